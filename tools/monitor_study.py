"""The change monitor's false alarms and detection delays (issue 4, SPEC 4 step 3).

:class:`navlearn.adapt.monitor.ChangeMonitor`: a one-sided Bernoulli CUSUM of each trial's
outcome against RS_p, drop 0.2. Every table is given for each threshold of
``--thresholds`` (default 5, the default when the study was asked for, and 10, the default
since commit 0f4ee58); the monitor is always built with explicit ``drop`` and
``threshold``, so a change of defaults does not change a figure.

(a) Monte Carlo on Bernoulli streams (``adaptation.simulate_monitor`` and the monitor
    itself, ``--streams`` streams per row):
    - false alarms: the fraction of streams that raise within 1,000 trials (and within
      400, the adapt loop's application budget) when the true rate equals RS_p, for RS_p
      in {0.85, 0.9, 0.95}, and when the true rate is 0.02 below RS_p (RS_p over-estimated
      by the evaluation that ended learning), with 95 % Wilson intervals;
    - detection delay after a change from RS_p = 0.9 to 0.7, 0.6, 0.5, 0.4: mean, median,
      95th percentile, max, in trials after the change (the alarm trial included); with the
      change at the monitor's first trial (what the adaptation loop does: a new monitor
      starts as P enters a new world) and after 200 unchanged trials (the classical CUSUM
      set-up; streams that raised before the change are counted apart);
    - a sweep of thresholds (RS_p 0.9): false alarms and delays side by side.
(b) real runs, for each seed: learn P1 in E1 as ``navlearn adapt`` does
    (``runs.record_training(..., until=0.9, min_trials=4000)``: 0.9 may end learning only
    once epsilon has decayed; default LearnConfig, 500 evaluation trials every 500), then
    apply P1 with ``runs.record_application`` under a ``ChangeMonitor(rs_p=P1's greedy
    rate)``: in E1 for 1,000 trials, in E2 for 400 (the adapt loop's budget), neither
    stopped at an alarm, so that one recording serves every threshold: the alarm trial of
    each threshold comes from feeding the recorded outcomes, in order, to a new monitor
    (for the threshold the run was monitored with, this is checked against the live
    monitor). Runs use 2 processes; recordings are kept under ``--dir``.

Reproduce (from the repository root; about 12 minutes on a shared 2-core machine):

    python tools/monitor_study.py --streams 2000 --seeds 0 1 2 3
    python tools/monitor_study.py --streams 2000 --seeds 0 1 2 3 --json
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.adapt.monitor import ChangeMonitor, simulate_monitor

DROP = 0.2
RS_PS = (0.85, 0.9, 0.95)
CHANGED = (0.7, 0.6, 0.5, 0.4)
HORIZON = 1000
APPLY_BUDGET = 400  # navlearn adapt applies P at most this many trials in a new world
BURN_IN = 200


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def false_alarms(streams: int, seed: int, h: float) -> list[dict[str, Any]]:
    rows = []
    rng = np.random.default_rng(seed)
    for rs_p in RS_PS:
        for offset in (0.0, -0.02):
            rate = rs_p + offset
            alarms = [
                simulate_monitor(rate, rs_p, HORIZON, rng, drop=DROP, threshold=h)
                for _ in range(streams)
            ]
            hit = [a for a in alarms if a is not None]
            lo, hi = wilson(len(hit), streams)
            rows.append(
                {
                    "threshold": h,
                    "rs_p": rs_p,
                    "true_rate": round(rate, 4),
                    "streams": streams,
                    "false_alarm_rate": len(hit) / streams,
                    "ci95": [lo, hi],
                    "false_alarm_rate_400": sum(a <= APPLY_BUDGET for a in hit) / streams,
                    "median_alarm_trial": statistics.median(hit) if hit else None,
                }
            )
    return rows


def delays(streams: int, seed: int, h: float, rs_p: float = 0.9) -> list[dict[str, Any]]:
    rows = []
    rng = np.random.default_rng(seed + 1)
    for rate in CHANGED:
        for burn in (0, BURN_IN):
            got: list[int] = []
            early = missed = 0
            for _ in range(streams):
                mon = ChangeMonitor(rs_p, drop=DROP, threshold=h)
                outcomes = np.concatenate(
                    [rng.random(burn) < rs_p, rng.random(HORIZON) < rate]
                ).tolist()
                for ok in outcomes:
                    if mon.update(ok):
                        break
                if mon.alarm_at is None:
                    missed += 1
                elif mon.alarm_at <= burn:
                    early += 1
                else:
                    got.append(mon.alarm_at - burn)  # trials after the change, inclusive
            arr = np.array(got)
            rows.append(
                {
                    "threshold": h,
                    "rs_p": rs_p,
                    "new_rate": rate,
                    "change_after": burn,
                    "streams": streams,
                    "alarm_before_change": early,
                    "missed_within_1000": missed,
                    "mean": float(arr.mean()),
                    "median": float(np.median(arr)),
                    "p95": float(np.percentile(arr, 95)),
                    "max": int(arr.max()),
                }
            )
    return rows


def threshold_sweep(streams: int, seed: int, thresholds: list[float], rs_p: float = 0.9):
    """False alarms within 400 and 1,000 trials and the median and 95th-percentile delay
    to 0.7 and 0.6 (change at the first trial), for several thresholds."""
    rng = np.random.default_rng(seed + 2)
    rows = []
    for h in thresholds:
        row: dict[str, Any] = {"threshold": h, "rs_p": rs_p, "streams": streams}
        for rate, key in ((rs_p, "fa"), (rs_p - 0.02, "fa_minus_0.02")):
            alarms = [
                simulate_monitor(rate, rs_p, HORIZON, rng, drop=DROP, threshold=h)
                for _ in range(streams)
            ]
            row[key + "_400"] = sum(a is not None and a <= APPLY_BUDGET for a in alarms) / streams
            row[key + "_1000"] = sum(a is not None for a in alarms) / streams
        for rate in (0.7, 0.6):
            got = [
                simulate_monitor(rate, rs_p, HORIZON, rng, drop=DROP, threshold=h)
                for _ in range(streams)
            ]
            got = [g if g is not None else HORIZON + 1 for g in got]
            row[f"median_delay_{rate}"] = float(np.median(got))
            row[f"p95_delay_{rate}"] = float(np.percentile(got, 95))
        rows.append(row)
    return rows


def alarm_on(outcomes: list[bool], rs_p: float, h: float) -> tuple[int | None, float]:
    """(alarm trial, max statistic) of a new monitor fed ``outcomes`` in order."""
    mon = ChangeMonitor(rs_p, drop=DROP, threshold=h)
    for ok in outcomes:
        mon.update(ok)
    return mon.alarm_at, max(mon.history, default=0.0)


def real_run(task: tuple[int, str, int, int, list[float]]) -> dict[str, Any]:
    """P1 in E1 (until 0.9), then P1 applied under the monitor in E1 and in E2."""
    seed, out_dir, learn_trials, learn_min, thresholds = task
    from navlearn.learn.learner import LearnConfig
    from navlearn.learn.runs import record_application, record_training
    from navlearn.learn.summaries import TrainingSummary
    from navlearn.replay.reader import open_recording

    d = Path(out_dir)
    p1 = d / f"P1_E1_s{seed}_min{learn_min}.mcap"
    t0 = time.perf_counter()
    res = None
    if p1.exists():  # a finished P1 from an earlier call is reused
        try:
            rec = open_recording(p1)
            if rec.result and not rec.truncated and not rec.result.get("interrupted"):
                res = TrainingSummary.from_result(rec.result, str(p1))
        except Exception:  # noqa: BLE001 - any unreadable cache is rebuilt
            res = None
    if res is None:
        res = record_training(
            "E1",
            p1,
            seed=seed,
            trials=learn_trials,
            until=0.9,
            min_trials=learn_min,
            config=LearnConfig(),
            force=True,
        )
    rs_p = float(res.greedy_success_rate)
    out: dict[str, Any] = {
        "seed": seed,
        "p1": str(p1),
        "learn_trials": res.trials,
        "rs_p": rs_p,
        "learn_seconds": time.perf_counter() - t0,
    }
    live_h = thresholds[0]
    for world, trials in (("E1", 1000), ("E2", APPLY_BUDGET)):
        live = ChangeMonitor(rs_p, drop=DROP, threshold=live_h)
        path = d / f"apply_P1_{world}_s{seed}_min{learn_min}.mcap"
        s = record_application(
            world,
            p1,
            path,
            seed=seed + 1000,
            trials=trials,
            force=True,
            monitor=live,
            min_trials=trials,
        )
        outcomes = [e.reached for e in open_recording(path).episodes()]
        assert len(outcomes) == s.trials, (len(outcomes), s.trials)
        per_h = {}
        for h in thresholds:
            at, peak = alarm_on(outcomes, rs_p, h)
            per_h[str(h)] = {"alarm_at": at, "max_statistic": peak}
        assert per_h[str(live_h)]["alarm_at"] == s.detected_at, (per_h, s.detected_at)
        out[world] = {
            "trials": s.trials,
            "success_rate": s.success_rate,
            "outcomes": s.outcomes,
            "alarms": per_h,
            "file": str(path),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--streams", type=int, default=2000, help="Monte Carlo streams per row")
    parser.add_argument("--mc-seed", type=int, default=7)
    parser.add_argument(
        "--thresholds",
        type=float,
        nargs="+",
        default=[5.0, 10.0],
        help="thresholds of the main tables and the real runs",
    )
    parser.add_argument(
        "--sweep",
        type=float,
        nargs="*",
        default=[4, 5, 6, 7, 8, 10, 12],
        help="thresholds of the sweep (none: skip it)",
    )
    parser.add_argument(
        "--seeds",
        type=int,
        nargs="*",
        default=[0, 1, 2, 3],
        help="seeds of the real runs (none: skip them)",
    )
    parser.add_argument("--learn-trials", type=int, default=20_000, help="P1 trial budget")
    parser.add_argument(
        "--learn-min-trials",
        type=int,
        default=None,
        help="trials before 0.9 may end learning (default: the epsilon decay, as navlearn adapt)",
    )
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--dir", type=Path, default=Path("recordings/monitor_study"))
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args(argv)
    from navlearn.learn.learner import LearnConfig

    learn_min = (
        LearnConfig().epsilon_decay_trials
        if args.learn_min_trials is None
        else args.learn_min_trials
    )
    say = (lambda *a: print(*a, file=sys.stderr, flush=True)) if args.json else print
    out: dict[str, Any] = {
        "drop": DROP,
        "thresholds": args.thresholds,
        "current_default": {
            "drop": ChangeMonitor(0.9).drop,
            "threshold": ChangeMonitor(0.9).threshold,
        },
        "machine": {
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "note": "2 vCPUs shared with other workers",
        },
    }
    t0 = time.perf_counter()
    pool = pending = None
    if args.seeds:  # the real runs go first, in the background, while the Monte Carlo runs
        args.dir.mkdir(parents=True, exist_ok=True)
        pool = mp.get_context("spawn").Pool(args.processes)
        tasks = [
            (s, str(args.dir), args.learn_trials, learn_min, args.thresholds) for s in args.seeds
        ]
        pending = pool.map_async(real_run, tasks)
    out["false_alarms"] = []
    out["delays"] = []
    for h in args.thresholds:
        fa = false_alarms(args.streams, args.mc_seed, h)
        dl = delays(args.streams, args.mc_seed, h)
        out["false_alarms"] += fa
        out["delays"] += dl
        say(
            f"(a) threshold {h:g}, drop {DROP}: false alarms within {HORIZON} trials "
            f"({args.streams} streams each)"
        )
        say(
            f"  {'RS_p':>5} {'true rate':>9} {'false alarms':>12} {'95 % CI':>15} "
            f"{'median trial':>12} {'within 400':>10}"
        )
        for r in fa:
            med = "-" if r["median_alarm_trial"] is None else f"{r['median_alarm_trial']:.0f}"
            say(
                f"  {r['rs_p']:>5} {r['true_rate']:>9} {r['false_alarm_rate']:>12.1%} "
                f"{r['ci95'][0]:>7.1%}..{r['ci95'][1]:<6.1%} {med:>12} "
                f"{r['false_alarm_rate_400']:>10.1%}"
            )
        say(
            f"  threshold {h:g}: delay after RS_p = 0.9 falls (trials after the change, alarm "
            f"trial included)"
        )
        say(
            f"  {'new rate':>8} {'change at':>9} {'mean':>6} {'median':>6} {'p95':>5} {'max':>5} "
            f"{'early':>6} {'missed':>6}"
        )
        for r in dl:
            say(
                f"  {r['new_rate']:>8} {r['change_after']:>9} {r['mean']:>6.1f} "
                f"{r['median']:>6.0f} {r['p95']:>5.0f} {r['max']:>5} "
                f"{r['alarm_before_change']:>6} {r['missed_within_1000']:>6}"
            )
    if args.sweep:
        sw = threshold_sweep(args.streams, args.mc_seed, args.sweep)
        out["threshold_sweep"] = sw
        say(
            "(a) sweep (drop 0.2, RS_p 0.9): false alarms within 400 / 1000 trials, median "
            "(p95) delay, change at the first trial"
        )
        say(f"  {'h':>4} {'FA at 0.90':>15} {'FA at 0.88':>15} {'to 0.7':>10} {'to 0.6':>10}")
        for r in sw:
            say(
                f"  {r['threshold']:>4g} {r['fa_400']:>6.1%} / {r['fa_1000']:<6.1%} "
                f"{r['fa_minus_0.02_400']:>6.1%} / {r['fa_minus_0.02_1000']:<6.1%} "
                f"{r['median_delay_0.7']:>4.0f} ({r['p95_delay_0.7']:>3.0f}) "
                f"{r['median_delay_0.6']:>4.0f} ({r['p95_delay_0.6']:>3.0f})"
            )
    if pending is not None and pool is not None:
        real = pending.get()
        pool.close()
        pool.join()
        out["real"] = real
        hs = [str(h) for h in args.thresholds]
        say(
            f"(b) real runs: P1 learned in E1 until 0.9 (at least {learn_min} trials), applied "
            f"with RS_p = P1's greedy rate; alarm trial per threshold {', '.join(hs)}"
        )
        say(
            f"  {'seed':>4} {'P1 trials':>9} {'RS_p':>6} | {'E1 rate':>7} {'E1 alarms':>12} | "
            f"{'E2 rate':>7} {'E2 alarms':>12}"
        )
        for r in real:
            e1, e2 = r["E1"], r["E2"]
            a1 = "/".join(str(e1["alarms"][h]["alarm_at"]) for h in hs)
            a2 = "/".join(str(e2["alarms"][h]["alarm_at"]) for h in hs)
            say(
                f"  {r['seed']:>4} {r['learn_trials']:>9} {r['rs_p']:>6.1%} | "
                f"{e1['success_rate']:>7.1%} {a1:>12} | {e2['success_rate']:>7.1%} {a2:>12}"
            )
    out["elapsed_seconds"] = time.perf_counter() - t0
    if args.json:
        print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
