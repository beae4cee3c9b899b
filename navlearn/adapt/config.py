"""The settings of the method (:class:`AdaptConfig`, :class:`RelearnConfig`): the paper's
loop as sections, and the extensions' sections nested where they act.

Each section is a table of the run file (:mod:`navlearn.adapt.runfile`); an extension's
section is ``None`` (off) unless its table is there. The dataclasses' defaults are the
paper's loop with no extension (the preset ``paper-strict``); the default preset,
``paper``, turns some on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from navlearn.adapt.extensions.confirm import Confirm
from navlearn.adapt.extensions.consolidate import Consolidate
from navlearn.adapt.extensions.cycles import Cycles
from navlearn.adapt.extensions.explore_again import ExploreAgain
from navlearn.adapt.extensions.fallback import Fallback
from navlearn.adapt.extensions.judges import Judges
from navlearn.adapt.extensions.memory import Memory
from navlearn.adapt.extensions.rehearse import Rehearse
from navlearn.adapt.extensions.values import ValuesEverywhere
from navlearn.adapt.extensions.widen import Widen
from navlearn.adapt.monitor import K
from navlearn.codes import FAILURES
from navlearn.learn.learner import TRAIN_TRIALS, LearnConfig
from navlearn.settings import Section, SettingError, setting

JUDGED_RULES = ("consolidate", "rehearse")  # the sections that need [judges]


@dataclass(frozen=True)
class RelearnConfig(Section):
    """The relearning of steps 4-6 of the method (docs/method.md), and the extensions of it that are on."""

    name = "relearn"
    beta: float = setting(0.5, min=0.0, max=1.0, flag="--beta")
    """adaptability rate of eq. (2): RS_d = RS_c + beta (RS_p - RS_c) (paper: 0.5)"""
    k: int = setting(K, min=1, max=1000, flag="--k")
    """decisions before a failure whose states join S_r"""
    trials: int = setting(5_000, min=1, max=10_000_000, flag="--relearn-trials")
    """trial budget of one relearning"""
    batch: int = setting(100, min=1, max=1_000_000)
    """trials between evaluations (and widenings of S_r)"""
    s_r_from: tuple[str, ...] = setting(
        ("COLLIDED",), choices=FAILURES, upper=True, nonempty=True, flag="--relearn-on"
    )
    """the failures whose last k states make S_r (the method (docs/method.md): collisions)"""
    radius: int = setting(0, min=0, max=20)
    """S_r grows by the states within this many quantisation steps (0: S_r as made)"""
    use_s_u: bool = setting(False, flag="--s-u")
    """also learn in S_u, the never-experienced states (the paper's rule; off: here S_u
    is about three quarters of the state space, and learning in it undoes P)"""
    fallback: Fallback | None = None
    widen: Widen | None = None
    values_everywhere: ValuesEverywhere | None = None
    confirm: Confirm | None = None
    consolidate: Consolidate | None = None
    rehearse: Rehearse | None = None
    explore_again: ExploreAgain | None = None

    def judged_rules(self) -> list[str]:
        """The rules that are on and work in the earlier worlds, so need [judges]."""
        return [n for n in JUDGED_RULES if getattr(self, n) is not None]

    def check(self) -> None:
        if self.consolidate is not None and self.values_everywhere is None:
            raise SettingError("consolidate: needs [values_everywhere]")


@dataclass(frozen=True)
class Restart(Section):
    """Learn in the first world again while P1 falls short of RS (not the paper's: it
    learns once)."""

    name = "restart"
    max: int = setting(2, min=1, max=20, flag="--learn-restarts")
    """learnings again, from the best P1 so far with its exploration started anew (each
    of its own seed), while P1 falls short of RS at the end of the budget; the best P1
    is kept"""


@dataclass(frozen=True)
class FirstWorld(Section):
    """Learning in the first world (steps 1-2 of the method (docs/method.md))."""

    name = "learn"
    rs: float = setting(0.9, min=0.0, max=1.0, flag="--rs")
    """success rate that ends learning in the first world (paper: RS)"""
    trials: int = setting(TRAIN_TRIALS, min=1, max=10_000_000, flag="--learn-trials")
    """trial budget of learning in the first world"""
    min_trials: int | None = setting(None, min=0, max=10_000_000, flag="--learn-min-trials")
    """trials learned at least before RS may end learning (not set: the epsilon decay, so
    that P is the greedy policy of a learner that has stopped exploring)"""
    restart: Restart | None = None


@dataclass(frozen=True)
class Monitoring(Section):
    """Applying P in a new world under the change monitor (step 3 of the method (docs/method.md))."""

    name = "monitor"
    apply_trials: int = setting(400, min=1, max=10_000_000, flag="--apply-trials")
    """trials P is applied in a new world at most"""
    min_apply: int = setting(200, min=1, max=10_000_000, flag="--min-apply")
    """trials applied at least, so that RS_c is measured on enough trials"""
    drop: float = setting(0.2, min=0.01, max=0.99, flag="--drop")
    """the fall of the success rate below RS_p that the change monitor looks for"""
    reference: str = setting("previous", choices=("previous", "rs"), flag="--reference")
    """RS_p, the rate the monitor compares P against and eq. (2) relearns towards: the
    rate P had in the world before (previous), or the pre-specified RS of step 2 (rs)"""


@dataclass(frozen=True)
class Evaluations(Section):
    """The greedy evaluations: every relearning's, and every P_i on every E_j."""

    name = "evaluation"
    trials: int = setting(LearnConfig.eval_trials, min=1, max=1_000_000, flag="--eval-trials")
    """trials of every evaluation, on the fixed evaluation starts"""


@dataclass(frozen=True)
class AdaptConfig(Section):
    """The settings of one ``adapt`` run: the paper's loop and the extensions that are on."""

    name = "adapt"
    learn: FirstWorld = field(default_factory=FirstWorld)
    monitor: Monitoring = field(default_factory=Monitoring)
    evaluation: Evaluations = field(default_factory=Evaluations)
    relearn: RelearnConfig = field(default_factory=RelearnConfig)
    cycles: Cycles | None = None
    judges: Judges | None = None
    memory: Memory | None = None

    def check(self) -> None:
        if self.memory is not None and self.judges is None:
            raise SettingError("memory: needs [judges], the earlier worlds it remembers")
        for name in self.relearn.judged_rules() if self.judges is None else []:
            raise SettingError(f"{name}: needs [judges], the earlier worlds it works in")
