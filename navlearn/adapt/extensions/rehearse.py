"""Rehearsal: episodes in the earlier (judge) worlds while relearning, recorded beside it.

Not the paper's method: its robot relearns in the one world it is in. Here each
relearning trial may be preceded by ``per_trial`` episodes in the worlds of the
relearning's judges, learned by the same agent under the same restriction (only S_r's
greedy actions change), so that the relearned actions serve every world met so far
(docs/REPRODUCTION.md, "Rehearsing the earlier worlds while relearning").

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
from typing import Any

import numpy as np

from navlearn.learn.learner import Agent, LearnConfig, make_env, run_episode
from navlearn.learn.loop import free_start
from navlearn.learn.runs import Policy, check_output, run_metadata
from navlearn.record.recorder import Recorder
from navlearn.sim.world import World
from navlearn.state.quantizer import QuantizerSpec

BY = ("shortfall", "turns")


def rehearsal_paths(out: Path, worlds: list[World]) -> list[Path]:
    """The recordings a relearning written to ``out`` rehearses ``worlds`` into."""
    return [
        out.with_name(f"{out.stem}.rehearsal{j}_{_slug(w.name)}.mcap")
        for j, w in enumerate(worlds, start=1)
    ]


def _slug(name: str) -> str:
    """A world's name as a file name part: a world file by its stem, odd characters as _."""
    stem = Path(name).stem if name.endswith(".toml") else name
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in stem) or "world"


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
        # the generator the study drew from (tools/rehearsal_study.py), so that its
        # figures are this option's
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
