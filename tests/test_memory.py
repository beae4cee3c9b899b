"""The robot's memory (navlearn.memory): maps from recordings, the count model, the
importance estimate, ``navlearn evaluate``, and the ``recorded`` preset's promise: while
it adapts in E_k it simulates E_k only and reads only what it recorded in E_1..E_k."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import cli, no_traceback, one_line_error

from navlearn.codes import Mode
from navlearn.errors import RecordingError
from navlearn.learn.learner import LearnConfig
from navlearn.learn.runs import load_policy, record_application, record_training
from navlearn.memory import group_by_world, remember
from navlearn.memory.model import TransitionModel, weighted_is
from navlearn.replay.reader import Recording, open_recording
from navlearn.sim.world import load_world

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def e2(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A short learning in E2 and an application of its policy there."""
    d = tmp_path_factory.mktemp("memory")
    cfg = LearnConfig(curriculum_trials=0, epsilon_decay_trials=200)
    record_training("E2", d / "learn.mcap", seed=3, trials=300, config=cfg)
    record_application("E2", load_policy(d / "learn.mcap"), d / "apply.mcap", trials=60, seed=4)
    return {"dir": d, "learn": d / "learn.mcap", "apply": d / "apply.mcap"}


def test_the_map_puts_the_objects_where_the_world_has_them(e2: dict[str, Path]) -> None:
    mem = remember("E2", [e2["learn"], e2["apply"]])
    true = load_world("E2")
    m = mem.map
    assert math.hypot(m.target.x - true.target.x, m.target.y - true.target.y) < 0.03
    assert len(m.obstacles) == len(true.obstacles)
    for o in true.obstacles:
        assert min(math.hypot(o.x - p.x, o.y - p.y) for p in m.obstacles) < 0.03
        assert min(abs(o.radius - p.radius) for p in m.obstacles) < 0.02
    assert mem.world_map.agreement > 0.97
    assert m.name == "E2 (memory)" and m.time_limit == true.time_limit
    assert m.start.x[0] >= true.start.x[0] and m.start.x[1] <= true.start.x[1]


def test_the_map_never_reads_the_world_a_recording_stores(
    e2: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    before = remember("E2", [e2["apply"]]).world_map.summary()

    def forbidden(self: Recording) -> None:
        raise AssertionError("the memory read the stored world")

    monkeypatch.setattr(Recording, "world_data", forbidden)
    assert remember("E2", [e2["apply"]]).world_map.summary() == before


def test_the_model_counts_every_recorded_transition(e2: dict[str, Path], tmp_path: Path) -> None:
    mem = remember("E2", [e2["apply"]])
    eps = list(open_recording(e2["apply"]).episodes())
    assert mem.model.decisions == sum(e.steps for e in eps)
    assert mem.model.starts.sum() == len(eps)
    # saved and read back, and a forged file refused
    mem.model.save(tmp_path / "m.npz")
    back = TransitionModel.load(tmp_path / "m.npz")
    assert np.array_equal(back.keys, mem.model.keys) and np.array_equal(
        back.counts, mem.model.counts
    )
    np.savez(tmp_path / "bad.npz", n_states=back.n_states, keys=back.keys[::-1],
             counts=back.counts, starts=back.starts, max_steps=back.max_steps)  # fmt: skip
    with pytest.raises(RecordingError, match="do not fit"):
        TransitionModel.load(tmp_path / "bad.npz")
    # P's own rollouts in a model of P's own episodes: every state-action was seen
    pol = load_policy(e2["learn"]).actions
    r = mem.model.rollouts(pol, 500, np.random.default_rng(0))
    assert r.unseen == 0.0


def test_a_forged_schedule_or_model_is_one_line(e2: dict[str, Path], tmp_path: Path) -> None:
    from conftest import forged

    for key, value in (("epsilon", {"start": "abc"}), ("epsilon", {"decay_trials": 1e30}),
                       ("config", {"curriculum_trials": -5})):  # fmt: skip
        bad = forged(e2["learn"], tmp_path / f"{key}.mcap", "navlearn", key, value)
        r = cli("evaluate", "--policy", e2["learn"], "--recordings", bad, "--trials", 20, "--json")
        assert "must be a number from" in one_line_error(r)
    mem = remember("E2", [e2["apply"]])
    np.savez(tmp_path / "m.npz", n_states=np.array([3060, 1]), keys=mem.model.keys,
             counts=mem.model.counts, starts=mem.model.starts, max_steps=10)  # fmt: skip
    with pytest.raises(RecordingError, match="not integers"):
        TransitionModel.load(tmp_path / "m.npz")


def test_importance_sampling_of_the_policy_itself_is_its_recorded_rate(e2: dict[str, Path]) -> None:
    mem = remember("E2", [e2["apply"]])
    pol = load_policy(e2["learn"]).actions
    eps = list(open_recording(e2["apply"]).episodes())
    assert all((e.modes == int(Mode.POLICY)).all() for e in eps)
    got = weighted_is(pol, mem.episodes)
    assert got.matching == len(eps)
    assert got.success_rate == pytest.approx(sum(e.reached for e in eps) / len(eps))
    other = (pol + 1) % 9  # another action everywhere: no recorded episode acts as it
    assert weighted_is(other, mem.episodes).success_rate is None


def test_memory_refuses_what_the_robot_did_not_record(e2: dict[str, Path], tmp_path: Path) -> None:
    from navlearn.adapt.sequence import record_evaluation

    ev = tmp_path / "eval.mcap"
    record_evaluation("E2", e2["learn"], ev, "P1", 20, LearnConfig())
    with pytest.raises(RecordingError, match="harness"):
        remember("E2", [ev])
    with pytest.raises(RecordingError, match="made in E2, not E3"):
        remember("E3", [e2["apply"]])
    assert set(group_by_world([e2["dir"]])) == {"E2"}


def test_evaluate_command_estimates_from_recordings(e2: dict[str, Path]) -> None:
    import json

    r = cli("evaluate", "--policy", e2["learn"], "--recordings", e2["dir"], "--trials", 200,
            "--json")  # fmt: skip
    no_traceback(r)
    assert r.exit_code == 0, r.output
    got = json.loads(r.stdout)
    (row,) = got["worlds"]
    assert row["world"] == "E2" and 0.0 <= row["map"] <= 1.0
    assert row["importance_matching"] > 0
    assert len(row["memory"]["obstacles"]) == 2
    bad = cli("evaluate", "--policy", e2["learn"], "--recordings", e2["dir"] / "nothing")
    assert "nothing" in one_line_error(bad)
    other = cli("evaluate", "--policy", e2["learn"], "--recordings", e2["apply"], "--world", "E4")
    assert "no recording of E4 (the recordings hold E2)" in one_line_error(other)
    # --save writes a world file navlearn reads back, and never over a file
    save = e2["dir"] / "maps"
    args = ("evaluate", "--policy", e2["learn"], "--recordings", e2["apply"], "--trials", 50)
    assert cli(*args, "--save", save).exit_code == 0
    assert load_world(save / "E2.toml").obstacles
    assert TransitionModel.load(save / "E2.model.npz").decisions > 0
    before = (save / "E2.toml").read_bytes()
    assert "exists" in one_line_error(cli(*args, "--save", save))
    assert (save / "E2.toml").read_bytes() == before


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """A tiny ``recorded`` adapt over E1, E2, E3, watched: every simulator it made, every
    recording it read episodes of and every stored world it read, with the world the
    method was in at the time (None: the harness's evaluations, after the method)."""
    import navlearn.adapt.sequence as sequence
    from navlearn.adapt.runfile import preset
    from navlearn.sim.sensors import SensorGeometry

    where: list[str | None] = [None]
    simulated: list[tuple[str | None, str]] = []
    read: list[tuple[str | None, str, str]] = []
    stored: list[tuple[str | None, str]] = []
    geometry_of = SensorGeometry.of.__func__  # type: ignore[attr-defined]
    episodes, world_data = Recording.episodes, Recording.world_data
    world_step = sequence.Sequence.world

    def of(cls: type, world: object) -> SensorGeometry:
        simulated.append((where[0], world.name))  # type: ignore[attr-defined]
        return geometry_of(cls, world)

    def reading(self: Recording, *a: object, **k: object) -> object:
        read.append((where[0], self.world, self.path.name))
        return episodes(self, *a, **k)

    def stored_world(self: Recording) -> object:
        stored.append((where[0], self.world))
        return world_data(self)

    def in_world(self: sequence.Sequence, i: int, w: str, current: Path) -> Path:
        where[0] = w
        try:
            return world_step(self, i, w, current)
        finally:
            where[0] = None

    from dataclasses import replace

    cfg = preset("recorded")
    cfg = replace(
        cfg,
        learn=replace(cfg.learn, trials=300),
        monitor=replace(cfg.monitor, apply_trials=60, min_apply=30),
        evaluation=replace(cfg.evaluation, trials=40),
        relearn=replace(cfg.relearn, trials=100),
    )
    out = tmp_path_factory.mktemp("recorded") / "run"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(SensorGeometry, "of", classmethod(of))
        mp.setattr(Recording, "episodes", reading)
        mp.setattr(Recording, "world_data", stored_world)
        mp.setattr(sequence.Sequence, "world", in_world)
        sequence.adapt(["E1", "E2", "E3"], out, config=cfg, seed=1)
    return {"out": out, "simulated": simulated, "read": read, "stored": stored}


def test_recorded_preset_simulates_only_the_world_it_is_in(recorded_run: dict) -> None:
    """While adapting in E_k: every simulator is E_k's or a map of an earlier world;
    every recording read was made in E_1..E_k and is not an evaluation; no stored world
    but E_k's is read. The evaluations of Table 2 come after, apart."""
    simulated, read, stored = (
        recorded_run["simulated"],
        recorded_run["read"],
        recorded_run["stored"],
    )
    order = {"E1": 0, "E2": 1, "E3": 2}
    in_e = [(w, s) for w, s in simulated if w is not None]
    assert {w for w, _ in in_e} >= {"E2", "E3"}, "no relearning ran"
    assert any(s.endswith("(memory)") for _, s in in_e), "no map was judged in"
    for w, s in in_e:
        if s.endswith(" (memory)"):
            assert order[s.removesuffix(" (memory)")] < order[w], (w, s)
        else:
            assert s == w, f"in {w} the method simulated {s}"
    for w, rec_world, name in read:
        if w is None:
            continue
        assert not name.startswith("eval_"), (w, name)
        assert order[rec_world.removesuffix(" (memory)")] <= order[w], (w, rec_world, name)
    assert any(w == "E2" and rw == "E1" for w, rw, _ in read), "E1 was not remembered in E2"
    assert any(w == "E3" and rw == "E2" for w, rw, _ in read), "E2 was not remembered in E3"
    assert all(rw == w for w, rw in stored if w is not None), stored
    # the harness, apart, measured every P_i on every true world
    assert {s for w, s in simulated if w is None} >= {"E1", "E2", "E3"}


def test_a_recorded_relearning_says_what_it_remembered(recorded_run: dict, tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    run = recorded_run["out"]
    # the relearning whose policy is P2, so that Table 2's evaluations of it lie beside it
    rel = run / open_recording(run / "eval_P2_E1.mcap").metadata["policy_file"]
    assert "_relearn_E2" in rel.name
    rec = open_recording(rel)
    (mem,) = rec.metadata["memory"]
    assert mem["remembered"] == "E1" and mem["files"] == ["01_learn_E1.mcap"]
    assert len(mem["obstacles"]) == 1 and mem["agreement"] > 0.97
    assert rec.metadata["judges"][0][0] == "E1 (memory)"
    assert [j["world"] for j in rec.result["judges"]] == ["E1 (memory)"]
    r = cli("inspect", rel)
    assert r.exit_code == 0, r.output
    assert "memory       E1 (memory): from 01_learn_E1.mcap" in r.stdout
    assert "judged in    E1 (memory) " in r.stdout
    out = tmp_path / "v.rrd"
    r = cli("view", rel, "--save", out)
    assert r.exit_code == 0, r.output
    entities = {c.entity_path for c in RrdReader(out).stream() if not c.is_empty}
    judged = [e for e in entities if "/judges/E1__memory_/" in e]
    # the estimates at every evaluation, and the handed-on policy's Table 2 rate in E1
    assert any(e.endswith("/estimated") for e in judged), sorted(entities)
    assert any(e.endswith("/simulated") for e in judged), sorted(entities)
