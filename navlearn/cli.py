"""The command line: parse, build a config, call one library function, print.

Heavy imports (pymunk, mcap, rerun, matplotlib) happen inside the commands that need them.
Every expected failure (bad file, unknown world, bad flag) is one line on stderr and a
non-zero exit code, never a traceback.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from functools import wraps
from typing import Any

import click


class UserError(click.ClickException):
    """An expected failure: printed as one line, exit code 1."""

    def show(self, file: Any = None) -> None:
        click.echo(f"navlearn: error: {self.format_message()}", err=True)


def friendly(fn: Callable) -> Callable:
    """Turn the library's expected errors into one-line messages."""

    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from navlearn.errors import EXPECTED

        try:
            return fn(*args, **kwargs)
        except EXPECTED as exc:
            raise UserError(str(exc)) from None

    return wrapper


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="navlearn")
def main() -> None:
    """navlearn: learn, record, replay and adapt robot navigation policies (Minato & Asada)."""


@main.command()
@click.argument("world", required=False)
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@friendly
def worlds(world: str | None, as_json: bool) -> None:
    """List the built-in worlds, or describe WORLD (a built-in name or a world file)."""
    from navlearn.world import BUILTIN_WORLDS, load_world

    if world is None:
        rows = [load_world(n) for n in BUILTIN_WORLDS]
        if as_json:
            click.echo(
                json.dumps(
                    [
                        {
                            "name": w.name,
                            "obstacles": len(w.obstacles),
                            "description": w.description,
                        }
                        for w in rows
                    ]
                )
            )
            return
        click.echo(f"{'world':<6} {'obstacles':>9}  description")
        for w in rows:
            click.echo(f"{w.name:<6} {len(w.obstacles):>9}  {w.description}")
        return
    w = load_world(world)
    if as_json:
        click.echo(json.dumps(w.to_dict()))
        return
    click.echo(f"world {w.name}: {w.description}")
    click.echo(f"  field      {w.width} x {w.height} m, time limit {w.time_limit} s")
    click.echo(f"  target     ({w.target.x}, {w.target.y}) r={w.target.radius} m")
    click.echo(f"  obstacles  {len(w.obstacles)}")
    for i, o in enumerate(w.obstacles):
        click.echo(f"    [{i}]      ({o.x}, {o.y}) r={o.radius} m")
    s = w.start
    click.echo(
        f"  start      x {s.x[0]}..{s.x[1]} m, y {s.y[0]}..{s.y[1]} m, "
        f"heading {s.heading[0]}..{s.heading[1]} deg"
    )


class ProgressBar:
    """Trials done, the current success rate and time left, on stderr (terminals only)."""

    def __init__(self, total: int, label: str, quiet: bool) -> None:
        self.enabled = not quiet and sys.stderr.isatty()
        self.total = total
        self.rate: float | None = None
        self.done = 0
        self._bar = None
        if self.enabled:
            self._bar = click.progressbar(
                length=total,
                label=label,
                file=sys.stderr,
                show_eta=True,
                show_pos=True,
                item_show_func=lambda _: "" if self.rate is None else f"success {self.rate:.1%}",
            )
            self._bar.__enter__()

    def __call__(self, done: int, rate: float | None) -> None:
        if rate is not None:
            self.rate = rate
        if self._bar is not None:
            self._bar.update(done - self.done, done)
        self.done = done

    def close(self) -> None:
        if self._bar is not None:
            self._bar.__exit__(None, None, None)
            self._bar = None


def _emit(summary: dict[str, Any], as_json: bool, lines: list[str]) -> None:
    if as_json:
        click.echo(json.dumps(summary, default=_jsonable))
    else:
        for line in lines:
            click.echo(line)


def _jsonable(x: Any) -> Any:
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def _rate(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.1%}"


def _stopped_note(summary: dict[str, Any], flag: Any) -> None:
    if summary.get("interrupted"):
        click.echo(
            f"navlearn: stopped early; {summary['output']} holds the {summary['episodes']} "
            "complete episodes and the Q-table reached so far",
            err=True,
        )


_common_out = [
    click.option(
        "-o",
        "--output",
        "output",
        required=True,
        type=click.Path(dir_okay=False),
        help="The recording to write (.mcap).",
    ),
    click.option("--force", is_flag=True, help="Overwrite an existing recording."),
    click.option("--seed", type=int, default=0, show_default=True, help="Run seed."),
    click.option("--json", "as_json", is_flag=True, help="Print one JSON object."),
    click.option("--quiet", "-q", is_flag=True, help="No progress bar."),
]


def common_out(fn: Callable) -> Callable:
    for opt in reversed(_common_out):
        fn = opt(fn)
    return fn


@main.command("train")
@click.option(
    "--world", "-w", default="E1", show_default=True, help="Built-in world or world file."
)
@click.option(
    "--trials", type=click.IntRange(min=1), default=20_000, show_default=True, help="Trial budget."
)
@click.option(
    "--until",
    type=click.FloatRange(0, 1),
    default=None,
    help="Stop at the first evaluation with this greedy success rate.",
)
@click.option(
    "--init",
    "init",
    type=click.Path(),
    default=None,
    help="Start from this policy (recording or .npy Q-table) instead of Q = 0.",
)
@click.option(
    "--eval-every",
    type=click.IntRange(min=1),
    default=500,
    show_default=True,
    help="Trials between greedy evaluations.",
)
@click.option(
    "--eval-trials",
    type=click.IntRange(min=1),
    default=500,
    show_default=True,
    help="Trials per evaluation.",
)
@common_out
@friendly
def train_cmd(
    world: str,
    trials: int,
    until: float | None,
    init: str | None,
    eval_every: int,
    eval_trials: int,
    output: str,
    force: bool,
    seed: int,
    as_json: bool,
    quiet: bool,
) -> None:
    """Learn in a world by Q-learning, recording every episode to MCAP."""
    from navlearn.learner import LearnConfig
    from navlearn.runs import graceful_stop, record_training

    config = LearnConfig(eval_every=eval_every, eval_trials=eval_trials)
    bar = ProgressBar(trials, f"train {world}", quiet)
    try:
        with graceful_stop() as flag:
            s = record_training(
                world,
                output,
                seed=seed,
                trials=trials,
                until=until,
                config=config,
                init=init,
                force=force,
                progress=bar,
                should_stop=flag,
            )
    finally:
        bar.close()
    _stopped_note(s, flag)
    _emit(
        s,
        as_json,
        [
            f"trained in {s['world']}: {s['trials']} trials, {s['decisions']} decisions, "
            f"{s['wall_time']:.1f} s",
            f"  greedy success rate   {_rate(s['greedy_success_rate'])} "
            f"({config.eval_trials} evaluation trials)",
            f"  training episodes     {_rate(s['success_rate'])} reached",
            f"  wrote                 {s['output']}",
        ],
    )
    if s["interrupted"]:
        sys.exit(130)


@main.command("run")
@click.option("--world", "-w", required=True, help="Built-in world or world file.")
@click.option(
    "--policy",
    "-p",
    required=True,
    type=click.Path(),
    help="A recording (its q_final.npy) or a .npy Q-table.",
)
@click.option("--trials", type=click.IntRange(min=1), default=500, show_default=True)
@common_out
@friendly
def run_cmd(
    world: str,
    policy: str,
    trials: int,
    output: str,
    force: bool,
    seed: int,
    as_json: bool,
    quiet: bool,
) -> None:
    """Apply a fixed policy (greedy, no learning), recording every episode."""
    from navlearn.runs import graceful_stop, record_application

    bar = ProgressBar(trials, f"run {world}", quiet)
    try:
        with graceful_stop() as flag:
            s = record_application(
                world,
                policy,
                output,
                seed=seed,
                trials=trials,
                force=force,
                progress=bar,
                should_stop=flag,
            )
    finally:
        bar.close()
    _stopped_note(s, flag)
    _emit(
        s,
        as_json,
        [
            f"applied {s['policy']} in {s['world']}: {s['trials']} trials, "
            f"success rate {_rate(s['success_rate'])}",
            "  outcomes  " + ", ".join(f"{k} {v}" for k, v in s["outcomes"].items()),
            f"  wrote     {s['output']}",
        ],
    )
    if s["interrupted"]:
        sys.exit(130)


@main.command("inspect")
@click.argument("recording", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@friendly
def inspect_cmd(recording: str, as_json: bool) -> None:
    """Channels, episodes, outcomes, success rate, phase, world and lineage of a recording."""
    from navlearn.replay import open_recording

    rec = open_recording(recording)
    scan = rec.scan()
    n = scan["episodes"]
    outcomes = {
        k: scan["outcomes"].get(k, 0) for k in ("REACHED", "COLLIDED", "TIMEOUT", "OUT_OF_FIELD")
    }
    summary = {
        "file": str(rec.path),
        "phase": rec.phase,
        "world": rec.world,
        "seed": rec.metadata.get("seed"),
        "episodes": n,
        "decisions": scan["decisions"],
        "success_rate": outcomes["REACHED"] / n if n else 0.0,
        "outcomes": outcomes,
        "channels": scan["channels"],
        "attachments": rec.attachment_names,
        "truncated": rec.truncated,
        "parent": rec.metadata.get("parent"),
        "lineage": rec.metadata.get("lineage", []),
        "quantizer": rec.spec().label,
        "states": rec.spec().n_states,
        "result": rec.result,
    }
    for k in ("rs_p", "rs_c", "rs_d", "beta"):
        if k in rec.metadata:
            summary[k] = rec.metadata[k]
    lines = [
        f"{rec.path}: {rec.phase} in {rec.world}"
        + ("  (CUT OFF: salvaged the complete episodes)" if rec.truncated else ""),
        f"  episodes     {n} ({scan['decisions']} decisions), success rate "
        f"{summary['success_rate']:.1%}",
        "  outcomes     " + ", ".join(f"{k} {v}" for k, v in outcomes.items()),
        f"  state space  {summary['quantizer']} ({summary['states']} states)",
        "  channels",
        *[f"    {t:<16} {c:>9}" for t, c in scan["channels"].items()],
        "  attachments  " + (", ".join(rec.attachment_names) or "none"),
    ]
    if summary["lineage"]:
        lines.append(
            "  lineage      "
            + " -> ".join(
                f"{x.get('file')} ({x.get('phase')} {x.get('world')})" for x in summary["lineage"]
            )
        )
    for k in ("rs_p", "rs_c", "rs_d"):
        if k in summary and summary[k] is not None:
            lines.append(f"  {k.upper():<12} {float(summary[k]):.1%}")
    _emit(summary, as_json, lines)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
