"""The demo's output folder: the files of an earlier demo in it are kept unless the run
is told to overwrite them (``navlearn demo --force``)."""

from __future__ import annotations

from pathlib import Path

from navlearn.errors import OutputError
from navlearn.experiments.demo import DEMO_FILES


def check_demo_output(output: str | Path, force: bool) -> None:
    """Refuse (OutputError) a folder holding an earlier demo's files, unless ``force``."""
    there = [f for f in DEMO_FILES if (Path(output) / f).exists()]
    if there and not force:
        raise OutputError(
            f"{Path(output) / there[0]} exists, from an earlier demo (use --force to overwrite"
            + (f" it and {len(there) - 1} more)" if len(there) > 1 else " it)")
        )
