"""Recordings as Arrow tables: one row per decision, one per episode.

For the tools people already know (pandas, polars, DuckDB, a notebook), as LeRobot and
Hugging Face datasets store episodes. :func:`decision_batches` turns a recording's
episodes (read with the batch sensor reader, :mod:`navlearn.replay.indexed`, or
:mod:`navlearn.replay.columns`) into Arrow record batches of at most ``rows`` decisions
each, so a recording of any size is converted in bounded memory. The columns and their
types are fixed (:data:`DECISION_SCHEMA`, :data:`EPISODE_SCHEMA`; docs/recording.md lists
them), whatever the recording holds, so that two exports concatenate. A table's key-value
metadata ``navlearn`` is JSON: every recording's ``navlearn`` metadata (lineage included),
its result, and whether it was cut off. :mod:`navlearn.replay.export` writes the batches
to Parquet files.

This module does not import the reader (a :class:`~navlearn.replay.reader.Recording` is
only passed in), so that ``Recording.to_arrow`` can import it lazily without a cycle.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from navlearn import __version__
from navlearn.errors import RecordingError
from navlearn.record import messages as m
from navlearn.replay import indexed as indexed_columns
from navlearn.replay.episode import Episode
from navlearn.replay.indexed import ColumnBatch
from navlearn.replay.wire import Unsupported
from navlearn.sim.sensors import N_SONAR

if TYPE_CHECKING:
    from navlearn.replay.reader import Recording

ROWS_PER_GROUP = 1 << 16  # decisions per record batch / Parquet row group
BYTES_PER_DECISION = 450  # uncompressed decision-chunk bytes of a decision (docs/recording.md)
METADATA_KEY = b"navlearn"
SCHEMA_VERSION = 1  # of the columns below; raised when a column changes

_MODE = pa.dictionary(pa.int8(), pa.string())
_OUTCOME = pa.dictionary(pa.int8(), pa.string())
_NAME = pa.dictionary(pa.int32(), pa.string())
MODE_NAMES = [n.removeprefix("MODE_") for n in m.MODES]  # by code: UNSPECIFIED, POLICY, ...
OUTCOME_NAMES = list(m.OUTCOMES)  # by code: OUTCOME_UNSPECIFIED, REACHED, ...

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


_NUMPY = {
    pa.int8(): np.int8,
    pa.int32(): np.int32,
    pa.uint64(): np.uint64,
    pa.float32(): np.float32,
    pa.float64(): np.float64,
}


def _array(values: Any, type: pa.DataType) -> pa.Array:
    """A NumPy column as an Arrow array, without a copy where the dtype is already right.

    ``pa.array`` would do, but its first call imports pandas when pandas is installed
    (about a second), which is most of the time of a small export."""
    if type == pa.bool_():
        v = np.asarray(values, bool)
        bits = np.packbits(v, bitorder="little")
        return pa.Array.from_buffers(pa.bool_(), len(v), [None, pa.py_buffer(bits)])
    v = np.ascontiguousarray(values, _NUMPY[type])
    return pa.Array.from_buffers(type, len(v), [None, pa.py_buffer(v)])


def _strings(values: Sequence[str]) -> pa.Array:
    """A string array (see :func:`_array`)."""
    data = [v.encode() for v in values]
    offsets = np.zeros(len(data) + 1, np.int32)
    np.cumsum([len(d) for d in data], out=offsets[1:])
    buffers = [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(data))]
    return pa.Array.from_buffers(pa.string(), len(data), buffers)


def _dictionary(codes: Any, names: Sequence[str], index: pa.DataType) -> pa.Array:
    """A dictionary array over all of ``names`` (so every batch has the same dictionary)."""
    return pa.DictionaryArray.from_arrays(_array(codes, index), _strings(names), safe=False)


def _from_episodes(eps: list[Episode]) -> ColumnBatch:
    """Episodes (with their sensor columns, or without: no per-decision sensor rows) as
    one :class:`ColumnBatch`, the form the fast reader gives."""
    k = len(eps)
    steps = np.fromiter((e.steps for e in eps), np.int64, k)

    def cat(name: str, dtype: Any, shape: tuple[int, ...] = ()) -> np.ndarray:
        parts = [getattr(e, name) for e in eps]
        if any(p is None for p in parts) or not parts:
            return np.zeros((0, *shape), dtype)
        return np.concatenate(parts).astype(dtype, copy=False)

    def col(f: Any, dtype: Any) -> np.ndarray:
        return np.fromiter((f(e) for e in eps), dtype, k)

    n = int(steps.sum())
    ends = np.cumsum(steps)
    return ColumnBatch(
        t=cat("t", np.float64),
        episode_row=np.repeat(np.arange(k), steps),
        step=(np.arange(n) - np.repeat(ends - steps, steps)).astype(np.int32),
        state=cat("states", np.int64),
        action=cat("actions", np.int64),
        mode=cat("modes", np.int64),
        learned=cat("learned", bool),
        reward=cat("rewards", np.float64),
        next_state=cat("next_states", np.int64),
        pose=cat("pose", np.float64, (3,)),
        sonar=cat("sonar", np.float64, (N_SONAR,)),
        camera=cat("camera", np.float64, (4,)),
        index=col(lambda e: e.index, np.int64),
        world=[e.world for e in eps],
        seed=col(lambda e: e.seed, np.uint64),
        outcome=col(lambda e: m.OUTCOMES.index(e.outcome), np.int64),
        steps=steps,
        ticks=col(lambda e: e.ticks, np.int64),
        duration=col(lambda e: e.duration, np.float64),
        start_pose=np.array([e.start_pose for e in eps], np.float64).reshape(-1, 3),
        end_pose=np.array([e.end_pose for e in eps], np.float64).reshape(-1, 3),
        terminated=col(lambda e: e.terminated, bool),
        truncated=col(lambda e: e.truncated, bool),
    )


def _name_column(name: str, n: int) -> pa.Array:
    return pa.DictionaryArray.from_arrays(
        _array(np.zeros(n, np.int32), pa.int32()), _strings([name])
    )


def _decisions_batch(name: str, c: ColumnBatch) -> pa.RecordBatch:
    """The decisions of a batch as one record batch of DECISION_SCHEMA."""
    n = c.decisions
    if n and (c.mode.min() < 0 or c.mode.max() >= len(MODE_NAMES)):
        raise RecordingError(f"{name}: an action mode outside {MODE_NAMES}")
    if len(c.outcome) and (c.outcome.min() < 0 or c.outcome.max() >= len(OUTCOME_NAMES)):
        raise RecordingError(f"{name}: an outcome outside {OUTCOME_NAMES}")
    last = np.zeros(n, bool)
    has = c.steps > 0
    last[np.cumsum(c.steps)[has] - 1] = True
    row = c.episode_row
    sonar = c.sonar.astype(np.float32)
    columns = [
        _name_column(name, n),
        _array(c.index[row], pa.int32()),
        _array(c.step, pa.int32()),
        _array(c.t, pa.float64()),
        _array(c.state, pa.int32()),
        _array(c.action, pa.int8()),
        _dictionary(c.mode, MODE_NAMES, pa.int8()),
        _array(c.learned, pa.bool_()),
        _array(c.reward, pa.float64()),
        _array(c.next_state, pa.int32()),
        _array(c.terminated[row] & last, pa.bool_()),
        _array(c.truncated[row] & last, pa.bool_()),
        *[_array(c.pose[:, i], pa.float64()) for i in range(3)],
        *[_array(sonar[:, i], pa.float32()) for i in range(N_SONAR)],
        _array(c.camera[:, 0] != 0, pa.bool_()),
        _array(c.camera[:, 1], pa.float64()),
        _array(c.camera[:, 2], pa.float64()),
        _array(c.camera[:, 3], pa.int8()),
        _dictionary(c.outcome[row], OUTCOME_NAMES, pa.int8()),
        _array(c.seed[row], pa.uint64()),
        _array(c.steps[row], pa.int32()),
    ]
    return pa.RecordBatch.from_arrays(columns, schema=DECISION_SCHEMA)


def _episodes_batch(name: str, phase: str, c: ColumnBatch) -> pa.RecordBatch:
    """The episodes of a batch as one record batch of EPISODE_SCHEMA."""
    k = len(c.index)
    columns = [
        _name_column(name, k),
        _array(c.index, pa.int32()),
        _strings(c.world),
        _array(c.seed, pa.uint64()),
        _dictionary(c.outcome, OUTCOME_NAMES, pa.int8()),
        _array(c.steps, pa.int32()),
        _array(c.ticks, pa.int32()),
        _array(c.duration, pa.float64()),
        *[_array(c.start_pose[:, i], pa.float64()) for i in range(3)],
        *[_array(c.end_pose[:, i], pa.float64()) for i in range(3)],
        _array(c.terminated, pa.bool_()),
        _array(c.truncated, pa.bool_()),
        _strings([phase] * k),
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


def column_batches(
    rec: Recording, rows: int = ROWS_PER_GROUP, fast: bool = True
) -> Iterator[ColumnBatch]:
    """The decisions of ``rec`` as :class:`ColumnBatch` es of whole episodes, about
    ``rows`` decisions each: through the message indexes (:mod:`navlearn.replay.indexed`)
    where the file has them, else (``fast=False``, the compact layout, another writer's
    layout) through ``Recording.episodes(sensors=True)``, from the first episode the
    fast reader did not give."""
    done = 0
    if fast:
        try:
            for c in indexed_columns.column_batches(rec, batch_bytes=rows * BYTES_PER_DECISION):
                yield c
                done += len(c.index)
            return
        except Unsupported:
            pass
    queue: list[Episode] = []
    queued = 0
    for ep in rec.episodes(sensors=True, start=done):
        queue.append(ep)
        queued += ep.steps
        if queued >= rows:
            yield _from_episodes(queue)
            queue, queued = [], 0
    if queue:
        yield _from_episodes(queue)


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
    for c in column_batches(rec, rows):
        stats.episodes += len(c.index)
        stats.decisions += c.decisions
        if episodes_out is not None:
            episodes_out.append(_episodes_batch(name, rec.phase, c))
        yield _decisions_batch(name, c)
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
            batches.append(_episodes_batch(rec.path.name, rec.phase, _from_episodes(queue)))
            queue = []
    if queue:
        batches.append(_episodes_batch(rec.path.name, rec.phase, _from_episodes(queue)))
    meta = file_metadata([recording_metadata(rec)])
    return pa.Table.from_batches(batches, EPISODE_SCHEMA).replace_schema_metadata(meta)
