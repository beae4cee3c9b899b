"""Recordings as Minari datasets (navlearn dataset, navlearn.replay.minari), tested as the
outside world uses them: opened with minari itself, held against ``inspect`` and the
recordings, and a Q-table rebuilt offline from the dataset's transitions alone that equals
``navlearn rebuild --offline`` on the same recordings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import cli, one_line_error

from navlearn.codes import N_ACTIONS
from navlearn.replay.reader import open_recording
from navlearn.replay.rebuild import rebuild_offline
from navlearn.state.quantizer import Quantizer

minari = pytest.importorskip("minari")


@pytest.fixture()
def root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty MINARI_DATASETS_PATH of the test's own."""
    d = tmp_path / "datasets"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(d))
    return d


def _files(d: Path) -> list[Path]:
    return sorted(p for p in d.rglob("*") if p.is_file()) if d.exists() else []


def test_a_training_run_opens_with_minari(small_runs: dict[str, Path], root: Path) -> None:
    """Spaces, counts, outcomes (against inspect), observations, actions, rewards, ends,
    infos, episode and dataset metadata, and the recovered environment."""
    train = small_runs["train"]
    r = cli("dataset", train, "--id", "navlearn/E1-train-v0", "--json")
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    facts = json.loads(cli("inspect", train, "--json").stdout)
    ds = minari.load_dataset("navlearn/E1-train-v0")
    assert str(ds.observation_space) == "Discrete(3060)"
    assert str(ds.action_space) == f"Discrete({N_ACTIONS})"
    assert ds.total_episodes == facts["episodes"] == out["episodes"]
    assert ds.total_steps == facts["decisions"] == out["decisions"]
    eps = list(ds.iterate_episodes())
    assert len(eps) == facts["episodes"]
    outcomes = [str(e.infos["outcome"][-1]) for e in eps]
    assert {k: outcomes.count(k) for k in facts["outcomes"]} == facts["outcomes"]
    recorded = list(open_recording(train).episodes())
    for e, ep in zip(eps, recorded, strict=True):
        assert np.array_equal(e.observations, np.append(ep.states, ep.next_states[-1]))
        assert np.array_equal(e.actions, ep.actions)
        assert np.array_equal(e.rewards, ep.rewards)
        assert np.array_equal(e.terminations, ep.terminals)
        assert e.truncations.tolist() == [False] * (ep.steps - 1) + [ep.truncated]
        assert len(e.infos["mode"]) == ep.steps + 1 and e.infos["mode"][0] == ""
        assert set(e.infos["mode"][1:]) <= {"POLICY", "GREEDY", "EXPLORE"}
        assert np.array_equal(e.infos["learned"][1:], ep.learned)
        assert set(e.infos["outcome"][:-1]) == {""}
    meta = list(ds.storage.get_episode_metadata([0, len(eps) - 1]))
    for doc, ep in zip(meta, [recorded[0], recorded[-1]], strict=True):
        assert (doc["seed"], doc["world"], doc["phase"], doc["index"]) == (
            ep.seed,
            "E1",
            "learning",
            ep.index,
        )
        assert doc["noise"] == open_recording(train).metadata["noise"]
    nav = ds.storage.metadata["navlearn"]
    assert nav["observation"] == "state" and nav["quantizer"]["max_states"] == 3060
    (src,) = nav["sources"]
    from navlearn.record.episode_file import sha256_file

    assert src["sha256"] == sha256_file(train) and src["file"] == train.name
    env = ds.recover_environment()
    base = env.unwrapped
    assert base.spec.id == "navlearn/Navigation-v0"
    assert base.world.name == "E1" and base.observation_mode == "state"
    assert base.noise.to_dict() == open_recording(train).metadata["noise"]
    assert type(env).__name__ == "HoldAction"  # the learner's decisions, held actions
    obs, _ = env.reset(seed=1)
    assert ds.observation_space.contains(obs)
    env.close()


def _q_from_dataset(ds, alpha: float, gamma: float, tol: float = 1e-9) -> np.ndarray:
    """Batch Q-learning on a dataset's transitions, written from Minari's arrays alone:
    (s, a, r, s', terminated) from each episode, synchronous sweeps of the mean target."""
    s, a, r, s2, term = [], [], [], [], []
    for e in ds.iterate_episodes():
        s.append(e.observations[:-1])
        a.append(e.actions)
        r.append(e.rewards)
        s2.append(e.observations[1:])
        term.append(e.terminations)
    s_, a_, r_, s2_, t_ = (np.concatenate(x) for x in (s, a, r, s2, term))
    n = ds.observation_space.n
    sa = s_ * N_ACTIONS + a_
    counts = np.bincount(sa, minlength=n * N_ACTIONS)
    seen = counts > 0
    q = np.zeros(n * N_ACTIONS)
    change = float("inf")
    while change > tol:
        v = q.reshape(n, N_ACTIONS).max(axis=1)
        target = r_ + np.where(t_, 0.0, gamma * v[s2_])
        mean = np.bincount(sa, weights=target, minlength=n * N_ACTIONS)[seen] / counts[seen]
        new = (1.0 - alpha) * q[seen] + alpha * mean
        change = float(np.max(np.abs(new - q[seen])))
        q[seen] = new
    return q.reshape(n, N_ACTIONS)


def test_offline_q_from_the_dataset_equals_rebuild_offline(
    small_runs: dict[str, Path], root: Path
) -> None:
    """Two recordings of one world (P1 applied in E2 and the relearning from it) make one
    dataset; the Q-table learnt offline from its transitions is rebuild --offline's."""
    paths = [small_runs["app"], small_runs["relearn"]]
    r = cli("dataset", *paths, "--id", "navlearn/E2-v1")
    assert r.exit_code == 0, r.output
    ds = minari.load_dataset("navlearn/E2-v1")
    assert ds.total_episodes == sum(len(list(open_recording(p).episodes())) for p in paths)
    names = [d["recording"] for d in ds.storage.get_episode_metadata(ds.episode_indices)]
    assert sorted(set(names)) == sorted(p.name for p in paths)
    off = rebuild_offline(paths)
    q = _q_from_dataset(ds, off["alpha"], off["gamma"])
    assert off["converged"]
    assert np.allclose(q, off["q"], rtol=0, atol=1e-12)
    assert np.array_equal(q != 0, off["q"] != 0)


def test_raw_observations_are_the_sensed_readings(small_runs: dict[str, Path], root: Path):
    """--raw: the env's raw Dict space; the recorded sonar and camera of every decision, and
    at the end the reading sensed again from the end pose and the last period's noise;
    each quantises to the recorded state (the final one to the last next state)."""
    app = small_runs["app"]
    assert cli("dataset", app, "--id", "raw-v0", "--raw").exit_code == 0
    ds = minari.load_dataset("raw-v0")
    assert set(ds.observation_space.spaces) == {"sonar", "camera"}
    rec = open_recording(app)
    qz = Quantizer(rec.spec())
    for e, ep in zip(ds.iterate_episodes(), rec.episodes(sensors=True), strict=True):
        sonar, cam = e.observations["sonar"], e.observations["camera"]
        assert sonar.shape == (ep.steps + 1, 12) and cam.shape == (ep.steps + 1, 4)
        assert ep.sonar is not None and ep.camera is not None  # read with its sensors
        assert np.array_equal(sonar[:-1], ep.sonar.astype(np.float32))
        assert np.array_equal(cam[:-1], ep.camera.astype(np.float32))
        sonar64, cam64 = sonar.astype(np.float64), cam.astype(np.float64)
        states = [
            qz.index(
                sonar64[i].tolist(), bool(cam64[i, 0]), cam64[i, 1], cam64[i, 2], int(cam64[i, 3])
            )
            for i in range(ep.steps + 1)
        ]
        assert states[-1] == ep.next_states[-1]
        assert sum(s == t for s, t in zip(states, ep.states, strict=False)) >= ep.steps - 1
    assert str(ds.recover_environment().unwrapped.observation_space) == str(ds.observation_space)


def test_refusals_are_one_line_and_write_nothing(
    small_runs: dict[str, Path], root: Path, tmp_path: Path
) -> None:
    train, app = small_runs["train"], small_runs["app"]
    line = one_line_error(cli("dataset", train, app, "--id", "mixed-v0"))
    assert "world" in line and "one dataset is one environment" in line
    assert "NAME-vVERSION" in one_line_error(cli("dataset", train, "--id", "no version"))
    assert "missing.mcap" in one_line_error(
        cli("dataset", tmp_path / "missing.mcap", "--id", "m-v0")
    )
    text = tmp_path / "not.mcap"
    text.write_text("not a recording")
    one_line_error(cli("dataset", text, "--id", "t-v0"))
    cut = tmp_path / "cut.mcap"  # cut before its first episode ended
    cut.write_bytes(train.read_bytes()[:3000])
    assert "no complete episode" in one_line_error(cli("dataset", cut, "--id", "ns/cut-v0"))
    assert not root.exists()  # not even the folders
    assert cli("dataset", train, "--id", "once-v0").exit_code == 0
    before = [(p, p.stat().st_mtime_ns) for p in _files(root)]
    assert "--force" in one_line_error(cli("dataset", train, "--id", "once-v0"))
    assert [(p, p.stat().st_mtime_ns) for p in _files(root)] == before
    assert cli("dataset", train, "--id", "once-v0", "--force").exit_code == 0
    assert minari.load_dataset("once-v0").total_episodes == len(
        list(open_recording(train).episodes())
    )
    assert not [p for p in root.iterdir() if p.name.startswith(".")]  # no temporary left
