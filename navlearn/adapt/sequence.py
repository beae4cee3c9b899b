"""The whole algorithm over a sequence of worlds, and Table 2 (paper sections 4 and 5).

``adapt``: learn in the first world; in each next world apply P under the change
monitor, and on a detected change relearn (:mod:`navlearn.adapt.relearn`). Every phase is
its own recording in the run folder; at the end every P_i is applied to every world on
the evaluation starts (recorded too) and Table 2 is written. ``table`` rebuilds Table 2
from the recordings alone. A phase whose recording is already complete is not run again,
so an interrupted sequence resumes where it stopped.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

from navlearn.adapt.config import AdaptConfig
from navlearn.adapt.extensions.cycles import again_suffix, cycles_of
from navlearn.adapt.monitor import ChangeMonitor
from navlearn.adapt.relearn import NothingToRelearn, relearn, relearn_config
from navlearn.adapt.relearn_summary import RelearningSummary
from navlearn.adapt.runfile import AdaptRun, RunFile, claim_folder, noise_name, preset
from navlearn.errors import FieldError, RecordingError
from navlearn.learn.learner import LearnConfig, Progress, evaluate
from navlearn.learn.runs import load_policy, record_application, record_training
from navlearn.learn.summaries import ApplicationSummary, PhaseSummary, TrainingSummary
from navlearn.memory import WorldMemory, remember
from navlearn.record.recorder import recording_run
from navlearn.replay.reader import open_recording
from navlearn.sim.world import load_world
from navlearn.validate import printable

RESTART_SEED = 1_000_003  # a restarted learning's seed: the run's plus this times the restart
S = TypeVar("S", bound=PhaseSummary)  # the summary of the phase a run folder's file holds


def _complete(path: Path, kind: type[S]) -> S | None:
    """The summary (a ``kind``) of a finished recording at ``path``, or None if it must
    be (re)made."""
    if not path.exists():
        return None
    try:
        rec = open_recording(path)
    except FieldError:  # forged or damaged values: said, not made again over
        raise
    except RecordingError:  # not written whole (a crash before its header): made again
        return None
    if rec.truncated or not rec.result or rec.result.get("interrupted"):
        return None
    return kind.from_result(rec.result, str(path))


Log = Callable[[str], None]
ProgressFactory = Callable[[str, int], Progress]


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
    run_file: RunFile | None = None,
) -> dict[str, Any]:
    """Run the adaptation algorithm over ``worlds``; Table 2 as a dict (also written).

    ``config``: the method's settings (default: the ``paper`` preset's). ``writer``: where
    every phase's recording is encoded and written (``Recorder``); the recordings are the
    same either way. ``progress(label, trials)``, when given, makes the progress callback
    of each learning, application and relearning phase. ``run_file``: the run as the
    command line resolved it (default: one made of these arguments), kept in the folder
    (``run.toml``) and in every recording; a folder made with other settings is refused.
    """
    if len(worlds) < 1:
        raise ValueError("adapt needs at least one world")
    _distinct_names(worlds)
    config = config or preset("paper")
    lcfg = learn_config or LearnConfig()
    if run_file is None:
        run = AdaptRun(worlds=tuple(worlds), seed=seed, noise=noise_name(lcfg.noise))
        run_file = RunFile("adapt", run, config)
    if lcfg.noise is None:  # one noise for the whole sequence: the first world's
        lcfg = replace(lcfg, noise=load_world(worlds[0]).noise)
    out = Path(out_dir)
    claim_folder(out, run_file)
    seq = Sequence(worlds, out, seed, config, lcfg, log, should_stop, writer, progress)
    with recording_run("adapt", run_file.toml()):
        return seq.run()


@dataclass
class Sequence:
    """One ``adapt`` run: its worlds, its folder, its settings, and what it has made."""

    worlds: list[str]
    out: Path
    seed: int
    cfg: AdaptConfig
    lcfg: LearnConfig
    log: Log | None
    should_stop: Callable[[], bool] | None
    writer: str
    progress: ProgressFactory | None
    steps: list[dict[str, Any]] = field(default_factory=list)
    policies: list[dict[str, Any]] = field(default_factory=list)
    made: dict[str, list[Path]] = field(default_factory=dict)
    """the recordings the robot made in each world so far (its memory, with [memory])"""
    memories: dict[str, WorldMemory] = field(default_factory=dict)
    """each earlier world's memory, once made (:mod:`navlearn.memory`)"""
    n: int = 2
    """the number of the next phase's recording"""

    def run(self) -> dict[str, Any]:
        """the method (docs/method.md): learn in the first world, then apply and relearn in each next; Table 2."""
        current = self.learn_first()
        for i, w in enumerate(self.worlds[1:], start=2):
            if self.stopped():
                break
            current = self.world(i, w, current)
        self.evaluate_all()
        if self.stopped():  # a signal: every finished phase is kept, the run resumes
            return {"stopped": True}
        table = table_from_recordings(self.out)
        table["steps"] = self.steps
        table["seed"] = self.seed
        write_table(table, self.out)
        return table

    def say(self, msg: str) -> None:
        if self.log:
            self.log(msg)

    def stopped(self) -> bool:
        return bool(self.should_stop and self.should_stop())

    def bar(self, label: str, trials: int) -> Progress | None:
        return self.progress(label, trials) if self.progress else None

    def learn_first(self) -> Path:
        """Steps 1-2: learn in the first world until RS or the budget; with
        ``[restart]``, on from the best P1 so far, exploring anew, while P1 falls short of
        RS (a fresh Q-table learns the same plateau again: docs/learning.md)."""
        cfg, w = self.cfg.learn, self.worlds[0]
        restarts = 0 if cfg.restart is None else cfg.restart.max
        best: tuple[Path, TrainingSummary] | None = None
        for attempt in range(restarts + 1):
            suffix = f"_restart{attempt}" if attempt else ""
            path = self.out / f"01_learn_{world_slug(w)}{suffix}.mcap"
            res = self.learn_once(path, self.seed + RESTART_SEED * attempt,
                                  None if best is None else best[0])  # fmt: skip
            self.made.setdefault(w, []).append(path)
            if self.stopped():  # a signal: this learning is kept (cut off) and resumed
                best = best or (path, res)
                break
            rate = res.greedy_success_rate or 0.0
            if best is None or rate > (best[1].greedy_success_rate or 0.0):
                best = (path, res)
            if rate >= cfg.rs:
                break
            if attempt < restarts:
                self.say(f"P1 at {rate:.1%} after {res.trials} trials, short of RS "
                         f"{cfg.rs:.0%}: learning on from the best P1, exploring anew")  # fmt: skip
        assert best is not None
        first, res = best
        got = "-" if res.greedy_success_rate is None else f"{res.greedy_success_rate:.1%}"
        self.say(f"P1 from {w}: greedy {got} after {res.trials} trials")
        self.policies.append(
            {"label": "P1", "file": first.name, "world": w, "s_r": None, "trials": res.trials,
             "rate": res.greedy_success_rate}
        )  # fmt: skip
        return first

    def learn_once(self, path: Path, seed: int, init: Path | None = None) -> TrainingSummary:
        """One learning in the first world, recorded to ``path`` (kept if complete), from
        a fresh Q-table or from the policy ``init``."""
        cfg, w = self.cfg.learn, self.worlds[0]
        res = _complete(path, TrainingSummary)
        if res is None:
            self.say(f"learning in {w} until {cfg.rs:.0%} ...")
            res = record_training(
                w, path, seed=seed, trials=cfg.trials, until=cfg.rs,
                min_trials=(
                    self.lcfg.epsilon_decay_trials if cfg.min_trials is None else cfg.min_trials
                ),
                config=self.lcfg, force=True, writer=self.writer, should_stop=self.should_stop,
                progress=self.bar(f"learn {w}", cfg.trials), init=init,
            )  # fmt: skip
        return res

    def world(self, i: int, w: str, current: Path) -> Path:
        """Steps 3-6 in world ``i``: apply P, relearn on a change, again while P falls
        short (``[cycles]``); the policy the world hands on."""
        step: dict[str, Any] = {"world": w, "relearn": None, "s_r": 0}
        relearned: list[tuple[Path, RelearningSummary]] = []  # (its file, its summary)
        judges: list[tuple[str, float]] | None = None  # made at the first relearning
        before = current  # the policy the world starts with, whose rates are the floors
        for cycle in range(cycles_of(self.cfg.cycles)):
            label = f"P{i - 1}" if cycle == 0 else f"P{i}"
            app, app_res = self.apply(i, w, cycle, label, current, relearned)
            self.made.setdefault(w, []).append(app)
            if cycle == 0:
                step.update(apply=app.name, rs_c=app_res.success_rate,
                            change_detected=app_res.change_detected,
                            detected_at=app_res.detected_at)  # fmt: skip
            if self.stopped():
                break
            if not app_res.change_detected:
                if cycle == 0:
                    self.say(f"no change detected in {w}: P{i - 1} carries over as P{i}")
                else:
                    self.say(f"P{i} holds in {w}: no drop against RS_p after {cycle} relearning(s)")
                break
            rel = self.out / f"{self.n:02d}_relearn_{world_slug(w)}{again_suffix(cycle)}.mcap"
            self.n += 1
            rres = _complete(rel, RelearningSummary)
            if rres is None:
                self.say(
                    f"change detected in {w} after {app_res.detected_at} trials; relearning ..."
                )
                if judges is None:
                    # from the world's first policy, also when a resumed run finds its
                    # first relearnings already done
                    judges = self.judges(load_policy(before), self.worlds[: i - 1])
                rres = self.relearn(i, w, cycle, label, app, rel, judges)
            if rres is None:
                break
            self.made[w].append(rel)
            current = rel
            relearned.append((rel, rres))
            self.say(
                f"P{i}: RS_p {rres.rs_p:.1%} RS_c {rres.rs_c:.1%} RS_d {rres.rs_d:.1%}"
                f" -> {rres.policy_success_rate:.1%} in {rres.trials} trials, |S_r| {rres.s_r}"
            )
            if rres.interrupted:
                break
        self.record_step(i, w, step, current, relearned)
        return current

    def apply(
        self, i: int, w: str, cycle: int, label: str, current: Path,
        relearned: list[tuple[Path, RelearningSummary]],
    ) -> tuple[Path, ApplicationSummary]:  # fmt: skip
        """Step 3: apply P under the change monitor (recorded)."""
        mon_cfg = self.cfg.monitor
        app = self.out / f"{self.n:02d}_apply_{label}_{world_slug(w)}{again_suffix(cycle)}.mcap"
        self.n += 1
        app_res = _complete(app, ApplicationSummary)
        if app_res is not None:
            return app, app_res
        pol = load_policy(current)
        if mon_cfg.reference == "rs":
            ref = self.cfg.learn.rs
        elif cycle == 0:
            ref = self.cfg.learn.rs if pol.success_rate is None else pol.success_rate
        else:
            ref = relearned[0][1].rs_p  # the same world: the same previous rate
        self.say(f"applying {label} in {w} under the change monitor ...")
        return app, record_application(
            w, pol, app, seed=self.seed + i + 1000 * cycle, trials=mon_cfg.apply_trials,
            config=self.lcfg, force=True, writer=self.writer,
            monitor=ChangeMonitor(ref, drop=mon_cfg.drop), min_trials=mon_cfg.min_apply,
            should_stop=self.should_stop,
            progress=self.bar(f"apply {label} in {w}", mon_cfg.apply_trials),
            # what the relearning from this file aims at (its metadata's rs_p)
            rs_p=None if cycle == 0 and mon_cfg.reference == "previous" else ref,
        )  # fmt: skip

    def relearn(
        self, i: int, w: str, cycle: int, label: str, app: Path, rel: Path,
        judges: list[tuple[Any, float]],
    ) -> RelearningSummary | None:  # fmt: skip
        """Steps 4-6: relearn around the failures (None: nothing to relearn)."""
        mem = self.cfg.memory
        remembered = [self.memories[self._named(j)].summary() for j, _ in judges] if mem else []
        try:
            return relearn(
                app, rel, self.cfg.relearn, judges=judges, memory=remembered,
                judge_seed=None if mem is None else mem.seed,
                seed=self.seed + 100 + i + 1000 * cycle, force=True, writer=self.writer,
                should_stop=self.should_stop,
                learn=relearn_config(self.lcfg, self.cfg.evaluation.trials),
                progress=self.bar(f"relearn {w}", self.cfg.relearn.trials),
            )  # fmt: skip
        except NothingToRelearn:
            what = "/".join(self.cfg.relearn.s_r_from).lower()
            self.say(f"no {what} episode of {label} in {w}: nothing to relearn, "
                     f"{label} carries over as P{i}")  # fmt: skip
            return None

    def judges(self, pol: Any, earlier: list[str]) -> list[tuple[Any, float]]:
        """The earlier worlds a relearning is judged in, with the floor in each: P's rate
        there less ``[judges] drop`` (none without ``[judges]``). With ``[memory]`` each
        is the map of the recordings made there, once per world."""
        if self.cfg.judges is None:
            return []
        config = relearn_config(self.lcfg, self.cfg.evaluation.trials)
        if self.cfg.memory is not None:
            config = replace(config, eval_seed=self.cfg.memory.seed)
        out: list[tuple[Any, float]] = []
        for name in list(dict.fromkeys(earlier)) if self.cfg.memory else earlier:
            world = self.remembered(name) if self.cfg.memory else load_world(name)
            rate = evaluate(pol.actions, world, pol.spec, config).success_rate
            out.append((world if self.cfg.memory else name, max(0.0, rate - self.cfg.judges.drop)))
        return out

    def remembered(self, name: str) -> Any:
        """The map of world ``name`` from the recordings made there (made once)."""
        if name not in self.memories:
            self.say(f"remembering {name} from {len(self.made[name])} recording(s) ...")
            self.memories[name] = remember(name, self.made[name], f"{name} (memory)")
        return self.memories[name].map

    def _named(self, world: Any) -> str:
        """The world a judge's map remembers."""
        return next(n for n, m in self.memories.items() if m.map is world)

    def record_step(
        self, i: int, w: str, step: dict[str, Any], current: Path,
        relearned: list[tuple[Path, RelearningSummary]],
    ) -> None:  # fmt: skip
        """What world ``i`` did, and the policy P_i it hands on."""
        if relearned:
            first_r = relearned[0][1]
            step.update(
                relearn=current.name, s_r=_s_r_union([f for f, _ in relearned]),
                s_r_initial=first_r.s_r_initial, rs_p=first_r.rs_p, rs_d=first_r.rs_d,
                trials=sum(r.trials for _, r in relearned),
                final=relearned[-1][1].policy_success_rate, reached_rs_d=first_r.reached_rs_d,
                cycles=len(relearned),
            )  # fmt: skip
        self.steps.append(step)
        self.policies.append(
            {"label": f"P{i}", "file": current.name, "world": w, "s_r": step.get("s_r"),
             "trials": step.get("trials"), "rate": step.get("final")}
        )  # fmt: skip

    def evaluate_all(self) -> None:
        """Table 2: every P_i on every E_j, on the evaluation starts, recorded."""
        for p in self.policies:
            for w in self.worlds:
                if self.stopped():
                    break
                ev = self.out / f"eval_{p['label']}_{world_slug(w)}.mcap"
                if _complete(ev, ApplicationSummary) is None:
                    record_evaluation(
                        w, self.out / p["file"], ev, p["label"], self.cfg.evaluation.trials,
                        self.lcfg, writer=self.writer,
                    )  # fmt: skip


def relearning_world(path: Path) -> str:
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


def _distinct_names(worlds: list[str]) -> None:
    """Two different worlds whose recordings would have one name (``E2`` and
    ``maps/E2.toml``) would share their column of Table 2: refused. The same world met
    again (``E1,E1``) is one column, as it is one world."""
    seen: dict[str, str] = {}
    for w in worlds:
        slug = world_slug(w)
        if slug in seen and load_world(seen[slug]).to_dict() != load_world(w).to_dict():
            raise RecordingError(
                f"--worlds: {seen[slug]} and {w} are different worlds whose recordings would "
                f"both be named {slug!r}; copy one world file under another name"
            )
        seen.setdefault(slug, w)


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
    """Table 2 from a run folder's recordings alone: success of each P_i on each E_j. An
    evaluation that cannot be read, is cut off or holds no episode leaves its cell empty
    and says why in ``notes`` (absent when there is nothing to say)."""
    d = Path(run_dir)
    if not d.is_dir():
        raise RecordingError(f"{d}: not a run folder")
    cells: dict[tuple[str, str], float] = {}
    s_r: dict[str, int | None] = {}
    worlds: list[str] = []
    notes: list[str] = []
    files: dict[str, str] = {}  # a policy file -> its label
    for path in sorted(d.glob("eval_*.mcap")):
        try:
            rec = open_recording(path)
        except FieldError:  # a value navlearn never writes: refused, not a cell left empty
            raise
        except RecordingError as exc:
            notes.append(f"{path.name}: not read: {exc}")
            continue
        label = rec.metadata.get("policy_label")
        if rec.metadata.get("purpose") != "evaluation" or not label or label[0] != "P":
            notes.append(f"{path.name}: not an evaluation of a policy of the run")
            continue
        # a policy carried over is evaluated under each label: its file is the first's
        file = str(rec.metadata.get("policy_file"))
        if file not in files or int(label[1:]) < int(files[file][1:]):
            files[file] = label
        eps = list(rec.episodes())
        if rec.truncated or not eps:
            what = "cut off" if rec.truncated else "holds no episode"
            notes.append(f"{path.name}: {what}: its cell ({label} on {rec.world}) is left empty")
            continue
        cells[(label, rec.world)] = sum(e.reached for e in eps) / len(eps)
        if rec.world not in worlds:
            worlds.append(rec.world)
    relearnings = sorted(d.glob("*_relearn_*.mcap"))
    for path in relearnings:
        label = files.get(path.name)  # a relearning's policy is named by its place
        if label:  # with cycles, S_r is that of all of this world's relearnings
            same = [q for q in relearnings if relearning_world(q) == relearning_world(path)]
            s_r[label] = _s_r_union(same)
    if not cells:
        why = f" ({notes[0]})" if notes else ""
        raise RecordingError(f"{d}: no evaluation recordings (eval_*.mcap) found{why}")
    labels = sorted({p for p, _ in cells} | set(files.values()), key=lambda s: int(s[1:]))
    order = _sequence_order(d, worlds)
    said = {n.split(":", 1)[0] for n in notes}
    for p in labels:
        for w in order:
            name = f"eval_{p}_{world_slug(w)}.mcap"
            if (p, w) not in cells and name not in said:
                notes.append(f"{name}: missing: its cell ({p} on {w}) is left empty")
    table: dict[str, Any] = {
        "policies": labels,
        "worlds": order,
        "success": [[cells.get((p, w)) for w in order] for p in labels],
        "s_r": [s_r.get(p) for p in labels],
    }
    if notes:
        table["notes"] = notes
    return table


def _sequence_order(run_dir: Path, worlds: list[str]) -> list[str]:
    """The worlds of a run in the order it met them: those of its numbered phase
    recordings (``01_learn_E1``, ``02_apply_P1_E2``, ...), then those of ``worlds`` (the
    evaluations') that no phase names."""
    met: list[str] = []
    numbered = [p for p in run_dir.glob("[0-9]*_*.mcap") if p.name.split("_", 1)[0].isdigit()]
    for path in sorted(numbered, key=lambda p: int(p.name.split("_", 1)[0])):
        try:
            rec = open_recording(path)
        except FieldError:
            raise
        except RecordingError:
            continue
        name = rec.world
        if rec.phase == "rehearsal":  # in an earlier world, or in a map of one
            continue
        if name not in met:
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
    notes = [f"- {printable(n)}" for n in table.get("notes", [])]
    return "\n".join(rows + ([""] + notes if notes else [])) + "\n"
