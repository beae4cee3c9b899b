"""The phase summaries: typed records whose dict is, key for key and in order, what a
recording stores as its result and ``--json`` prints."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from navlearn.adapt.monitor import ChangeMonitor
from navlearn.adapt.relearn import RelearnConfig, relearn, relearn_config
from navlearn.adapt.relearn_summary import RelearningSummary
from navlearn.jsonvalues import jsonable, optional, present_fields
from navlearn.learn.learner import LearnConfig
from navlearn.learn.runs import record_application, record_training
from navlearn.learn.summaries import ApplicationSummary, TrainingSummary
from navlearn.replay.reader import open_recording

# the keys, in order, of each phase's summary as the functions wrote them as dicts (the
# golden check digests them; a field moved or renamed changes every recording)
HEAD = ["output", "phase", "world", "noise"]
TRAINING_KEYS = [*HEAD, "seed", "trials", "episodes", "decisions", "success_rate",
                 "greedy_success_rate", "curve", "outcomes", "wall_time", "interrupted"]  # fmt: skip
APPLICATION_KEYS = [*HEAD, "seed", "policy", "trials", "episodes", "decisions", "success_rate",
                    "outcomes", "wall_time", "interrupted", "noise_note"]  # fmt: skip
RELEARNING_KEYS = [*HEAD, "noise_note", "source", "rs_p", "rs_c", "rs_d", "beta", "k",
                   "s_r_initial", "s_r", "s_u", "trials", "episodes", "success_rate",
                   "final_success_rate", "reached_rs_d", "initial_success_rate", "policy",
                   "values", "policy_success_rate", "policy_trials", "policy_episodes",
                   "widenings", "stuck_at", "curve", "outcomes", "wall_time", "interrupted",
                   "source_truncated"]  # fmt: skip
CFG = LearnConfig(eval_every=10**6)  # no evaluation: a few trials in well under a second


def _application(**kw) -> ApplicationSummary:
    base = dict(output="a.mcap", world="E2", noise={"sigma": 0.0}, seed=0, policy="p.mcap",
                trials=3, episodes=3, decisions=40, success_rate=1 / 3,
                outcomes={"REACHED": 1, "COLLIDED": 2}, wall_time=0.5, interrupted=False,
                noise_note=None)  # fmt: skip
    return ApplicationSummary(**{**base, **kw})


def test_a_monitored_application_has_both_keys_and_an_unmonitored_one_neither() -> None:
    assert list(_application().to_dict()) == APPLICATION_KEYS
    quiet = _application(change_detected=False, detected_at=None).to_dict()
    assert list(quiet) == [*APPLICATION_KEYS, "change_detected", "detected_at"]
    assert quiet["change_detected"] is False and quiet["detected_at"] is None
    fired = _application(change_detected=True, detected_at=17).to_dict()
    assert (fired["change_detected"], fired["detected_at"]) == (True, 17)


def test_the_phase_is_the_class_s_and_the_summary_is_frozen() -> None:
    s = _application()
    assert s.phase == "application" and s.to_dict()["phase"] == "application"
    with pytest.raises(TypeError):
        ApplicationSummary(**{**dataclasses.asdict(s), "phase": "learning"})
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.trials = 4  # type: ignore[misc]


def test_consolidations_and_judges_stand_between_stuck_at_and_curve() -> None:
    values = {k: 0 for k in RELEARNING_KEYS if k != "phase"}
    plain = RelearningSummary(**values)
    assert list(plain.to_dict()) == RELEARNING_KEYS
    judged = RelearningSummary(**values, consolidations=[], policy_reverted=0, judges=[])
    at = RELEARNING_KEYS.index("curve")
    extra = ["consolidations", "policy_reverted", "judges"]
    assert list(judged.to_dict()) == RELEARNING_KEYS[:at] + extra + RELEARNING_KEYS[at:]
    # an empty list of consolidations is there: consolidation was on and never ran
    assert judged.to_dict()["consolidations"] == []


def test_jsonable_leaves_out_what_to_dict_leaves_out() -> None:
    s = _application()
    assert jsonable(s) == jsonable(s.to_dict())
    assert "change_detected" not in json.dumps(jsonable(s))
    assert s.result() == {k: v for k, v in s.to_dict().items() if k != "output"}


def test_an_optional_field_tied_to_another_follows_it_and_not_its_own_none() -> None:
    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Rec:
        a: int
        b: int | None = optional()
        c: int | None = optional(with_field="b")
        d: int | None = optional()

    assert present_fields(Rec(a=1)) == {"a": 1}
    assert present_fields(Rec(a=1, b=2)) == {"a": 1, "b": 2, "c": None}
    assert present_fields(Rec(a=1, c=3, d=0)) == {"a": 1, "d": 0}  # c goes with b


def test_from_result_reads_an_older_result_with_the_missing_fields_none() -> None:
    s = _application()
    old = {k: v for k, v in s.result().items() if k != "noise_note"}
    back = ApplicationSummary.from_result({**old, "unknown": 1}, "a.mcap")
    assert back == s  # noise_note None, as it is in s; the unknown key ignored


def test_training_and_application_return_what_their_recordings_hold(tmp_path: Path) -> None:
    train = tmp_path / "t.mcap"
    t = record_training("E1", train, seed=1, trials=3, config=CFG)
    assert isinstance(t, TrainingSummary) and list(t.to_dict()) == TRAINING_KEYS
    assert t.output == str(train) and t.trials == t.episodes == 3
    result = open_recording(train).result
    assert result == t.result() and list(result) == TRAINING_KEYS[1:]
    assert TrainingSummary.from_result(result, t.output) == t
    for monitor in (None, ChangeMonitor(0.99)):
        out = tmp_path / f"a_{monitor is None}.mcap"
        a = record_application("E2", train, out, seed=2, trials=3, config=CFG, monitor=monitor)
        keys = APPLICATION_KEYS + ([] if monitor is None else ["change_detected", "detected_at"])
        assert list(a.to_dict()) == keys
        result = open_recording(out).result
        assert result == a.result() and list(result) == keys[1:]
        assert ApplicationSummary.from_result(result, a.output) == a


def test_relearning_returns_what_its_recording_holds(small_runs, tmp_path: Path) -> None:
    out = tmp_path / "r.mcap"
    cfg = relearn_config(LearnConfig(eval_every=10, eval_trials=10))
    r = relearn(small_runs["app"], out, RelearnConfig(trials=20, batch=10), learn=cfg)
    assert isinstance(r, RelearningSummary) and list(r.to_dict()) == RELEARNING_KEYS
    assert r.consolidations is r.policy_reverted is r.judges is None
    result = open_recording(out).result
    assert result == r.result() and list(result) == RELEARNING_KEYS[1:]
    assert RelearningSummary.from_result(result, r.output) == r
