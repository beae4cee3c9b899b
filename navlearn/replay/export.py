"""Recordings as Parquet files: the decisions of any number of recordings in one file,
their episodes in another (:mod:`navlearn.replay.tables` makes the Arrow batches).

:func:`export_parquet` writes the record batches as row groups. A cut-off recording
exports the episodes that ended before the cut, as every navlearn reader does, and its
entry in the metadata says ``"truncated": true``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from navlearn.errors import RecordingError
from navlearn.replay.reader import Recording, open_recording
from navlearn.replay.tables import (
    DECISION_SCHEMA,
    EPISODE_SCHEMA,
    ROWS_PER_GROUP,
    ExportStats,
    decision_batches,
    file_metadata,
    recording_metadata,
)
from navlearn.validate import writable_path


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
        writable_path(o)  # never onto a device, a FIFO or a socket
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
        damaged = [r for r in recs if r.damaged]
        if damaged:  # lost values are never exported as data
            r = damaged[0]
            raise RecordingError(
                f"{r.path}: {r.damaged} damaged chunk(s) (navlearn inspect shows them): not "
                "exported, since their decisions' values are lost; `navlearn repack` writes "
                "a file of the episodes that are whole"
            )
        for tmp, o in zip(tmps, outputs, strict=True):
            os.replace(tmp, o)
    finally:
        for tmp in tmps:
            if tmp.exists():
                tmp.unlink()
    return result
