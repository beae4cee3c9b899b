"""The commands that show recordings: ``view`` (the rerun viewer, or an .rrd file) and
``plot`` (figures as PNG)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import click

from navlearn.cli.app import UserError, emit
from navlearn.cli.options import (
    budget_option,
    default_of,
    file_option,
    json_option,
    output_option,
    shown,
)
from navlearn.validate import input_files, output_path
from navlearn.view.display import can_open_browser
from navlearn.view.plots import (
    curves_from_recordings,
    load_table,
    plot_learning_curves,
    plot_table2,
    plot_trajectories,
)
from navlearn.view.viewer import DETAIL_DECISIONS, WEB_PORT, parse_episodes, view

PORT = click.IntRange(1, 65535)  # a TCP port


def _episode_slice(value: str | None) -> Any:
    if value is not None and not value.strip():
        raise UserError(
            "--episodes: empty; give START:STOP, START:, :STOP or N (leave it out for all)"
        )
    try:
        return parse_episodes(value)
    except ValueError as exc:
        raise UserError(f"--episodes: {exc}") from None


@click.command("view")
@click.argument("recordings", nargs=-1, required=True, type=click.Path())
@click.option(
    "--episodes",
    default=None,
    metavar="START:STOP",
    help="Episodes of each recording to show, by position from 0, STOP excluded: 0:20, "
    "100:, :50 or 7.",
)
@budget_option(
    "--stride",
    default_of(view, "stride"),
    "Log every N-th decision (by its index in the file), for very long runs.",
)
@file_option(
    "--save",
    "save",
    "Write an .rrd file (open it later with `rerun FILE`) instead of a viewer.",
)
@click.option("--web", is_flag=True, help="Serve a web viewer instead of the native one.")
@shown("--web-port", PORT, WEB_PORT, "With --web: the port of the viewer's page.")
@shown("--grpc-port", PORT, 9876, "With --web: the port the data is served on.")
@click.option(
    "--no-browser",
    is_flag=True,
    help="With --web: do not ask the system to open the page (it does where there is a display).",
)
@click.option(
    "--all",
    "every",
    is_flag=True,
    help=f"Every decision in full detail; by default a view holds about {DETAIL_DECISIONS:,} "
    "decisions (the last episodes), the earlier episodes as trajectories and outcomes only.",
)
@click.option("--force", is_flag=True, help="Overwrite an existing --save file.")
@json_option
def view_cmd(
    recordings: tuple[str, ...],
    episodes: str | None,
    stride: int,
    save: str | None,
    web: bool,
    web_port: int,
    grpc_port: int,
    no_browser: bool,
    every: bool,
    force: bool,
    as_json: bool,
) -> None:
    """Show recordings in the rerun viewer (several side by side), or save them as .rrd."""
    if save and web:
        raise UserError("--save and --web exclude each other")
    if web and web_port == grpc_port:
        raise UserError("--web-port and --grpc-port must differ")
    sel = _episode_slice(episodes)
    if save:
        output_path(save, force, input_files(*recordings))
    s = view(
        list(recordings),
        episodes=sel,
        stride=stride,
        save=save,
        web=web,
        spawn=True,
        web_port=web_port,
        grpc_port=grpc_port,
        open_browser=not no_browser and can_open_browser(),
        detail=None if every else DETAIL_DECISIONS,
    )
    stream = s.pop("stream")  # keeps a web viewer's server alive while we wait
    where = save or s["url"] or "the rerun viewer"
    lines = []
    for r in s["recordings"]:
        lines.append(
            f"{r['path']}: {r['episodes']} episodes, {r['decisions']} decisions "
            f"({r['rows']} logged{', cut off' if r['truncated'] else ''})"
            + (f" as {r['prefix']}/" if r["prefix"] else "")
        )
        if r.get("damaged"):
            lines.append(
                f"  DAMAGED: {r['damaged']} decision chunk(s) failed their check; their "
                "sensor rows are lost and not shown"
            )
        if r["left_out"]:
            lines.append(f"  left out: {r['left_out']}")
    lines.append(f"  sent to {where} in {s['seconds']:.1f} s")
    emit(s, as_json, lines)
    if web:
        click.echo(f"serving the web viewer: open {s['web_url']} (Ctrl-C to stop)", err=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
    del stream


@click.group("plot")
def plot_group() -> None:
    """Figures from recordings and tables, as PNG (matplotlib)."""


_plot_out = output_option("The PNG to write.")
_plot_force = click.option("--force", is_flag=True, help="Overwrite an existing PNG.")


def _plot_output(output: str, force: bool, inputs: tuple[str, ...]) -> None:
    """A PNG that is none of the inputs, and not an existing file without --force."""
    output_path(output, force, input_files(*inputs))


@plot_group.command("trajectories")
@click.argument("recordings", nargs=-1, required=True, type=click.Path())
@_plot_out
@click.option(
    "--episodes", default=None, metavar="START:STOP", help="Episodes to draw (default all)."
)
@_plot_force
def plot_trajectories_cmd(
    recordings: tuple[str, ...], output: str, episodes: str | None, force: bool
) -> None:
    """Trajectories coloured by outcome, one panel per recording (paper Figure 6)."""
    _plot_output(output, force, recordings)
    s = plot_trajectories(list(recordings), output, episodes=_episode_slice(episodes))
    click.echo(f"wrote {output}: {s['panels']} panels, {s['episodes']} trajectories")


@plot_group.command("curve")
@click.argument("recordings", nargs=-1, required=True, type=click.Path())
@_plot_out
@_plot_force
def plot_curve_cmd(recordings: tuple[str, ...], output: str, force: bool) -> None:
    """Greedy success rate against trials, from training recordings' results."""
    _plot_output(output, force, recordings)
    s = plot_learning_curves(curves_from_recordings(list(recordings)), output)
    click.echo(f"wrote {output}: {s['lines']} curves")


@plot_group.command("table2")
@click.argument("table", type=click.Path())
@_plot_out
@_plot_force
def plot_table2_cmd(table: str, output: str, force: bool) -> None:
    """Success rates of policies P_i on worlds E_j as a heat map (paper Table 2)."""
    tables = (table, str(Path(table) / "table2.json")) if Path(table).is_dir() else (table,)
    _plot_output(output, force, tables)
    s = plot_table2(load_table(table), output)
    click.echo(f"wrote {output}: {s['rows']} policies x {s['columns']} worlds")
