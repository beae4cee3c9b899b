"""Rehearsal (``RelearnConfig.rehearse``): episodes in the judges' worlds before each
relearning trial, recorded beside the relearning and replayed by ``rebuild`` in order."""

from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import pytest
from conftest import cli, one_line_error

from navlearn.adapt.config import AdaptConfig
from navlearn.adapt.extensions.rehearse import Rehearse, rehearsal_paths
from navlearn.adapt.extensions.values import ValuesEverywhere
from navlearn.adapt.relearn import RELEARN_CONFIG, RelearnConfig, relearn
from navlearn.errors import RecordingError
from navlearn.learn.qlearning import to_array, to_rows
from navlearn.replay.reader import open_recording
from navlearn.replay.rebuild import REHEARSAL_SCHEDULE, rebuild_faithful, replay_episode
from navlearn.sim.world import load_world

pytestmark = pytest.mark.slow  # an integration module: the fast subset leaves it out

LEARN = replace(RELEARN_CONFIG, eval_trials=10)


def _relearn(small_runs, out, by="turns", floor=0.0, trials=20, force=False):
    cfg = RelearnConfig(
        trials=trials, batch=10, values_everywhere=ValuesEverywhere(), rehearse=Rehearse(1, by)
    )
    return relearn(
        small_runs["app"], out, cfg, learn=LEARN, seed=4, rs_prev=0.99,
        judges=[("E1", floor), ("E3", floor)], force=force,
    )  # fmt: skip


@pytest.mark.parametrize("by, floor", [("turns", 0.0), ("shortfall", 1.0)])
def test_a_rehearsed_relearning_is_recorded_and_rebuilds_exactly(small_runs, tmp_path, by, floor):
    out = tmp_path / "rel.mcap"
    res = _relearn(small_runs, out, by, floor)
    side = rehearsal_paths(out, [load_world("E1"), load_world("E3")])
    assert [p.name for p in side] == ["rel.rehearsal1_E1.mcap", "rel.rehearsal2_E3.mcap"]
    recs = [open_recording(p) for p in side]
    assert [(r.phase, r.world) for r in recs] == [("rehearsal", "E1"), ("rehearsal", "E3")]
    counts = [sum(1 for _ in r.episodes()) for r in recs]
    assert sum(counts) == res.trials  # one rehearsal episode a trial
    if by == "turns":
        assert counts == [res.trials // 2, res.trials - res.trials // 2]
    main = open_recording(out)
    schedule = main.attachment(REHEARSAL_SCHEDULE)
    assert schedule.shape == (res.trials, 2)
    assert schedule[:, 1].tolist() == list(range(res.trials))  # before every trial, in order
    assert np.bincount(schedule[:, 0], minlength=2).tolist() == counts
    assert res.rehearsal == {"per_trial": 1, "by": by, "files": [p.name for p in side],
                             "episodes": counts}  # fmt: skip
    assert main.metadata["rehearsal_files"] == [p.name for p in side]
    rb = rebuild_faithful([out])
    assert rb.files[0]["matches"] is True
    # the rehearsal's transitions are needed: the relearning's own episodes alone miss q_final
    q = to_rows(main.attachment("q_initial.npy"))
    visits = np.asarray(main.attachment("visits_initial.npy")).tolist()
    for ep in main.episodes():
        replay_episode(ep, q, visits, LEARN.alpha, LEARN.gamma)
    assert not np.array_equal(to_array(q), main.attachment("q_final.npy"))
    # and a relearning copied without its rehearsal recordings is refused
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(out, alone / out.name)
    with pytest.raises(RecordingError, match="no such|not found|rehearsal"):
        rebuild_faithful([alone / out.name])


def test_the_same_seed_rehearses_the_same(small_runs, tmp_path) -> None:
    a = _relearn(small_runs, tmp_path / "a.mcap", "shortfall", 1.0)
    b = _relearn(small_runs, tmp_path / "b.mcap", "shortfall", 1.0)
    sa = open_recording(tmp_path / "a.mcap").attachment(REHEARSAL_SCHEDULE)
    sb = open_recording(tmp_path / "b.mcap").attachment(REHEARSAL_SCHEDULE)
    assert np.array_equal(sa, sb) and a.curve == b.curve
    qa = open_recording(tmp_path / "a.mcap").attachment("q_final.npy")
    assert np.array_equal(qa, open_recording(tmp_path / "b.mcap").attachment("q_final.npy"))


def test_a_rehearsal_recording_is_not_overwritten_without_force(small_runs, tmp_path) -> None:
    out = tmp_path / "rel.mcap"
    rehearsal_paths(out, [load_world("E1")])[0].write_bytes(b"kept")
    with pytest.raises(FileExistsError):
        relearn(
            small_runs["app"], out, RelearnConfig(trials=10, batch=10, rehearse=Rehearse(1)),
            learn=LEARN, seed=4, judges=[("E1", 0.0)],
        )  # fmt: skip
    assert (tmp_path / "rel.rehearsal1_E1.mcap").read_bytes() == b"kept"


def test_rehearsal_settings_are_checked(small_runs, tmp_path) -> None:
    with pytest.raises(ValueError, match="rehearse.episodes: an integer from 1 to 100, not -1"):
        Rehearse(-1)
    with pytest.raises(ValueError, match='rehearse.by: one of shortfall, turns, not "often"'):
        Rehearse(1, "often")
    with pytest.raises(ValueError, match="rehearse: needs judges"):
        relearn(
            small_runs["app"], tmp_path / "x.mcap", RelearnConfig(rehearse=Rehearse(1)), learn=LEARN
        )
    with pytest.raises(ValueError, match=r"rehearse: needs \[judges\]"):
        AdaptConfig(relearn=RelearnConfig(rehearse=Rehearse(1)))
    for cmd in (["adapt", "--worlds", "E1,E2"], ["experiment", "table2", "--seeds", "1"]):
        r = cli(*cmd, "--rehearse", "1", "-o", tmp_path / "runs")
        assert "rehearse: needs [judges]" in one_line_error(r)
        assert not (tmp_path / "runs").exists()
    r = cli("adapt", "--rehearse", "-1", "--judge-drop", "0.05", "-o", tmp_path / "runs")
    assert "--rehearse: an integer from 1 to 100, not -1" in one_line_error(r)
    r = cli("relearn", small_runs["app"], "--preset", "oracle", "-o", tmp_path / "r.mcap")
    line = one_line_error(r)
    assert "[consolidate]: needs [judges]" in line and "internal" not in line
    assert not (tmp_path / "r.mcap").exists()
