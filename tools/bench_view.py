"""Viewer throughput: decisions per second and peak memory of ``view(..., save=out.rrd)``.

A recording of a million decisions takes minutes to learn, so the benchmark writes a
synthetic but valid one: 40 E1 episodes are sensed once by the real environment (a noisy
steer-to-target rule over held actions), then a replay environment plays them back, over
and over, through the real :class:`navlearn.record.recorder.Recorder`. The file is a navlearn recording like any
other (it opens with ``navlearn.replay.reader`` and ``navlearn inspect``); only the physics was
skipped for the copies.

Each repeat runs ``view`` (every decision: ``detail=None``, the CLI's ``--all``) end to
end in a fresh process (importing rerun, reading the MCAP, building the columns, writing
the ``.rrd``), so peak memory (``ru_maxrss``) is per repeat; wall time, CPU time (rerun's
encoder threads included) and memory are medians over the repeats. Wall time depends on
what else the machine runs: the load average is printed.

    python tools/bench_view.py                              # 1,000,000 decisions, 3 repeats
    python tools/bench_view.py --decisions 200000 --repeats 1 --json
    python tools/bench_view.py --input big.mcap             # an existing recording
    python tools/bench_view.py --input rec.mcap --verify 25,50,100,500   # rerun rrd verify

``--verify N,M,...`` views the first N, M, ... episodes of ``--input`` (all of them for
``all``) into an ``.rrd`` each and times ``rerun rrd verify`` on it (the rerun CLI that
rerun-sdk installs), at most ``--timeout`` seconds each: how the file's layout scales in
rerun's own tools.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from navlearn.codes import N_ACTIONS, Mode, Outcome
from navlearn.view.viewer import view

TARGET_DECISIONS_PER_S = 100_000


class ReplayEnv(gym.Env):
    """Plays back pre-sensed episodes (lists of Readings) with no physics."""

    def __init__(self, world: Any, episodes: list[tuple[list[Any], list[int], Any]], dt: float):
        self.world = world
        self.dt = dt  # seconds per sensing period
        self.action_space = spaces.Discrete(N_ACTIONS)
        self.observation_space = spaces.Discrete(3060)
        self._episodes = episodes
        self._k = -1
        self._i = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._k = (self._k + 1) % len(self._episodes)
        self._i = 0
        r = self._episodes[self._k][0][0]
        return r.state, {"state": r.state, "reading": r}

    def step(self, action: Any):
        readings, _actions, outcome = self._episodes[self._k]
        self._i += 1
        r = readings[self._i]
        done = self._i == len(readings) - 1
        out = outcome if done else Outcome.NONE
        terminated = done and outcome != Outcome.TIMEOUT
        truncated = done and outcome == Outcome.TIMEOUT
        reward = 1.0 if out == Outcome.REACHED else 0.0
        info = {"state": r.state, "outcome": out, "reading": r, "ticks": 1}
        return r.state, reward, terminated, truncated, info


def _steer(visible: bool, g_x: float) -> int:
    """Forward at a centred target, turn toward an off-centre one, spin when it is lost."""
    if not visible:
        return 3  # L0R+: turn left
    if g_x < -1 / 3:
        return 3
    if g_x > 1 / 3:
        return 1  # L+R0: turn right
    return 0  # L+R+: forward


def sense_episodes(world: str, n: int, seed: int) -> list[tuple[list[Any], list[int], Any]]:
    """``n`` real episodes of a noisy steer-to-target rule: (readings, actions, outcome) each."""
    # lazy: the timed child process (_child) imports none of the recording side
    from navlearn.sim.env import NavigationEnv
    from navlearn.sim.wrappers import HoldAction

    env = HoldAction(NavigationEnv(world))
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        _, info = env.reset(seed=seed + k)
        readings, actions = [info["reading"]], []
        while True:
            r = info["reading"]
            a = _steer(r.visible, r.g_x) if rng.random() > 0.3 else int(rng.integers(9))
            _, _, term, trunc, info = env.step(a)
            readings.append(info["reading"])
            actions.append(a)
            if term or trunc:
                break
        out.append((readings, actions, info["outcome"]))
    return out


def write_synthetic(path: Path, decisions: int, world: str = "E1", seed: int = 0) -> int:
    """A valid navlearn recording of at least ``decisions`` decisions; the count written."""
    # lazy: the timed child process imports none of the recording side (its peak RSS is view's)
    from navlearn.learn.learner import LearnConfig
    from navlearn.learn.qlearning import new_q, new_visits
    from navlearn.learn.runs import run_metadata
    from navlearn.record.recorder import Recorder
    from navlearn.sim.world import load_world
    from navlearn.state.quantizer import default_spec

    w = load_world(world)
    config = LearnConfig()
    spec = default_spec()
    source = sense_episodes(world, 40, seed)
    meta = run_metadata("application", w, seed, config, spec, synthetic=True)
    q = new_q(spec.n_states)
    v = new_visits(spec.n_states)
    rec = Recorder(
        ReplayEnv(w, source, config.dt),
        path,
        metadata=meta,
        attachments={"q_initial.npy": q, "visits_initial.npy": v},
        force=True,
    )
    reached = 0
    while rec.decisions_written < decisions:
        rec.reset(seed=rec.episodes_written)
        _readings, actions, _ = source[rec.episodes_written % len(source)]
        for a in actions:
            rec.note(Mode.POLICY, False)
            _, r, _, _, _ = rec.step(a)
        reached += int(r > 0)
    n_ep = rec.episodes_written
    rec.finish(
        attachments={"q_final.npy": q, "visits_final.npy": v},
        result={"trials": n_ep, "success_rate": reached / n_ep, "synthetic": True},
    )
    return rec.decisions_written


def _child(recording: str, out: str, stride: int) -> None:
    """One timed ``view`` in this process; prints JSON (seconds, cpu, decisions, peak RSS)."""
    before = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    # every decision (--all): the throughput of a full view, not of the default bound
    stats = view([recording], stride=stride, save=out, spawn=False, detail=None)
    dt = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_SELF)
    row = {
        "seconds": dt,
        # this process, rerun's encoder threads included
        "cpu_seconds": (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime),
        "decisions": stats["decisions"],
        "peak_rss_mb": after.ru_maxrss / 1024,
        "fast_reader": all(r["fast"] for r in stats["recordings"]),
    }
    print(json.dumps(row))


def run_once(recording: Path, out: Path, stride: int) -> dict[str, Any]:
    """Time one ``view`` in a fresh interpreter."""
    cmd = [sys.executable, __file__, "--child", str(recording), str(out), "--stride", str(stride)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def rerun_cli() -> str:
    """The ``rerun`` on PATH, else the one rerun-sdk installed beside this Python."""
    import shutil

    exe = shutil.which("rerun") or shutil.which("rerun", path=str(Path(sys.executable).parent))
    if exe is None:
        raise SystemExit("bench_view: no rerun CLI on PATH or beside this Python")
    return exe


def verify_times(recording: Path, counts: list[str], timeout: float) -> list[dict[str, Any]]:
    """``rerun rrd verify`` on views of the first N episodes of ``recording``, for each N."""
    exe = rerun_cli()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for c in counts:
            out = Path(tmp) / f"first_{c}.rrd"
            episodes = None if c == "all" else slice(0, int(c))
            stats = view([recording], episodes=episodes, save=out, spawn=False)
            t0 = time.perf_counter()
            try:
                res = subprocess.run(
                    [exe, "rrd", "verify", str(out)],
                    capture_output=True,
                    text=True,
                    timeout=timeout,
                )
                secs: float | None = time.perf_counter() - t0
                ok = res.returncode == 0
            except subprocess.TimeoutExpired:
                secs, ok = None, False
            rows.append(
                {
                    "episodes": stats["episodes"],
                    "decisions": stats["decisions"],
                    "rrd_mb": round(out.stat().st_size / 2**20, 2),
                    "view_seconds": round(stats["seconds"], 2),
                    "verify_seconds": None if secs is None else round(secs, 2),
                    "verified": ok,
                    "timeout": timeout,
                }
            )
            out.unlink()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--decisions", type=int, default=1_000_000, help="size of the synthetic file")
    ap.add_argument("--input", type=Path, help="use this recording instead of a synthetic one")
    ap.add_argument("--keep", type=Path, help="write the synthetic recording here and keep it")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument(
        "--verify",
        metavar="N,M,...",
        help="time `rerun rrd verify` on views of the first N, M, ... episodes of --input",
    )
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per verify (--verify)")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.child[0], args.child[1], args.stride)
        return
    if args.verify:
        if args.input is None:
            raise SystemExit("bench_view: --verify needs --input REC.mcap")
        rows = verify_times(args.input, args.verify.split(","), args.timeout)
        if args.json:
            print(json.dumps(rows))
            return
        print("episodes  decisions  rrd MB  view s  verify s")
        for r in rows:
            v = (
                f"{r['verify_seconds']:.2f}"
                if r["verify_seconds"] is not None
                else f"> {r['timeout']:.0f}"
            )
            print(
                f"{r['episodes']:8}  {r['decisions']:9,}  {r['rrd_mb']:6.1f}  "
                f"{r['view_seconds']:6.2f}  {v:>8}"
                + ("" if r["verified"] or r["verify_seconds"] is None else "  FAILED")
            )
        return
    with tempfile.TemporaryDirectory() as tmp:
        t_gen = None
        if args.input:
            recording = args.input
        else:
            recording = args.keep or Path(tmp) / "bench.mcap"
            t0 = time.perf_counter()
            write_synthetic(recording, args.decisions)
            t_gen = time.perf_counter() - t0
        load_before = os.getloadavg()[0]
        runs = [
            run_once(recording, Path(tmp) / "out.rrd", args.stride) for _ in range(args.repeats)
        ]
        load_after = os.getloadavg()[0]
        recording_mb = recording.stat().st_size / 2**20
        rrd_mb = (Path(tmp) / "out.rrd").stat().st_size / 2**20
    secs = statistics.median(r["seconds"] for r in runs)
    cpu = statistics.median(r["cpu_seconds"] for r in runs)
    n = runs[0]["decisions"]
    result = {
        "recording": str(recording),
        "recording_mb": round(recording_mb, 1),
        "generate_seconds": None if t_gen is None else round(t_gen, 2),
        "decisions": n,
        "stride": args.stride,
        "repeats": args.repeats,
        "seconds_median": round(secs, 3),
        "seconds_all": [round(r["seconds"], 3) for r in runs],
        "decisions_per_s": round(n / secs),
        "cpu_seconds_median": round(cpu, 3),
        "decisions_per_cpu_s": round(n / cpu),
        "fast_reader": all(r["fast_reader"] for r in runs),
        "load_average_1min": [round(load_before, 2), round(load_after, 2)],
        "peak_rss_mb_median": round(statistics.median(r["peak_rss_mb"] for r in runs), 1),
        "rrd_mb": round(rrd_mb, 1),
        "target_decisions_per_s": TARGET_DECISIONS_PER_S,
        "meets_target": n / secs >= TARGET_DECISIONS_PER_S,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"recording      {result['recording']} ({result['recording_mb']} MB)")
    if t_gen is not None:
        print(f"generated in   {t_gen:.1f} s")
    print(f"decisions      {n:,} (stride {args.stride})")
    print(f"view --save    {secs:.2f} s median of {args.repeats}: {n / secs:,.0f} decisions/s")
    print(f"cpu time       {cpu:.2f} s median: {n / cpu:,.0f} decisions per cpu-second")
    print(f"peak memory    {result['peak_rss_mb_median']} MB (ru_maxrss, median)")
    print(
        f"load average   {load_before:.2f} before, {load_after:.2f} after (on {os.cpu_count()} cpus)"
    )
    print(f"rrd            {result['rrd_mb']} MB")
    met = "met" if result["meets_target"] else "NOT met"
    print(f"target         {TARGET_DECISIONS_PER_S:,} decisions/s (wall clock): {met}")


if __name__ == "__main__":
    main()
