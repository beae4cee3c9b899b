"""``navlearn evaluate``: a policy's success rate in each world its recordings were made
in, estimated from the recordings alone (:mod:`navlearn.memory`)."""

from __future__ import annotations

from pathlib import Path

import click

from navlearn.cli.app import SEED, UserError, emit
from navlearn.cli.options import budget_option, json_option
from navlearn.learn.runs import load_policy
from navlearn.memory import WorldMemory, group_by_world, remember
from navlearn.memory.mapping import world_toml
from navlearn.validate import file_part


@click.command("evaluate")
@click.option("--policy", "policy", type=click.Path(dir_okay=False), required=True,
              help="The policy: a recording (its Q handed on) or a .npy Q-table.")  # fmt: skip
@click.option("--recordings", "recordings", type=click.Path(), multiple=True, required=True,
              help="Recordings made in the worlds (files, or folders of them); repeatable.")  # fmt: skip
@click.option("--world", "only", default=None, help="Only this world of the recordings.")
@budget_option("--trials", 1000, "Episodes of each estimate (map episodes and model rollouts).")
@click.option("--seed", type=SEED, default=0, show_default=True, help="Seed of the model rollouts.")
@click.option("--save", "save", type=click.Path(file_okay=False), default=None,
              help="Write each world's map (WORLD.toml, a world file) and model "
                   "(WORLD.model.npz) into this folder.")  # fmt: skip
@json_option
def evaluate_cmd(
    policy: str, recordings: tuple[str, ...], only: str | None, trials: int, seed: int,
    save: str | None, as_json: bool,
) -> None:  # fmt: skip
    """A policy's success rate in each recorded world, estimated from its recordings.

    Each world's recordings (learning, applications and relearnings; never the
    evaluations of Table 2 or rehearsals) are read into a map of the world (from the
    sonar, the camera and the poses) and a count model over the discrete states. The
    estimates: the policy's episodes in the map, on starts of its own; rollouts in the
    count model, a state-action never recorded counting as a failure; and weighted
    importance sampling of the recorded episodes.
    """
    for r in recordings:
        if not Path(r).exists():
            raise UserError(f"--recordings: {r}: no such file or folder")
    pol = load_policy(policy)
    groups = group_by_world(recordings)
    if only is not None:
        if only not in groups:
            raise UserError(f"--world: no recording of {only} (the recordings hold "
                            f"{', '.join(groups) or 'none'})")  # fmt: skip
        groups = {only: groups[only]}
    if not groups:
        raise UserError("--recordings: no recording made in a world (learning, application "
                        "or relearning)")  # fmt: skip
    for world in groups if save is not None else []:  # refused before any work
        for f in _saved(Path(save), world):  # type: ignore[arg-type]
            if f.exists() or f.is_symlink():
                raise UserError(f"--save: {f} exists; navlearn writes over no file "
                                "(choose another folder)")  # fmt: skip
    rows, lines = [], [f"{policy}: estimated from recordings alone ({trials} episodes each)"]
    for world, files in groups.items():
        if not as_json:
            click.echo(f"remembering {world} from {len(files)} recording(s) ...", err=True)
        mem = remember(world, files)
        est = mem.evaluate(pol.actions, trials, seed=seed, spec=pol.spec)
        row = {**est.as_dict(), "memory": mem.summary()}
        rows.append(row)
        if save is not None:
            _save(Path(save), world, mem)
        imp = "-" if est.importance.success_rate is None else f"{est.importance.success_rate:.1%}"
        lines += [
            f"  {world}: map {est.map:.1%}  model {est.model.success_rate:.1%} "
            f"({est.model.unseen:.0%} of rollouts met an unseen state-action)  "
            f"importance {imp} ({est.importance.matching} of {est.importance.episodes} "
            "episodes act as the policy)",
            f"    map: target {row['memory']['target'][:2]}, {len(mem.map.obstacles)} obstacle(s),"
            f" {mem.world_map.agreement:.1%} of the sonar readings agree, from "
            f"{len(files)} recording(s)",
        ]
    emit({"policy": policy, "trials": trials, "worlds": rows}, as_json, lines)


def _saved(out: Path, world: str) -> list[Path]:
    """Where --save writes a world's map (a world file) and its model."""
    stem = file_part(world)
    return [out / f"{stem}.toml", out / f"{stem}.model.npz"]


def _save(out: Path, world: str, mem: WorldMemory) -> None:
    """The map as a world file and the model as .npz (checked absent beforehand)."""
    toml_path, model_path = _saved(out, world)
    out.mkdir(parents=True, exist_ok=True)
    toml_path.write_text(world_toml(mem.map))
    mem.model.save(model_path)
