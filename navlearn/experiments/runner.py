"""The job runner: resumable sweeps of jobs, run in this process, a process pool or Ray.

A sweep is a list of :class:`Job` s, one per seed x configuration. A job is a call of a
top-level function with picklable parameters; it writes everything it makes into its own
folder under the sweep's folder and, when it has finished, ``result.json`` (written to a
temporary file, then renamed, so it exists only whole). A job whose ``result.json``
exists is skipped, so an interrupted sweep runs only what is unfinished; one made with
other parameters (:func:`stored_params`, :data:`ADDED_SETTINGS`) is refused. Jobs run in
the calling process (one worker), in a local process pool, or as Ray tasks on a cluster;
every job draws all its randomness from its own seed, so the results do not depend on
where, or in what order, the jobs ran. Ctrl-C or SIGTERM stops the running jobs after
their current trial.

This module knows no experiment: the experiments (table2, transfer, features,
baselines) import it, never the other way.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict

from navlearn.jsonvalues import jsonable
from navlearn.learn.runs import graceful_stop
from navlearn.record import recorder
from navlearn.sim.noise import OFF as OFF_NOISE
from navlearn.validate import printable

RESULT = "result.json"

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
        """Every job finished (ran, or was found finished)."""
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
        d = _holder(out, path)
        if d is not None:
            d.pop(path[-1], None)
    return out


def _holder(params: dict[str, Any], path: tuple[str, ...]) -> dict[str, Any] | None:
    """The dict of ``params`` that holds the setting at ``path`` (a path of keys), or None
    when a part of the path is not there."""
    d: Any = params
    for key in path[:-1]:
        d = d.get(key) if isinstance(d, dict) else None
    return d if isinstance(d, dict) else None


# settings added after sweeps were run, at the value that gives the earlier behaviour:
# a result.json without one was made with that value (path of keys -> value). The
# method's settings became sections in 0.2 (run files): a sweep made before does not resume
ADDED_SETTINGS: dict[tuple[str, ...], Any] = {
    # sweeps from before noise (issue 7) ran the deterministic simulator
    ("learn_config", "noise"): OFF_NOISE.to_dict(),
}


def with_added_settings(params: dict[str, Any]) -> dict[str, Any]:
    """A stored job's parameters with the settings added since at their earlier value,
    so that a sweep made before them resumes (any other difference still refuses it)."""
    out = json.loads(json.dumps(params))
    for path, value in ADDED_SETTINGS.items():
        d = _holder(out, path)
        if d is not None and path[-1] not in d:
            d[path[-1]] = value
    return out


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON to a temporary file beside ``path``, then rename it over ``path``."""
    write_text_atomic(path, json.dumps(jsonable(data), indent=1, sort_keys=True) + "\n")


def write_text_atomic(path: Path, text: str) -> None:
    """Write text to a temporary file beside ``path``, then rename it over ``path``."""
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


def _parent_asks() -> bool:
    """In a pool worker: the parent has set the stop event."""
    return _STOP_EVENT is not None and _STOP_EVENT.is_set()


@contextmanager
def _stop_requests(
    also: Callable[[], bool] = lambda: False,
) -> Iterator[Callable[[], bool]]:
    """``should_stop``: a SIGINT/SIGTERM in this process (handled only on the main
    thread, the one Python delivers signals to), or ``also``."""
    if threading.current_thread() is not threading.main_thread():
        yield also
        return
    with graceful_stop() as flag:
        yield lambda: flag() or also()


def execute(job: Job, root: str) -> dict[str, Any]:
    """Run one job into ``root/job.key`` and write its result.json; the record written."""
    out = Path(root) / job.key
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with _stop_requests(_parent_asks) as should_stop:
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
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        if address and all(c.isalnum() or c in "._-" for c in address):
            return  # "auto", "local", a cluster name...: Ray's own lookup
        raise ExperimentError(
            f"--ray {printable(address)}: an address is auto, local, a cluster name, "
            f"HOST:PORT or ray://HOST:PORT {_RAY_HINT}"
        )
    if not 0 < int(port) < 65536 or not all(c.isalnum() or c in ".-[]:" for c in host):
        raise ExperimentError(f"--ray {printable(address)}: not a host and port {_RAY_HINT}")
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
        import ray  # lazy: a heavy import, and an optional dependency only --ray needs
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
    ``recorder.usable_cpus``, so ``taskset`` is honoured; 1 runs the jobs in this process).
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
    workers = max(1, min(workers or recorder.usable_cpus(), len(pending) or 1))
    total, n = len(pending), 0
    seen: set[str] = set()
    with _stop_requests() as parent_stop:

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
    command: str = ""
    """the command line that ran it, for the reports ("" names none)"""

    def publish(
        self, name: str, agg: dict[str, Any], markdown: Callable[[dict[str, Any], str], str]
    ) -> None:
        """``DIR/<name>.json`` and ``DIR/<name>.md`` (with the command and job time).

        The JSON holds neither wall-clock times nor absolute paths (a job's result.json
        adds its wall time, the ``.md`` a compute-time line), so two runs of the same
        sweep, however they ran, write the same JSON."""
        write_json_atomic(self.root / f"{name}.json", agg)
        compute = f"Compute: {self.report.wall_time:.0f} s of job time, summed over the jobs."
        write_text_atomic(self.root / f"{name}.md", f"{markdown(agg, self.command)}\n{compute}\n")


class SweepOptions(TypedDict, total=False):
    """Where a sweep's jobs run and what its reports name: the keyword arguments every
    ``run_<experiment>`` takes besides its own, passed on to :func:`run_sweep`."""

    workers: int | None
    """processes (default: the CPUs this process may use; 1: the jobs run in this one)"""
    ray_address: str | None
    """run the jobs as Ray tasks on that cluster ("local": a local instance)"""
    log: Log | None
    """one line per finished job (default: stderr)"""
    command: str
    """the command line, written into the Markdown report"""


def seed_jobs(
    name: str,
    fn: Callable[..., dict[str, Any]],
    seeds: Iterable[int],
    params: dict[str, Any],
    options: dict[str, Any] | None = None,
) -> list[Job]:
    """One job a seed, ``DIR/<name>/seed_S``: ``fn(seed=S, **params, **options)``."""
    return [Job(f"{name}/seed_{s}", fn, {"seed": s, **params}, dict(options or {})) for s in seeds]


def run_sweep(
    name: str,
    jobs: list[Job],
    out_dir: str | Path,
    describe: Callable[[dict[str, Any]], str],
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    log: Log | None = None,
    command: str = "",
) -> Sweep:
    """Run a sweep's jobs into ``out_dir`` (:func:`run_jobs`; ``describe`` a finished
    job's result in its progress line); raise :class:`ExperimentIncomplete` unless every
    job finished. ``command``: the command line its reports name."""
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
    return Sweep(root, results, stored_params(jobs[0].params), report, command)
