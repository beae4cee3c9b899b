"""The robot's memory of the worlds it has been in: their recordings, turned into a model
of each world and offline evaluations of policies there (docs/memory.md).

:class:`WorldMemory` is what the recordings made in one world hold, read once by
streaming every file (the readers ``rebuild`` uses, sensors included): the map of the
world (:mod:`navlearn.memory.mapping`), the empirical model over the discrete states and
the recorded episodes with their behaviour (:mod:`navlearn.memory.model`).
:meth:`WorldMemory.evaluate` estimates a policy's success rate there three ways:

- ``map``: the policy's episodes in the mapped world, on its own evaluation starts (the
  estimate the ``recorded`` preset judges by);
- ``model``: rollouts in the count model from the recorded start states, a state-action
  never recorded counted as a failure;
- ``importance``: weighted importance sampling of the recorded episodes.

Only recordings the robot made are memory: an evaluation (``purpose: evaluation``, the
harness's measurement of Table 2) and a rehearsal (made in a map, not the world) are
refused, and the world the harness stored in each file is never read.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.errors import FieldError, RecordingError
from navlearn.learn.learner import LearnConfig, evaluate
from navlearn.learn.runs import sha256_file
from navlearn.memory.mapping import Sensed, WorldMap, map_world, sensed_from
from navlearn.memory.model import (
    _ENDS,
    Importance,
    Rollouts,
    TransitionModel,
    behaviour_log_prob,
    weighted_is,
)
from navlearn.replay.reader import Recording, open_recording
from navlearn.sim.noise import NoiseSpec

MEMORY_PHASES = ("learning", "application", "relearning")
MAX_TRIALS = 10_000_000  # a recorded schedule's trials at most (the budgets' bound)
ESTIMATORS = ("map", "model", "importance")
# the map's evaluation starts: their own seed, not Table 2's (EVAL_SEED), so that an
# estimate shares no start or noise draw with the harness's measurement it is held to
MEMORY_EVAL_SEED = 20240602


@dataclass(frozen=True)
class Estimate:
    """A policy's success rate in one remembered world, by each estimator."""

    world: str
    map: float
    model: Rollouts
    importance: Importance

    def as_dict(self) -> dict[str, Any]:
        return {
            "world": self.world,
            "map": self.map,
            "model": self.model.success_rate,
            "model_unseen": self.model.unseen,
            "importance": self.importance.success_rate,
            "importance_matching": self.importance.matching,
            "importance_effective": round(self.importance.effective, 2),
            "episodes": self.importance.episodes,
        }


@dataclass
class WorldMemory:
    """The recordings of one world and what they are read into."""

    world: str
    files: list[Path]
    sha256: list[str]
    world_map: WorldMap
    model: TransitionModel
    episodes: list[tuple[np.ndarray, np.ndarray, float, bool]] = field(repr=False)
    noise: NoiseSpec | None = None

    @property
    def map(self) -> Any:
        """The mapped world (a :class:`~navlearn.sim.world.World`)."""
        return self.world_map.world

    def evaluate(
        self, actions: Sequence[int] | np.ndarray, trials: int = 1000, seed: int = 0,
        spec: Any = None, config: Any = None,
    ) -> Estimate:  # fmt: skip
        """The policy's success rate here by the three estimators (module docstring);
        ``config``: sensing and holding (default: the learner's, with the recorded noise)."""
        act = np.asarray(actions, np.int64)
        cfg = config or LearnConfig(noise=self.noise)
        rate = evaluate(act, self.map, spec, cfg, trials=trials, seed=MEMORY_EVAL_SEED).success_rate
        rng = np.random.default_rng(seed)
        return Estimate(
            self.world, rate, self.model.rollouts(act, trials, rng), weighted_is(act, self.episodes)
        )

    def summary(self) -> dict[str, Any]:
        """What the memory holds, for metadata and ``inspect``."""
        return {
            **self.world_map.summary(),
            "remembered": self.world,
            "files": [f.name for f in self.files],
            "sha256": self.sha256,
            "state_actions": self.model.seen(),
            "model_decisions": self.model.decisions,
        }


def remember(world: str, paths: Iterable[str | Path], name: str | None = None) -> WorldMemory:
    """The memory of ``world`` from recordings made there (every file must be of it)."""
    files = [Path(p) for p in paths]
    if not files:
        raise RecordingError(f"{world}: no recording to remember it by")
    parts: list[Sensed] = []
    decisions: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []
    behaved: list[tuple[np.ndarray, np.ndarray, float, bool]] = []
    starts: list[int] = []
    shas: list[str] = []
    noise: NoiseSpec | None = None
    n_states = None
    for path in files:
        rec = _memory_recording(path, world)
        shas.append(sha256_file(path))
        n_states = rec.spec().n_states if n_states is None else n_states
        if rec.spec().n_states != n_states:
            raise RecordingError(f"{path}: another state space than the others of {world}")
        if noise is None and rec.metadata.get("noise") is not None:
            noise = NoiseSpec.from_dict(rec.metadata["noise"], "noise")
        curriculum, eps = _schedule(rec)
        every = 3 if rec.phase == "learning" else 1
        parts.append(
            sensed_from(_each(rec, decisions, behaved, starts, curriculum, eps), curriculum, every)
        )
    assert n_states is not None
    sensed = _merge(parts)
    wmap = map_world(sensed, name or f"{world} (memory)", noise)
    if not starts:  # a learning cut off in its curriculum: every episode's first state
        starts = [int(d[0][0]) for d in decisions]
    model = TransitionModel.from_decisions(n_states, decisions, starts)
    return WorldMemory(world, files, shas, wmap, model, behaved, noise)


def _each(
    rec: Recording, decisions: list, behaved: list, starts: list[int], curriculum: int, eps: Any
) -> Iterable[Any]:
    """The recording's episodes with sensors, noting each one's decisions on the way."""
    for e in rec.episodes(sensors=True):
        if e.steps:
            end = _ENDS.get(e.outcome, 0)
            decisions.append((e.states, e.actions, e.next_states, end))
            if e.index >= curriculum:
                starts.append(int(e.states[0]))
            logb = float(behaviour_log_prob(e.modes, eps(e.index)).sum())
            behaved.append((e.states, e.actions, logb, e.reached))
        yield e


def _is_memory(rec: Recording) -> bool:
    """Whether the robot made ``rec`` in its world: a learning, an application or a
    relearning, and not an evaluation of Table 2."""
    return rec.phase in MEMORY_PHASES and rec.metadata.get("purpose") != "evaluation"


def _memory_recording(path: Path, world: str) -> Recording:
    rec = open_recording(path)
    if not _is_memory(rec):
        if rec.phase in MEMORY_PHASES:
            raise RecordingError(f"{path}: an evaluation of Table 2 (the harness's), not memory")
        raise RecordingError(
            f"{path}: a {rec.phase or 'unknown'}-phase recording is not memory (it was not "
            "made in the world itself)"
        )
    if rec.world != world:
        raise RecordingError(f"{path}: made in {rec.world}, not {world}")
    return rec


def _schedule(rec: Recording) -> tuple[int, Callable[[int], float]]:
    """(the episodes before the start region is reached, trial -> epsilon) of a
    recording: its recorded schedule, checked, as the learner computes it."""
    eps = rec.metadata.get("epsilon") or {}
    config = (rec.metadata.get("config") or {}) if rec.phase == "learning" else {}
    got = {}
    for key, value, low, high in (
        ("epsilon.start", eps.get("start", 0.0), 0.0, 1.0),
        ("epsilon.end", eps.get("end", 0.0), 0.0, 1.0),
        ("epsilon.decay_trials", eps.get("decay_trials", 0), 0, MAX_TRIALS),
        ("config.curriculum_trials", config.get("curriculum_trials", 0), 0, MAX_TRIALS),
    ):
        number = isinstance(value, int | float) and not isinstance(value, bool)
        whole = key.endswith("_trials")
        if not number or (whole and not isinstance(value, int)) or not low <= value <= high:
            raise FieldError(f"{rec.path}: {key} must be a number from {low} to {high}, got "
                             f"{str(value)[:40]!r}")  # fmt: skip
        got[key] = value
    schedule = LearnConfig(
        epsilon_start=float(got["epsilon.start"]), epsilon_end=float(got["epsilon.end"]),
        epsilon_decay_trials=int(got["epsilon.decay_trials"]),
    )  # fmt: skip
    return int(got["config.curriculum_trials"]), schedule.epsilon


def _merge(parts: list[Sensed]) -> Sensed:
    """One world's sensing from its files'."""

    def cat(name: str, width: int) -> np.ndarray:
        arrays = [getattr(p, name) for p in parts if len(getattr(p, name))]
        return np.concatenate(arrays) if arrays else np.empty((0, width))

    return Sensed(
        cat("pose", 3), cat("sonar", 12), cat("camera", 4),
        [o for p in parts for o in p.outcomes], cat("starts", 3),
        np.concatenate([p.region for p in parts]) if parts else np.empty(0, bool), cat("ends", 3),
        np.concatenate([p.durations for p in parts]) if parts else np.empty(0),
        sum(p.decisions for p in parts),
    )  # fmt: skip


def group_by_world(paths: Iterable[str | Path]) -> dict[str, list[Path]]:
    """Recordings that are memory, by the world they were made in, in the order given
    (a folder: its ``*.mcap`` files but the evaluations and rehearsals, in name order)."""
    out: dict[str, list[Path]] = {}
    for p in paths:
        path = Path(p)
        if path.is_dir():
            found = sorted(path.glob("*.mcap"))
            for f in found:
                rec = open_recording(f)
                if _is_memory(rec):
                    out.setdefault(rec.world, []).append(f)
            continue
        out.setdefault(open_recording(path).world, []).append(path)
    return out


__all__ = ["ESTIMATORS", "Estimate", "WorldMemory", "WorldMap", "group_by_world", "remember"]
