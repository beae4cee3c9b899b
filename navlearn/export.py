"""Recordings as Arrow tables and Parquet files: one row per decision, one per episode.

For the tools people already know (pandas, polars, DuckDB, a notebook), as LeRobot and
Hugging Face datasets store episodes. :func:`decision_batches` turns a recording's
episodes (read with the batch sensor reader, :mod:`navlearn.replay_columns`) into Arrow
record batches of at most ``rows`` decisions each, so a recording of any size is
converted in bounded memory; :func:`export_parquet` writes them as row groups, one
Parquet file for any number of recordings. The columns and their types are fixed
(:data:`DECISION_SCHEMA`, :data:`EPISODE_SCHEMA`; docs/recording.md lists them), whatever
the recording holds, so that two exports concatenate. The Parquet file's key-value
metadata ``navlearn`` is JSON: every recording's ``navlearn`` metadata (lineage
included), its result, and whether it was cut off.

A cut-off recording exports the episodes that ended before the cut, as every navlearn
reader does, and its entry in the metadata says ``"truncated": true``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from navlearn import __version__
from navlearn import messages as m
from navlearn.errors import RecordingError
from navlearn.replay import Episode, Recording, open_recording
from navlearn.sensors import N_SONAR

ROWS_PER_GROUP = 1 << 17  # decisions per record batch / Parquet row group (~20 MB in memory)
METADATA_KEY = b"navlearn"
SCHEMA_VERSION = 1  # of the columns below; raised when a column changes

_MODE = pa.dictionary(pa.int8(), pa.string())
_OUTCOME = pa.dictionary(pa.int8(), pa.string())
_NAME = pa.dictionary(pa.int32(), pa.string())
MODE_NAMES = [n.removeprefix("MODE_") for n in m.MODES]  # by code: UNSPECIFIED, POLICY, ...
OUTCOME_NAMES = [n.removeprefix("OUTCOME_") for n in m.OUTCOMES]

DECISION_SCHEMA = pa.schema(
    [
        pa.field("recording", _NAME, False),  # the file name of the recording
        pa.field("episode", pa.int32(), False),  # the episode's index in its recording
        pa.field("step", pa.int32(), False),  # the decision's index in its episode
        pa.field("t", pa.float64(), False),  # s, the decision's start on the file's clock
        pa.field("state", pa.int32(), False),
        pa.field("action", pa.int8(), False),  # 0..8, robot.ACTION_NAMES
        pa.field("mode", _MODE, False),  # POLICY, GREEDY or EXPLORE
        pa.field("learned", pa.bool_(), False),  # a Q-update was applied
        pa.field("reward", pa.float64(), False),
        pa.field("next_state", pa.int32(), False),
        pa.field("terminated", pa.bool_(), False),
        pa.field("truncated", pa.bool_(), False),
        pa.field("x", pa.float64(), False),  # m, the true pose at the decision's start
        pa.field("y", pa.float64(), False),
        pa.field("heading", pa.float64(), False),  # rad
        # m, what the sonar sensed (recorded at float32 precision, so stored exactly)
        *[pa.field(f"sonar_{i}", pa.float32(), False) for i in range(N_SONAR)],
        pa.field("visible", pa.bool_(), False),  # the camera sees the target
        pa.field("g_x", pa.float64(), False),  # -1 left .. 1 right edge of the image
        pa.field("g_h", pa.float64(), False),  # the target's image height / image height
        pa.field("side", pa.int8(), False),  # +1 target to the left, -1 to the right
        pa.field("outcome", _OUTCOME, False),  # the episode's outcome
        pa.field("seed", pa.uint64(), False),  # the episode's reset seed
        pa.field("steps", pa.int32(), False),  # the episode's decisions (step < steps)
    ]
)

EPISODE_SCHEMA = pa.schema(
    [
        pa.field("recording", _NAME, False),
        pa.field("index", pa.int32(), False),
        pa.field("world", pa.string(), False),
        pa.field("seed", pa.uint64(), False),
        pa.field("outcome", _OUTCOME, False),
        pa.field("steps", pa.int32(), False),  # decisions
        pa.field("ticks", pa.int32(), False),  # sensing periods
        pa.field("duration", pa.float64(), False),  # s
        pa.field("start_x", pa.float64(), False),  # m
        pa.field("start_y", pa.float64(), False),
        pa.field("start_heading", pa.float64(), False),  # rad
        pa.field("end_x", pa.float64(), False),
        pa.field("end_y", pa.float64(), False),
        pa.field("end_heading", pa.float64(), False),
        pa.field("terminated", pa.bool_(), False),
        pa.field("truncated", pa.bool_(), False),
        pa.field("phase", pa.string(), False),  # learning, application or relearning
    ]
)


@dataclass
class ExportStats:
    """What was exported from one recording."""

    file: str
    episodes: int = 0
    decisions: int = 0
    truncated: bool = False


@dataclass
class ExportResult:
    """What :func:`export_parquet` wrote."""

    output: str
    episodes_output: str | None
    recordings: list[ExportStats] = field(default_factory=list)
    row_groups: int = 0
    seconds: float = 0.0

    @property
    def decisions(self) -> int:
        return sum(r.decisions for r in self.recordings)

    @property
    def episodes(self) -> int:
        return sum(r.episodes for r in self.recordings)


def _dictionary(codes: np.ndarray, names: list[str], index: pa.DataType) -> pa.Array:
    """A dictionary array over all of ``names`` (so every batch has the same dictionary)."""
    return pa.DictionaryArray.from_arrays(
        pa.array(codes, index), pa.array(names, pa.string()), safe=False
    )


def _concat(eps: list[Episode], name: str) -> np.ndarray:
    parts = [getattr(e, name) for e in eps]
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def _decisions_batch(name: str, eps: list[Episode]) -> pa.RecordBatch:
    """The decisions of ``eps`` (with sensors) as one record batch of DECISION_SCHEMA."""
    steps = np.fromiter((e.steps for e in eps), np.int64, len(eps))
    n = int(steps.sum())
    ends = np.cumsum(steps)
    starts = ends - steps
    step = np.arange(n, dtype=np.int32) - np.repeat(starts, steps).astype(np.int32)
    last = np.zeros(n, bool)
    last[ends[steps > 0] - 1] = True

    def per_episode(values: Sequence[Any], dtype: Any) -> np.ndarray:
        return np.repeat(np.asarray(values, dtype=dtype), steps)

    term = per_episode([e.terminated for e in eps], bool) & last
    trunc = per_episode([e.truncated for e in eps], bool) & last
    outcome = per_episode([OUTCOME_NAMES.index(e.outcome) for e in eps], np.int8)
    pose = _concat(eps, "pose")
    sonar = _concat(eps, "sonar").astype(np.float32)
    cam = _concat(eps, "camera")
    modes = _concat(eps, "modes")
    if n and (modes.min() < 0 or modes.max() >= len(MODE_NAMES)):
        raise RecordingError(f"{name}: an action mode outside {MODE_NAMES}")
    columns = [
        pa.DictionaryArray.from_arrays(
            pa.array(np.zeros(n, np.int32)), pa.array([name]), safe=False
        ),
        pa.array(per_episode([e.index for e in eps], np.int32)),
        pa.array(step),
        pa.array(_concat(eps, "t")),
        pa.array(_concat(eps, "states").astype(np.int32)),
        pa.array(_concat(eps, "actions").astype(np.int8)),
        _dictionary(modes.astype(np.int8), MODE_NAMES, pa.int8()),
        pa.array(_concat(eps, "learned")),
        pa.array(_concat(eps, "rewards")),
        pa.array(_concat(eps, "next_states").astype(np.int32)),
        pa.array(term),
        pa.array(trunc),
        pa.array(np.ascontiguousarray(pose[:, 0])),
        pa.array(np.ascontiguousarray(pose[:, 1])),
        pa.array(np.ascontiguousarray(pose[:, 2])),
        *[pa.array(np.ascontiguousarray(sonar[:, i])) for i in range(N_SONAR)],
        pa.array(cam[:, 0] != 0),
        pa.array(np.ascontiguousarray(cam[:, 1])),
        pa.array(np.ascontiguousarray(cam[:, 2])),
        pa.array(cam[:, 3].astype(np.int8)),
        _dictionary(outcome, OUTCOME_NAMES, pa.int8()),
        pa.array(per_episode([e.seed for e in eps], np.uint64)),
        pa.array(np.repeat(steps.astype(np.int32), steps)),
    ]
    return pa.RecordBatch.from_arrays(columns, schema=DECISION_SCHEMA)


def _episodes_batch(name: str, phase: str, eps: list[Episode]) -> pa.RecordBatch:
    """``eps`` as one record batch of EPISODE_SCHEMA."""
    k = len(eps)

    def col(f: Any, dtype: Any) -> pa.Array:
        return pa.array(np.fromiter((f(e) for e in eps), dtype, k))

    columns = [
        pa.DictionaryArray.from_arrays(
            pa.array(np.zeros(k, np.int32)), pa.array([name]), safe=False
        ),
        col(lambda e: e.index, np.int32),
        pa.array([e.world for e in eps], pa.string()),
        col(lambda e: e.seed, np.uint64),
        _dictionary(
            np.fromiter((OUTCOME_NAMES.index(e.outcome) for e in eps), np.int8, k),
            OUTCOME_NAMES,
            pa.int8(),
        ),
        col(lambda e: e.steps, np.int32),
        col(lambda e: e.ticks, np.int32),
        col(lambda e: e.duration, np.float64),
        *[col(lambda e, i=i: e.start_pose[i], np.float64) for i in range(3)],
        *[col(lambda e, i=i: e.end_pose[i], np.float64) for i in range(3)],
        col(lambda e: e.terminated, bool),
        col(lambda e: e.truncated, bool),
        pa.array([phase] * k, pa.string()),
    ]
    return pa.RecordBatch.from_arrays(columns, schema=EPISODE_SCHEMA)


def recording_metadata(rec: Recording, truncated: bool | None = None) -> dict[str, Any]:
    """One recording's entry in the exported file's ``navlearn`` metadata."""
    return {
        "file": rec.path.name,
        "path": str(rec.path),
        "phase": rec.phase,
        "world": rec.world,
        "truncated": rec.truncated if truncated is None else truncated,
        "metadata": rec.metadata,  # the recording's own: seed, spec, parent, lineage, RS_*
        "result": rec.result,
    }


def file_metadata(entries: list[dict[str, Any]]) -> dict[bytes, bytes]:
    """The exported file's schema metadata (``pyarrow.parquet.read_schema(f).metadata``)."""
    doc = {"navlearn": __version__, "schema_version": SCHEMA_VERSION, "recordings": entries}
    return {METADATA_KEY: json.dumps(doc).encode()}


def decision_batches(
    rec: Recording,
    stats: ExportStats | None = None,
    rows: int = ROWS_PER_GROUP,
    episodes_out: list[pa.RecordBatch] | None = None,
) -> Iterator[pa.RecordBatch]:
    """Record batches of DECISION_SCHEMA, about ``rows`` decisions each (whole episodes),
    in the recording's order; the episodes' rows go to ``episodes_out`` when given."""
    name = rec.path.name
    stats = stats if stats is not None else ExportStats(str(rec.path))
    queue: list[Episode] = []
    queued = 0

    def flush() -> pa.RecordBatch:
        nonlocal queue, queued
        batch = _decisions_batch(name, queue)
        if episodes_out is not None:
            episodes_out.append(_episodes_batch(name, rec.phase, queue))
        queue, queued = [], 0
        return batch

    for ep in rec.episodes(sensors=True):
        queue.append(ep)
        queued += ep.steps
        stats.episodes += 1
        stats.decisions += ep.steps
        if queued >= rows:
            yield flush()
    if queue:
        yield flush()
    stats.truncated = rec.truncated


def to_arrow(rec: Recording) -> pa.Table:
    """All decisions of ``rec`` as one table (DECISION_SCHEMA; in memory: for big files
    use :func:`decision_batches` or :func:`export_parquet`)."""
    batches = list(decision_batches(rec))
    meta = file_metadata([recording_metadata(rec)])
    return pa.Table.from_batches(batches, DECISION_SCHEMA).replace_schema_metadata(meta)


def episodes_table(rec: Recording) -> pa.Table:
    """One row per complete episode of ``rec`` (EPISODE_SCHEMA), from ``/episode`` alone."""
    queue: list[Episode] = []
    batches: list[pa.RecordBatch] = []
    for ep in rec.episodes():
        queue.append(ep)
        if len(queue) >= ROWS_PER_GROUP:
            batches.append(_episodes_batch(rec.path.name, rec.phase, queue))
            queue = []
    if queue:
        batches.append(_episodes_batch(rec.path.name, rec.phase, queue))
    meta = file_metadata([recording_metadata(rec)])
    return pa.Table.from_batches(batches, EPISODE_SCHEMA).replace_schema_metadata(meta)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def export_parquet(
    recordings: Sequence[str | Path],
    output: str | Path,
    *,
    episodes_output: str | Path | None = None,
    force: bool = False,
    rows: int = ROWS_PER_GROUP,
    compression: str = "zstd",
) -> ExportResult:
    """Write the decisions of ``recordings`` to ``output`` (Parquet, a row group per about
    ``rows`` decisions) and, when given, their episodes to ``episodes_output``.

    Every input is opened (and so checked) before anything is written; no output may be
    an input or the other output; an existing output needs ``force``. Each output is
    written to a temporary file beside it and renamed into place at the end, so a failed
    export leaves no half-written file.
    """
    import time

    t0 = time.perf_counter()
    out = Path(output)
    eout = Path(episodes_output) if episodes_output is not None else None
    if not recordings:
        raise RecordingError("export: no recording given")
    recs = [open_recording(p) for p in recordings]
    outputs = [out] + ([eout] if eout is not None else [])
    if eout is not None and (eout == out or _same_file(eout, out)):
        raise RecordingError(f"{eout}: the episodes table and the decisions table are one file")
    for o in outputs:
        for r in recs:
            if o.resolve() == r.path.resolve() or _same_file(o, r.path):
                raise RecordingError(f"{o}: is an input recording; write the export elsewhere")
        if o.exists() and not force:
            raise FileExistsError(f"{o} exists (use --force to overwrite)")
        if o.is_dir():
            raise RecordingError(f"{o}: is a directory")
    for o in outputs:
        o.parent.mkdir(parents=True, exist_ok=True)
    # The schema metadata is written with the schema, before the rows: it says which
    # recordings are cut off as opening them found it (a cut). A damaged chunk is found
    # only when read; then the export runs once more with that known.
    truncated = [r.truncated for r in recs]
    while True:
        result = _write_parquet(recs, truncated, outputs, rows, compression)
        found = [s.truncated for s in result.recordings]
        if found == truncated:
            break
        truncated = found
        recs = [open_recording(r.path) for r in recs]
    result.seconds = time.perf_counter() - t0
    return result


def _write_parquet(
    recs: list[Recording],
    truncated: list[bool],
    outputs: list[Path],
    rows: int,
    compression: str,
) -> ExportResult:
    """One pass of :func:`export_parquet`: temporary files renamed into place at the end."""
    import pyarrow.parquet as pq

    eout = outputs[1] if len(outputs) > 1 else None
    result = ExportResult(str(outputs[0]), None if eout is None else str(eout))
    meta = file_metadata([recording_metadata(r, t) for r, t in zip(recs, truncated, strict=True)])
    tmps = [o.with_name(f".{o.name}.export-{os.getpid()}") for o in outputs]
    try:
        ep_batches: list[pa.RecordBatch] | None = None
        ep_writer = None
        if eout is not None:
            ep_batches = []
            ep_writer = pq.ParquetWriter(
                tmps[1], EPISODE_SCHEMA.with_metadata(meta), compression=compression
            )
        with pq.ParquetWriter(
            tmps[0], DECISION_SCHEMA.with_metadata(meta), compression=compression
        ) as writer:
            for rec in recs:
                stats = ExportStats(str(rec.path))
                for batch in decision_batches(rec, stats, rows, ep_batches):
                    writer.write_batch(batch, row_group_size=max(rows, batch.num_rows))
                    result.row_groups += 1
                    if ep_writer is not None and ep_batches:
                        ep_writer.write_table(pa.Table.from_batches(ep_batches, EPISODE_SCHEMA))
                        ep_batches.clear()
                result.recordings.append(stats)
        if ep_writer is not None:
            ep_writer.close()
        for tmp, o in zip(tmps, outputs, strict=True):
            os.replace(tmp, o)
    finally:
        for tmp in tmps:
            if tmp.exists():
                tmp.unlink()
    return result
