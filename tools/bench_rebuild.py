"""Faithful rebuild speed on a recording of at least 1,000,000 decisions (issue 4).

Times :func:`navlearn.replay.rebuild.rebuild_faithful` (replay every recorded ``learned``
transition from ``q_initial.npy`` through ``td_update`` and compare with ``q_final.npy``)
on a real recorded training run, median of ``--repeats``, in decisions per second
(target >= 200,000). Then shows where the time goes, each part timed on its own in the
same process, interleaved repeat by repeat:

  (i)   the plain ``mcap`` library reader (``make_reader(f).iter_messages()``) iterating
        every message, no decoding;
  (ii)  the same reader asked for ``/episode`` only (``topics=["/episode"]``);
  (ii+) that, each message decoded into an Episode: the library doing rebuild's reading
        (docs/design.md, "Libraries: measured and chosen");
  (iii) ``navlearn.replay.reader``: ``open_recording`` + ``Recording.episodes()`` (the columns
        of every episode as arrays), no replay;
  (iv)  the replay loop alone (the loop body of ``rebuild_faithful``) on episodes
        already in memory;
  plus ``open_recording`` and the three attachment look-ups ``rebuild_faithful`` makes,
  and a cProfile of one ``rebuild_faithful`` call.

The recording is built once and cached (``--input``; it takes minutes):

    navlearn train --world E1 --trials 20000 --eval-every 100000 \
        -o recordings/bench_rebuild_E1_s0.mcap --seed 0

Reproduce (from the repository root):

    python tools/bench_rebuild.py --repeats 3
    python tools/bench_rebuild.py --repeats 3 --json
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import platform
import pstats
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from navlearn.learn.qlearning import to_rows
from navlearn.replay.reader import open_recording
from navlearn.replay.rebuild import rebuild_faithful, replay_episode

TARGET = 200_000  # decisions per second
MIN_DECISIONS = 1_000_000


def build(path: Path, world: str, trials: int, seed: int) -> None:
    """Record a training run to ``path`` with the command line (evaluation only at the end)."""
    exe = Path(sys.executable).with_name("navlearn")
    cmd = [str(exe) if exe.exists() else (shutil.which("navlearn") or "navlearn")]
    cmd += [
        "train",
        "--world",
        world,
        "--trials",
        str(trials),
        "--eval-every",
        "100000",
        "--seed",
        str(seed),
        "-o",
        str(path),
        "--force",
        "--quiet",
    ]
    print("building:", " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True)


def timed(fn) -> tuple[float, Any]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def mcap_all(path: Path) -> int:
    """(i) every message through the mcap library's reader (log-time order, its default)."""
    from mcap.reader import make_reader

    n = 0
    with open(path, "rb") as f:
        for _ in make_reader(f).iter_messages():
            n += 1
    return n


def mcap_episodes(path: Path) -> int:
    """(ii) only /episode through the mcap library's reader."""
    from mcap.reader import make_reader

    n = 0
    with open(path, "rb") as f:
        for _ in make_reader(f).iter_messages(topics=["/episode"]):
            n += 1
    return n


def mcap_decoded_episodes(path: Path) -> list:
    """(ii+) what rebuild would read through the mcap library: its indexed reader (the
    summary's chunk indexes pick the chunks holding /episode, ``breakup_chunk`` splits
    them), each message decoded as navlearn's reader decodes it."""
    from mcap.reader import make_reader

    from navlearn.replay.episode import decode_episode

    n_states = open_recording(path).spec().n_states
    with open(path, "rb") as f:
        found = make_reader(f).iter_messages(topics=["/episode"], log_time_order=False)
        return [
            decode_episode(msg.data, msg.log_time, n_states, (path, i))
            for i, (_schema, _channel, msg) in enumerate(found)
        ]


def replay_episodes(path: Path) -> list:
    """(iii) navlearn.replay.reader: open, then every episode's columns, no replay."""
    return list(open_recording(path).episodes())


def open_and_attachments(path: Path) -> int:
    """What rebuild_faithful reads besides episodes: the metadata and three attachments."""
    rec = open_recording(path)
    found = 0
    for name in ("q_initial.npy", "visits_initial.npy", "q_final.npy"):
        found += rec.attachment(name) is not None
    return found


def replay_loop(episodes: list, q0, v0, alpha: float, gamma: float) -> int:
    """(iv) the loop of rebuild_faithful (``rebuild.replay_episode``), on episodes in memory."""
    q_rows = to_rows(q0)
    visits = v0.tolist()
    touched: dict[tuple[int, int], tuple[int, int]] = {}
    last_touch: dict[tuple[int, int], tuple[int, int]] = {}
    decisions = 0
    for ep in episodes:
        replay_episode(ep, q_rows, visits, alpha, gamma, touched, last_touch)
        decisions += ep.steps
    return decisions


def profile_rebuild(path: Path, top: int) -> str:
    prof = cProfile.Profile()
    prof.enable()
    rebuild_faithful([path])
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(top)
    return buf.getvalue()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--input",
        type=Path,
        default=Path("recordings/bench_rebuild_E1_s0.mcap"),
        help="the recording (built when missing)",
    )
    parser.add_argument("--world", default="E1", help="world of a recording to build")
    parser.add_argument("--trials", type=int, default=20_000, help="trials of a recording to build")
    parser.add_argument("--seed", type=int, default=0, help="seed of a recording to build")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--profile-top", type=int, default=15, help="cProfile lines (0: none)")
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one CPU")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args(argv)
    if args.repeats <= 0:
        parser.error("--repeats must be positive")
    if not args.input.exists():
        args.input.parent.mkdir(parents=True, exist_ok=True)
        build(args.input, args.world, args.trials, args.seed)
    pinned = "not pinned"
    if not args.no_pin and hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        pinned = f"pinned to CPU {cpu}"
    path = args.input
    rec = open_recording(path)
    q0 = rec.attachment("q_initial.npy")
    v0 = rec.attachment("visits_initial.npy")
    alpha, gamma = float(rec.metadata["alpha"]), float(rec.metadata["gamma"])
    episodes = replay_episodes(path)  # also the warm-up
    decisions = sum(e.steps for e in episodes)
    if decisions < MIN_DECISIONS:
        print(
            f"warning: {path} holds {decisions:,} decisions (< {MIN_DECISIONS:,}); "
            "build a larger one with --trials and a new --input",
            file=sys.stderr,
        )

    parts = {
        "rebuild_faithful (whole)": lambda: rebuild_faithful([path]),
        "(i) mcap reader, all messages": lambda: mcap_all(path),
        "(ii) mcap reader, /episode only": lambda: mcap_episodes(path),
        "(ii+) mcap indexed reader, /episode decoded": lambda: mcap_decoded_episodes(path),
        "(iii) navlearn.replay.reader episodes (no replay)": lambda: replay_episodes(path),
        "open_recording + 3 attachments": lambda: open_and_attachments(path),
        "(iv) replay loop on in-memory columns": lambda: replay_loop(
            episodes, q0, v0, alpha, gamma
        ),
    }
    times: dict[str, list[float]] = {k: [] for k in parts}
    matches = None
    messages = None
    for _ in range(args.repeats):
        for name, fn in parts.items():
            sec, out = timed(fn)
            times[name].append(sec)
            if name.startswith("rebuild"):
                assert out.decisions == decisions, (out.decisions, decisions)
                matches = out.matches
            elif name.startswith("(i)"):
                messages = out
    rows = []
    whole = statistics.median(times["rebuild_faithful (whole)"])
    for name, ts in times.items():
        med = statistics.median(ts)
        rows.append(
            {
                "part": name,
                "median_seconds": med,
                "min_seconds": min(ts),
                "max_seconds": max(ts),
                "decisions_per_s": decisions / med,
                "share_of_rebuild": med / whole,
                "seconds": ts,
            }
        )
    result: dict[str, Any] = {
        "file": str(path),
        "file_bytes": path.stat().st_size,
        "episodes": len(episodes),
        "decisions": decisions,
        "messages": messages,
        "matches_q_final": matches,
        "repeats": args.repeats,
        "rebuild_decisions_per_s": decisions / whole,
        "target_decisions_per_s": TARGET,
        "rows": rows,
        "machine": {
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "cpu": pinned,
            "note": "2 vCPUs shared with other workers; compare within one run",
        },
    }
    if args.profile_top:
        result["profile"] = profile_rebuild(path, args.profile_top)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(
        f"{path}: {path.stat().st_size / 1e6:.1f} MB, {len(episodes):,} episodes, "
        f"{decisions:,} decisions, {messages:,} messages; {args.repeats} repeats, {pinned}"
    )
    print(f"{'part':<44} {'median s':>9} {'min..max s':>13} {'decisions/s':>12} {'x rebuild':>9}")
    for r in rows:
        print(
            f"{r['part']:<44} {r['median_seconds']:>9.2f} "
            f"{r['min_seconds']:>6.2f}..{r['max_seconds']:<6.2f} {r['decisions_per_s']:>12,.0f} "
            f"{r['share_of_rebuild']:>9.2f}"
        )
    ok = result["rebuild_decisions_per_s"] >= TARGET
    print(
        f"rebuild: {result['rebuild_decisions_per_s']:,.0f} decisions/s, q_final matched: "
        f"{matches}; target >= {TARGET:,}: {'met' if ok else 'MISSED'}"
    )
    if args.profile_top:
        print(result["profile"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
