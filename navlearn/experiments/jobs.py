"""The paper's experiments (section 5, SPEC 4) as resumable sweeps of jobs over seeds.

An experiment is a list of :class:`Job` s, one per seed x configuration. A job is a call
of a top-level function with picklable parameters; it writes everything it makes into
its own folder under the experiment folder and, when it has finished, ``result.json``
(written to a temporary file, then renamed, so it exists only whole). A job whose
``result.json`` exists is skipped, so an interrupted sweep runs only what is unfinished.
Jobs run in the calling process (one worker), in a local process pool, or as Ray tasks
on a cluster; every job draws all its randomness from its own seed, so the results do
not depend on where, or in what order, the jobs ran.

| experiment | one job (per seed) | aggregate, in the experiment folder |
|---|---|---|
| ``table2`` | ``adapt`` over E1..E5 | ``table2.json/.md/.png``: Table 2, mean and spread |
| ``transfer`` | E2 from scratch vs. P1 + relearning | ``transfer.json/.md/.png``: trials, ratio |
| ``features`` | one state space of Figure 4 in E1 | ``features.json/.md/.png``: the ranking |
| ``baselines`` | naive transfer, one policy per world | ``baselines.json/.md``: retention, memory |

The aggregate JSON files hold neither wall-clock times nor absolute paths (a job's
``result.json`` adds its wall time, the ``.md`` files a compute-time line), so two runs of
the same sweep, however they ran, write the same JSON. A table2 folder and a baselines
folder may be one: the baselines report then sets the method's final policy beside them.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.jsonvalues import jsonable
from navlearn.sim.noise import DEFAULT as DEFAULT_NOISE
from navlearn.sim.noise import OFF as OFF_NOISE
from navlearn.view.plots import plot_features, plot_learning_curves, plot_table2

RESULT = "result.json"
WORLDS = ("E1", "E2", "E3", "E4", "E5")

# paper Table 2 (success rates as fractions; |S_r| of the relearned policies)
PAPER_TABLE2: dict[str, Any] = {
    "policies": ["P1", "P2", "P3", "P4", "P5"],
    "worlds": list(WORLDS),
    "success": [
        [0.909, 0.610, 0.482, 0.473, 0.615],
        [0.924, 0.908, 0.452, 0.502, 0.695],
        [0.882, 0.888, 0.933, 0.827, 0.689],
        [0.822, 0.870, 0.932, 0.875, 0.674],
        [0.894, 0.899, 0.898, 0.764, 0.847],
    ],
    "s_r": [None, 61, 75, 44, 69],
}
# paper section 5: trials to converge in E2
PAPER_TRANSFER = {"scratch": 5400, "method": 1900, "ratio": 1900 / 5400}

# Figure 4's spaces: image feature set x range feature x direction feature (None: no feature)
IMAGE_SETS: tuple[tuple[str, ...], ...] = (("g_x",), ("g_h",), ("g_x", "g_h"))
RANGE_FEATURES: tuple[str | None, ...] = ("d_min", "d_max", "d_mean", "d_diff", None)
DIRECTION_FEATURES: tuple[str | None, ...] = (
    "theta_min",
    "theta_max",
    "theta_mean",
    "theta_diff",
    None,
)

Log = Callable[[str], None]


class ExperimentError(ValueError):
    """A sweep that cannot run as asked (settings that differ from the folder's, no Ray...)."""


class ExperimentIncomplete(ExperimentError):
    """The sweep ended with jobs unfinished (stopped, or failed); no aggregate was written."""

    def __init__(self, message: str, report: RunReport) -> None:
        super().__init__(message)
        self.report = report


class JobInterrupted(Exception):
    """A job stopped early on request; it wrote no result.json."""


# ---------------------------------------------------------------------------------------
# jobs and the runner


@dataclass(frozen=True)
class Job:
    """One unit of a sweep: ``fn(out_dir, should_stop=..., **params, **options)``."""

    key: str
    """the job's folder, relative to the experiment folder (``table2/seed_3``)"""
    fn: Callable[..., dict[str, Any]]
    """a top-level function (picklable by reference); returns the job's result, JSON-able"""
    params: dict[str, Any]
    """what makes the result: stored in result.json and checked when a sweep resumes"""
    options: dict[str, Any] = field(default_factory=dict)
    """what does not change the result (recording or not): passed, neither stored nor checked"""


@dataclass
class RunReport:
    """What a sweep did: results by job key, and which jobs ran, were skipped or failed."""

    results: dict[str, dict[str, Any]] = field(default_factory=dict)
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    interrupted: list[str] = field(default_factory=list)
    not_run: list[str] = field(default_factory=list)
    stopped: bool = False
    wall_time: float = 0.0  # seconds of job time, summed over the finished jobs (skipped too)

    @property
    def complete(self) -> bool:
        return not (self.failed or self.interrupted or self.not_run)


# settings that say how a result is computed, not what it is: the batched simulator's
# episodes are the scalar env's (tests/test_batch.py), so a sweep may resume with the
# other; neither stored nor checked (path of keys)
NEUTRAL_SETTINGS: tuple[tuple[str, ...], ...] = (("learn_config", "batch"),)


def stored_params(params: dict[str, Any]) -> dict[str, Any]:
    """A job's parameters as JSON values, as result.json stores and a resume checks them
    (without :data:`NEUTRAL_SETTINGS`)."""
    out = jsonable(params)
    for path in NEUTRAL_SETTINGS:
        d = out
        for key in path[:-1]:
            d = d.get(key) if isinstance(d, dict) else None
        if isinstance(d, dict):
            d.pop(path[-1], None)
    return out


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON to a temporary file beside ``path``, then rename it over ``path``."""
    write_text_atomic(path, json.dumps(jsonable(data), indent=1, sort_keys=True) + "\n")


def write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_result(path: Path) -> dict[str, Any] | None:
    """A finished job's record, or None when there is none (or it cannot be read)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and "result" in data else None


_STOP_EVENT: Any = None  # a pool worker's multiprocessing.Event: the parent asks to stop


def _init_worker(event: Any) -> None:
    """Pool worker start: remember the stop event; Ctrl-C is the parent's to handle."""
    global _STOP_EVENT
    _STOP_EVENT = event
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextmanager
def _stop_requests() -> Iterator[Callable[[], bool]]:
    """``should_stop`` for a job: a SIGINT/SIGTERM in this process, or the parent's event."""

    def event_set() -> bool:
        return _STOP_EVENT is not None and _STOP_EVENT.is_set()

    if threading.current_thread() is not threading.main_thread():
        yield event_set
        return
    from navlearn.learn.runs import graceful_stop

    with graceful_stop() as flag:
        yield lambda: flag() or event_set()


def execute(job: Job, root: str) -> dict[str, Any]:
    """Run one job into ``root/job.key`` and write its result.json; the record written."""
    out = Path(root) / job.key
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with _stop_requests() as should_stop:
        result = job.fn(out, should_stop=should_stop, **job.params, **job.options)
        if should_stop():
            raise JobInterrupted(job.key)
    record = {
        "key": job.key,
        "params": stored_params(job.params),
        "result": result,
        "wall_time": time.perf_counter() - t0,
    }
    write_json_atomic(out / RESULT, record)
    return record


Outcome = tuple[Job, dict[str, Any] | BaseException]


def _serial(pending: list[Job], root: str, stop: Callable[[], bool]) -> Iterator[Outcome]:
    for job in pending:
        if stop():
            return
        try:
            yield job, execute(job, root)
        except Exception as exc:  # noqa: BLE001 - a failed job is reported, the sweep goes on
            yield job, exc


def _pool(
    pending: list[Job], root: str, workers: int, stop: Callable[[], bool]
) -> Iterator[Outcome]:
    ctx = multiprocessing.get_context()
    event = ctx.Event()
    with ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(event,)
    ) as pool:
        futures = {pool.submit(execute, job, root): job for job in pending}
        remaining = set(futures)
        while remaining:
            done, remaining = wait(remaining, timeout=0.5, return_when=FIRST_COMPLETED)
            for fut in done:
                if fut.cancelled():
                    continue
                exc = fut.exception()
                yield futures[fut], exc if exc is not None else fut.result()
            if stop() and not event.is_set():
                event.set()  # running jobs stop after their current trial
                for fut in remaining:
                    fut.cancel()


_RAY_HINT = "(start a cluster with `ray start --head`, or use --ray local)"


def _check_ray_address(address: str, timeout: float = 5.0) -> None:
    """Fail in seconds, with one line, when nothing listens at a ``host:port`` (or
    ``ray://host:port``) address: ``ray.init`` would retry for minutes, printing warnings."""
    import socket

    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto", a cluster name...: Ray's own lookup
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout).close()
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise ExperimentError(
            f"--ray {address}: no Ray cluster answers there ({why}) {_RAY_HINT}"
        ) from None


def _ray(
    pending: list[Job], root: str, workers: int, address: str, stop: Callable[[], bool]
) -> Iterator[Outcome]:
    try:
        import ray
    except ImportError:
        raise ExperimentError(
            "--ray needs Ray: pip install 'navlearn[ray]' (on the cluster's nodes too)"
        ) from None
    started = False
    if not ray.is_initialized():
        if address == "local":  # a fresh single-machine instance (tests, one big box)
            ray.init(address="local", num_cpus=workers, include_dashboard=False)
        else:
            _check_ray_address(address)
            try:
                ray.init(address=address)
            except ConnectionError as exc:  # "auto" with no cluster here, a refused address
                why = "no running Ray instance on this machine" if address == "auto" else exc
                raise ExperimentError(f"--ray {address}: {why} {_RAY_HINT}") from None
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(execute)
        refs = {remote.remote(job, root): job for job in pending}
        remaining = list(refs)
        cancelled = False
        while remaining:
            done, remaining = ray.wait(remaining, num_returns=1, timeout=0.5)
            for ref in done:
                try:
                    yield refs[ref], ray.get(ref)
                except ray.exceptions.TaskCancelledError:
                    continue
                except Exception as exc:  # noqa: BLE001 - reported per job
                    yield refs[ref], getattr(exc, "cause", None) or exc
            if stop() and not cancelled:
                # ray.cancel interrupts a running task's main thread like a SIGINT: the
                # job's handler turns it into a stop after the current trial
                for ref in remaining:
                    ray.cancel(ref)
                cancelled = True
    finally:
        if started:
            ray.shutdown()


@contextmanager
def _parent_stop() -> Iterator[Callable[[], bool]]:
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return
    from navlearn.learn.runs import graceful_stop

    with graceful_stop() as flag:
        yield flag


# settings added after sweeps were run, at the value that gives the earlier behaviour:
# a result.json without one was made with that value (path of keys -> value)
ADDED_SETTINGS: dict[tuple[str, ...], Any] = {
    ("config", "relearn_on"): ["COLLIDED"],
    ("config", "widen_on"): None,
    ("config", "values"): "s_r",
    ("config", "confirm"): 1,
    ("config", "fallback_on"): [],
    ("config", "widen_stuck"): 0,
    ("config", "cycles"): 1,
    ("config", "drop"): 0.2,
    ("config", "reference"): "previous",
    ("config", "judge_drop"): None,
    ("config", "consolidate"): False,
    # sweeps from before noise (issue 7) ran the deterministic simulator
    ("learn_config", "noise"): OFF_NOISE.to_dict(),
}


def with_added_settings(params: dict[str, Any]) -> dict[str, Any]:
    """A stored job's parameters with the settings added since at their earlier value,
    so that a sweep made before them resumes (any other difference still refuses it)."""
    out = json.loads(json.dumps(params))
    for path, value in ADDED_SETTINGS.items():
        d = out
        for key in path[:-1]:
            d = d.get(key) if isinstance(d, dict) else None
        if isinstance(d, dict) and path[-1] not in d:
            d[path[-1]] = value
    return out


def run_jobs(
    jobs: Sequence[Job],
    root: str | Path,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    describe: Callable[[dict[str, Any]], str] | None = None,
    log: Log | None = None,
) -> RunReport:
    """Run the unfinished ``jobs`` into ``root``; one line per finished job on ``log``.

    ``workers``: processes (default: the CPUs this process may use,
    ``recording.usable_cpus``, so ``taskset`` is honoured; 1 runs the jobs in this process).
    ``ray_address``: run the jobs as Ray tasks on that cluster instead ("local": start a
    local instance of ``workers`` CPUs); the folder must be on a file system the nodes share.
    A job's folder that holds a result.json made with other parameters is an error.
    """
    say = log if log is not None else (lambda m: print(m, file=sys.stderr, flush=True))
    root = Path(root).resolve()
    report = RunReport()
    pending: list[Job] = []
    if len({j.key for j in jobs}) != len(jobs):
        raise ExperimentError("two jobs share a folder")
    for job in jobs:
        path = root / job.key / RESULT
        rec = read_result(path)
        if rec is None:
            pending.append(job)
            continue
        mine = json.dumps(stored_params(job.params), sort_keys=True)
        stored = with_added_settings(rec.get("params") or {})
        if json.dumps(stored, sort_keys=True) != mine:
            theirs, now = stored, stored_params(job.params)
            diff = sorted(k for k in set(theirs) | set(now) if theirs.get(k) != now.get(k))
            raise ExperimentError(
                f"{path} was made with other settings ({', '.join(diff)}); "
                "use another output folder, or delete that job's folder"
            )
        report.results[job.key] = rec["result"]
        report.skipped.append(job.key)
        report.wall_time += float(rec.get("wall_time") or 0.0)
    if report.skipped:
        say(f"{len(report.skipped)} of {len(jobs)} jobs already finished in {root}: skipped")
    from navlearn.record.recorder import usable_cpus

    workers = max(1, min(workers or usable_cpus(), len(pending) or 1))
    total, n = len(pending), 0
    seen: set[str] = set()
    with _parent_stop() as parent_stop:

        def stop() -> bool:
            return report.stopped or parent_stop()

        if ray_address:
            outcomes = _ray(pending, str(root), workers, ray_address, stop)
        elif workers == 1:
            outcomes = _serial(pending, str(root), stop)
        else:
            outcomes = _pool(pending, str(root), workers, stop)
        for job, out in outcomes:
            seen.add(job.key)
            n += 1
            if isinstance(out, JobInterrupted | KeyboardInterrupt):
                report.interrupted.append(job.key)
                report.stopped = True
                say(f"[{n}/{total}] {job.key}: stopped (run the same command again to resume)")
            elif isinstance(out, BaseException):
                report.failed[job.key] = f"{type(out).__name__}: {out}"
                err = root / job.key / "error.txt"
                err.parent.mkdir(parents=True, exist_ok=True)
                err.write_text("".join(traceback.format_exception(out)))
                say(f"[{n}/{total}] {job.key}: FAILED {report.failed[job.key]} (see {err})")
            else:
                if not (root / job.key / RESULT).exists():  # a Ray node without the shared folder
                    write_json_atomic(root / job.key / RESULT, out)
                report.results[job.key] = out["result"]
                report.ran.append(job.key)
                report.wall_time += out["wall_time"]
                what = _describe(describe, out["result"])
                say(f"[{n}/{total}] {job.key}: {what} ({out['wall_time']:.0f} s)")
        report.stopped = report.stopped or parent_stop()
    report.not_run = [j.key for j in pending if j.key not in seen]
    return report


def _describe(describe: Callable[[dict[str, Any]], str] | None, result: dict[str, Any]) -> str:
    """A finished job's progress text; a summary that fails costs the line, not the sweep."""
    try:
        return describe(result) if describe else "done"
    except (KeyError, TypeError, ValueError, IndexError):
        return "done"


@dataclass
class Sweep:
    """A finished sweep: its folder, its jobs' results in job order, the first job's
    parameters (JSON-able: what the aggregates record) and the report."""

    root: Path
    results: list[dict[str, Any]]
    params: dict[str, Any]
    report: RunReport

    def publish(
        self,
        name: str,
        agg: dict[str, Any],
        markdown: Callable[[dict[str, Any], str], str],
        command: str,
    ) -> None:
        """``DIR/<name>.json`` and ``DIR/<name>.md`` (with the command and job time)."""
        write_json_atomic(self.root / f"{name}.json", agg)
        compute = f"Compute: {self.report.wall_time:.0f} s of job time, summed over the jobs."
        write_text_atomic(self.root / f"{name}.md", f"{markdown(agg, command)}\n{compute}\n")


def seed_jobs(
    name: str,
    fn: Callable[..., dict[str, Any]],
    seeds: Iterable[int],
    params: dict[str, Any],
    options: dict[str, Any] | None = None,
) -> list[Job]:
    """One job a seed, ``DIR/<name>/seed_S``: ``fn(seed=S, **params, **options)``."""
    return [Job(f"{name}/seed_{s}", fn, {"seed": s, **params}, dict(options or {})) for s in seeds]


def adapt_configs(config: Any, learn_config: Any) -> tuple[Any, Any]:
    """The adaptation and learning configurations, defaulted as ``navlearn adapt`` does
    (learning evaluates on as many trials as adaptation)."""
    from navlearn.adapt.sequence import AdaptConfig
    from navlearn.learn.learner import LearnConfig

    config = config or AdaptConfig()
    learn_config = learn_config or LearnConfig(eval_trials=config.eval_trials)
    if learn_config.noise is None:  # a sweep says its noise: the default unless given
        learn_config = replace(learn_config, noise=DEFAULT_NOISE)
    return config, learn_config


def _sweep(
    name: str,
    jobs: list[Job],
    out_dir: str | Path,
    workers: int | None,
    ray_address: str | None,
    describe: Callable[[dict[str, Any]], str],
    log: Log | None,
) -> Sweep:
    """Run a sweep's jobs; raise :class:`ExperimentIncomplete` unless every job finished."""
    root = Path(out_dir)
    made = not root.exists()
    root.mkdir(parents=True, exist_ok=True)
    try:
        report = run_jobs(
            jobs, root, workers=workers, ray_address=ray_address, describe=describe, log=log
        )
    except ExperimentError:  # e.g. no Ray cluster: leave no empty folder behind
        if made and not any(root.iterdir()):
            root.rmdir()
        raise
    if not report.complete:
        done = len(report.results)
        parts = [f"{name}: {done} of {len(jobs)} jobs finished"]
        if report.failed:
            parts.append(f"{len(report.failed)} failed ({', '.join(report.failed)})")
        if report.interrupted or report.not_run:
            parts.append(f"{len(report.interrupted) + len(report.not_run)} not finished")
        raise ExperimentIncomplete(
            "; ".join(parts) + f"; run the same command again to resume {root}", report
        )
    results = [report.results[j.key] for j in jobs]
    return Sweep(root, results, stored_params(jobs[0].params), report)


# ---------------------------------------------------------------------------------------
# statistics and formatting


def stats(values: Iterable[float | None]) -> dict[str, Any]:
    """Mean, sample standard deviation (ddof 1; None below 2 values), min, max and n of the
    values that are not None."""
    xs = [float(v) for v in values if v is not None]
    if not xs:
        return {"n": 0, "mean": None, "std": None, "min": None, "max": None}
    a = np.array(xs)
    return {
        "n": len(xs),
        "mean": float(a.mean()),
        "std": float(a.std(ddof=1)) if len(xs) > 1 else None,
        "min": float(a.min()),
        "max": float(a.max()),
    }


def _pct(x: float | None, digits: int = 1) -> str:
    return "-" if x is None else f"{100 * x:.{digits}f}"


def _pm(s: dict[str, Any], scale: float = 100.0, digits: int = 1) -> str:
    """``mean ± std`` of a stats dict (percent by default)."""
    if s["mean"] is None:
        return "-"
    m = f"{scale * s['mean']:.{digits}f}"
    return m if s["std"] is None else f"{m} ± {scale * s['std']:.{digits}f}"


def _pm_pct(s: dict[str, Any]) -> str:
    """A ratio's ``mean ± std %``, or ``-``."""
    return "-" if s["mean"] is None else f"{_pm(s, 100, 0)} %"


def _range(s: dict[str, Any], scale: float = 100.0, digits: int = 1) -> str:
    if s["min"] is None:
        return "-"
    return f"{scale * s['min']:.{digits}f}–{scale * s['max']:.{digits}f}"


def _seeds_text(seeds: Sequence[int]) -> str:
    s = list(seeds)
    if s == list(range(len(s))):
        return f"{len(s)} seed{'s' if len(s) != 1 else ''} (0..{len(s) - 1})"
    return f"seeds {', '.join(map(str, s))}"


# ---------------------------------------------------------------------------------------
# Table 2


def table2_job(
    out_dir: Path,
    *,
    seed: int,
    worlds: list[str],
    config: Any,
    learn_config: Any,
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """One seed of Table 2: the adaptation algorithm over ``worlds`` (navlearn.adapt.sequence)."""
    from navlearn.adapt.sequence import adapt

    return adapt(
        worlds,
        out_dir,
        seed=seed,
        config=config,
        learn_config=learn_config,
        should_stop=should_stop,
    )


# what each adaptation step of ``adapt`` reports, kept per seed
_STEP_KEYS = (
    "change_detected",
    "rs_p",
    "rs_c",
    "rs_d",
    "final",
    "trials",
    "s_r_initial",
    "s_r",
    "reached_rs_d",
)


def _in_sequence(names: list[str], sequence: list[str] | None) -> list[str]:
    """World ``names`` in the order of the ``sequence`` that was run (built-in names or
    world files): per-seed tables made before that order was kept had them sorted by
    name, which misplaced world files. ``names`` as they are if a file cannot be read."""
    from navlearn.sim.world import load_world

    try:
        order = list(dict.fromkeys(load_world(w).name for w in sequence or []))
    except (ValueError, OSError):
        return names
    return [w for w in order if w in names] + [w for w in names if w not in order]


def aggregate_table2(tables: list[dict[str, Any]], params: dict[str, Any]) -> dict[str, Any]:
    """Mean, std, min and max over seeds of every cell of Table 2, of |S_r|, and RS_d reached."""
    tables = sorted(tables, key=lambda t: t["seed"])
    policies = max((t["policies"] for t in tables), key=len)
    worlds = _in_sequence(max((t["worlds"] for t in tables), key=len), params.get("worlds"))

    def cell(t: dict[str, Any], p: str, w: str) -> float | None:
        if p not in t["policies"] or w not in t["worlds"]:
            return None
        return t["success"][t["policies"].index(p)][t["worlds"].index(w)]

    def step(t: dict[str, Any], i: int) -> dict[str, Any] | None:  # the step that made P_i
        return t["steps"][i - 1] if 0 < i <= len(t["steps"]) else None

    success = [[stats(cell(t, p, w) for t in tables) for w in worlds] for p in policies]
    s_r, adaptation = [], []
    for i, p in enumerate(policies):
        steps = [step(t, i) for t in tables]
        # |S_r| of the seeds that relearned (0 would only say "no relearning")
        s_r.append(
            None if i == 0 else stats(s["s_r"] if s and s.get("relearn") else None for s in steps)
        )
        if i == 0:
            continue
        per_seed = [
            {
                "seed": t["seed"],
                "relearned": bool(s and s.get("relearn")),
                **{k: (s or {}).get(k) for k in _STEP_KEYS},
            }
            for t, s in zip(tables, steps, strict=True)
        ]
        relearned = [x for x in per_seed if x["relearned"]]
        adaptation.append(
            {
                "policy": p,
                "world": worlds[i] if i < len(worlds) else None,
                "seeds": per_seed,
                "changes_detected": sum(bool(x["change_detected"]) for x in per_seed),
                "relearned": len(relearned),
                "reached_rs_d": sum(bool(x["reached_rs_d"]) for x in relearned),
                "rs_c": stats(x["rs_c"] for x in per_seed),
                "rs_d": stats(x["rs_d"] for x in relearned),
                "final": stats(x["final"] for x in relearned),
                "trials": stats(x["trials"] for x in relearned),
            }
        )
    return {
        "experiment": "table2",
        "seeds": [t["seed"] for t in tables],
        "params": {k: v for k, v in params.items() if k != "seed"},
        "policies": policies,
        "worlds": worlds,
        "success": success,
        "s_r": s_r,
        "mean": {
            "policies": policies,
            "worlds": worlds,
            "success": [[c["mean"] for c in row] for row in success],
        },
        "adaptation": adaptation,
        "per_seed": {
            str(t["seed"]): {
                "success": [[cell(t, p, w) for w in worlds] for p in policies],
                "s_r": t["s_r"],
            }
            for t in tables
        },
        "paper": PAPER_TABLE2,
    }


def _paper_cell(p: str, w: str) -> float | None:
    P = PAPER_TABLE2
    if p in P["policies"] and w in P["worlds"]:
        return P["success"][P["policies"].index(p)][P["worlds"].index(w)]
    return None


def table2_markdown(agg: dict[str, Any], command: str = "") -> str:
    """Table 2 beside the paper's: mean ± std over seeds / paper, in percent."""
    pol, wor = agg["policies"], agg["worlds"]
    prm = agg["params"]
    cfg = prm.get("config", {})
    out = [
        "# Table 2: success rate of each policy P_i on every world [%]",
        "",
        f"{_seeds_text(agg['seeds'])}. Each cell: our mean ± sample std over seeds, then the "
        "paper's value after the slash. Parentheses: a world P_i has not seen yet (j > i). "
        "Success rates on the fixed evaluation starts "
        f"({cfg.get('eval_trials', '?')} trials per cell).",
        "",
    ]
    if command:
        out += [f"Command: `{command}`", ""]
    out += [
        f"Budgets: learning in {wor[0]} until {_pct(cfg.get('rs'), 0)} % or "
        f"{cfg.get('learn_trials')} trials; application under the monitor "
        f"{cfg.get('min_apply')}..{cfg.get('apply_trials')} trials; relearning until RS_d "
        f"(beta {cfg.get('beta')}) or {cfg.get('relearn_trials')} trials.",
        "",
        "| policy | # of s in S_r | " + " | ".join(wor) + " |",
        "|---|---:|" + "---:|" * len(wor),
    ]
    for i, p in enumerate(pol):
        sr = agg["s_r"][i]
        psr = PAPER_TABLE2["s_r"][i] if i < len(PAPER_TABLE2["s_r"]) else None
        sr_txt = "-" if sr is None else f"{_pm(sr, 1, 0)} / {psr if psr is not None else '-'}"
        cells = []
        for j, w in enumerate(wor):
            ours = _pm(agg["success"][i][j])
            paper = _pct(_paper_cell(p, w))
            txt = f"{ours} / {paper}"
            cells.append(f"({txt})" if j > i else txt)
        out.append(f"| {p} | {sr_txt} | " + " | ".join(cells) + " |")
    out += [
        "",
        "Spread over seeds, min–max [%]:",
        "",
        "| policy | # of s in S_r | " + " | ".join(wor) + " |",
        "|---|---:|" + "---:|" * len(wor),
    ]
    for i, p in enumerate(pol):
        sr = agg["s_r"][i]
        cells = [_range(agg["success"][i][j]) for j in range(len(wor))]
        out.append(
            f"| {p} | {'-' if sr is None else _range(sr, 1, 0)} | " + " | ".join(cells) + " |"
        )
    out += [
        "",
        "Did each relearning reach its RS_d? (RS_d = RS_c + beta (RS_p - RS_c); per seed in "
        "`table2.json` under `adaptation`)",
        "",
        "| policy | world | change detected | relearned | reached RS_d | RS_c [%] | RS_d [%] "
        "| final [%] | relearning trials |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    n = len(agg["seeds"])
    for a in agg["adaptation"]:
        out.append(
            f"| {a['policy']} | {a['world']} | {a['changes_detected']}/{n} | "
            f"{a['relearned']}/{n} | {a['reached_rs_d']}/{a['relearned']} | {_pm(a['rs_c'])} | "
            f"{_pm(a['rs_d'])} | {_pm(a['final'])} | {_pm(a['trials'], 1, 0)} |"
        )
    return "\n".join(out) + "\n"


def run_table2(
    out_dir: str | Path,
    seeds: Iterable[int],
    *,
    worlds: Sequence[str] = WORLDS,
    config: Any = None,
    learn_config: Any = None,
    workers: int | None = None,
    ray_address: str | None = None,
    log: Log | None = None,
    command: str = "",
) -> dict[str, Any]:
    """Table 2 over seeds: per seed ``adapt(worlds, DIR/table2/seed_S, seed=S)``; then
    ``DIR/table2.json``, ``table2.md`` and ``table2.png``. The aggregate."""
    config, learn_config = adapt_configs(config, learn_config)
    seeds = list(seeds)
    params = {"worlds": list(worlds), "config": config, "learn_config": learn_config}
    jobs = seed_jobs("table2", table2_job, seeds, params)

    def describe(t: dict[str, Any]) -> str:
        last = t["success"][-1] if t["success"] else []
        return (
            f"{t['policies'][-1]} on "
            + "/".join(t["worlds"])
            + ": "
            + "/".join(_pct(v, 0) for v in last)
            + " %"
        )

    sweep = _sweep("table2", jobs, out_dir, workers, ray_address, describe, log)
    agg = aggregate_table2(sweep.results, sweep.params)
    sweep.publish("table2", agg, table2_markdown, command)
    heat = {
        **agg["mean"],
        "s_r": [None if x is None or x["mean"] is None else round(x["mean"]) for x in agg["s_r"]],
        "title": f"Table 2, mean of {len(seeds)} seed(s) [%]",
    }
    plot_table2(heat, sweep.root / "table2.png")
    return agg


# ---------------------------------------------------------------------------------------
# transfer: E2 from scratch vs. P1 + relearning (paper section 5: 5400 vs 1900 trials)


def transfer_job(
    out_dir: Path,
    *,
    seed: int,
    config: Any,
    learn_config: Any,
    scratch_trials: int,
    eval_every: int,
    worlds: list[str],
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """One seed: case 2 (the method: P1 from E1, applied in E2, relearned until RS_d) and
    case 1 (learning in E2 from scratch until the same rate R = RS_d); ``worlds`` is the
    pair (E1, E2)."""
    from navlearn.adapt.sequence import adapt, world_slug
    from navlearn.learn.runs import record_training
    from navlearn.replay.reader import open_recording
    from navlearn.sim.world import load_world

    stop = should_stop or (lambda: False)
    method = out_dir / "method"
    first, second = worlds
    table = adapt(
        [first, second],
        method,
        seed=seed,
        config=config,
        learn_config=learn_config,
        should_stop=should_stop,
    )
    if stop():
        return {}
    step = table["steps"][0]
    apply_res = open_recording(method / step["apply"]).result
    p1_on_e2 = table["success"][0][1]  # on the evaluation starts
    relearned = bool(step.get("relearn"))
    base = {
        "seed": seed,
        "rs_p": step.get("rs_p"),
        "rs_c": step["rs_c"],
        "rs_d": step.get("rs_d"),
        "relearned": relearned,
        "worlds": table["worlds"],
        "p1_success": table["success"][0],  # on both worlds' evaluation starts
        "p2_success": table["success"][1],
        "p1_trials": open_recording(method / f"01_learn_{world_slug(first)}.mcap").result["trials"],
        "apply_trials": apply_res["trials"],
    }
    if not relearned:  # no RS_d, so no R: P1 carried over unchanged, case 1 is not run
        why = "no collision, so S_r is empty" if step.get("change_detected") else "no change"
        return {
            **base,
            "target": None,
            "not_relearned": why,
            "scratch": None,
            "method": None,
            "ratio": None,
            "ratio_with_application": None,
        }
    rel = open_recording(method / step["relearn"]).result
    target = step["rs_d"]
    case2 = {
        "trials": step["trials"] if step["reached_rs_d"] else None,
        "trials_run": step["trials"],
        "reached": bool(step["reached_rs_d"]),
        "s_r": step["s_r"],
        "apply_trials": apply_res["trials"],
        "eval_every": rel["curve"][0]["trials"] if rel["curve"] else None,  # the relearning batch
        "curve": [{"trials": 0, "success_rate": p1_on_e2}]
        + [{"trials": c["trials"], "success_rate": c["success_rate"]} for c in rel["curve"]],
    }
    lcfg = replace(learn_config, eval_every=eval_every)
    scratch = record_training(
        second,
        out_dir / f"scratch_{load_world(second).name}.mcap",
        seed=seed,
        trials=scratch_trials,
        until=target,
        config=lcfg,
        force=True,
        should_stop=should_stop,
    )
    if stop() or scratch["interrupted"]:
        return {}
    rate = scratch["greedy_success_rate"]
    case1 = {
        "trials": scratch["trials"] if rate is not None and rate >= target else None,
        "trials_run": scratch["trials"],
        "reached": bool(rate is not None and rate >= target),
        "budget": scratch_trials,
        "curve": scratch["curve"],
    }
    ratio, ratio_app = transfer_ratios(case1, case2)
    return {
        **base,
        "target": target,
        "not_relearned": None,
        "scratch": case1,
        "method": case2,
        "ratio": ratio,
        "ratio_with_application": ratio_app,
    }


def transfer_ratios(
    scratch: dict[str, Any], method: dict[str, Any]
) -> tuple[float | None, float | None]:
    """Case 2's trials over case 1's, without and with case 2's application trials (None
    unless both cases reached R)."""
    if not scratch["trials"] or method["trials"] is None:
        return None, None
    return (
        method["trials"] / scratch["trials"],
        (method["trials"] + method["apply_trials"]) / scratch["trials"],
    )


def aggregate_transfer(results: list[dict[str, Any]], params: dict[str, Any]) -> dict[str, Any]:
    """Trials of both cases, their ratio per seed, mean and spread. Seeds whose P1 was not
    relearned (no RS_d, so no R) count in no trial figure."""
    rs = sorted(results, key=lambda r: r["seed"])
    ran = [r for r in rs if r["method"] is not None]
    paired = [r for r in ran if r["ratio"] is not None]  # both cases reached R

    def col(case: str, extra: str | None = None) -> list[float | None]:
        return [
            None
            if r[case]["trials"] is None
            else r[case]["trials"] + (r[case][extra] if extra else 0)
            for r in ran
        ]

    m1 = np.mean([r["scratch"]["trials"] for r in paired]) if paired else None
    m2 = np.mean([r["method"]["trials"] for r in paired]) if paired else None
    return {
        "experiment": "transfer",
        "seeds": [r["seed"] for r in rs],
        "params": {k: v for k, v in params.items() if k != "seed"},
        "relearned": len(ran),
        "not_relearned": {str(r["seed"]): r["not_relearned"] for r in rs if r["method"] is None},
        "target": stats(r["target"] for r in rs),
        "scratch_trials": stats(col("scratch")),
        "method_trials": stats(col("method")),
        "method_trials_with_application": stats(col("method", "apply_trials")),
        "scratch_reached": sum(r["scratch"]["reached"] for r in ran),
        "method_reached": sum(r["method"]["reached"] for r in ran),
        "ratio": stats(r["ratio"] for r in rs),
        "ratio_with_application": stats(r["ratio_with_application"] for r in rs),
        # over the seeds where both cases reached R
        "ratio_of_means": None if not paired else float(m2 / m1),
        "per_seed": rs,
        "paper": PAPER_TRANSFER,
    }


def _batch(agg: dict[str, Any]) -> str:
    sizes = {r["method"].get("eval_every") for r in agg["per_seed"] if r["method"]}
    return "/".join(str(x) for x in sorted(sizes, key=str)) or "?"


def transfer_markdown(agg: dict[str, Any], command: str = "") -> str:
    prm = agg["params"]
    cfg = prm.get("config", {})
    out = [
        "# Transfer: trials to a rate R in E2, from scratch (case 1) vs. P1 + relearning (case 2)",
        "",
        f"{_seeds_text(agg['seeds'])}. R is the RS_d the method computes in E2 (RS_c + beta "
        "(RS_p - RS_c)); case 1 learns in E2 from Q = 0 until its greedy rate first reaches "
        f"the same R (evaluated every {prm.get('eval_every')} trials, budget "
        f"{prm.get('scratch_trials')}); case 2 counts the relearning trials (evaluated after "
        f"every relearning batch of {_batch(agg)} trials); P1's own learning in E1 is not "
        "counted. Rates on the fixed evaluation starts.",
        "",
    ]
    if command:
        out += [f"Command: `{command}`", ""]
    out += [
        f"Budgets: P1 in E1 until {_pct(cfg.get('rs'), 0)} % or {cfg.get('learn_trials')} "
        f"trials; relearning at most {cfg.get('relearn_trials')} trials.",
        "",
        "| seed | RS_p [%] | RS_c [%] | R [%] | case 1: trials to R | case 2: relearning "
        "trials | + application trials | ratio case 2 / case 1 |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in agg["per_seed"]:
        c1, c2 = r["scratch"], r["method"]
        if c2 is None:
            out.append(
                f"| {r['seed']} | {_pct(r['rs_p'])} | {_pct(r['rs_c'])} | - | not run | "
                f"P1 not relearned ({r['not_relearned']}) | {r['apply_trials']} | - |"
            )
            continue
        t1 = str(c1["trials"]) if c1["reached"] else f"> {c1['trials_run']} (not reached)"
        t2 = str(c2["trials"]) if c2["reached"] else f"> {c2['trials_run']} (not reached)"
        ratio = "-" if r["ratio"] is None else f"{100 * r['ratio']:.0f} %"
        out.append(
            f"| {r['seed']} | {_pct(r['rs_p'])} | {_pct(r['rs_c'])} | {_pct(r['target'])} | "
            f"{t1} | {t2} | {c2['apply_trials']} | {ratio} |"
        )
    n = agg["relearned"]
    rom = agg["ratio_of_means"]
    out += [
        "",
        "| | ours | paper |",
        "|---|---:|---:|",
        f"| case 1, trials (mean ± std, seeds that reached R: {agg['scratch_reached']}/{n}) | "
        f"{_pm(agg['scratch_trials'], 1, 0)} | {PAPER_TRANSFER['scratch']} |",
        f"| case 2, trials (seeds that reached RS_d: {agg['method_reached']}/{n}) | "
        f"{_pm(agg['method_trials'], 1, 0)} | {PAPER_TRANSFER['method']} |",
        f"| ratio case 2 / case 1, mean ± std over seeds | {_pm_pct(agg['ratio'])} | "
        f"{100 * PAPER_TRANSFER['ratio']:.0f} % |",
        f"| ratio of the mean trials (seeds where both reached R) | "
        f"{'-' if rom is None else f'{100 * rom:.0f} %'} | "
        f"{100 * PAPER_TRANSFER['ratio']:.0f} % |",
        f"| ratio counting case 2's application trials too | "
        f"{_pm_pct(agg['ratio_with_application'])} | - |",
    ]
    return "\n".join(out) + "\n"


def run_transfer(
    out_dir: str | Path,
    seeds: Iterable[int],
    *,
    config: Any = None,
    learn_config: Any = None,
    scratch_trials: int = 20_000,
    eval_every: int = 100,
    worlds: Sequence[str] = ("E1", "E2"),
    workers: int | None = None,
    ray_address: str | None = None,
    log: Log | None = None,
    command: str = "",
) -> dict[str, Any]:
    """The transfer experiment over seeds: ``DIR/transfer/seed_S``, then ``transfer.json``,
    ``transfer.md`` and ``transfer.png`` (both learning curves of every seed). ``worlds``:
    the first world (where P1 is learned) and the second (paper: E1, E2)."""
    config, learn_config = adapt_configs(config, learn_config)
    seeds = list(seeds)
    params = {
        "config": config,
        "learn_config": learn_config,
        "scratch_trials": scratch_trials,
        "eval_every": eval_every,
        "worlds": list(worlds),
    }
    jobs = seed_jobs("transfer", transfer_job, seeds, params)

    def describe(r: dict[str, Any]) -> str:
        if r["method"] is None:
            return f"P1 not relearned in {r['worlds'][1]} ({r['not_relearned']})"
        t1 = r["scratch"]["trials"] if r["scratch"]["reached"] else f">{r['scratch']['trials_run']}"
        t2 = r["method"]["trials"] if r["method"]["reached"] else f">{r['method']['trials_run']}"
        ratio = "" if r["ratio"] is None else f" ({100 * r['ratio']:.0f} %)"
        return f"R {_pct(r['target'])} %: scratch {t1} trials, method {t2}{ratio}"

    sweep = _sweep("transfer", jobs, out_dir, workers, ray_address, describe, log)
    agg = aggregate_transfer(sweep.results, sweep.params)
    sweep.publish("transfer", agg, transfer_markdown, command)
    curves: dict[str, list[dict[str, Any]]] = {}
    for r in agg["per_seed"]:
        if r["method"] is None:  # not relearned: no case 1, no relearning curve
            continue
        curves[f"case 1: from scratch in {r['worlds'][1]} (seed {r['seed']})"] = r["scratch"][
            "curve"
        ]
        curves[f"case 2: P1 + relearning (seed {r['seed']})"] = r["method"]["curve"]
    if curves:
        plot_learning_curves(curves, sweep.root / "transfer.png", None)
    return agg


# ---------------------------------------------------------------------------------------
# features: paper Figure 4, the state-space selection sweep


def feature_spaces(
    images: Iterable[tuple[str, ...]] = IMAGE_SETS,
    ranges: Iterable[str | None] = RANGE_FEATURES,
    directions: Iterable[str | None] = DIRECTION_FEATURES,
) -> list[dict[str, Any]]:
    """Figure 4's spaces: every image set x range feature x direction feature (75 in all)."""
    return [
        {"image": list(img), "direction": d, "range": r}
        for img in images
        for r in ranges
        for d in directions
    ]


def space_features(space: dict[str, Any]) -> list[str]:
    """The features of a space, in the default spec's order: image, direction, range."""
    return [*space["image"], *(f for f in (space["direction"], space["range"]) if f)]


def space_name(space: dict[str, Any]) -> str:
    """A folder-safe name: ``g_x+g_h__theta_min__d_none``."""
    return "__".join(
        ["+".join(space["image"]), space["direction"] or "theta_none", space["range"] or "d_none"]
    )


def features_job(
    out_dir: Path,
    *,
    seed: int,
    space: dict[str, Any],
    world: str,
    trials: int,
    max_states: int,
    learn_config: Any,
    record: bool = True,
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """Learn in ``world`` for ``trials`` trials with one state space (``auto_spec``); the
    final greedy success rate on the evaluation starts, and the curve."""
    from navlearn.learn.learner import train
    from navlearn.learn.runs import record_training
    from navlearn.sim.world import load_world
    from navlearn.state.quantizer import auto_spec

    spec = auto_spec(space_features(space), max_states=max_states)
    w = load_world(world)
    if record:
        res = record_training(
            w,
            out_dir / f"learn_{w.name}.mcap",
            seed=seed,
            trials=trials,
            config=learn_config,
            spec=spec,
            force=True,
            should_stop=should_stop,
        )
        curve, done, final = res["curve"], res["trials"], res["greedy_success_rate"]
    else:
        tr = train(
            w, spec=spec, config=learn_config, seed=seed, trials=trials, should_stop=should_stop
        )
        curve, done = tr.curve, tr.trials
        final = None if math.isnan(tr.greedy_success_rate) else tr.greedy_success_rate
    tail = [c["success_rate"] for c in curve[-3:]]
    return {
        "seed": seed,
        "space": space,
        "name": space_name(space),
        "states": spec.n_states,
        "bins": {f.feature: f.bins for f in spec.features},
        "trials": done,
        "final": final,
        "tail_mean": float(np.mean(tail)) if tail else None,
        "curve": curve,
    }


def aggregate_features(results: list[dict[str, Any]], params: dict[str, Any]) -> dict[str, Any]:
    """Rank the spaces by their mean final rate; theta_min spaces against the others."""
    by_space: dict[str, list[dict[str, Any]]] = {}
    for r in sorted(results, key=lambda r: (r["name"], r["seed"])):
        by_space.setdefault(r["name"], []).append(r)
    spaces = []
    for name, rs in by_space.items():
        sp = rs[0]["space"]
        spaces.append(
            {
                "name": name,
                "image": sp["image"],
                "direction": sp["direction"],
                "range": sp["range"],
                "states": rs[0]["states"],
                "bins": rs[0]["bins"],
                "final": stats(r["final"] for r in rs),
                "tail_mean": stats(r["tail_mean"] for r in rs),
                "per_seed": {str(r["seed"]): r["final"] for r in rs},
            }
        )

    def mean(s: dict[str, Any]) -> float:
        return s["final"]["mean"] if s["final"]["mean"] is not None else -1.0

    spaces.sort(key=lambda s: (-mean(s), s["name"]))
    for s in spaces:  # tied spaces share a rank (1, 2, 2, 4): no order among equals
        s["rank"] = 1 + sum(mean(o) > mean(s) for o in spaces)

    def group(key: str, value: Any) -> dict[str, Any]:
        members = [s for s in spaces if s[key] == value]
        return {
            "spaces": len(members),
            "mean": stats(s["final"]["mean"] for s in members)["mean"],
            "best_rank": min((s["rank"] for s in members), default=None),
            "median_rank": float(np.median([s["rank"] for s in members])) if members else None,
        }

    dirs = sorted({s["direction"] for s in spaces}, key=lambda d: DIRECTION_FEATURES.index(d))
    rngs = sorted({s["range"] for s in spaces}, key=lambda d: RANGE_FEATURES.index(d))
    imgs = sorted({tuple(s["image"]) for s in spaces}, key=lambda i: IMAGE_SETS.index(i))
    by_dir = {str(d or "theta_none"): group("direction", d) for d in dirs}
    by_rng = {str(r or "d_none"): group("range", r) for r in rngs}
    by_img = {"+".join(i): group("image", list(i)) for i in imgs}
    tm = [s["final"]["mean"] for s in spaces if s["direction"] == "theta_min"]
    other = [s["final"]["mean"] for s in spaces if s["direction"] != "theta_min"]
    n_tm = len(tm)

    def gmean(d: str) -> float:
        return by_dir[d]["mean"] if by_dir[d]["mean"] is not None else -1.0

    best_dirs = [d for d in by_dir if gmean(d) == max(map(gmean, by_dir))]  # ties: all
    top = [s for s in spaces if s["rank"] == 1]
    return {
        "experiment": "features",
        "seeds": sorted({r["seed"] for r in results}),
        "params": {k: v for k, v in params.items() if k not in ("seed", "space")},
        "spaces": spaces,
        "by_direction": by_dir,
        "by_range": by_rng,
        "by_image": by_img,
        "theta_min": {
            "mean": float(np.mean(tm)) if tm else None,
            "others_mean": float(np.mean(other)) if other else None,
            "best_direction_features": best_dirs,
            "theta_min_best_direction": best_dirs == ["theta_min"],
            # every space tied for rank 1 holds theta_min
            "top_space_has_theta_min": bool(top)
            and all(s["direction"] == "theta_min" for s in top),
            # of the spaces ranked within the top n (n = the number of theta_min spaces)
            "in_top_n": sum(s["direction"] == "theta_min" and s["rank"] <= n_tm for s in spaces),
            "n": n_tm,
        },
    }


def _space_label(s: dict[str, Any]) -> str:
    return "{" + ", ".join(s["image"]) + "}"


def features_markdown(agg: dict[str, Any], command: str = "") -> str:
    prm = agg["params"]
    tm = agg["theta_min"]
    out = [
        "# Figure 4: success rate of each state space",
        "",
        f"{_seeds_text(agg['seeds'])}; every space learned in {prm.get('world')} for "
        f"{prm.get('trials')} trials with the same learner settings, quantised with "
        f"`auto_spec(features, max_states={prm.get('max_states')})`; final greedy success "
        f"rate on the fixed evaluation starts "
        f"({prm.get('learn_config', {}).get('eval_trials')} trials), mean ± sample std over "
        'seeds; "last 3" is the mean of the last three evaluations '
        f"(every {prm.get('learn_config', {}).get('eval_every')} trials), which wobbles less.",
        "",
    ]
    if command:
        out += [f"Command: `{command}`", ""]
    if tm["mean"] is not None:
        out += [
            f"**Finding.** Spaces with theta_min: mean {_pct(tm['mean'])} % against "
            f"{_pct(tm['others_mean'])} % for the others; the best direction feature on average "
            f"is {' = '.join(tm['best_direction_features'])}; {tm['in_top_n']} of the "
            f"{tm['n']} theta_min spaces rank within the top {tm['n']}; "
            f"the top-ranked space{'' if tm['top_space_has_theta_min'] else ' does not'} "
            f"hold{'s' if tm['top_space_has_theta_min'] else ''} theta_min. Paper: "
            '"feature vectors including theta_min show high success rates regardless of the '
            'range features".',
            "",
        ]
    out += [
        "| direction feature | spaces | mean final [%] | best rank | median rank |",
        "|---|---:|---:|---:|---:|",
    ]
    for d, g in agg["by_direction"].items():
        out.append(
            f"| {d} | {g['spaces']} | {_pct(g['mean'])} | {g['best_rank']} | {g['median_rank']} |"
        )
    out += ["", "| range feature | spaces | mean final [%] | best rank |", "|---|---:|---:|---:|"]
    for d, g in agg["by_range"].items():
        out.append(f"| {d} | {g['spaces']} | {_pct(g['mean'])} | {g['best_rank']} |")
    out += ["", "| image features | spaces | mean final [%] | best rank |", "|---|---:|---:|---:|"]
    for d, g in agg["by_image"].items():
        out.append(f"| {d} | {g['spaces']} | {_pct(g['mean'])} | {g['best_rank']} |")
    out += [
        "",
        "| rank | image | direction | range | states | final [%] | min–max | last 3 [%] |",
        "|---:|---|---|---|---:|---:|---:|---:|",
    ]
    for s in agg["spaces"]:
        out.append(
            f"| {s['rank']} | {_space_label(s)} | {s['direction'] or 'theta_none'} | "
            f"{s['range'] or 'd_none'} | {s['states']} | {_pm(s['final'])} | "
            f"{_range(s['final'])} | {_pm(s['tail_mean'])} |"
        )
    return "\n".join(out) + "\n"


def run_features(
    out_dir: str | Path,
    seeds: Iterable[int],
    *,
    spaces: Sequence[dict[str, Any]] | None = None,
    world: str = "E1",
    trials: int = 5000,
    max_states: int = 3060,
    learn_config: Any = None,
    record: bool = True,
    workers: int | None = None,
    ray_address: str | None = None,
    log: Log | None = None,
    command: str = "",
) -> dict[str, Any]:
    """Figure 4 over seeds: ``DIR/features/<space>/seed_S`` for every space (default all
    75), then ``features.json``, ``features.md`` and ``features.png``."""
    from navlearn.learn.learner import LearnConfig
    from navlearn.state.quantizer import auto_spec

    learn_config = learn_config or LearnConfig()
    if learn_config.noise is None:  # a sweep says its noise: the default unless given
        learn_config = replace(learn_config, noise=DEFAULT_NOISE)
    spaces = list(spaces) if spaces is not None else feature_spaces()
    for sp in spaces:
        auto_spec(space_features(sp), max_states=max_states)  # a bad space fails before any work
    seeds = list(seeds)
    jobs = [
        Job(
            f"features/{space_name(sp)}/seed_{s}",
            features_job,
            {
                "seed": s,
                "space": sp,
                "world": world,
                "trials": trials,
                "max_states": max_states,
                "learn_config": learn_config,
            },
            {"record": record},
        )
        for sp in spaces
        for s in seeds
    ]

    def describe(r: dict[str, Any]) -> str:
        return f"{r['states']} states, final {_pct(r['final'])} %"

    sweep = _sweep("features", jobs, out_dir, workers, ray_address, describe, log)
    agg = aggregate_features(sweep.results, sweep.params)
    sweep.publish("features", agg, features_markdown, command)
    plot_features(agg, sweep.root / "features.png")
    return agg


# ---------------------------------------------------------------------------------------
# baselines: naive transfer, and one policy per world (multi-module)


def baselines_job(
    out_dir: Path,
    *,
    seed: int,
    worlds: list[str],
    config: Any,
    learn_config: Any,
    naive_config: Any,
    record: bool = True,
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """One seed of both baselines over ``worlds``, each policy evaluated on every world.

    Naive transfer: N1 is learned in the first world (as ``adapt`` learns P1, so with the
    same seed N1 is P1), then N_i is unrestricted Q-learning from N_{i-1} in world i until
    RS or the relearning budget.
    One policy per world: M_w learned from scratch in world w until RS or the learning
    budget (M of the first world is N1).
    """
    from navlearn.adapt.sequence import record_evaluation
    from navlearn.learn.learner import evaluate
    from navlearn.learn.runs import load_policy, record_training
    from navlearn.sim.world import load_world

    stop = should_stop or (lambda: False)
    loaded = [load_world(w) for w in worlds]
    names = [w.name for w in loaded]

    def learn(i: int, label: str, file: str, **kw: Any) -> dict[str, Any]:
        res = record_training(loaded[i], out_dir / file, force=True, should_stop=should_stop, **kw)
        if stop() or res["interrupted"]:
            raise JobInterrupted(file)
        return {
            "label": label,
            "world": names[i],
            "file": file,
            "trials": res["trials"],
            "rate": res["greedy_success_rate"],
        }

    # learning from scratch exactly as adapt learns P1 (the same floor under RS's stop)
    floor = config.learn_min_trials
    errors: dict[str, str] = {}  # policies that could not be made (reported, not retried)
    scratch = {
        "trials": config.learn_trials,
        "until": config.rs,
        "config": learn_config,
        "min_trials": learn_config.epsilon_decay_trials if floor is None else floor,
    }
    naive = [learn(0, "N1", f"learn_{names[0]}.mcap", seed=seed, **scratch)]
    modules = [{**naive[0], "label": f"M_{names[0]}"}]
    for i in range(1, len(worlds)):
        naive.append(
            learn(
                i,
                f"N{i + 1}",
                f"naive_N{i + 1}_{names[i]}.mcap",
                seed=seed + 101 + i,
                trials=config.relearn_trials,
                until=config.rs,
                config=naive_config,
                init=out_dir / naive[-1]["file"],
            )
        )
        label = f"M_{names[i]}"
        try:
            modules.append(learn(i, label, f"module_{names[i]}.mcap", seed=seed, **scratch))
        except RuntimeError as exc:  # a world the learner cannot even start in: kept, reported
            errors[label] = f"{type(exc).__name__}: {exc}"
            modules.append(
                {
                    "label": label,
                    "world": names[i],
                    "file": None,
                    "trials": None,
                    "rate": None,
                    "error": errors[label],
                }
            )
    rates: dict[tuple[str, int], float] = {}  # N1 and M of the first world are one file

    def success(p: dict[str, Any], j: int) -> float | None:
        if p["file"] is None:
            return None
        if (p["file"], j) not in rates:
            if record:
                r = record_evaluation(
                    loaded[j],
                    out_dir / p["file"],
                    out_dir / f"eval_{p['label']}_{names[j]}.mcap",
                    p["label"],
                    config.eval_trials,
                    learn_config,
                )
                rates[(p["file"], j)] = r["success_rate"]
            else:
                pol = load_policy(out_dir / p["file"])
                ev = evaluate(pol.actions, loaded[j], pol.spec, learn_config, config.eval_trials)
                rates[(p["file"], j)] = ev["success_rate"]
            if stop():
                raise JobInterrupted(p["file"])
        return rates[(p["file"], j)]

    for p in naive + modules:
        p["success"] = [success(p, j) for j in range(len(worlds))]
    return {
        "seed": seed,
        "worlds": names,
        "naive": naive,
        "modules": modules,
        "q_table_bytes": int(load_policy(out_dir / naive[0]["file"]).q.nbytes),
        "errors": errors,
    }


def _total(values: Iterable[int | None]) -> int | None:
    """The sum, or None when a part is missing."""
    vs = list(values)
    return None if any(v is None for v in vs) else sum(vs)


def _last_row_cell(table: dict[str, Any], world: str, j: int) -> float | None:
    """The last policy's rate on ``world`` in a Table 2 (by name; by position if the
    table does not name it)."""
    names = table["worlds"]
    return table["success"][-1][names.index(world) if world in names else j]


def aggregate_baselines(
    results: list[dict[str, Any]],
    params: dict[str, Any],
    method: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Success of each final policy on every world, and memory, for the method (from the
    table2 results of the same seeds, when given) and both baselines."""
    rs = sorted(results, key=lambda r: r["seed"])
    worlds = rs[0]["worlds"]
    n = len(worlds)

    def matrix(group: str) -> list[list[dict[str, Any]]]:
        return [[stats(r[group][i]["success"][j] for r in rs) for j in range(n)] for i in range(n)]

    q = rs[0]["q_table_bytes"]
    systems: dict[str, dict[str, Any]] = {}
    if method:
        ms = sorted(method, key=lambda t: t["seed"])
        systems["method"] = {
            "final": [stats(_last_row_cell(t, worlds[j], j) for t in ms) for j in range(n)],
            "tables": 1,
            "q_bytes": q,
            "trials": None,
            "note": "P_n of the table2 experiment, same seeds",
        }
    systems["naive"] = {
        "final": [stats(r["naive"][-1]["success"][j] for r in rs) for j in range(n)],
        "tables": 1,
        "q_bytes": q,
        "trials": stats(_total(p["trials"] for p in r["naive"]) for r in rs),
        "note": f"N{n}: Q-learning from the previous policy in each new world",
    }
    systems["multi-module"] = {
        "final": [stats(r["modules"][j]["success"][j] for r in rs) for j in range(n)],
        "tables": n,
        "q_bytes": n * q,
        "trials": stats(_total(p["trials"] for p in r["modules"]) for r in rs),
        "note": "the module of each world on its own world (the world is assumed known)",
    }
    return {
        "experiment": "baselines",
        "seeds": [r["seed"] for r in rs],
        "params": {k: v for k, v in params.items() if k != "seed"},
        "worlds": worlds,
        "naive": {
            "policies": [p["label"] for p in rs[0]["naive"]],
            "success": matrix("naive"),
            "trials": [stats(r["naive"][i]["trials"] for r in rs) for i in range(n)],
            "rate": [stats(r["naive"][i]["rate"] for r in rs) for i in range(n)],
        },
        "modules": {
            "policies": [p["label"] for p in rs[0]["modules"]],
            "success": matrix("modules"),
            "trials": [stats(r["modules"][i]["trials"] for r in rs) for i in range(n)],
            "rate": [stats(r["modules"][i]["rate"] for r in rs) for i in range(n)],
        },
        "systems": systems,
        "method_included": bool(method),
        "errors": {str(r["seed"]): r["errors"] for r in rs if r.get("errors")},
        "per_seed": rs,
    }


def baselines_markdown(agg: dict[str, Any], command: str = "") -> str:
    wor = agg["worlds"]
    prm = agg["params"]
    cfg = prm.get("config", {})
    out = [
        "# Baselines: what each approach keeps of earlier worlds, and its memory",
        "",
        f"{_seeds_text(agg['seeds'])}; success rates [%] on the fixed evaluation starts "
        f"({cfg.get('eval_trials')} trials per cell), mean ± sample std over seeds.",
        "",
    ]
    if command:
        out += [f"Command: `{command}`", ""]
    out += [
        f"Budgets: learning from scratch until {_pct(cfg.get('rs'), 0)} % or "
        f"{cfg.get('learn_trials')} trials; naive transfer until {_pct(cfg.get('rs'), 0)} % or "
        f"{cfg.get('relearn_trials')} trials per world, with the relearning's exploration "
        "(no start curriculum, epsilon "
        f"{prm.get('naive_config', {}).get('epsilon_start')} -> "
        f"{prm.get('naive_config', {}).get('epsilon_end')}) but no restriction to S_r and S_u.",
        "",
        "## The final policy of each approach on every world",
        "",
        "| approach | Q-tables kept | memory [bytes] | learning trials | " + " | ".join(wor) + " |",
        "|---|---:|---:|---:|" + "---:|" * len(wor),
    ]
    for name, s in agg["systems"].items():
        trials = "see table2" if s["trials"] is None else _pm(s["trials"], 1, 0)
        out.append(
            f"| {name} | {s['tables']} | {s['q_bytes']:,} | {trials} | "
            + " | ".join(_pm(c) for c in s["final"])
            + " |"
        )
    out.append("")
    for name, s in agg["systems"].items():
        out.append(f"- {name}: {s['note']}.")
    for seed, errs in agg.get("errors", {}).items():
        for label, msg in errs.items():
            out.append(
                f"- **{label} could not be learned** (seed {seed}): {msg}. To redo it, "
                f"delete baselines/seed_{seed} and run this command again."
            )
    if not agg["method_included"]:
        out += [
            "",
            "The method's row is missing: run `navlearn experiment table2` with the same -o "
            "and --seeds, then this command again.",
        ]
    for key, title in (("naive", "Naive transfer"), ("modules", "One policy per world")):
        g = agg[key]
        out += [
            "",
            f"## {title}: every policy on every world",
            "",
            "| policy | learned in | trials | " + " | ".join(wor) + " |",
            "|---|---|---:|" + "---:|" * len(wor),
        ]
        for i, p in enumerate(g["policies"]):
            cells = [_pm(g["success"][i][j]) for j in range(len(wor))]
            if key == "naive":
                cells = [f"({c})" if j > i else c for j, c in enumerate(cells)]
            out.append(
                f"| {p} | {wor[i]} | {_pm(g['trials'][i], 1, 0)} | " + " | ".join(cells) + " |"
            )
    return "\n".join(out) + "\n"


def run_baselines(
    out_dir: str | Path,
    seeds: Iterable[int],
    *,
    worlds: Sequence[str] = WORLDS,
    config: Any = None,
    learn_config: Any = None,
    naive_config: Any = None,
    record: bool = True,
    workers: int | None = None,
    ray_address: str | None = None,
    log: Log | None = None,
    command: str = "",
) -> dict[str, Any]:
    """Both baselines over seeds (``DIR/baselines/seed_S``); ``baselines.json`` and ``.md``,
    with the method's final policy beside them when ``DIR/table2`` holds the same seeds."""
    from navlearn.adapt.relearn import RELEARN_CONFIG

    config, learn_config = adapt_configs(config, learn_config)
    # the relearning's exploration and evaluation cadence, without its restriction
    naive_config = naive_config or replace(
        RELEARN_CONFIG, eval_every=250, eval_trials=config.eval_trials
    )
    seeds = list(seeds)
    params = {
        "worlds": list(worlds),
        "config": config,
        "learn_config": learn_config,
        "naive_config": naive_config,
    }
    jobs = seed_jobs("baselines", baselines_job, seeds, params, {"record": record})

    def describe(r: dict[str, Any]) -> str:
        last = r["naive"][-1]["success"]
        own = [m["success"][j] for j, m in enumerate(r["modules"])]
        return (
            "naive "
            + "/".join(_pct(v, 0) for v in last)
            + " %, modules "
            + "/".join(_pct(v, 0) for v in own)
            + " %"
        )

    sweep = _sweep("baselines", jobs, out_dir, workers, ray_address, describe, log)
    method = []
    for s in seeds:
        rec = read_result(sweep.root / "table2" / f"seed_{s}" / RESULT)
        if rec is None or rec["params"].get("worlds") != list(worlds):
            method = []
            break
        method.append(rec["result"])
    agg = aggregate_baselines(sweep.results, sweep.params, method)
    sweep.publish("baselines", agg, baselines_markdown, command)
    return agg
