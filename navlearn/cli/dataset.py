"""``navlearn dataset``: recordings of one world as a Minari dataset, for offline RL
(:mod:`navlearn.replay.minari`; docs/offline-rl.md)."""

from __future__ import annotations

import click

from navlearn.cli.app import emit
from navlearn.cli.options import json_option
from navlearn.replay.minari import export_minari


@click.command("dataset")
@click.argument("recordings", nargs=-1, required=True, type=click.Path())
@click.option(
    "--id",
    "dataset_id",
    required=True,
    help="The Minari dataset id, (NAMESPACE/)NAME-vVERSION, e.g. navlearn/E1-train-v0.",
)
@click.option(
    "--raw",
    is_flag=True,
    help="Observations: the sensed readings (the env's raw mode) instead of the states.",
)
@click.option("--description", default=None, help="The dataset's description.")
@click.option("--force", is_flag=True, help="Overwrite an existing dataset of that id.")
@json_option
def dataset_cmd(
    recordings: tuple[str, ...],
    dataset_id: str,
    raw: bool,
    description: str | None,
    force: bool,
    as_json: bool,
) -> None:
    """Recordings of one world as a Minari dataset, for offline RL (minari, d3rlpy).

    The dataset goes into MINARI_DATASETS_PATH (else ~/.minari/datasets), where
    minari.load_dataset(ID) opens it; docs/offline-rl.md."""
    r = export_minari(list(recordings), dataset_id, raw=raw, force=force, description=description)
    summary = {
        "dataset_id": r.dataset_id,
        "path": r.path,
        "observation": r.observation,
        "world": r.world,
        "episodes": r.episodes,
        "decisions": r.decisions,
        "seconds": r.seconds,
        "sources": [s.__dict__ for s in r.sources],
    }
    lines = [
        f"{s.file}: {s.episodes} episodes, {s.decisions} decisions"
        + ("  (CUT OFF: the complete episodes)" if s.truncated else "")
        for s in r.sources
    ]
    lines.append(
        f"  wrote {r.dataset_id} ({r.observation} observations, {r.world}): {r.path}; "
        f"open it with minari.load_dataset({r.dataset_id!r})"
    )
    emit(summary, as_json, lines)
