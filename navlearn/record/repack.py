"""Rewriting a recording record for record: message indexes on or off, a cut-off file salvaged.

A recording cut off by a crash or a full disk has no summary section, so MCAP's indexed
readers (``@mcap/core``, which Foxglove uses; the C++ library's) cannot open it, and a
recording written before message indexes became the default (or with
``Recorder(message_indexes=False)``, the compact layout) has none for them to use.
:func:`repack` writes a new file from an old one: every record of the data section is
copied byte for byte (header, schemas, channels, metadata, attachments, and every
chunk, still compressed), each chunk followed by freshly computed message indexes (or
none with ``message_indexes=False``), then a complete summary (statistics, chunk,
attachment and metadata indexes) and the footer.

Salvage: a cut-off input yields exactly what navlearn's reader yields from it, the
episodes that ended before the cut. Reading stops at the first record that is cut or
damaged (a chunk that does not decompress or fails its CRC, as in
:mod:`navlearn.replay.reader`), and the decision chunks after the last ``/episode`` message
are dropped, so the new file holds whole episodes only. A metadata record
``navlearn.repack`` says where the file came from (name, SHA-256, whether it was cut
off, what was dropped). The final attachments of a cut-off file (``q_final.npy`` ...)
were never written and are not made up here: ``navlearn`` rebuilds Q from the episodes
where it needs it, as it does for the cut-off file itself.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from navlearn.errors import RecordingError
from navlearn.record import messages as m
from navlearn.record.recorder import sha256_file
from navlearn.replay.layout import INDEX_RECORD_HEAD, MAGIC, MSG, REC, decompress
from navlearn.replay.reader import open_recording
from navlearn.validate import writable_path

METADATA_REPACK = m.METADATA_NAME + ".repack"
_COPIED = {Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.ATTACHMENT, Opcode.METADATA}


@dataclass
class RepackResult:
    """What :func:`repack` wrote."""

    source: str
    output: str
    truncated: bool  # the source was cut off (or damaged) before its end
    message_indexes: bool
    episodes: int = 0
    messages: int = 0
    chunks: int = 0
    dropped_chunks: int = 0  # decision chunks after the last /episode of a cut-off file
    cut_at: int | None = None  # a cut-off source: the byte where its whole records end
    bytes_in: int = 0
    bytes_out: int = 0
    channel_counts: dict[str, int] = field(default_factory=dict)


@dataclass
class _Chunk:
    record: bytes  # the chunk record as in the source, opcode and length included
    start: int  # message start and end time, ns
    end: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    index: dict[int, list[tuple[int, int]]]  # channel id -> (log time, offset) pairs
    episodes: int  # /episode messages in it


def _read_records(f: BinaryIO, size: int):
    """(opcode, body, raw record) of each whole record after the magic; at a cut (a
    record running past the end of the file) it stops. The caller decides when to end."""
    while True:
        at = f.tell()
        head = f.read(9)
        if len(head) < 9:
            return
        op, length = REC.unpack(head)
        if at + 9 + length > size:
            return
        body = f.read(length)
        yield op, body, head + body


def _parse_chunk(
    raw: bytes, body: bytes, schemas: dict[int, Schema], channels: dict[int, Channel]
) -> _Chunk | None:
    """A chunk with its message index, or None when it is damaged (the cut). Schemas and
    channels inside it (the mcap Writer puts them in the chunk it is filling) are noted."""
    s = ReadDataStream(io.BytesIO(body))
    start, end, usize, crc = s.read8(), s.read8(), s.read8(), s.read4()
    compression = s.read_prefixed_string()
    data = s.read(s.read8())
    plain = decompress(compression, data, usize)
    if plain is None or len(plain) != usize or (crc and zlib.crc32(plain) != crc):
        return None
    index: dict[int, list[tuple[int, int]]] = {}
    episodes, pos = 0, 0
    while pos + 9 <= len(plain):
        op, length = REC.unpack_from(plain, pos)
        if pos + 9 + length > len(plain):
            return None
        if op == Opcode.MESSAGE:
            cid, _seq, t, _pt = MSG.unpack_from(plain, pos + 9)
            index.setdefault(cid, []).append((t, pos))
            if cid in channels and channels[cid].topic == m.TOPIC_EPISODE:
                episodes += 1
        elif op == Opcode.CHANNEL:
            channels.setdefault(*_channel(plain[pos + 9 : pos + 9 + length]))
        elif op == Opcode.SCHEMA:
            sch = Schema.read(ReadDataStream(io.BytesIO(plain[pos + 9 : pos + 9 + length])))
            schemas.setdefault(sch.id, sch)
        pos += 9 + length
    if pos != len(plain):
        return None
    for entries in index.values():
        entries.sort(key=lambda e: e[0])  # an index is in log-time order
    return _Chunk(raw, start, end, compression, len(data), usize, index, episodes)


def _channel(body: bytes) -> tuple[int, Channel]:
    c = Channel.read(ReadDataStream(io.BytesIO(body)))
    return c.id, c


def repack(
    source: str | Path, output: str | Path, *, message_indexes: bool = True, force: bool = False
) -> RepackResult:
    """Write ``output`` from the recording ``source``: the same records, a fresh summary,
    message indexes after every chunk (or none), whole episodes only (module docstring)."""
    src, out = Path(source), Path(output)
    open_recording(src)  # a navlearn recording, or one line saying why not
    writable_path(out)  # never onto a device, a FIFO or a socket
    if out.exists():
        if out.resolve() == src.resolve() or os.path.samefile(out, src):
            raise RecordingError(f"{out}: is the input; write the repacked file elsewhere")
        if not force:
            raise FileExistsError(f"{out} exists (use --force to overwrite)")
    size = src.stat().st_size
    res = RepackResult(str(src), str(out), truncated=True, message_indexes=message_indexes)
    res.bytes_in = size
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    # the data section, in order: raw records to copy and chunks; cut back after the loop
    items: list[bytes | _Chunk] = []
    last_whole = 0  # items up to here end with the last chunk holding an /episode (or /world)
    with open(src, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise RecordingError(f"{src}: not an MCAP file")
        whole = len(MAGIC)  # where the whole records read so far end
        for op, body, raw in _read_records(f, size):
            if op in (Opcode.DATA_END, Opcode.FOOTER):
                res.truncated = False
                break
            if op == Opcode.CHUNK:
                chunk = _parse_chunk(raw, body, schemas, channels)
                if chunk is None:
                    break  # a damaged chunk: the cut
                whole += len(raw)
                items.append(chunk)
                topics = {channels[c].topic for c in chunk.index if c in channels}
                if chunk.episodes or m.TOPIC_WORLD in topics:
                    last_whole = len(items)
                continue
            if op == Opcode.SCHEMA:
                sch = Schema.read(ReadDataStream(io.BytesIO(body)))
                schemas[sch.id] = sch
            elif op == Opcode.CHANNEL:
                cid, ch = _channel(body)
                channels[cid] = ch
            elif op == Opcode.MESSAGE:
                raise RecordingError(f"{src}: a message outside any chunk; not a navlearn layout")
            whole += len(raw)
            if op in _COPIED:
                items.append(raw)
            # message indexes, summary records, unknown records: not copied (made anew)
    if res.truncated:
        res.cut_at = whole
        # the decision chunks after the last whole episode belong to no episode
        tail = items[last_whole:]
        dropped = [x for x in tail if isinstance(x, _Chunk)]
        items = items[:last_whole] + [x for x in tail if not isinstance(x, _Chunk)]
        res.dropped_chunks = len(dropped)
    meta = {
        "source": src.name,
        "source_sha256": sha256_file(src),
        "source_truncated": "true" if res.truncated else "false",
        "dropped_chunks": str(res.dropped_chunks),
        "message_indexes": "true" if message_indexes else "false",
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.repack-{os.getpid()}")
    try:
        with open(tmp, "wb") as g:
            _write(g, items, schemas, channels, meta, res)
            g.flush()
            os.fsync(g.fileno())
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    res.bytes_out = out.stat().st_size
    res.channel_counts = {
        channels[c].topic if c in channels else str(c): k for c, k in sorted(_counts(items).items())
    }
    return res


def _counts(items: list[bytes | _Chunk]) -> dict[int, int]:
    out: dict[int, int] = {}
    for x in items:
        if isinstance(x, _Chunk):
            for c, entries in x.index.items():
                out[c] = out.get(c, 0) + len(entries)
    return out


def _write(
    g: BinaryIO,
    items: list[bytes | _Chunk],
    schemas: dict[int, Schema],
    channels: dict[int, Channel],
    meta: dict[str, str],
    res: RepackResult,
) -> None:
    """The data section (``items`` and a ``navlearn.record.repack`` metadata record) and a summary."""
    data = _DataSection(g)
    data.emit(MAGIC)
    b = RecordBuilder()
    Metadata(name=METADATA_REPACK, metadata=meta).write(b)
    repack_record = b.end()
    header_done = False
    for x in items:
        if isinstance(x, _Chunk):
            data.chunk(x, res.message_indexes)
            res.chunks += 1
            res.episodes += x.episodes
            continue
        op = x[0]
        start = data.pos
        data.emit(x)
        if op == Opcode.HEADER and not header_done:  # the repack record right after it
            header_done = True
            data.metadata_indexes.append(
                MetadataIndex(data.pos, len(repack_record), METADATA_REPACK)
            )
            data.emit(repack_record)
        elif op == Opcode.ATTACHMENT:
            data.attachment_indexes.append(_attachment_index(x, start))
        elif op == Opcode.METADATA:
            name = ReadDataStream(io.BytesIO(x[9:])).read_prefixed_string()
            data.metadata_indexes.append(MetadataIndex(start, len(x), name))
    if not header_done:
        raise RecordingError(f"{res.source}: no MCAP header record")
    b = RecordBuilder()
    DataEnd(data.crc).write(b)
    data.emit(b.end())
    counts = _counts(items)
    res.messages = sum(counts.values())
    _write_summary(g, data, schemas, channels, counts)


@dataclass
class _DataSection:
    """The data section as it is written to ``g``: its CRC and length so far, and the
    index entries of the records it holds (for the summary)."""

    g: BinaryIO
    crc: int = 0
    pos: int = 0
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    attachment_indexes: list[AttachmentIndex] = field(default_factory=list)
    metadata_indexes: list[MetadataIndex] = field(default_factory=list)
    t_min: int | None = None  # the log times of the messages (none yet: t_min None)
    t_max: int = 0

    def emit(self, data: bytes) -> None:
        self.g.write(data)
        self.crc = zlib.crc32(data, self.crc)
        self.pos += len(data)

    def chunk(self, x: _Chunk, message_indexes: bool) -> None:
        """A chunk, copied, then (with ``message_indexes``) its message indexes made anew."""
        start = self.pos
        self.emit(x.record)
        offsets: dict[int, int] = {}
        if message_indexes:
            for cid in sorted(x.index):
                body = np.array(x.index[cid], dtype="<u8").tobytes()
                offsets[cid] = self.pos
                self.emit(
                    INDEX_RECORD_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + len(body), cid, len(body))
                )
                self.emit(body)
        self.chunk_indexes.append(
            ChunkIndex(
                message_start_time=x.start,
                message_end_time=x.end,
                chunk_start_offset=start,
                chunk_length=len(x.record),
                message_index_offsets=offsets,
                message_index_length=self.pos - start - len(x.record),
                compression=x.compression,
                compressed_size=x.compressed_size,
                uncompressed_size=x.uncompressed_size,
            )
        )
        if x.index:
            self.t_min = x.start if self.t_min is None else min(self.t_min, x.start)
            self.t_max = max(self.t_max, x.end)


def _attachment_index(x: bytes, offset: int) -> AttachmentIndex:
    """The index entry of the attachment record ``x``, written at ``offset``."""
    s = ReadDataStream(io.BytesIO(x[9:]))
    log_time, create_time = s.read8(), s.read8()
    name, media = s.read_prefixed_string(), s.read_prefixed_string()
    return AttachmentIndex(
        offset=offset,
        length=len(x),
        log_time=log_time,
        create_time=create_time,
        data_size=s.read8(),
        name=name,
        media_type=media,
    )


def _write_summary(
    g: BinaryIO,
    data: _DataSection,
    schemas: dict[int, Schema],
    channels: dict[int, Channel],
    counts: dict[int, int],
) -> None:
    """The summary section after ``data`` (schemas, channels, statistics and the indexes,
    each group with its summary offset), the footer and the closing magic."""
    summary_start = data.pos
    sb = RecordBuilder()
    offsets_: list[SummaryOffset] = []

    def group(opcode: Opcode, records: list) -> None:
        if not records:
            return
        at = sb.count
        for r in records:
            r.write(sb)
        offsets_.append(SummaryOffset(opcode, summary_start + at, sb.count - at))

    group(Opcode.SCHEMA, list(schemas.values()))
    group(Opcode.CHANNEL, list(channels.values()))
    group(
        Opcode.STATISTICS,
        [
            Statistics(
                attachment_count=len(data.attachment_indexes),
                channel_count=len(channels),
                channel_message_counts=counts,
                chunk_count=len(data.chunk_indexes),
                message_count=sum(counts.values()),
                message_end_time=data.t_max,
                message_start_time=data.t_min or 0,
                metadata_count=len(data.metadata_indexes),
                schema_count=len(schemas),
            )
        ],
    )
    group(Opcode.CHUNK_INDEX, data.chunk_indexes)
    group(Opcode.ATTACHMENT_INDEX, data.attachment_indexes)
    group(Opcode.METADATA_INDEX, data.metadata_indexes)
    summary_offset_start = summary_start + sb.count
    for o in offsets_:
        o.write(sb)
    summary = sb.end()
    footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
    summary_crc = zlib.crc32(footer_head, zlib.crc32(summary))
    g.write(summary)
    b = RecordBuilder()
    Footer(summary_start, summary_offset_start, summary_crc).write(b)
    g.write(b.end())
    g.write(MAGIC)
