"""The whole algorithm over a sequence of worlds, and Table 2 (paper sections 4 and 5).

``adapt``: learn in the first world; in each next world apply P under the change
monitor, and on a detected change relearn (``navlearn.adapt.relearn``). Every phase is its
own recording in the run folder; at the end every P_i is applied to every world on the
evaluation starts (recorded too) and Table 2 is written. ``table`` rebuilds Table 2 from
the recordings alone. A phase whose recording is already complete is not run again, so
an interrupted sequence resumes where it stopped.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

from navlearn.adapt.monitor import ChangeMonitor
from navlearn.adapt.relearn import NothingToRelearn, RelearnConfig, relearn, relearn_config
from navlearn.adapt.relearn_summary import RelearningSummary
from navlearn.errors import RecordingError
from navlearn.learn.learner import TRAIN_TRIALS, LearnConfig, Progress, evaluate
from navlearn.learn.runs import load_policy, record_application, record_training
from navlearn.learn.summaries import ApplicationSummary, PhaseSummary, TrainingSummary
from navlearn.replay.reader import open_recording
from navlearn.sim.world import load_world

_R = RelearnConfig  # the relearning's defaults, written once there
S = TypeVar("S", bound=PhaseSummary)  # the summary of the phase a run folder's file holds


@dataclass(frozen=True)
class AdaptConfig:
    """The settings of one ``adapt`` run."""

    rs: float = 0.9
    """success rate that ends learning in the first world (paper: RS)"""
    learn_trials: int = TRAIN_TRIALS
    """trial budget of learning in the first world"""
    learn_min_trials: int | None = None
    """trials learned at least before RS may end learning (None: the epsilon decay, so that
    P is the greedy policy of a learner that has stopped exploring; docs/design.md)"""
    apply_trials: int = 400
    """trials P is applied in a new world at most, under the monitor"""
    min_apply: int = 200
    """trials applied at least, so that RS_c is measured on enough trials"""
    beta: float = _R.beta
    """adaptability rate (paper: 0.5)"""
    k: int = _R.k
    """decisions before a collision whose states join S_r"""
    relearn_trials: int = _R.max_trials
    """trial budget of one relearning"""
    eval_trials: int = LearnConfig.eval_trials
    """trials of every evaluation of P_i on E_j"""
    use_s_u: bool = _R.use_s_u
    """relearn in S_u too (the paper's rule; off: measured to undo P here, docs/design.md)"""
    relearn_on: tuple[str, ...] = _R.s_r_from
    """the outcomes whose last ``k`` states make S_r (SPEC 4: collisions; the paper's
    words, "the states where it fails to achieve the goal", also cover ``TIMEOUT`` and
    ``OUT_OF_FIELD``: docs/REPRODUCTION.md measures both)"""
    widen_on: tuple[str, ...] | None = _R.widen_on
    """the outcomes of relearning episodes whose last ``k`` states widen S_r between
    evaluations (None: those of ``relearn_on``)"""
    values: str = _R.values
    """where relearning updates Q (``relearning.relearn``'s ``values``): ``s_r`` (SPEC 4)
    or ``all``"""
    confirm: int = _R.confirm
    """evaluations in a row at or above RS_d that stop a relearning (1: SPEC 4)"""
    fallback_on: tuple[str, ...] = _R.fallback_on
    """the outcomes S_r is made from when ``relearn_on``'s give none"""
    widen_stuck: int = _R.widen_stuck
    """evaluations without a new best after which a relearning widens S_r by its
    time-outs too (``relearning.relearn``'s ``widen_stuck``; 0: never)"""
    explore_again: int = _R.explore_again
    """evaluations without a new best, once epsilon has decayed, after which a relearning
    explores again (``relearning.relearn``'s ``explore_again``; 0: never)"""
    cycles: int = 1
    """apply-and-relearn cycles per world at most (1: one relearning per world). The
    paper's step 6 goes back to step 3 with the new P, in the world it is in; from the
    second cycle on the monitor compares P against the same RS_p, the rate in the world
    before, and RS_d = RS_c + beta (RS_p - RS_c) with the new RS_c (docs/REPRODUCTION.md)"""
    drop: float = 0.2
    """the fall of the success rate the change monitor looks for (``ChangeMonitor.drop``)"""
    reference: str = "previous"
    """RS_p, the rate the monitor compares P against and eq. (2) relearns towards:
    ``previous``, the rate P had in the world before (SPEC 4), or ``rs``, the
    pre-specified rate RS of step 2 ("apply P ... unless RS decreases"), for every world"""
    judge_drop: float | None = None
    """judge each relearning on the earlier worlds too: a relearned policy must keep in
    each of them the rate P had there before this world's first relearning, less this
    much (``relearning.relearn``'s ``judges``; None: judged in its own world only, as
    the paper's robot is)"""
    consolidate: bool = _R.consolidate
    """with ``judge_drop`` and ``values="all"``: give a candidate that reaches RS_d but
    misses a floor P's actions back in the relearned states the earlier worlds fail
    through (``relearning.relearn``'s ``consolidate``)"""
    rehearse: int = _R.rehearse
    """with ``judge_drop``: episodes in the earlier worlds before each relearning trial,
    recorded beside the relearning (``RelearnConfig.rehearse``; 0: none)"""
    rehearse_by: str = _R.rehearse_by
    """which earlier world a rehearsal episode runs in (``RelearnConfig.rehearse_by``)"""

    def __post_init__(self) -> None:
        if self.consolidate and self.judge_drop is None:
            raise ValueError("consolidate needs judge_drop")
        if self.rehearse and self.judge_drop is None:
            raise ValueError("rehearse needs judge_drop: the earlier worlds are its judges")
        self.relearning()  # RelearnConfig checks the relearning's settings

    def relearning(self) -> RelearnConfig:
        """The settings of each relearning of the run."""
        return RelearnConfig(
            beta=self.beta,
            k=self.k,
            max_trials=self.relearn_trials,
            use_s_u=self.use_s_u,
            s_r_from=tuple(self.relearn_on),
            widen_on=None if self.widen_on is None else tuple(self.widen_on),
            values=self.values,
            confirm=self.confirm,
            fallback_on=tuple(self.fallback_on),
            widen_stuck=self.widen_stuck,
            explore_again=self.explore_again,
            consolidate=self.consolidate,
            rehearse=self.rehearse,
            rehearse_by=self.rehearse_by,
        )


def _complete(path: Path, kind: type[S]) -> S | None:
    """The summary (a ``kind``) of a finished recording at ``path``, or None if it must
    be (re)made."""
    if not path.exists():
        return None
    try:
        rec = open_recording(path)
    except RecordingError:
        return None
    if rec.truncated or not rec.result or rec.result.get("interrupted"):
        return None
    return kind.from_result(rec.result, str(path))


Log = Callable[[str], None]
ProgressFactory = Callable[[str, int], Progress]


def _judges(
    cfg: AdaptConfig, pol: Any, earlier: list[str], lcfg: LearnConfig
) -> list[tuple[str, float]]:
    """The earlier worlds a relearning is judged on, with the floor in each: P's rate
    there less ``cfg.judge_drop`` (none without ``judge_drop``)."""
    if cfg.judge_drop is None:
        return []
    config = relearn_config(lcfg, cfg.eval_trials)
    out = []
    for name in earlier:
        rate = evaluate(pol.actions, load_world(name), pol.spec, config).success_rate
        out.append((name, max(0.0, rate - cfg.judge_drop)))
    return out


def adapt(
    worlds: list[str],
    out_dir: str | Path,
    *,
    seed: int = 0,
    config: AdaptConfig | None = None,
    learn_config: LearnConfig | None = None,
    log: Log | None = None,
    should_stop: Callable[[], bool] | None = None,
    writer: str = "inline",
    progress: ProgressFactory | None = None,
) -> dict[str, Any]:
    """Run the adaptation algorithm over ``worlds``; Table 2 as a dict (also written).

    ``writer``: where every phase's recording is encoded and written (``Recorder``); the
    recordings are the same either way. ``progress(label, trials)``, when given, makes the
    progress callback of each learning, application and relearning phase.
    """
    if len(worlds) < 1:
        raise ValueError("adapt needs at least one world")
    cfg = config or AdaptConfig()
    lcfg = learn_config or LearnConfig()
    if lcfg.noise is None:  # one noise for the whole sequence: the first world's
        lcfg = replace(lcfg, noise=load_world(worlds[0]).noise)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = log or (lambda _msg: None)
    steps: list[dict[str, Any]] = []

    def stopped() -> bool:
        return bool(should_stop and should_stop())

    def bar(label: str, trials: int) -> Progress | None:
        return progress(label, trials) if progress else None

    # 1-2: learn in the first world until RS or the budget
    first = out / f"01_learn_{world_slug(worlds[0])}.mcap"
    res = _complete(first, TrainingSummary)
    if res is None:
        say(f"learning in {worlds[0]} until {cfg.rs:.0%} ...")
        res = record_training(
            worlds[0],
            first,
            seed=seed,
            trials=cfg.learn_trials,
            until=cfg.rs,
            min_trials=(
                lcfg.epsilon_decay_trials if cfg.learn_min_trials is None else cfg.learn_min_trials
            ),
            config=lcfg,
            force=True,
            writer=writer,
            should_stop=should_stop,
            progress=bar(f"learn {worlds[0]}", cfg.learn_trials),
        )
    say(f"P1 from {worlds[0]}: greedy {res.greedy_success_rate:.1%} after {res.trials} trials")
    policies: list[dict[str, Any]] = [
        {
            "label": "P1",
            "file": first.name,
            "world": worlds[0],
            "s_r": None,
            "trials": res.trials,
            "rate": res.greedy_success_rate,
        }
    ]
    current = first
    n = 2
    for i, w in enumerate(worlds[1:], start=2):
        if stopped():
            break
        step: dict[str, Any] = {"world": w, "relearn": None, "s_r": 0}
        relearned: list[tuple[Path, RelearningSummary]] = []  # (its file, its summary)
        judges: list[tuple[str, float]] | None = None  # made at the first relearning
        before = current  # the policy the world starts with, whose rates are the floors
        for cycle in range(cfg.cycles):
            again = "" if cycle == 0 else f"_again{cycle}"
            label = f"P{i - 1}" if cycle == 0 else f"P{i}"
            # 3: apply P under the monitor
            app = out / f"{n:02d}_apply_{label}_{world_slug(w)}{again}.mcap"
            n += 1
            app_res = _complete(app, ApplicationSummary)
            if app_res is None:
                pol = load_policy(current)
                if cfg.reference == "rs":
                    ref = cfg.rs
                elif cycle == 0:
                    ref = cfg.rs if pol.success_rate is None else pol.success_rate
                else:
                    ref = relearned[0][1].rs_p  # the same world: the same previous rate
                mon = ChangeMonitor(ref, drop=cfg.drop)
                say(f"applying {label} in {w} under the change monitor ...")
                app_res = record_application(
                    w,
                    pol,
                    app,
                    seed=seed + i + 1000 * cycle,
                    trials=cfg.apply_trials,
                    config=lcfg,
                    force=True,
                    writer=writer,
                    monitor=mon,
                    min_trials=cfg.min_apply,
                    should_stop=should_stop,
                    progress=bar(f"apply {label} in {w}", cfg.apply_trials),
                    # what the relearning from this file aims at (its metadata's rs_p)
                    rs_p=None if cycle == 0 and cfg.reference == "previous" else ref,
                )
            if cycle == 0:
                step.update(
                    apply=app.name,
                    rs_c=app_res.success_rate,
                    change_detected=app_res.change_detected,
                    detected_at=app_res.detected_at,
                )
            if stopped():
                break
            if not app_res.change_detected:
                if cycle == 0:
                    say(f"no change detected in {w}: P{i - 1} carries over as P{i}")
                else:
                    say(f"P{i} holds in {w}: no drop against RS_p after {cycle} relearning(s)")
                break
            # 4-6: relearn around the collisions
            rel = out / f"{n:02d}_relearn_{world_slug(w)}{again}.mcap"
            n += 1
            rres = _complete(rel, RelearningSummary)
            if rres is None:
                say(f"change detected in {w} after {app_res.detected_at} trials; relearning ...")
                if judges is None:
                    # from the world's first policy, also when a resumed run finds its
                    # first relearnings already done
                    judges = _judges(cfg, load_policy(before), worlds[: i - 1], lcfg)
                try:
                    rres = relearn(
                        app,
                        rel,
                        cfg.relearning(),
                        judges=judges,
                        seed=seed + 100 + i + 1000 * cycle,
                        force=True,
                        writer=writer,
                        should_stop=should_stop,
                        learn=relearn_config(lcfg, cfg.eval_trials),
                        progress=bar(f"relearn {w}", cfg.relearn_trials),
                    )
                except NothingToRelearn:
                    what = "/".join(cfg.relearn_on).lower()
                    say(f"no {what} episode of {label} in {w}: nothing to relearn, "
                        f"{label} carries over as P{i}")  # fmt: skip
                    rres = None
            if rres is None:
                break
            current = rel
            relearned.append((rel, rres))
            say(
                f"P{i}: RS_p {rres.rs_p:.1%} RS_c {rres.rs_c:.1%} RS_d {rres.rs_d:.1%}"
                f" -> {rres.policy_success_rate:.1%} in {rres.trials} trials,"
                f" |S_r| {rres.s_r}"
            )
            if rres.interrupted:
                break
        if relearned:
            first_r = relearned[0][1]
            step.update(
                relearn=current.name,
                s_r=_s_r_union([f for f, _ in relearned]),
                s_r_initial=first_r.s_r_initial,
                rs_p=first_r.rs_p,
                rs_d=first_r.rs_d,
                trials=sum(r.trials for _, r in relearned),
                final=relearned[-1][1].policy_success_rate,
                reached_rs_d=first_r.reached_rs_d,
                cycles=len(relearned),
            )
        steps.append(step)
        policies.append(
            {
                "label": f"P{i}",
                "file": current.name,
                "world": w,
                "s_r": step.get("s_r"),
                "trials": step.get("trials"),
                "rate": step.get("final"),
            }
        )
    # Table 2: every P_i on every E_j, on the evaluation starts, recorded
    for p in policies:
        for w in worlds:
            if stopped():
                break
            ev = out / f"eval_{p['label']}_{world_slug(w)}.mcap"
            if _complete(ev, ApplicationSummary) is None:
                record_evaluation(
                    w, out / p["file"], ev, p["label"], cfg.eval_trials, lcfg, writer=writer
                )
    table = table_from_recordings(out)
    table["steps"] = steps
    table["seed"] = seed
    write_table(table, out)
    return table


def _relearning_of(path: Path) -> str:
    """The world a relearning file is of: ``07_relearn_E4_again1.mcap`` -> ``E4``."""
    name = path.stem.split("_relearn_", 1)[1]
    head, sep, tail = name.rpartition("_again")
    return head if sep and tail.isdigit() else name


def _s_r_union(paths: list[Path]) -> int | None:
    """|S_r| of a world's relearnings together: the distinct states they relearned."""
    states: set[int] = set()
    found = False
    for path in paths:
        got = open_recording(path).attachment("relearn_states.npy")
        if got is not None:
            found = True
            states.update(int(x) for x in got)
    return len(states) if found else None


def world_slug(world: str) -> str:
    """The part of a file name that names a world: a built-in name as it is, a world
    file by its stem (``adapt --worlds E1,maps/x.toml`` writes ``..._x.mcap``)."""
    p = Path(str(world))
    return p.stem if p.suffix == ".toml" else str(world)


def record_evaluation(
    world: str | Any,
    policy: Path,
    out: Path,
    label: str,
    trials: int,
    config: LearnConfig,
    writer: str = "inline",
) -> ApplicationSummary:
    """P_i (``policy``, named ``label``) applied on the evaluation starts, recorded as an
    evaluation that :func:`table_from_recordings` finds."""
    return record_application(
        world,
        policy,
        out,
        trials=trials,
        config=config,
        force=True,
        eval_starts=True,
        extra_meta={"purpose": "evaluation", "policy_label": label, "policy_file": policy.name},
        writer=writer,
    )


def table_from_recordings(run_dir: str | Path) -> dict[str, Any]:
    """Table 2 from a run folder's recordings alone: success of each P_i on each E_j."""
    d = Path(run_dir)
    if not d.is_dir():
        raise RecordingError(f"{d}: not a run folder")
    cells: dict[tuple[str, str], float] = {}
    s_r: dict[str, int | None] = {}
    worlds: list[str] = []
    for path in sorted(d.glob("eval_*.mcap")):
        rec = open_recording(path)
        label = rec.metadata.get("policy_label")
        if rec.metadata.get("purpose") != "evaluation" or not label:
            continue
        eps = list(rec.episodes())
        if not eps:
            continue
        cells[(label, rec.world)] = sum(e.reached for e in eps) / len(eps)
        if rec.world not in worlds:
            worlds.append(rec.world)
    relearnings = sorted(d.glob("*_relearn_*.mcap"))
    for path in relearnings:
        label = None
        # the policy a relearning makes is named after its position in the sequence
        for p in sorted(d.glob("eval_*.mcap")):
            r = open_recording(p)
            if r.metadata.get("policy_file") == path.name:
                label = r.metadata.get("policy_label")
                break
        if label:  # with cycles, S_r is that of all of this world's relearnings
            same = [q for q in relearnings if _relearning_of(q) == _relearning_of(path)]
            s_r[label] = _s_r_union(same)
    if not cells:
        raise RecordingError(f"{d}: no evaluation recordings (eval_*.mcap) found")
    labels = sorted({p for p, _ in cells}, key=lambda s: int(s[1:]))
    order = _sequence_order(d, worlds)
    return {
        "policies": labels,
        "worlds": order,
        "success": [[cells.get((p, w)) for w in order] for p in labels],
        "s_r": [s_r.get(p) for p in labels],
    }


def _sequence_order(run_dir: Path, worlds: list[str]) -> list[str]:
    """``worlds`` in the order the run met them: that of its numbered phase recordings
    (``01_learn_E1``, ``02_apply_P1_E2``, ...); a world no phase names goes last."""
    met: list[str] = []
    numbered = [p for p in run_dir.glob("[0-9]*_*.mcap") if p.name.split("_", 1)[0].isdigit()]
    for path in sorted(numbered, key=lambda p: int(p.name.split("_", 1)[0])):
        try:
            name = open_recording(path).world
        except RecordingError:
            continue
        if name in worlds and name not in met:
            met.append(name)
    return met + sorted(w for w in worlds if w not in met)


def write_table(table: dict[str, Any], out_dir: Path) -> None:
    """table2.json and table2.md in ``out_dir``."""
    (out_dir / "table2.json").write_text(json.dumps(table, indent=1))
    (out_dir / "table2.md").write_text(table_markdown(table))


def table_markdown(table: dict[str, Any]) -> str:
    """Table 2 as Markdown, success rates in percent."""
    head = "| policy | # of s in S_r | " + " | ".join(table["worlds"]) + " |"
    sep = "|---|---:|" + "---:|" * len(table["worlds"])
    rows = [head, sep]
    for p, srow, nsr in zip(table["policies"], table["success"], table["s_r"], strict=True):
        cells = " | ".join("-" if v is None else f"{100 * v:.1f}" for v in srow)
        rows.append(f"| {p} | {'-' if nsr is None else nsr} | {cells} |")
    return "\n".join(rows) + "\n"
