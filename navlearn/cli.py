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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
