"""The README's main job, `navlearn demo`, on tiny budgets: what it writes, that its
figures are those of its recordings, and that a stop keeps what was done."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from navlearn.experiments.demo import run_demo
from navlearn.learn.runs import load_policy
from navlearn.replay.reader import open_recording

pytestmark = pytest.mark.slow  # an integration module: the fast subset leaves it out

TINY = {"learn_trials": 40, "apply_trials": 20, "relearn_trials": 40}
STEPS = ["demo_1_learn_E1", "demo_2_apply_P1_E2", "demo_3_relearn_E2", "demo_4_apply_P2_E2"]


def _reached(path: str | Path) -> float:
    eps = list(open_recording(path).episodes())
    return sum(e.outcome == "REACHED" for e in eps) / len(eps)


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("demo")
    said: list[str] = []
    return out, run_demo(out, seed=0, say=said.append, **TINY) | {"said": said}


def test_the_demo_writes_the_whole_loop(demo):
    out, r = demo
    assert r["interrupted"] is False
    names = [Path(f).name for f in r["files"]]
    assert names[:4] == [f"{s}.mcap" for s in STEPS]
    assert {Path(f).suffix for f in r["files"][4:]} == {".rrd", ".png"}
    assert all(Path(f).stat().st_size > 0 for f in r["files"])
    # one lineage: learn E1 -> apply in E2 -> relearn that recording -> apply P2 in E2
    meta = [open_recording(out / f"{s}.mcap").metadata for s in STEPS]
    assert [m["phase"] for m in meta] == ["learning", "application", "relearning", "application"]
    assert [m["world"] for m in meta] == ["E1", "E2", "E2", "E2"]
    assert [m.get("parent") for m in meta[1:]] == [f"{s}.mcap" for s in STEPS[:3]]
    # the last step applies the policy that the relearning hands on
    applied = open_recording(out / f"{STEPS[3]}.mcap")
    handed_on = load_policy(out / f"{STEPS[2]}.mcap")
    for ep in applied.episodes():
        assert np.array_equal(ep.actions, handed_on.actions[ep.states])
    assert len(r["said"]) == 10 and r["said"][-1].startswith("5/5")
    # the P2 line names the policy the relearning recording says it handed on
    handed = open_recording(out / f"{STEPS[2]}.mcap").result
    p2_line = next(x for x in r["said"] if x.strip().startswith("P2:"))
    assert ("P1 itself" in p2_line) == (handed["policy"] == "q_initial.npy")
    assert ("RS_d reached" in p2_line) == handed["reached_rs_d"]


def test_the_demo_reports_its_recordings_figures(demo):
    out, r = demo
    assert r["p1_e2"] == _reached(out / f"{STEPS[1]}.mcap")
    assert r["p2_e2"] == _reached(out / f"{STEPS[3]}.mcap")
    rel = open_recording(out / f"{STEPS[2]}.mcap").metadata
    assert r["relearn"]["rs_c"] == pytest.approx(float(rel["rs_c"]))
    assert r["relearn"]["trials"] == TINY["relearn_trials"]


def test_the_demo_rrd_holds_both_runs(demo):
    from rerun.chunk import RrdReader

    out, r = demo
    rrd = next(f for f in r["files"] if f.endswith("P1_vs_P2_in_E2.rrd"))
    roots = {c.entity_path.strip("/").split("/")[0] for c in RrdReader(rrd).stream()}
    assert {STEPS[1], STEPS[3]} <= roots


def test_a_stopped_demo_goes_no_further(tmp_path):
    asked = []

    def stop() -> bool:  # Ctrl-C arrives once the learning step has run its trials
        asked.append(1)
        return len(asked) > TINY["learn_trials"]

    r = run_demo(tmp_path, say=lambda _: None, should_stop=stop, **TINY)
    assert r["interrupted"] is True
    assert [Path(f).name for f in r["files"]] == [f"{STEPS[0]}.mcap"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{STEPS[0]}.mcap"]
    assert len(list(open_recording(tmp_path / f"{STEPS[0]}.mcap").episodes())) == 40


def test_the_demo_command(tmp_path, monkeypatch):
    """`navlearn demo --json`: one JSON object on stdout, the steps on stderr, exit 0."""
    from click.testing import CliRunner

    import navlearn.experiments.demo
    from navlearn.cli.app import main

    monkeypatch.setattr(navlearn.experiments.demo.run_demo, "__kwdefaults__", {
        **navlearn.experiments.demo.run_demo.__kwdefaults__, **TINY
    })  # fmt: skip
    r = CliRunner().invoke(main, ["demo", "-o", str(tmp_path), "--json", "-q"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert [Path(f).name for f in s["files"][:4]] == [f"{x}.mcap" for x in STEPS]
    assert s["p2_e2"] == _reached(tmp_path / f"{STEPS[3]}.mcap")
    assert "5/5 writing" in r.stderr


def test_a_stopped_demo_command_exits_as_interrupted(tmp_path, monkeypatch):
    """The command says what it kept and exits 128 + the signal (130: Ctrl-C)."""
    from click.testing import CliRunner

    import navlearn.experiments.demo
    from navlearn.cli.app import main

    def stopped_demo(out, *, should_stop, **kw):
        return run_demo(out, should_stop=lambda: True, **{**kw, **TINY})

    monkeypatch.setattr(navlearn.experiments.demo, "run_demo", stopped_demo)
    r = CliRunner().invoke(main, ["demo", "-o", str(tmp_path)])
    assert r.exit_code == 130, r.output
    assert r.stderr.strip().splitlines()[-1] == (
        f"navlearn: demo stopped early; kept the complete episodes in "
        f"{tmp_path / (STEPS[0] + '.mcap')}"
    )
    assert "done in" not in r.stdout


def test_the_demo_is_the_readme_loop(demo, tmp_path):
    """Typing the README's loop (train --until 0.9, run, relearn) with the demo's budgets
    gives the demo's recordings: the same Q-tables at every step, the same figures."""
    out, r = demo
    p1, app, p2 = tmp_path / "p1.mcap", tmp_path / "p1_e2.mcap", tmp_path / "p2.mcap"
    steps = [
        ["train", "--world", "E1", "--until", 0.9, "--trials", TINY["learn_trials"], "-o", p1],
        ["run", "--world", "E2", "--policy", p1, "--trials", TINY["apply_trials"], "-o", app],
        ["relearn", app, "--relearn-trials", TINY["relearn_trials"], "-o", p2],
    ]
    from click.testing import CliRunner

    from navlearn.cli.app import main

    for args in steps:
        res = CliRunner().invoke(main, [str(a) for a in [*args, "-q"]])
        assert res.exit_code == 0, res.output
    for mine, theirs in zip((p1, app, p2), STEPS[:3], strict=True):
        a, b = open_recording(mine), open_recording(out / f"{theirs}.mcap")
        for name in ("q_initial.npy", "q_final.npy"):
            assert np.array_equal(a.attachment(name), b.attachment(name)), (theirs, name)
    assert _reached(app) == r["p1_e2"]
