"""Rehearsal (``[rehearse]``, with ``[judges]``): episodes in the earlier worlds while
relearning, recorded beside it.

Not the paper's method: its robot relearns in the one world it is in. Here each
relearning trial is preceded by ``episodes`` episodes in the worlds of the relearning's
judges, learned by the same agent under the same restriction (only S_r's greedy actions
change), so that the relearned actions serve every world met so far. It runs the
simulators of worlds the robot has left: an oracle.

Each judge world's episodes go to a recording of their own beside the relearning's,
``<relearning>.rehearsal<j>_<world>.mcap`` (phase ``rehearsal``), and the relearning's
``rehearsal_schedule.npy`` says which of them ran before which trial, (judge, trial) per
episode in order, so that :func:`navlearn.replay.rebuild.rebuild_faithful` replays the
two streams as they were learned.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from navlearn.adapt.extension import Extension
from navlearn.learn.learner import Agent, LearnConfig, make_env, run_episode
from navlearn.learn.loop import free_start
from navlearn.learn.runs import Policy, check_output, run_metadata
from navlearn.record.recorder import Recorder
from navlearn.replay.rebuild import REHEARSAL_SCHEDULE
from navlearn.settings import Section, setting
from navlearn.sim.world import World
from navlearn.state.quantizer import QuantizerSpec
from navlearn.validate import file_part

if TYPE_CHECKING:
    from navlearn.adapt.loop import Relearning

BY = ("shortfall", "turns")


@dataclass(frozen=True)
class Rehearse(Section):
    """Rehearse the earlier worlds while relearning (an oracle: their simulators)."""

    name = "rehearse"
    episodes: int = setting(1, min=1, max=100, flag="--rehearse")
    """episodes in the earlier worlds before each relearning trial, recorded beside it"""
    by: str = setting("shortfall", choices=BY, flag="--rehearse-by")
    """which earlier world an episode runs in: drawn by how far each fell below its floor
    at the last evaluation (in turn when none did), or in turn"""


def rehearsal_paths(out: Path, worlds: list[World]) -> list[Path]:
    """The recordings a relearning written to ``out`` rehearses ``worlds`` into."""
    return [
        out.with_name(f"{out.stem}.rehearsal{j}_{_slug(w.name)}.mcap")
        for j, w in enumerate(worlds, start=1)
    ]


def _slug(name: str) -> str:
    """A world's name as a file name part: a world file by its stem, odd characters as _."""
    stem = Path(name).stem if name.endswith(".toml") else name
    return file_part(stem) or "world"


@dataclass
class Rehearsal:
    """The rehearsal of one relearning: its judge worlds' recorders and its schedule."""

    worlds: list[World]
    floors: list[float]
    per_trial: int
    by: str
    recorders: list[Recorder]
    rng: np.random.Generator
    schedule: list[tuple[int, int]] = field(default_factory=list)
    turn: int = 0

    @classmethod
    def start(
        cls,
        out: Path,
        judged: list[tuple[World, float]],
        per_trial: int,
        by: str,
        *,
        seed: int,
        learning: LearnConfig,
        spec: QuantizerSpec,
        parent: Policy,
        force: bool,
        inputs: tuple[Any, ...],
    ) -> Rehearsal:
        """Open a recording per judge world (refusing to overwrite an input)."""
        worlds = [w for w, _ in judged]
        paths = [check_output(p, force, inputs) for p in rehearsal_paths(out, worlds)]
        recorders = [
            Recorder(
                make_env(w, spec, learning),
                p,
                metadata=run_metadata(
                    "rehearsal", w, seed, learning, spec, parent, relearning=out.name, judge=j
                ),
                force=force,
                writer="inline",
            )
            for j, (w, p) in enumerate(zip(worlds, paths, strict=True), start=1)
        ]
        # a generator of its own, apart from the relearning's three
        rng = np.random.default_rng(seed + 7)
        return cls(worlds, [f for _, f in judged], per_trial, by, recorders, rng)

    def next_judge(self, rates: list[float]) -> int:
        """In proportion to each judge world's shortfall below its floor at the last
        evaluation (``by="shortfall"``; in turn when none falls short), or in turn."""
        short = [max(f - r, 0.0) for f, r in zip(self.floors, rates, strict=True)]
        if self.by == "shortfall" and sum(short) > 0:
            return int(self.rng.choice(len(short), p=np.array(short) / sum(short)))
        self.turn += 1
        return (self.turn - 1) % len(self.worlds)

    def run(self, agent: Agent, trial: int, rates: list[float]) -> None:
        """The rehearsal episodes before relearning trial ``trial``."""
        for _ in range(self.per_trial):
            j = self.next_judge(rates)
            rec = self.recorders[j]
            pose = free_start(self.worlds[j], self.rng)
            run_episode(rec, agent, pose, int(self.rng.integers(2**63)), rec)
            self.schedule.append((j, trial))

    def schedule_array(self) -> np.ndarray:
        """(judge index, trial) per rehearsal episode, in the order they ran."""
        return np.array(self.schedule, dtype=np.int64).reshape(-1, 2)

    def finish(self, interrupted: bool) -> dict[str, Any]:
        """Close the recordings; what the relearning's result says of them."""
        per_judge = Counter(j for j, _ in self.schedule)
        for j, rec in enumerate(self.recorders):
            rec.finish(result={"episodes": per_judge[j], "interrupted": interrupted})
        return {
            "per_trial": self.per_trial,
            "by": self.by,
            "files": [r.path.name for r in self.recorders],
            "episodes": [per_judge[j] for j in range(len(self.recorders))],
        }

    def close(self) -> None:
        """Close what is open (after an error)."""
        for rec in self.recorders:
            if not rec.finished:
                rec.finish(result={"interrupted": True})


class RehearseRule(Extension):
    def __init__(
        self, config: Rehearse, judged: list[tuple[World, float]], out: Path, parent: Policy,
        force: bool, inputs: tuple[Any, ...],
    ) -> None:  # fmt: skip
        self.config, self.judged, self.out = config, judged, out
        self.parent, self.force, self.inputs = parent, force, inputs
        self.rehearsal: Rehearsal | None = None

    def prepare(self, loop: Relearning) -> None:
        loop.recorded["rehearse"] = self.config.episodes
        loop.recorded["rehearse_by"] = self.config.by
        paths = rehearsal_paths(self.out, [w for w, _ in self.judged])
        loop.recorded["rehearsal_files"] = [p.name for p in paths]

    def start(self, loop: Relearning) -> None:
        self.rehearsal = Rehearsal.start(
            self.out, self.judged, self.config.episodes, self.config.by, seed=loop.seed,
            learning=loop.learning, spec=loop.spec, parent=self.parent, force=self.force,
            inputs=self.inputs,
        )  # fmt: skip

    def before_trial(self, loop: Relearning, trial: int) -> None:
        assert self.rehearsal is not None
        self.rehearsal.run(loop.agent, trial, loop.judge_rates)

    def summary(self, loop: Relearning, keep_best: bool) -> dict[str, Any]:
        assert self.rehearsal is not None
        return {"rehearsal": self.rehearsal.finish(loop.interrupted)}

    def attachments(self, loop: Relearning, keep_best: bool) -> dict[str, np.ndarray]:
        assert self.rehearsal is not None
        return {REHEARSAL_SCHEDULE: self.rehearsal.schedule_array()}

    def abort(self, loop: Relearning) -> None:
        if self.rehearsal is not None:
            self.rehearsal.close()
