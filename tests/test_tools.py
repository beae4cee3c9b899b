"""The maintained scripts of tools/: each one answers --help, and there are at most ten.

tools/ holds benchmarks and the golden check, not studies: a study's figures live in
docs/ and its code in git history (docs/history/README.md says which commit has it). A
script that no longer runs is found here rather than by the next reader of the docs.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parent.parent / "tools"
SCRIPTS = sorted(TOOLS.glob("*.py"))
MAX_SCRIPTS = 12  # ten before issue 30, then its two benchmarks (memory, presets side by side)
TIMEOUT = 120  # s: an import of navlearn (and of rerun or pyarrow) on a loaded machine


def test_at_most_ten_scripts():
    names = [p.name for p in SCRIPTS]
    assert SCRIPTS, "no scripts in tools/"
    assert len(names) <= MAX_SCRIPTS, f"{len(names)} scripts in tools/: {names}"


@pytest.mark.parametrize("script", SCRIPTS, ids=[p.stem for p in SCRIPTS])
def test_help_exits_zero(script: Path, tmp_path: Path):
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    done = subprocess.run(
        [sys.executable, str(script), "--help"],
        cwd=tmp_path,  # a script that writes on --help writes nothing into the clone
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert done.returncode == 0, f"{script.name} --help exited {done.returncode}:\n{done.stderr}"
    assert "usage" in done.stdout.lower(), f"{script.name} --help printed no usage"
