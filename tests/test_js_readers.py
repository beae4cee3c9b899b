"""Recordings read as Foxglove reads them: ``@mcap/core``'s indexed reader under Node.js.

``tests/js/read_indexed.mjs`` opens each file with ``McapIndexedReader`` (the summary and
every chunk's message indexes), decompresses with ``@mcap/support`` and decodes every
message with protobufjs from the schemas embedded in the file. Every kind of recording
navlearn writes is read that way (training, application, relearning, and a cut-off file
after ``navlearn repack`` salvaged it) and held to navlearn's own reader: message
counts, states, actions and modes, rewards, outcomes, seeds, sonar and pose.

``.ci/run`` installs the Node packages (``npm install --prefix tests/js``); where Node.js
is missing the tests are skipped, and where only the packages are, they are installed
here first.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import cli_process

from navlearn.record import messages as m
from navlearn.replay.reader import open_recording

JS = Path(__file__).parent / "js"
NODE = shutil.which("node")
pytestmark = [
    pytest.mark.slow,  # an integration module: the fast subset leaves it out
    pytest.mark.skipif(
        NODE is None, reason="Node.js is not installed (.ci/run installs it and runs these tests)"
    ),
]
PER_DECISION = ["/sensor/sonar", "/sensor/camera", "/robot/pose", "/state", "/action", "/reward"]


@pytest.fixture(scope="module")
def node_modules() -> Path:
    """tests/js/node_modules, installed from tests/js/package.json if it is not there."""
    if not (JS / "node_modules" / "@mcap" / "core").exists():
        npm = shutil.which("npm")
        assert npm, "npm is missing: install the packages with `npm install --prefix tests/js`"
        p = subprocess.run(
            [npm, "install", "--no-audit", "--no-fund", "--no-package-lock"],
            cwd=JS,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert p.returncode == 0, f"npm install in tests/js failed: {p.stderr[-2000:]}"
    return JS / "node_modules"


def read_with_node(*paths: Path) -> list[dict]:
    """read_indexed.mjs's JSON line per file (an AssertionError with its stderr if it fails)."""
    p = subprocess.run(
        [NODE, str(JS / "read_indexed.mjs"), *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr
    return [json.loads(line) for line in p.stdout.splitlines()]


def cut_before_last_episode(src: Path, dst: Path) -> int:
    """``src`` cut 10 bytes into its last ``/episode`` chunk: the last episode's decision
    chunk is whole, its ``/episode`` is not (the cut a salvage must clean up)."""
    from mcap.reader import make_reader

    with open(src, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    episode_chunks = [c for c in chunks if c.message_start_time == c.message_end_time]
    at = episode_chunks[-1].chunk_start_offset + 10
    dst.write_bytes(src.read_bytes()[:at])
    return at


@pytest.fixture(scope="module")
def files(small_runs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The three recordings, and a cut-off copy of the training run salvaged by repack."""
    d = tmp_path_factory.mktemp("js")
    cut = d / "cut.mcap"
    cut_before_last_episode(small_runs["train"], cut)
    salvaged = d / "salvaged.mcap"
    p = cli_process("repack", cut, "-o", salvaged, "--json")
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)
    assert summary["truncated"] and summary["dropped_chunks"] == 1
    return {**small_runs, "cut": cut, "salvaged": salvaged}


def expected(path: Path) -> dict:
    """What navlearn's reader finds in ``path``, laid out as read_indexed.mjs prints it."""
    rec = open_recording(path)
    eps = list(rec.episodes(sensors=True))
    out: dict = {"/state": [], "/action": [], "/reward": [], "/episode": [], "sonar": []}
    out["pose"] = []
    for e in eps:
        for i in range(e.steps):
            out["/state"].append([e.index, i, int(e.states[i])])
            out["/action"].append([e.index, i, int(e.actions[i]), m.MODES[e.modes[i]]])
            last = i == e.steps - 1
            out["/reward"].append(
                [
                    e.index,
                    i,
                    float(e.rewards[i]),
                    int(e.next_states[i]),
                    bool(last and e.terminated),
                    bool(last and e.truncated),
                    bool(e.learned[i]),
                ]
            )
        out["/episode"].append([e.index, e.world, str(e.seed), e.outcome, e.steps])
        out["sonar"].append(e.sonar)
        out["pose"].append(e.pose)
    out["decisions"] = sum(e.steps for e in eps)
    out["episodes"] = len(eps)
    out["truncated"] = rec.truncated
    return out


@pytest.mark.parametrize("name", ["train", "app", "relearn", "salvaged"])
def test_the_indexed_reader_reads_what_navlearn_reads(node_modules, files, name):
    (got,) = read_with_node(files[name])
    # the cut-off file's salvage holds exactly what navlearn reads from the cut-off file
    want = expected(files["cut" if name == "salvaged" else name])
    assert want["episodes"] > 0
    if name == "salvaged":
        assert want["truncated"], "the cut-off file reads as cut off"
        assert not open_recording(files["salvaged"]).truncated
    n = want["decisions"]
    assert got["counts"] == {
        "/world": 1,
        **dict.fromkeys(PER_DECISION, n),
        "/episode": want["episodes"],
    }
    assert got["statistics"] == 1 + 6 * n + want["episodes"]
    for topic in ("/state", "/action", "/reward", "/episode"):
        assert got["topics"][topic] == want[topic], topic
    assert {x[3] for x in got["topics"]["/episode"]} <= {
        "REACHED",
        "COLLIDED",
        "TIMEOUT",
        "OUT_OF_FIELD",
    }
    sonar = np.array([r[2] for r in got["topics"]["/sensor/sonar"]])
    assert {r[1] for r in got["topics"]["/sensor/sonar"]} == {"robot"}
    np.testing.assert_array_equal(sonar, np.concatenate(want["sonar"]))
    pose = got["topics"]["/robot/pose"]
    assert {(p[1], p[2]) for p in pose} == {("world", "robot")}
    xyh = np.array([[p[3], p[4], 2 * math.atan2(p[5], p[6])] for p in pose])
    np.testing.assert_allclose(xyh, np.concatenate(want["pose"]), rtol=0, atol=1e-12)
    if name == "relearn":
        assert {"POLICY", "EXPLORE"} <= {a[3] for a in got["topics"]["/action"]}
        assert "relearn_states.npy" in got["attachments"]


def test_the_compact_layout_is_refused_by_the_indexed_reader_and_repack_fixes_it(
    node_modules, files, tmp_path
):
    compact = tmp_path / "compact.mcap"
    p = cli_process("repack", files["train"], "-o", compact, "--compact")
    assert p.returncode == 0, p.stderr
    # what the message indexes cost: 16 bytes a message at least
    messages = sum(open_recording(files["train"]).scan()["channels"].values())
    assert files["train"].stat().st_size - compact.stat().st_size >= 16 * messages
    r = subprocess.run(
        [NODE, str(JS / "read_indexed.mjs"), str(compact)], capture_output=True, text=True
    )
    assert r.returncode == 1
    assert "chunk index without message indexes" in r.stderr
    back = tmp_path / "indexed.mcap"
    assert cli_process("repack", compact, "-o", back).returncode == 0
    (got,) = read_with_node(back)
    assert got["topics"]["/state"] == expected(files["train"])["/state"]
