"""Sweeps of the paper's experiments (issue 6) on tiny budgets: the files they write, the
aggregate arithmetic against numpy on the per-seed JSON, resuming (finished jobs are
skipped, a deleted result is redone alone), and the same results from a process pool,
from one process and from Ray.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
from conftest import budgets

from navlearn.adapt.config import AdaptConfig
from navlearn.experiments import baselines, defaults, features, runner, stats, table2, transfer
from navlearn.learn.learner import LearnConfig
from navlearn.replay.reader import open_recording
from navlearn.sim.noise import OFF as OFF_NOISE

pytestmark = pytest.mark.slow  # an integration module: the fast subset leaves it out

SEEDS = (0, 1)
# two small world files (written below) where P1 learns fast and the second world breaks
# it: the whole adaptation path (change detected, S_r, relearning) runs on tiny budgets
NEAR1 = """name = "near1"
description = "test: the target straight ahead of a narrow start strip"
time_limit = 12.0
[field]
width = 3.0
height = 3.0
[target]
x = 1.5
y = 2.0
[start]
x = [1.3, 1.7]
y = [0.5, 0.7]
heading = [75.0, 105.0]
[[obstacles]]
x = 0.4
y = 2.6
"""
NEAR2 = NEAR1.replace("near1", "near2") + "[[obstacles]]\nx = 1.75\ny = 1.3\n"
# relative names: sequence.adapt names its recordings after the worlds as given
WORLDS = ["near1.toml", "near2.toml"]
LEARN = LearnConfig(curriculum_trials=0, epsilon_decay_trials=30, eval_every=10, eval_trials=20)
ADAPT = budgets(learn=30, apply=30, min_apply=10, relearn=40, evals=20)
# two direction x two range features with both image features: theta_min and not
SPACES = features.feature_spaces([("g_x", "g_h")], ["d_min", None], ["theta_min", None])
FEATURES = dict(spaces=SPACES, trials=20, learn_config=LearnConfig(eval_every=10, eval_trials=10))


@pytest.fixture(scope="module", autouse=True)
def in_world_folder(tmp_path_factory: pytest.TempPathFactory):
    """Run this module's tests in a folder holding near1.toml and near2.toml."""
    d = tmp_path_factory.mktemp("worlds")
    (d / "near1.toml").write_text(NEAR1)
    (d / "near2.toml").write_text(NEAR2)
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(d)
        yield d


def load(path: Path) -> dict:
    return json.loads(path.read_text())


def results(root: Path) -> dict[str, dict]:
    """Every result.json under ``root`` without its wall time, by job folder."""
    out = {}
    for p in sorted(root.rglob(runner.RESULT)):
        rec = load(p)
        rec.pop("wall_time")
        out[str(p.parent.relative_to(root))] = rec
    return out


def mtimes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob(runner.RESULT)}


def check_stats(s: dict, values: list) -> None:
    """A stats dict against numpy on the values (None values left out)."""
    v = np.array([x for x in values if x is not None], dtype=float)
    assert s["n"] == len(v)
    if not len(v):
        assert s["mean"] is None
        return
    assert s["mean"] == pytest.approx(v.mean(), abs=1e-12)
    assert s["min"] == v.min() and s["max"] == v.max()
    if len(v) > 1:
        assert s["std"] == pytest.approx(v.std(ddof=1), abs=1e-12)
    else:
        assert s["std"] is None


class Log(list):
    def __call__(self, msg: str) -> None:
        self.append(msg)

    def finished(self) -> list[str]:
        """The job keys of the one-per-job progress lines."""
        return sorted(m.split("] ", 1)[1].split(":", 1)[0] for m in self if m.startswith("["))


# --- the pure parts ---------------------------------------------------------------------


def test_a_report_table_and_head_are_markdown() -> None:
    rows = [[1, None], ["x", 2.5]]
    assert stats.table("a | b", "lr", rows) == [
        "| a | b |",
        "|---|---:|",
        "| 1 | None |",
        "| x | 2.5 |",
    ]
    assert stats.report_head("T", [0, 1], ": what.") == ["# T", "", "2 seeds (0..1): what.", ""]
    head = stats.report_head("T", [4, 7], ".", "navlearn x")
    assert head == ["# T", "", "seeds 4, 7.", "", "Command: `navlearn x`", ""]
    assert stats.text(["a", "b"]) == "a\nb\n"


def test_stats_against_numpy() -> None:
    vals = [0.25, None, 0.5, 0.125, 1.0]
    check_stats(stats.stats(vals), vals)
    check_stats(stats.stats([0.3]), [0.3])
    assert stats.stats([None, None]) == {
        "n": 0,
        "mean": None,
        "std": None,
        "min": None,
        "max": None,
    }


def test_feature_spaces_are_figure_4() -> None:
    spaces = features.feature_spaces()
    assert len(spaces) == 75
    assert len({features.space_name(s) for s in spaces}) == 75
    assert features.space_features(
        {"image": ["g_x", "g_h"], "direction": "theta_min", "range": "d_min"}
    ) == ["g_x", "g_h", "theta_min", "d_min"]
    from navlearn.state.quantizer import auto_spec

    assert max(auto_spec(features.space_features(s)).n_states for s in spaces) <= 3060


# --- the runner: skipping, interrupting, failing ------------------------------------------


def stop_myself(out_dir: Path, *, n: int, should_stop) -> dict:
    """A job that is asked to stop while it runs (as by Ctrl-C)."""
    if n == 1:
        os.kill(os.getpid(), signal.SIGINT)
    return {"n": n}


def fail(out_dir: Path, *, n: int, should_stop) -> dict:
    if n == 1:
        raise RuntimeError("boom")
    return {"n": n}


def test_a_stopped_job_writes_no_result_and_the_sweep_stops(tmp_path: Path) -> None:
    jobs = [runner.Job(f"j{n}", stop_myself, {"n": n}) for n in range(3)]
    log = Log()
    rep = runner.run_jobs(jobs, tmp_path, workers=1, log=log)
    assert rep.ran == ["j0"] and rep.interrupted == ["j1"] and rep.not_run == ["j2"]
    assert rep.stopped and not rep.complete
    assert (tmp_path / "j0" / runner.RESULT).exists()
    assert not (tmp_path / "j1" / runner.RESULT).exists()
    # resuming runs j1 and j2 only (j1 stops again: it asks for it every time)
    rep = runner.run_jobs(jobs, tmp_path, workers=1, log=log)
    assert rep.skipped == ["j0"] and rep.interrupted == ["j1"]


def test_a_failed_job_is_reported_and_the_others_finish(tmp_path: Path) -> None:
    jobs = [runner.Job(f"j{n}", fail, {"n": n}) for n in range(3)]
    rep = runner.run_jobs(jobs, tmp_path, workers=2, log=Log())
    assert sorted(rep.ran) == ["j0", "j2"] and list(rep.failed) == ["j1"]
    assert "RuntimeError: boom" in rep.failed["j1"]
    assert "boom" in (tmp_path / "j1" / "error.txt").read_text()
    with pytest.raises(runner.ExperimentIncomplete, match="1 failed"):
        runner.run_sweep("t", jobs, tmp_path, lambda r: "", workers=1, log=Log())


def my_pid(out_dir: Path, *, n: int, should_stop) -> dict:
    return {"pid": os.getpid()}


@pytest.mark.parametrize("cpus", [1, 2])
def test_the_default_workers_are_the_cpus_this_process_may_use(tmp_path, monkeypatch, cpus):
    from navlearn.record import recorder as recording

    monkeypatch.setattr(recording, "usable_cpus", lambda: cpus)  # as under taskset
    jobs = [runner.Job(f"j{n}", my_pid, {"n": n}) for n in range(2)]
    rep = runner.run_jobs(jobs, tmp_path, log=Log())
    in_here = [rep.results[f"j{n}"]["pid"] == os.getpid() for n in range(2)]
    assert in_here == [cpus == 1] * 2  # one CPU: in this process; two: a pool


def echo_seed(out_dir: Path, *, seed: int, config: AdaptConfig, learn_config=None,
              should_stop=None) -> dict:  # fmt: skip
    return {"seed": seed, "k": config.relearn.k}


def test_a_sweep_made_before_a_setting_was_added_resumes(tmp_path: Path) -> None:
    params = {"config": AdaptConfig(), "learn_config": LearnConfig(noise=OFF_NOISE)}
    jobs = runner.seed_jobs("t", echo_seed, [0], params)
    assert runner.run_jobs(jobs, tmp_path, workers=1, log=Log()).ran == ["t/seed_0"]
    path = tmp_path / "t" / "seed_0" / runner.RESULT
    rec = load(path)
    del rec["params"]["learn_config"]["noise"]  # as a result.json from before noise
    path.write_text(json.dumps(rec))
    assert runner.run_jobs(jobs, tmp_path, workers=1, log=Log()).skipped == ["t/seed_0"]
    rec["params"]["config"]["relearn"]["k"] = 4  # another setting: refused
    path.write_text(json.dumps(rec))
    with pytest.raises(runner.ExperimentError, match=r"other settings \(config\)"):
        runner.run_jobs(jobs, tmp_path, workers=1, log=Log())


# --- Table 2 and the baselines, in one experiment folder ----------------------------------


@pytest.fixture(scope="module")
def table2_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("table2")
    table2.run_table2(
        root, SEEDS, worlds=WORLDS, config=ADAPT, learn_config=LEARN, workers=2, log=Log()
    )
    return root


def test_table2_writes_its_files_and_aggregates_every_cell(table2_dir: Path) -> None:
    agg = load(table2_dir / "table2.json")
    for name in ("table2.json", "table2.md", "table2.png"):
        assert (table2_dir / name).stat().st_size > 0
    per_seed = [load(table2_dir / "table2" / f"seed_{s}" / "table2.json") for s in SEEDS]
    for s, t in zip(SEEDS, per_seed, strict=True):
        assert t["seed"] == s
        assert load(table2_dir / "table2" / f"seed_{s}" / runner.RESULT)["result"] == t
        assert (table2_dir / "table2" / f"seed_{s}" / "01_learn_near1.mcap").exists()
    assert agg["seeds"] == list(SEEDS)
    assert agg["policies"] == ["P1", "P2"] and agg["worlds"] == ["near1", "near2"]
    for i in range(2):
        for j in range(2):
            check_stats(agg["success"][i][j], [t["success"][i][j] for t in per_seed])
            assert agg["mean"]["success"][i][j] == agg["success"][i][j]["mean"]
    assert agg["s_r"][0] is None
    check_stats(
        agg["s_r"][1],
        [t["steps"][0]["s_r"] if t["steps"][0]["relearn"] else None for t in per_seed],
    )
    a = agg["adaptation"][0]
    steps = [t["steps"][0] for t in per_seed]
    relearned = [st for st in steps if st.get("relearn")]
    assert relearned  # the tiny worlds are made for it
    assert a["relearned"] == len(relearned) and a["changes_detected"] == len(SEEDS)
    assert a["reached_rs_d"] == sum(bool(st["reached_rs_d"]) for st in relearned)
    check_stats(a["rs_d"], [st["rs_d"] for st in relearned])
    md = (table2_dir / "table2.md").read_text()
    assert "| P2 |" in md and "(" in md  # unseen worlds in parentheses
    p1e1 = agg["success"][0][0]
    assert f"{100 * p1e1['mean']:.1f}" in md
    # the job time of the sweep, summed over its jobs' result.json
    jobs = [
        json.loads((table2_dir / "table2" / f"seed_{s}" / "result.json").read_text()) for s in SEEDS
    ]
    compute = sum(j["wall_time"] for j in jobs)
    assert md.rstrip().endswith(f"Compute: {compute:.0f} s of job time, summed over the jobs.")


def test_table2_markdown_sets_the_paper_beside_ours() -> None:
    rng = np.random.default_rng(3)
    tables = [
        {
            "seed": s,
            "policies": ["P1", "P2", "P3", "P4", "P5"],
            "worlds": list(defaults.WORLDS),
            "success": rng.uniform(0, 1, (5, 5)).round(3).tolist(),
            "s_r": [None, 5, 6, 7, 8],
            "steps": [
                {
                    "s_r": 5 + i + s,
                    "change_detected": True,
                    "relearn": "x.mcap",
                    "rs_c": 0.5,
                    "rs_d": 0.7,
                    "final": 0.72,
                    "trials": 250,
                    "reached_rs_d": i != 2,
                }
                for i in range(4)
            ],
        }
        for s in range(3)
    ]
    agg = table2.aggregate_table2(tables, {"seed": 0, "config": {}})
    for i in range(5):
        for j in range(5):
            check_stats(agg["success"][i][j], [t["success"][i][j] for t in tables])
    check_stats(agg["s_r"][3], [7, 8, 9])
    assert [a["reached_rs_d"] for a in agg["adaptation"]] == [3, 3, 0, 3]
    md = table2.table2_markdown(agg)
    row = next(line for line in md.splitlines() if line.startswith("| P1 |"))
    assert f"{_pm(agg['success'][0][0])} / 90.9 |" in row  # ours, then the paper's
    assert f"({_pm(agg['success'][0][4])} / 61.5) |" in row  # a world P1 has not seen
    p5 = next(line for line in md.splitlines() if line.startswith("| P5 |"))
    assert "/ 69 |" in p5 and "/ 84.7 |" in p5 and "(" not in p5


def _pm(s: dict) -> str:
    return f"{100 * s['mean']:.1f} ± {100 * s['std']:.1f}"


def test_table2_is_the_same_from_one_process(table2_dir: Path, tmp_path: Path) -> None:
    log = Log()
    table2.run_table2(
        tmp_path, SEEDS, worlds=WORLDS, config=ADAPT, learn_config=LEARN, workers=1, log=log
    )
    assert log.finished() == ["table2/seed_0", "table2/seed_1"]
    assert load(tmp_path / "table2.json") == load(table2_dir / "table2.json")
    mine = results(tmp_path)
    assert mine == {k: v for k, v in results(table2_dir).items() if k.startswith("table2")}


def test_baselines_retention_and_memory(table2_dir: Path) -> None:
    agg = baselines.run_baselines(
        table2_dir, SEEDS, worlds=WORLDS, config=ADAPT, learn_config=LEARN, workers=2, log=Log()
    )
    assert (table2_dir / "baselines.md").stat().st_size > 0
    assert load(table2_dir / "baselines.json") == json.loads(json.dumps(agg))
    per_seed = [
        load(table2_dir / "baselines" / f"seed_{s}" / runner.RESULT)["result"] for s in SEEDS
    ]
    q = 3060 * 9 * 8
    assert all(r["q_table_bytes"] == q for r in per_seed)
    sy = agg["systems"]
    assert agg["method_included"]  # table2 of the same seeds is in the folder
    assert (sy["method"]["q_bytes"], sy["naive"]["q_bytes"], sy["multi-module"]["q_bytes"]) == (
        q,
        q,
        2 * q,
    )
    tables = [load(table2_dir / "table2" / f"seed_{s}" / "table2.json") for s in SEEDS]
    for j in range(2):
        check_stats(sy["naive"]["final"][j], [r["naive"][-1]["success"][j] for r in per_seed])
        check_stats(
            sy["multi-module"]["final"][j], [r["modules"][j]["success"][j] for r in per_seed]
        )
        check_stats(sy["method"]["final"][j], [t["success"][-1][j] for t in tables])
    for r in per_seed:
        d = table2_dir / "baselines" / f"seed_{r['seed']}"
        assert r["naive"][0]["file"] == r["modules"][0]["file"]  # N1 is M_E1
        rec = open_recording(d / r["naive"][1]["file"])
        assert rec.metadata["parent"] == r["naive"][0]["file"]  # naive learns on from N1
        assert open_recording(d / r["modules"][1]["file"]).metadata.get("parent") is None
        # the evaluations are recorded, and their outcomes give the success rates
        ev = open_recording(d / "eval_N2_near1.mcap")
        eps = list(ev.episodes())
        assert len(eps) == ADAPT.evaluation.trials
        assert sum(e.reached for e in eps) / len(eps) == r["naive"][1]["success"][0]
        # the same seed and settings as the method's P1: the same policy on the same starts
        t = next(t for t in tables if t["seed"] == r["seed"])
        assert r["naive"][0]["success"] == t["success"][0]


# --- transfer -----------------------------------------------------------------------------


def test_transfer_ratios_and_their_aggregate() -> None:
    def seed(s: int, t1: int | None, t2: int | None, app: int = 200) -> dict:
        c1 = {"trials": t1, "reached": t1 is not None, "trials_run": t1 or 9000}
        c2 = {"trials": t2, "reached": t2 is not None, "trials_run": t2 or 5000,
              "apply_trials": app, "eval_every": 100}  # fmt: skip
        r, ra = transfer.transfer_ratios(c1, c2)
        return {"seed": s, "target": 0.7, "rs_p": 0.9, "rs_c": 0.5, "apply_trials": app,
                "not_relearned": None, "scratch": c1, "method": c2, "ratio": r,
                "ratio_with_application": ra}  # fmt: skip

    rs = [seed(0, 5400, 1900), seed(1, 2000, 500, 300), seed(2, None, 250), seed(3, 3000, None)]
    # a seed whose P1 was not relearned: no RS_d, no R, case 1 not run
    rs.append({**seed(4, 1, 1), "target": None, "not_relearned": "no change", "scratch": None,
               "method": None, "ratio": None, "ratio_with_application": None})  # fmt: skip
    assert rs[0]["ratio"] == 1900 / 5400 and rs[1]["ratio_with_application"] == 800 / 2000
    assert rs[2]["ratio"] is None and rs[3]["ratio"] is None
    agg = transfer.aggregate_transfer(rs, {"seed": 0})
    check_stats(agg["ratio"], [1900 / 5400, 500 / 2000])
    check_stats(agg["scratch_trials"], [5400, 2000, None, 3000])
    check_stats(agg["method_trials"], [1900, 500, 250, None])
    check_stats(agg["method_trials_with_application"], [2100, 800, 450, None])
    # the ratio of the means pairs the seeds where both cases reached R
    assert agg["ratio_of_means"] == pytest.approx((1900 + 500) / (5400 + 2000))
    assert (agg["relearned"], agg["scratch_reached"], agg["method_reached"]) == (4, 3, 3)
    assert agg["not_relearned"] == {"4": "no change"}
    md = transfer.transfer_markdown(agg)
    assert "> 9000 (not reached)" in md and "35 %" in md
    assert "P1 not relearned (no change)" in md and "batch of 100 trials" in md


def test_transfer_trials_ratio_and_curves(tmp_path: Path) -> None:
    agg = transfer.run_transfer(
        tmp_path,
        SEEDS,
        worlds=WORLDS,
        config=ADAPT,
        learn_config=LEARN,
        scratch_trials=30,
        eval_every=10,
        workers=2,
        log=Log(),
    )
    for name in ("transfer.json", "transfer.md", "transfer.png"):
        assert (tmp_path / name).stat().st_size > 0
    per_seed = [load(tmp_path / "transfer" / f"seed_{s}" / runner.RESULT)["result"] for s in SEEDS]
    for r in per_seed:
        d = tmp_path / "transfer" / f"seed_{r['seed']}"
        table = load(d / "method" / "table2.json")
        step = table["steps"][0]
        assert step["relearn"]  # the tiny worlds are made for it
        assert r["target"] == step["rs_d"] and r["method"]["trials_run"] == step["trials"]
        assert r["method"]["curve"][0] == {"trials": 0, "success_rate": table["success"][0][1]}
        scratch = open_recording(d / "scratch_near2.mcap")
        assert scratch.result["curve"] == r["scratch"]["curve"]
        # case 1 stops at its first evaluation at or above R, and not before
        rates = [c["success_rate"] for c in r["scratch"]["curve"]]
        assert all(x < r["target"] for x in rates[:-1])
        if r["scratch"]["reached"]:
            assert rates[-1] >= r["target"]
            assert r["scratch"]["trials"] == r["scratch"]["curve"][-1]["trials"]
        if r["ratio"] is not None:
            assert r["ratio"] == r["method"]["trials"] / r["scratch"]["trials"]
    check_stats(agg["ratio"], [r["ratio"] for r in per_seed])
    check_stats(agg["scratch_trials"], [r["scratch"]["trials"] for r in per_seed])
    check_stats(agg["method_trials"], [r["method"]["trials"] for r in per_seed])
    assert "35 %" in (tmp_path / "transfer.md").read_text()


# --- features: pool, one process, resuming, Ray -------------------------------------------


@pytest.fixture(scope="module")
def features_serial(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("features_serial")
    features.run_features(root, SEEDS, workers=1, log=Log(), **FEATURES)
    return root


def test_features_ranking_against_the_per_seed_results(features_serial: Path) -> None:
    agg = load(features_serial / "features.json")
    assert (features_serial / "features.png").stat().st_size > 0
    assert len(agg["spaces"]) == len(SPACES)
    finals = {}
    for sp in SPACES:
        rs = [
            load(
                features_serial / "features" / features.space_name(sp) / f"seed_{s}" / runner.RESULT
            )
            for s in SEEDS
        ]
        finals[features.space_name(sp)] = [r["result"]["final"] for r in rs]
        assert all(r["result"]["curve"][-1]["trials"] == FEATURES["trials"] for r in rs)
    for s in agg["spaces"]:
        check_stats(s["final"], finals[s["name"]])
    means = [s["final"]["mean"] for s in agg["spaces"]]
    assert means == sorted(means, reverse=True)
    assert [s["rank"] for s in agg["spaces"]] == [1 + sum(m > x for m in means) for x in means]
    tm = [np.mean(v) for k, v in finals.items() if "__theta_min__" in k]
    other = [np.mean(v) for k, v in finals.items() if "__theta_min__" not in k]
    assert agg["theta_min"]["mean"] == pytest.approx(np.mean(tm))
    assert agg["theta_min"]["others_mean"] == pytest.approx(np.mean(other))
    rec = open_recording(
        features_serial / "features" / features.space_name(SPACES[0]) / "seed_0" / "learn_E1.mcap"
    )
    assert rec.spec().label == "g_x+g_h+theta_min+d_min"


def test_features_pool_equals_one_process_and_resumes(
    features_serial: Path, tmp_path: Path
) -> None:
    log = Log()
    features.run_features(tmp_path, SEEDS, workers=2, log=log, **FEATURES)
    assert len(log.finished()) == len(SPACES) * len(SEEDS)
    assert results(tmp_path) == results(features_serial)
    assert load(tmp_path / "features.json") == load(features_serial / "features.json")

    before = mtimes(tmp_path)
    log = Log()
    features.run_features(tmp_path, SEEDS, workers=2, log=log, **FEATURES)
    assert log.finished() == [] and "8 of 8 jobs already finished" in log[0]
    assert mtimes(tmp_path) == before

    gone = f"features/{features.space_name(SPACES[2])}/seed_1"
    (tmp_path / gone / runner.RESULT).unlink()
    log = Log()
    features.run_features(tmp_path, SEEDS, workers=2, log=log, **FEATURES)
    assert log.finished() == [gone]
    after = mtimes(tmp_path)
    assert {k: v for k, v in after.items() if not k.startswith(gone)} == {
        k: v for k, v in before.items() if not k.startswith(gone)
    }
    assert results(tmp_path) == results(features_serial)

    with pytest.raises(runner.ExperimentError, match=r"other settings \(trials\)"):
        features.run_features(tmp_path, SEEDS, workers=2, log=Log(), **{**FEATURES, "trials": 21})


def test_features_on_ray_equal_one_process(features_serial: Path, tmp_path: Path) -> None:
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        log = Log()
        # not recorded: the results are the recorded runs' all the same
        features.run_features(
            tmp_path, SEEDS, ray_address="local", record=False, log=log, **FEATURES
        )
    finally:
        ray.shutdown()
    assert len(log.finished()) == len(SPACES) * len(SEEDS)
    assert results(tmp_path) == results(features_serial)
    assert load(tmp_path / "features.json") == load(features_serial / "features.json")
    assert not list(tmp_path.rglob("*.mcap"))


def test_a_ray_address_where_nothing_listens_fails_in_seconds(tmp_path: Path) -> None:
    """ray.init would retry such an address for minutes; the sweep says so in one line."""
    import socket
    import time

    from click.testing import CliRunner

    from navlearn.cli.app import main

    pytest.importorskip("ray")
    with socket.socket() as s:  # a port that was free a moment ago: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    out = tmp_path / "sweep"
    args = ["experiment", "features", "-o", out, "--seeds", 1, "--ray", f"127.0.0.1:{port}"]
    r = CliRunner().invoke(main, [str(a) for a in args])
    assert time.monotonic() - t0 < 60  # not a speed target: Ray alone retries for minutes
    assert r.exit_code == 1 and isinstance(r.exception, SystemExit)
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith(f"navlearn: error: --ray 127.0.0.1:{port}: no Ray cluster answers")
    assert not out.exists()  # nothing ran: no empty sweep folder left behind
    for other in ("auto", "local", "ray-cluster-name"):  # left to Ray's own lookup
        assert runner._check_ray_address(other) is None


# --- the command line -----------------------------------------------------------------------


def test_cli_experiment_features(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from navlearn.cli.app import main

    args = [
        "experiment",
        "features",
        "-o",
        tmp_path,
        "--seeds",
        "2",
        "--workers",
        "2",
        "--trials",
        "20",
        "--eval-every",
        "10",
        "--eval-trials",
        "10",
        "--image",
        "g_x+g_h",
        "--range",
        "d_min",
        "--range",
        "none",
        "--direction",
        "theta_min",
        "--direction",
        "none",
    ]
    r = CliRunner().invoke(main, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    assert "# Figure 4" in r.stdout and "wrote features.json, features.md, features.png" in r.stdout
    assert len([m for m in r.stderr.splitlines() if m.startswith("[")]) == 8
    md = (tmp_path / "features.md").read_text()
    assert "Command: `navlearn experiment features --output" in md
    for bad, msg in (
        (["--image", "g_z"], "unknown image set 'g_z'"),
        (["--direction", "theta_x"], "unknown direction feature 'theta_x'"),
        (["--trials", "21"], "made with other settings (trials)"),
    ):
        r = CliRunner().invoke(main, [str(a) for a in [*args, *bad]])
        assert r.exit_code == 1 and "Traceback" not in r.output
        assert r.stderr.strip().splitlines()[-1].startswith("navlearn: error: ")
        assert msg in r.stderr


def test_table2_columns_follow_the_sequence_a_world_once():
    assert table2._in_sequence(["E1", "E2"], ["E2", "E1", "E2"]) == ["E2", "E1"]
    assert table2._in_sequence(["E1", "E2"], ["E1", "missing/world.toml"]) == ["E1", "E2"]
