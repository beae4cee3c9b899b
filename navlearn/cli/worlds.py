"""``navlearn worlds``: the built-in worlds, or one world described."""

from __future__ import annotations

import json

import click

from navlearn.cli.app import printable_text
from navlearn.sim.world import NAMED_WORLDS, load_world


@click.command()
@click.argument("world", required=False)
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def worlds(world: str | None, as_json: bool) -> None:
    """List the built-in worlds, or describe WORLD (a built-in name or a world file)."""
    if world is None:
        rows = [load_world(n) for n in NAMED_WORLDS]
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
        click.echo(f"{'world':<10} {'obstacles':>9}  description")
        for w in rows:
            click.echo(printable_text(f"{w.name:<10} {len(w.obstacles):>9}  {w.description}"))
        return
    w = load_world(world)
    if as_json:
        click.echo(json.dumps(w.to_dict()))
        return
    click.echo(printable_text(f"world {w.name}: {w.description}"))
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
