"""The whole algorithm over a sequence of worlds and Table 2 (paper sections 4-5): the run
folder's recordings, Table 2 rebuilt from the evaluation recordings alone, resuming
without rewriting, ``navlearn table``, and a world where P carries over.

The budgets are tiny, so P1 is weak (a few percent in E1) and the real monitor, which
looks for a drop of 20 points below RS_p, would rarely see one; the run that must
relearn uses a real ChangeMonitor with a low threshold instead.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import budgets, cli, one_line_error, tweak
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from navlearn.adapt import sequence
from navlearn.adapt.config import AdaptConfig
from navlearn.adapt.extensions.consolidate import Consolidate
from navlearn.adapt.extensions.values import ValuesEverywhere
from navlearn.adapt.monitor import ChangeMonitor
from navlearn.adapt.sequence import adapt, table_from_recordings
from navlearn.learn.learner import LearnConfig
from navlearn.learn.runs import record_training
from navlearn.replay.reader import open_recording
from navlearn.sim.world import load_world

pytestmark = pytest.mark.slow  # an integration module: the fast subset leaves it out

ACFG = budgets(learn=40, apply=30, min_apply=10, relearn=40, evals=20)
LCFG = LearnConfig(eval_every=20, eval_trials=20)


def plain_outcomes(path: Path) -> list[str]:
    """The /episode outcomes, read with the plain mcap library."""
    out = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, _ch, _m, d in reader.iter_decoded_messages(topics=["/episode"]):
            name = d.DESCRIPTOR.fields_by_name["outcome"].enum_type.values_by_number[d.outcome]
            out.append(name.name.removeprefix("OUTCOME_"))
    return out


def plain_rate(path: Path) -> float:
    o = plain_outcomes(path)
    return sum(x == "REACHED" for x in o) / len(o)


def run_adapt(out: Path, worlds, monitor, *, config=ACFG, lcfg=LCFG, seed=0):
    logs: list[str] = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sequence, "ChangeMonitor", monitor)
        table = adapt(worlds, out, seed=seed, config=config, learn_config=lcfg, log=logs.append)
    return table, logs


@pytest.fixture(scope="module")
def changed(tmp_path_factory) -> dict:
    """E1 -> E2 with a monitor that raises on a small drop, so that E2 is relearned."""
    out = tmp_path_factory.mktemp("seq") / "run"
    sensitive = functools.partial(ChangeMonitor, threshold=0.3)
    table, logs = run_adapt(out, ["E1", "E2"], sensitive)
    assert table["steps"][0]["change_detected"], "the monitor did not raise: nothing relearned"
    assert table["steps"][0]["relearn"], "change detected but no relearning (no collision?)"
    return {"dir": out, "table": table, "logs": logs, "sensitive": sensitive}


def test_the_run_folder_holds_every_phase(changed):
    d = changed["dir"]
    names = sorted(p.name for p in d.glob("*.mcap"))
    assert names == sorted(
        [
            "01_learn_E1.mcap",
            "02_apply_P1_E2.mcap",
            "03_relearn_E2.mcap",
            "eval_P1_E1.mcap",
            "eval_P1_E2.mcap",
            "eval_P2_E1.mcap",
            "eval_P2_E2.mcap",
        ]
    )
    assert (d / "table2.json").is_file() and (d / "table2.md").is_file()
    phases = {p.name: open_recording(p) for p in d.glob("*.mcap")}
    assert phases["01_learn_E1.mcap"].phase == "learning"
    assert phases["02_apply_P1_E2.mcap"].phase == "application"
    assert phases["03_relearn_E2.mcap"].phase == "relearning"
    assert phases["03_relearn_E2.mcap"].metadata["parent"] == "02_apply_P1_E2.mcap"
    assert phases["02_apply_P1_E2.mcap"].metadata["parent"] == "01_learn_E1.mcap"
    for name, rec in phases.items():
        assert not rec.truncated, name
        if name.startswith("eval_"):
            label, world = name[5:-5].split("_")
            assert rec.phase == "application"
            assert rec.metadata["purpose"] == "evaluation"
            assert rec.metadata["policy_label"] == label
            assert rec.world == world
            want = "01_learn_E1.mcap" if label == "P1" else "03_relearn_E2.mcap"
            assert rec.metadata["policy_file"] == want
            assert rec.metadata["parent"] == want
            assert len(plain_outcomes(rec.path)) == ACFG.evaluation.trials


def test_evaluations_use_the_same_starts(changed):
    """P1 and P2 are compared on the fixed evaluation starts of each world."""
    d = changed["dir"]
    for w in ("E1", "E2"):
        s1 = [e.start_pose for e in open_recording(d / f"eval_P1_{w}.mcap").episodes()]
        s2 = [e.start_pose for e in open_recording(d / f"eval_P2_{w}.mcap").episodes()]
        expected = load_world(w).sample_starts(LCFG.eval_seed, ACFG.evaluation.trials)
        assert s1 == s2
        assert np.allclose(np.array(s1), np.array(expected), atol=1e-9)


def test_table_reproduces_the_evaluation_outcomes_exactly(changed):
    d, table = changed["dir"], changed["table"]
    again = table_from_recordings(d)
    stored = json.loads((d / "table2.json").read_text())
    assert again["policies"] == stored["policies"] == ["P1", "P2"]
    assert again["worlds"] == stored["worlds"] == ["E1", "E2"]
    for i, p in enumerate(again["policies"]):
        for j, w in enumerate(again["worlds"]):
            rate = plain_rate(d / f"eval_{p}_{w}.mcap")
            assert again["success"][i][j] == rate
            assert stored["success"][i][j] == rate
            assert table["success"][i][j] == rate
    n_sr = len(open_recording(d / "03_relearn_E2.mcap").attachment("relearn_states.npy"))
    assert again["s_r"] == stored["s_r"] == [None, n_sr]
    md = (d / "table2.md").read_text()
    for p, row, nsr in zip(again["policies"], again["success"], again["s_r"], strict=True):
        line = next(x for x in md.splitlines() if x.startswith(f"| {p} |"))
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[1] == ("-" if nsr is None else str(nsr))
        assert cells[2:] == [f"{100 * v:.1f}" for v in row]


def test_steps_record_the_detection_and_the_relearning(changed):
    d, step = changed["dir"], changed["table"]["steps"][0]
    app = d / "02_apply_P1_E2.mcap"
    n_app = len(plain_outcomes(app))
    assert step["world"] == "E2" and step["apply"] == app.name
    assert step["rs_c"] == plain_rate(app)
    assert step["detected_at"] is not None
    # stopped once the change was declared and min_apply trials were run
    assert n_app == max(step["detected_at"], ACFG.monitor.min_apply) <= ACFG.monitor.apply_trials
    rel = open_recording(d / "03_relearn_E2.mcap")
    assert step["relearn"] == rel.path.name
    assert step["s_r"] == len(rel.attachment("relearn_states.npy"))
    assert rel.metadata["rs_c"] == pytest.approx(plain_rate(app))
    p1 = open_recording(d / "01_learn_E1.mcap").result["greedy_success_rate"]
    assert rel.metadata["rs_p"] == pytest.approx(p1)
    assert any("change detected in E2" in x for x in changed["logs"])


def test_adapt_resumes_without_rewriting_a_recording(changed):
    d = changed["dir"]
    before = {p.name: p.stat().st_mtime_ns for p in d.glob("*.mcap")}
    table, logs = run_adapt(d, ["E1", "E2"], changed["sensitive"])
    after = {p.name: p.stat().st_mtime_ns for p in d.glob("*.mcap")}
    assert after == before
    assert table["success"] == changed["table"]["success"]
    assert table["steps"] == changed["table"]["steps"]
    assert not any(x.startswith(("learning in", "applying", "change detected")) for x in logs)


def test_table_cli_matches_table2_json(changed):
    d = changed["dir"]
    r = cli("table", d, "--json")
    assert r.exit_code == 0, r.output + r.stderr
    j = json.loads(r.stdout)
    stored = json.loads((d / "table2.json").read_text())
    assert j["success"] == stored["success"]
    assert j["policies"] == stored["policies"] and j["worlds"] == stored["worlds"]
    text = cli("table", d)
    assert text.exit_code == 0 and "| P2 |" in text.stdout


def test_table_of_a_folder_without_evaluations_is_a_one_line_error(tmp_path):
    r = cli("table", tmp_path)
    assert r.exit_code != 0
    assert "Traceback" not in r.output + r.stderr
    assert r.stderr.strip().startswith("navlearn: error: ")
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_monitor_that_never_raises_carries_p_over(tmp_path):
    quiet = functools.partial(ChangeMonitor, threshold=1e9)
    d = tmp_path / "run"
    table, logs = run_adapt(d, ["E1", "E2"], quiet)
    step = table["steps"][0]
    assert step["change_detected"] is False and step["relearn"] is None
    assert any("P1 carries over as P2" in x for x in logs)
    assert not list(d.glob("*_relearn_*.mcap"))
    assert len(plain_outcomes(d / "02_apply_P1_E2.mcap")) == ACFG.monitor.apply_trials
    for w in ("E1", "E2"):
        assert open_recording(d / f"eval_P2_{w}.mcap").metadata["policy_file"] == (
            "01_learn_E1.mcap"
        )
    assert table["policies"] == ["P1", "P2"]
    assert table["success"][0] == table["success"][1]  # one policy, the same starts


@pytest.fixture
def zero_rate_p1(tmp_path) -> Path:
    """A run folder whose P1 (learned in E1) reached the target in none of its
    evaluation trials: RS_p = 0."""
    d = tmp_path / "run"
    lcfg = LearnConfig(eval_every=20, eval_trials=10)
    for seed in range(10):
        s = record_training(
            "E1", d / "01_learn_E1.mcap", seed=seed, trials=40, config=lcfg, force=True
        )
        if s.greedy_success_rate == 0.0:
            return d
    pytest.fail("no seed gave a P1 with a greedy success rate of 0")


def test_a_policy_that_never_succeeded_cannot_drop(zero_rate_p1):
    """With RS_p = 0 there is no rate to fall from: in the same world, no change."""
    cfg = budgets(learn=40, apply=30, min_apply=10, relearn=20, evals=10)
    table = adapt(
        ["E1", "E1"],
        zero_rate_p1,
        config=cfg,
        learn_config=LearnConfig(eval_every=20, eval_trials=10),
    )
    assert table["steps"][0]["change_detected"] is False


def test_a_world_file_in_the_sequence_names_its_recordings_by_its_stem(changed, tmp_path):
    import navlearn
    from navlearn.adapt.sequence import world_slug

    world_file = tmp_path / "maps" / "my_e2.toml"
    world_file.parent.mkdir()
    world_file.write_text((Path(navlearn.__file__).parent / "worlds" / "E2.toml").read_text())
    assert world_slug(str(world_file)) == "my_e2" and world_slug("E3") == "E3"
    out = tmp_path / "run"
    short = budgets(learn=20, apply=10, min_apply=5, relearn=20, evals=5)
    table, _ = run_adapt(out, ["E1", str(world_file)], changed["sensitive"], config=short)
    names = {p.name for p in out.glob("*.mcap")}
    assert "02_apply_P1_my_e2.mcap" in names and "eval_P1_my_e2.mcap" in names
    assert table["steps"][0]["apply"] == "02_apply_P1_my_e2.mcap"


def test_table_2_keeps_the_order_of_the_sequence(changed, tmp_path):
    """A world file whose name sorts before E1 is still the second world (column 2)."""
    import navlearn
    from navlearn.experiments.table2 import aggregate_table2

    world_file = tmp_path / "second.toml"
    text = (Path(navlearn.__file__).parent / "worlds" / "E2.toml").read_text()
    world_file.write_text(text.replace('name = "E2"', 'name = "A2"'))
    out = tmp_path / "run"
    short = budgets(learn=20, apply=10, min_apply=5, relearn=20, evals=5)
    table, _ = run_adapt(out, ["E1", str(world_file)], changed["sensitive"], config=short)
    assert table["worlds"] == ["E1", "A2"]
    assert table_from_recordings(out)["worlds"] == ["E1", "A2"]
    e1 = plain_rate(out / "eval_P1_E1.mcap")
    a2 = plain_rate(out / "eval_P1_second.mcap")
    assert table["success"][0] == [e1, a2]
    # a table stored in the earlier, sorted order is put back in the sequence's order
    old = {**table, "seed": 0, "worlds": ["A2", "E1"],
           "success": [row[::-1] for row in table["success"]]}  # fmt: skip
    agg = aggregate_table2([old], {"worlds": ["E1", str(world_file)]})
    assert agg["worlds"] == ["E1", "A2"]
    assert [c["mean"] for c in agg["success"][0]] == [e1, a2]
    assert agg["per_seed"]["0"]["success"][0] == [e1, a2]


@pytest.mark.parametrize("widen_on", [None, ("COLLIDED",)])
def test_relearn_on_time_outs_makes_s_r_of_their_last_states(changed, tmp_path, widen_on):

    from navlearn.adapt.monitor import collision_states

    out = tmp_path / "run"
    cfg = tweak(ACFG, relearn={"s_r_from": ["TIMEOUT"]}, widen=widen_on and {"on": widen_on})
    table, _ = run_adapt(out, ["E1", "E2"], changed["sensitive"], config=cfg)
    step = table["steps"][0]
    assert step["relearn"], step
    app = list(open_recording(out / step["apply"]).episodes())
    timeouts = collision_states(app, ACFG.relearn.k, ("TIMEOUT",))
    crashes = collision_states(app, ACFG.relearn.k, ("COLLIDED",))
    assert timeouts and set(timeouts) != set(crashes)  # the choice makes a difference here
    rel = open_recording(out / step["relearn"])
    assert rel.metadata["s_r_initial"] == len(timeouts)
    assert rel.metadata["widen_on"] == list(widen_on or ["TIMEOUT"])
    assert set(timeouts) <= set(rel.attachment("relearn_states.npy").tolist())


def test_relearn_on_takes_failures_only(tmp_path):
    r = cli("adapt", "--worlds", "E1", "-o", tmp_path / "x", "--relearn-on", "timeout,reached")
    line = one_line_error(r)
    assert '--relearn-on: one of collided, timeout, out_of_field, not "reached"' in line
    assert not (tmp_path / "x").exists()


def test_every_phase_reports_progress(changed, tmp_path):
    """adapt(progress=...) makes one progress callback per learning, application and
    relearning phase, labelled, with the phase's budget; the last count each one hears is
    the number of trials its recording holds."""
    totals: dict[str, int] = {}
    calls: dict[str, list] = {}

    def factory(label: str, total: int):
        totals[label], calls[label] = total, []
        return lambda done, _rate: calls[label].append(done)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sequence, "ChangeMonitor", changed["sensitive"])
        adapt(["E1", "E2"], tmp_path, config=ACFG, learn_config=LCFG, progress=factory)
    assert totals == {
        "learn E1": ACFG.learn.trials,
        "apply P1 in E2": ACFG.monitor.apply_trials,
        "relearn E2": ACFG.relearn.trials,
    }
    files = {"learn E1": "01_learn_E1", "apply P1 in E2": "02_apply_P1_E2"}
    files["relearn E2"] = "03_relearn_E2"
    for label, name in files.items():
        n = len(plain_outcomes(tmp_path / f"{name}.mcap"))
        assert calls[label][-1] == n, label
        assert calls[label] == sorted(calls[label])  # counts only go up


def test_adapt_prints_progress_lines_in_a_log(tmp_path, monkeypatch):
    from navlearn.cli.progress import ProgressBar

    monkeypatch.setattr(ProgressBar, "LINE_EVERY", 0.0)
    r = cli("adapt", "--worlds", "E1", "-o", tmp_path / "run", "--learn-trials", 40,
            "--eval-trials", 20)  # fmt: skip
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("learn E1: ")]
    assert lines and lines[-1].startswith("learn E1: 40/40 trials")


def test_cycles_relearn_a_world_again_against_the_same_rs_p(changed, tmp_path):
    """--cycles: after a relearning P is applied in the same world again, compared
    against the RS_p of the world before, and relearned while it still falls short."""

    refs: list[float] = []

    def monitor(rs_p, **kw):
        refs.append(rs_p)
        return changed["sensitive"](rs_p, **kw)

    out = tmp_path / "run"
    table, logs = run_adapt(out, ["E1", "E2"], monitor, config=tweak(ACFG, cycles={"max": 3}))
    step = table["steps"][0]
    rels = sorted(out.glob("*_relearn_E2*.mcap"), key=lambda p: int(p.name.split("_")[0]))
    apps = sorted(out.glob("*_apply_*_E2*.mcap"), key=lambda p: int(p.name.split("_")[0]))
    assert len(rels) >= 2, (logs, "the sensitive monitor should raise again after relearning")
    assert step["cycles"] == len(rels) <= 3 and len(apps) in (len(rels), len(rels) + 1)
    assert [p.name for p in apps[:2]] == ["02_apply_P1_E2.mcap", "04_apply_P2_E2_again1.mcap"]
    first = open_recording(rels[0]).metadata
    # every cycle compares against, and relearns towards, the same RS_p
    assert refs == [pytest.approx(first["rs_p"])] * len(apps)
    for i, rel in enumerate(rels):
        meta = open_recording(rel).metadata
        assert meta["rs_p"] == pytest.approx(first["rs_p"])
        assert meta["rs_c"] == pytest.approx(plain_rate(apps[i]))
        # each application runs the policy the relearning before it handed on
        if i:
            assert open_recording(apps[i]).metadata["parent"] == rels[i - 1].name
    assert step["relearn"] == rels[-1].name
    assert step["trials"] == sum(open_recording(r).result["trials"] for r in rels)
    union = set().union(
        *(open_recording(r).attachment("relearn_states.npy").tolist() for r in rels)
    )
    assert step["s_r"] == len(union) == table["s_r"][1]
    assert table["policies"] == ["P1", "P2"]  # a cycle makes no new policy label
    # one cycle is the run without cycles, file for file
    assert not list(changed["dir"].glob("*_again*"))


def test_reference_rs_compares_and_relearns_against_the_prespecified_rate(changed, tmp_path):

    refs: list[float] = []

    def monitor(rs_p, **kw):
        refs.append(rs_p)
        return changed["sensitive"](rs_p, **kw)

    out = tmp_path / "run"
    cfg = tweak(ACFG, monitor={"reference": "rs"}, learn={"rs": 0.85})
    table, _ = run_adapt(out, ["E1", "E2"], monitor, config=cfg)
    p1 = open_recording(out / "01_learn_E1.mcap").result["greedy_success_rate"]
    assert p1 != pytest.approx(0.85)  # tiny budgets: P1's own rate is far from RS
    assert refs == [0.85]
    assert open_recording(out / "02_apply_P1_E2.mcap").metadata["rs_p"] == pytest.approx(0.85)
    step = table["steps"][0]
    assert step["rs_p"] == pytest.approx(0.85)
    assert step["rs_d"] == pytest.approx(step["rs_c"] + 0.5 * (0.85 - step["rs_c"]))


def test_judge_drop_judges_a_relearning_on_the_earlier_worlds(changed, tmp_path, monkeypatch):
    """--judge-drop 0.1: E2's relearning is judged on E1, with P1's own E1 rate (on the
    evaluation starts) less 0.1 as the floor; without it, on nothing."""
    import shutil

    from navlearn.adapt.relearn import relearn_config
    from navlearn.learn.learner import evaluate
    from navlearn.learn.runs import load_policy

    seen: list = []
    real = sequence.relearn

    def spy(*a, **kw):
        seen.append(kw["judges"])
        return real(*a, **kw)

    monkeypatch.setattr(sequence, "relearn", spy)
    out = tmp_path / "run"
    out.mkdir()
    for name in ("01_learn_E1.mcap", "02_apply_P1_E2.mcap"):  # resumed: the same P1 and RS_c
        shutil.copy(changed["dir"] / name, out / name)
    table, _ = run_adapt(out, ["E1", "E2"], changed["sensitive"],
                         config=tweak(ACFG, judges={"drop": 0.1}))  # fmt: skip
    p1 = load_policy(out / "01_learn_E1.mcap")
    rate = evaluate(p1.actions, load_world("E1"), p1.spec, relearn_config(LCFG, 20))
    assert seen == [[("E1", pytest.approx(max(0.0, rate.success_rate - 0.1)))]]
    meta = open_recording(out / "03_relearn_E2.mcap").metadata
    assert meta["judges"][0][0] == "E1"
    res = open_recording(out / "03_relearn_E2.mcap").result
    assert res["judges"][0]["world"] == "E1"
    # the run without judge_drop passed none
    assert "judges" not in open_recording(changed["dir"] / "03_relearn_E2.mcap").metadata


def test_judge_drop_out_of_range_is_a_one_line_error(tmp_path):
    r = cli("adapt", "--worlds", "E1,E2", "-o", tmp_path / "run", "--judge-drop", "2")
    assert "--judge-drop: a number from 0 to 1, not 2.0" in one_line_error(r)
    assert not (tmp_path / "run").exists()


def test_consolidate_reaches_each_relearning(changed, tmp_path, monkeypatch):
    """--consolidate (with --judge-drop and --values all) is passed to every relearning
    and recorded in its metadata."""
    import shutil

    seen: list = []
    real = sequence.relearn

    def spy(*a, **kw):
        seen.append((a[2].consolidate, a[2].values_everywhere, bool(kw["judges"])))
        return real(*a, **kw)

    monkeypatch.setattr(sequence, "relearn", spy)
    out = tmp_path / "run"
    out.mkdir()
    for name in ("01_learn_E1.mcap", "02_apply_P1_E2.mcap"):
        shutil.copy(changed["dir"] / name, out / name)
    cfg = tweak(ACFG, judges={"drop": 0.1}, values_everywhere={}, consolidate={})
    run_adapt(out, ["E1", "E2"], changed["sensitive"], config=cfg)
    assert seen == [(Consolidate(), ValuesEverywhere(), True)]
    assert open_recording(out / "03_relearn_E2.mcap").metadata["consolidate"] is True
    assert "consolidations" in open_recording(out / "03_relearn_E2.mcap").result


@pytest.mark.parametrize("extra", [[], ["--judge-drop", "0.1"], ["--values-everywhere"]])
def test_consolidate_without_judges_and_values_everywhere_is_a_one_line_error(tmp_path, extra):
    for cmd in (["adapt", "--worlds", "E1,E2"], ["experiment", "table2", "--seeds", "1"]):
        r = cli(*cmd, "-o", tmp_path / "run", "--preset", "paper-strict", "--consolidate", *extra)
        line = one_line_error(r)
        assert "consolidate: needs" in line
        assert not (tmp_path / "run").exists()
    # AdaptConfig checks the judges, RelearnConfig the values
    with pytest.raises(ValueError, match=r"consolidate: needs \[judges\]"):
        tweak(AdaptConfig(), values_everywhere={}, consolidate={})
    with pytest.raises(ValueError, match=r"consolidate: needs \[values_everywhere\]"):
        tweak(AdaptConfig(), judges={"drop": 0.1}, consolidate={})


def test_judge_floors_come_from_the_worlds_first_policy_on_resume(changed, tmp_path, monkeypatch):
    """A resumed run whose first relearning of E2 is done still takes the floors of the
    next cycle from P1, not from the policy that relearning handed on."""
    import shutil

    from navlearn.learn.runs import load_policy

    used: list = []
    real = sequence.Sequence.judges

    def spy(self, pol, earlier):
        used.append(pol)
        return real(self, pol, earlier)

    monkeypatch.setattr(sequence.Sequence, "judges", spy)
    out = tmp_path / "run"
    out.mkdir()
    for name in ("01_learn_E1.mcap", "02_apply_P1_E2.mcap", "03_relearn_E2.mcap"):
        shutil.copy(changed["dir"] / name, out / name)
    run_adapt(out, ["E1", "E2"], changed["sensitive"],
              config=tweak(ACFG, judges={"drop": 0.1}, cycles={"max": 2}))  # fmt: skip
    if not used:
        pytest.skip("the monitor did not raise again after the relearning")
    p1, p2 = load_policy(out / "01_learn_E1.mcap"), load_policy(out / "03_relearn_E2.mcap")
    assert not np.array_equal(p1.actions, p2.actions), "P2 is P1: the test shows nothing"
    assert len(used) == 1 and np.array_equal(used[0].actions, p1.actions)
