"""The one-command demo: the user's whole loop on the built-in worlds, in a few minutes.

Learn in E1 (recorded), apply the policy P1 in E2 (recorded), relearn from that
recording (recorded), apply the new P2 in E2, then write rerun files and PNG figures.
Everything lands in one folder (``recordings/`` by default) under ``demo_*`` names, which
the demo overwrites on every run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from navlearn.adapt.relearn import relearn
from navlearn.adapt.relearn_summary import RelearningSummary
from navlearn.adapt.runfile import preset
from navlearn.learn.learner import LearnConfig
from navlearn.learn.runs import rate_text, record_application, record_training
from navlearn.learn.summaries import ApplicationSummary, TrainingSummary
from navlearn.sim.noise import NoiseSpec
from navlearn.view import plots
from navlearn.view.viewer import view  # rerun itself is imported when a view is written

# the files run_demo writes into its folder (the command refuses to overwrite them
# without --force)
DEMO_FILES = (
    "demo_1_learn_E1.mcap",
    "demo_2_apply_P1_E2.mcap",
    "demo_3_relearn_E2.mcap",
    "demo_4_apply_P2_E2.mcap",
    "demo_P1_vs_P2_in_E2.rrd",
    "demo_learning_E1.rrd",
    "demo_trajectories.png",
    "demo_learning_curves.png",
)


def run_demo(
    out_dir: str | Path = "recordings",
    *,
    seed: int = 0,
    learn_trials: int = 4500,
    apply_trials: int = 500,
    relearn_trials: int = 3000,
    say: Callable[[str], None] = print,
    should_stop: Callable[[], bool] | None = None,
    progress: Callable[[str, int], Any] | None = None,
    noise: NoiseSpec | None = None,
    preset_name: str = "paper",
) -> dict[str, Any]:
    """Run the demo; what it wrote, and the figures of each step.

    When ``should_stop`` turns true (Ctrl-C, SIGTERM) the step that is running ends
    with its complete episodes recorded and the demo goes no further: the result then
    has ``interrupted`` true and lists only the files written so far.

    ``noise``: the robot's noise in every step (None: E1's own, the default); the later
    steps take it from the recordings they start from, as the commands do.
    ``preset_name``: the relearning's settings, those of ``navlearn relearn --preset``."""
    config = replace(preset(preset_name).relearn, trials=relearn_trials)
    stop = should_stop or (lambda: False)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    files: dict[str, Path] = {
        k: out / name
        for k, name in zip(("learn", "apply", "relearn", "check"), DEMO_FILES[:4], strict=True)
    }
    done: list[str] = []  # the steps whose recordings are complete

    def ended(step: str, result: TrainingSummary | ApplicationSummary | RelearningSummary) -> bool:
        """Step ``step`` has written its recording; True when the demo stops after it."""
        done.append(step)
        return result.interrupted or stop()

    def bar(label: str, total: int) -> Any:
        """A step's progress display, when the caller gives one."""
        return progress(label, total) if progress else None

    def apply_in_e2(policy: str, step: str) -> ApplicationSummary:
        """Apply the policy of the recording ``files[policy]`` in E2, into ``files[step]``."""
        return record_application(
            "E2", files[policy], files[step], seed=seed, trials=apply_trials, force=True,
            should_stop=should_stop,
        )  # fmt: skip

    say(f"1/5 learning in E1 until a 90 % greedy success rate (at most {learn_trials} trials) ...")
    learn = record_training(
        "E1", files["learn"], seed=seed, trials=learn_trials, until=0.9, force=True,
        config=LearnConfig(noise=noise), progress=bar("train E1", learn_trials),
        should_stop=should_stop,
    )  # fmt: skip
    say(f"    P1: {rate_text(learn.greedy_success_rate)} after {learn.trials} trials "
        f"({learn.wall_time:.0f} s; noise {NoiseSpec.from_dict(learn.noise).label})")  # fmt: skip
    if ended("learn", learn):
        return _stopped(files, done, t0)
    say(f"2/5 applying P1 in E2 for {apply_trials} trials ...")
    app = apply_in_e2("learn", "apply")
    say(f"    P1 in E2: {app.success_rate:.1%} (RS_c)")
    if ended("apply", app):
        return _stopped(files, done, t0)
    say("3/5 navlearn relearn: relearning around the collisions of P1 in E2 ...")
    rel = relearn(
        files["apply"],
        files["relearn"],
        config,
        seed=seed,
        force=True,
        progress=bar("relearn E2", relearn_trials),
        should_stop=should_stop,
    )
    say(f"    RS_p {rel.rs_p:.1%}, RS_c {rel.rs_c:.1%}, RS_d {rel.rs_d:.1%}; "
        f"|S_r| {rel.s_r}, |S_u| {rel.s_u}; {rel.trials} trials")  # fmt: skip
    say(f"    P2: {_handed_on(rel)}")
    if ended("relearn", rel):
        return _stopped(files, done, t0)
    say("4/5 applying P2 in E2 ...")
    chk = apply_in_e2("relearn", "check")
    say(f"    P2 in E2: {chk.success_rate:.1%}")
    if ended("check", chk):
        return _stopped(files, done, t0)
    say("5/5 writing rerun files and figures ...")
    rrd_runs = out / DEMO_FILES[4]
    rrd_learn = out / DEMO_FILES[5]
    view([files["apply"], files["check"]], save=rrd_runs, spawn=False)
    view([files["learn"]], save=rrd_learn, spawn=False, stride=1)
    traj = out / DEMO_FILES[6]
    plots.plot_trajectories([files["apply"], files["check"]], traj)
    curve = out / DEMO_FILES[7]
    plots.plot_learning_curves(
        {"learning in E1 (P1)": learn.curve, "relearning in E2 (P2)": rel.curve}, curve
    )
    wrote = [*files.values(), rrd_runs, rrd_learn, traj, curve]
    return {
        "files": [str(p) for p in wrote],
        "p1_e1": learn.greedy_success_rate,
        "p1_e2": app.success_rate,
        "p2_e2": chk.success_rate,
        "relearn": {
            "rs_p": rel.rs_p,
            "rs_c": rel.rs_c,
            "rs_d": rel.rs_d,
            "s_r": rel.s_r,
            "s_u": rel.s_u,
            "trials": rel.trials,
        },  # fmt: skip
        "wall_time": time.perf_counter() - t0,
        "interrupted": False,
    }


def _handed_on(rel: RelearningSummary) -> str:
    """Which policy the relearning hands on, in words (it keeps the best it evaluated)."""
    rate = rate_text(rel.policy_success_rate)
    if rel.reached_rs_d:
        return f"{rate}, RS_d reached after {rel.policy_trials} trials"
    if rel.policy == "q_initial.npy":
        return f"P1 itself ({rate}): no evaluation beat it, RS_d not reached"
    return f"{rate}, the best evaluation (after {rel.policy_trials} trials); RS_d not reached"


def _stopped(files: dict[str, Path], done: list[str], t0: float) -> dict[str, Any]:
    """The result of a demo stopped after the steps ``done``."""
    return {
        "files": [str(files[k]) for k in done],
        "wall_time": time.perf_counter() - t0,
        "interrupted": True,
    }
