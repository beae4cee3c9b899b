"""The commands that read recordings: ``inspect`` (what one holds), ``rebuild`` (its
Q-table again), ``states`` (S_r and S_u), ``repack`` (rewritten with or without indexes)
and ``export`` (as Parquet)."""

from __future__ import annotations

import click

from navlearn.adapt.monitor import K
from navlearn.adapt.states import state_sets
from navlearn.cli.app import Finite, UserError, emit
from navlearn.cli.options import (
    budget_option,
    default_of,
    file_option,
    json_option,
    output_option,
    rate_option,
    shown,
)
from navlearn.learn.runs import rate_text
from navlearn.record.repack import repack
from navlearn.replay.export import export_parquet
from navlearn.replay.inspect import recording_summary
from navlearn.replay.rebuild import rebuild_offline
from navlearn.replay.rebuild_file import (
    WHICH,
    differs,
    faithful_to_file,
    npy_output,
    offline_to_file,
)
from navlearn.sim.noise import NoiseSpec


@click.command("inspect")
@click.argument("recording", type=click.Path())
@json_option
def inspect_cmd(recording: str, as_json: bool) -> None:
    """Channels, episodes, outcomes, success rate, phase, world, noise and lineage of a
    recording."""
    summary = recording_summary(recording)
    noise, outcomes, truncated = summary["noise"], summary["outcomes"], summary["truncated"]
    lines = [
        f"{summary['file']}: {summary['phase']} in {summary['world']}"
        + ("  (CUT OFF: salvaged the complete episodes)" if truncated else ""),
        f"  episodes     {summary['episodes']} ({summary['decisions']} decisions), success rate "
        f"{summary['success_rate']:.1%}",
        "  outcomes     " + ", ".join(f"{k} {v}" for k, v in outcomes.items()),
        f"  state space  {summary['quantizer']} ({summary['states']} states)",
        f"  noise        {'unknown' if noise is None else NoiseSpec.from_dict(noise).label}",
        "  channels",
        *[f"    {t:<16} {c:>9}" for t, c in summary["channels"].items()],
        "  attachments  " + (", ".join(summary["attachments"]) or "none"),
    ]
    if summary["damaged_chunks"]:
        lines.insert(
            1,
            f"  DAMAGED: {summary['damaged_chunks']} decision chunk(s) failed their check; "
            "their sensor rows are lost, their episodes stand",
        )
    if summary["repack"]:
        cut = summary["repack"].get("source_truncated") == "true"
        lines.append(
            f"  repacked     from {summary['repack'].get('source')}"
            + (" (cut off: its complete episodes, salvaged)" if cut else "")
        )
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
    lines += _relearning_lines(summary["result"])
    lines += _memory_lines(summary.get("memory") or [], summary["result"])
    emit(summary, as_json, lines)


def _memory_lines(memory: list, result: dict) -> list[str]:
    """The worlds a relearning was judged in and what it remembered of them: each map's
    recordings and objects, the estimates judged by, and the states given back to P."""
    lines = []
    for m in memory if isinstance(memory, list) else []:
        if not isinstance(m, dict):
            continue
        files = ", ".join(str(f) for f in m.get("files", []))
        lines.append(
            f"  memory       {m.get('world')}: from {files}; target {m.get('target')}, "
            f"{len(m.get('obstacles') or [])} obstacle(s), {float(m.get('agreement', 0)):.1%} "
            "of the sonar readings agree"
        )
    judged = result.get("judges") or []
    if judged:
        lines.append(
            "  judged in    "
            + ", ".join(
                f"{j.get('world')} {float(j.get('success_rate', 0)):.1%} (floor "
                f"{float(j.get('floor', 0)):.1%})"
                for j in judged
                if isinstance(j, dict)
            )
        )
    if result.get("policy_reverted"):
        lines.append(f"  protected    {result['policy_reverted']} state(s) given back P's action")
    return lines


def _relearning_lines(result: dict) -> list[str]:
    """What a finished relearning did: RS_d reached or not, the policy it hands on, and
    when its exploration started again (none for other phases or a cut-off file)."""
    if "reached_rs_d" not in result:
        return []
    rate = result.get("policy_success_rate")
    lines = [
        f"  relearned    RS_d {'reached' if result['reached_rs_d'] else 'not reached'}; hands "
        f"on {result.get('policy', 'q_final.npy')}"
        + (
            ""
            if rate is None
            else f" ({float(rate):.1%} after {result.get('policy_trials')} trials)"
        )
    ]
    if result.get("explore_restarts"):
        at = ", ".join(str(t) for t in result["explore_restarts"])
        lines.append(f"  restarts     exploration again at trials {at}")
    return lines


def _faithful_lines(summary: dict, n_recordings: int) -> list[str]:
    """What a faithful rebuild did, a line per file's check against its q_final.npy, and
    which table it wrote (a relearning may hand on another than its final Q)."""
    last = summary["files"][-1]["file"] if summary["files"] else "the last recording"
    wrote = summary["wrote"]
    if summary["which"] == "policy":
        what = f"the rebuilt {wrote} of {last}, the policy it hands on"
    else:
        what = f"the rebuilt {wrote} of {last}"
        other = summary.get("hands_on")
        if other not in (None, "q_final.npy"):
            what += f" (it hands on {other}: --which policy rebuilds that)"
    return [
        f"replayed {summary['updates']} learned transitions of {summary['decisions']} "
        f"decisions ({summary['episodes']} episodes) from {n_recordings} recording(s)",
        *[
            f"  {f['file']}: "
            + (
                "no q_final.npy (cut off): nothing to check against"
                if f["matches"] is None
                else (
                    "equals q_final.npy"
                    if f["matches"]
                    else f"DIFFERS from q_final.npy (max error {f['max_error']:.3g}, "
                    f"first divergence {f.get('first_divergence')})"
                )
            )
            for f in summary["files"]
        ],
        f"  wrote {summary['output']}: {what}",
    ]


def _offline_lines(r: dict) -> list[str]:
    """What an offline rebuild did: its sweeps, state space and comparison."""
    lines = [
        f"batch Q-learning over {r['transitions']} recorded transitions: {r['sweeps']} sweeps, "
        f"last change {r['last_change']:.3g}" + ("" if r["converged"] else " (not converged)"),
        f"  state space  {r['spec']} ({r['states']} states)",
    ]
    if "comparison" in r:
        c = r["comparison"]
        lines.append(
            f"  greedy success on {c['world']}: offline {c['offline']:.1%}, "
            f"online {rate_text(c.get('online'))}"
        )
    lines.append(f"  wrote {r['output']}")
    return lines


@click.command("rebuild")
@click.argument("recordings", nargs=-1, required=True, type=click.Path())
@output_option("The Q-table to write (.npy).")
@click.option(
    "--offline",
    is_flag=True,
    help="Batch off-policy Q-learning over the recorded experience instead of replay.",
)
@click.option(
    "--alpha",
    type=Finite(0, 1, min_open=True),
    default=None,
    help="Batch mode: learning rate (default: the recording's).",
)
@rate_option("--gamma", "Batch mode: discount (default: the recording's).")
@shown(
    "--tol",
    Finite(min=0, min_open=True),
    default_of(rebuild_offline, "tol"),
    "Batch mode: stop when a sweep changes no value by more than this.",
)
@file_option(
    "--spec",
    "spec_path",
    "Batch mode: a quantiser spec (JSON) to re-quantise the raw sensors with.",
    exists=True,
)
@click.option("--evaluate", "eval_world",
              help="Batch mode: compare the greedy policies on this world's evaluation starts.")  # fmt: skip
@click.option(
    "--which",
    type=click.Choice(WHICH),
    default="final",
    show_default=True,
    help="Faithful mode: the last recording's final Q, or the policy a relearning hands on "
    "(q_best, q_initial or, with values learned everywhere, q_policy.npy).",
)
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
@json_option
def rebuild_cmd(
    recordings: tuple[str, ...],
    output: str,
    offline: bool,
    alpha: float | None,
    gamma: float | None,
    tol: float,
    spec_path: str | None,
    eval_world: str | None,
    which: str,
    force: bool,
    as_json: bool,
) -> None:
    """Rebuild the Q-table from recordings alone (faithful replay, or --offline batch)."""
    out = npy_output(output, force, (*recordings, spec_path, eval_world))
    if not offline:
        if spec_path or alpha is not None or gamma is not None:
            raise UserError("--spec, --alpha and --gamma go with --offline")
        summary = faithful_to_file(recordings, out, which)
        emit(summary, as_json, _faithful_lines(summary, len(recordings)))
        error = differs(summary)
        if error is not None:
            raise error
        return
    if which != "final":
        raise UserError("--which goes with a faithful rebuild, not --offline")
    r = offline_to_file(
        recordings, out, alpha=alpha, gamma=gamma, tol=tol, spec_path=spec_path,
        evaluate_world=eval_world,
    )  # fmt: skip
    emit(r, as_json, _offline_lines(r))


@click.command("states")
@click.argument("recording", type=click.Path())
@budget_option("--k", K, "Decisions before each collision whose states count.")
@json_option
def states_cmd(recording: str, k: int, as_json: bool) -> None:
    """The collision-adjacent states S_r (with counts) and the never-experienced states S_u."""
    summary = state_sets(recording, k)
    s_r = summary["s_r"]
    lines = [
        f"{summary['file']}: {summary['collisions']} collisions in {summary['episodes']} "
        "episodes" + (" (cut off)" if summary["truncated"] else ""),
        f"  S_r: {len(s_r)} states within {k} decisions of a collision",
    ]
    for row in s_r[:20]:
        lines.append(f"    {row['state']:>5} x{row['count']:<4} {row['bins']}")
    if len(s_r) > 20:
        lines.append(f"    ... {len(s_r) - 20} more (--json lists all)")
    lines.append(f"  S_u: {summary['n_s_u']} of {summary['n_states']} states never experienced")
    emit(summary, as_json, lines)


@click.command("repack")
@click.argument("recording", type=click.Path())
@output_option("The file to write.")
@click.option(
    "--compact",
    is_flag=True,
    help="Without MCAP message indexes: about half the bytes, but MCAP's indexed readers "
    "(@mcap/core, so Foxglove; the C++ library) refuse it.",
)
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
@json_option
def repack_cmd(recording: str, output: str, compact: bool, force: bool, as_json: bool) -> None:
    """Rewrite a recording with message indexes (or --compact, without); a cut-off file
    becomes a complete one holding its complete episodes (salvaged)."""
    r = repack(recording, output, message_indexes=not compact, force=force)
    what = "salvaged" if r.truncated else "repacked"
    emit(
        r.__dict__,
        as_json,
        [
            f"{r.source}: {what} {r.episodes} episodes ({r.messages} messages, {r.chunks} chunks)"
            + (
                f"; cut off at byte {r.cut_at}, {r.dropped_chunks} chunk(s) of an unfinished "
                "episode dropped"
                if r.truncated
                else ""
            ),
            f"  wrote {r.output}: {r.bytes_out} bytes (from {r.bytes_in}), "
            + ("with message indexes" if r.message_indexes else "compact, no message indexes"),
        ],
    )


@click.command("export")
@click.argument("recordings", nargs=-1, required=True, type=click.Path())
@output_option("The Parquet file to write: one row per decision.")
@file_option(
    "--episodes-table",
    "episodes_output",
    "Also write this Parquet file: one row per episode.",
)
@click.option("--force", is_flag=True, help="Overwrite existing outputs.")
@json_option
def export_cmd(
    recordings: tuple[str, ...],
    output: str,
    episodes_output: str | None,
    force: bool,
    as_json: bool,
) -> None:
    """Decisions (and episodes) of recordings as Parquet, for pandas, polars or DuckDB."""
    r = export_parquet(list(recordings), output, episodes_output=episodes_output, force=force)
    summary = {
        "output": r.output,
        "episodes_output": r.episodes_output,
        "decisions": r.decisions,
        "episodes": r.episodes,
        "row_groups": r.row_groups,
        "seconds": r.seconds,
        "recordings": [s.__dict__ for s in r.recordings],
    }
    lines = [
        f"{s.file}: {s.episodes} episodes, {s.decisions} decisions"
        + ("  (CUT OFF: exported the complete episodes)" if s.truncated else "")
        for s in r.recordings
    ]
    lines.append(f"  wrote {r.output} ({r.decisions} rows, {r.row_groups} row groups)")
    if r.episodes_output:
        lines.append(f"  wrote {r.episodes_output} ({r.episodes} rows)")
    emit(summary, as_json, lines)
