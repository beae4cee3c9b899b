"""mcap's Writer with one fast path: whole chunks of message records packed by the caller.

:class:`EpisodeWriter` is what :class:`navlearn.record.episode_file.EpisodeFile` writes
through. The mcap library has no public way to add a chunk that is already packed, so
this subclass uses eight private attributes of its ``Writer`` (:data:`PRIVATE_STATE`);
``pyproject.toml`` pins the minor version that was tested, the constructor refuses any
other ``Writer`` loudly, and ``tests/test_recording.py`` checks them (docs/design.md,
"Libraries: measured and chosen").
"""

from __future__ import annotations

import zlib
from typing import Any, NamedTuple

import mcap
import numpy as np
from mcap.records import ChunkIndex
from mcap.writer import CompressionType, Writer

from navlearn.errors import RecordingError
from navlearn.replay.layout import (
    CHUNK_RECORD_HEAD,
    INDEX_RECORD_HEAD,
    OP_CHUNK,
    OP_MESSAGE_INDEX,
    U64,
)

# the mcap Writer's private attributes add_raw_chunks uses (name-mangled: _Writer__*)
PRIVATE_STATE = (
    "finalize_chunk",
    "flush",
    "statistics",
    "compression",
    "stream",
    "chunk_indices",
    "enable_data_crcs",
    "data_section_crc",
)


class RawChunk(NamedTuple):
    """A chunk of message records packed by the caller, for :meth:`EpisodeWriter.add_raw_chunks`."""

    raw: bytes  # message records, uncompressed
    counts: dict[int, int]  # messages per channel id
    t_min: int  # least and greatest log time, ns
    t_max: int
    # per channel id, its messages' (log time, offset in raw) as a (k, 2) uint64 array,
    # in log-time order; None: no message index (the compact layout)
    index: list[tuple[int, np.ndarray]] | None = None  # type: ignore[assignment]  # shadows tuple.index


_ZSTD: list[Any] = []


def zstd_compressor() -> Any:
    """One zstd compressor for every chunk (making one per call costs ~150 us).

    Level 3 (the default) with match tables sized for an episode's chunk (tens of KB)
    rather than for megabytes: as small as the default's output (+0.7 B a decision) and
    a quarter faster in a training run, where the large tables fall out of the cache
    between episodes (docs/recording.md).
    """
    if not _ZSTD:
        import zstandard  # lazily: only a zstd recording needs it

        params = zstandard.ZstdCompressionParameters(
            compression_level=3, window_log=15, hash_log=12, chain_log=12
        )
        _ZSTD.append(zstandard.ZstdCompressor(compression_params=params))
    return _ZSTD[0]


class EpisodeWriter(Writer):
    """The ``mcap`` library's Writer, plus one fast path for a whole episode of messages.

    ``Writer.add_message`` costs about 3.7 us a message in Python (a record object, the
    statistics, per-message index bookkeeping); at six messages a decision that alone was
    half the cost of a training step. :meth:`add_raw_chunks` writes chunks of message
    records the Recorder packed itself (``pbcolumns``, ``struct``), each followed by its
    message indexes when it is given them, and keeps the library's chunk index and
    statistics, so the file is the one ``add_message`` + ``flush`` would write
    (``tests/test_recording.py`` reads every file with the plain ``mcap`` reader, and
    ``tests/test_js_readers.py`` with ``@mcap/core``'s indexed reader). It uses the
    Writer's private state (:data:`PRIVATE_STATE`), so ``pyproject.toml`` pins mcap's minor
    version, and a Writer without that state is refused here, before a file is written.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        missing = [n for n in PRIVATE_STATE if not hasattr(self, f"_Writer__{n}")]
        if missing:
            raise RecordingError(
                f"this mcap library ({mcap.__version__}) lacks the Writer "
                f"state navlearn writes through ({', '.join(missing)}); install the version "
                "pyproject.toml pins (mcap>=1.6,<1.7)"
            )

    def add_raw_chunks(self, chunks: list[RawChunk]) -> None:
        """Write several chunks of packed message records at once, in one stream write.

        Each is a :class:`RawChunk`: message records already packed, the number of
        messages of each channel id in them, their least and greatest log time, and the
        chunk's message index (or None: a chunk without one, the compact layout).
        """
        # whatever add_message left pending goes first (without flushing the OS buffer)
        self._Writer__finalize_chunk()  # type: ignore[attr-defined]
        self._Writer__flush()  # type: ignore[attr-defined]
        stats = self._Writer__statistics  # type: ignore[attr-defined]
        compression = self._Writer__compression  # type: ignore[attr-defined]
        stream = self._Writer__stream  # type: ignore[attr-defined]
        start = stream.tell()
        records = []
        for raw, counts, t_min, t_max, index in chunks:
            for channel, k in counts.items():
                stats.channel_message_counts[channel] += k
            if stats.message_count == 0:
                stats.message_start_time = t_min
            else:
                stats.message_start_time = min(t_min, stats.message_start_time)
            stats.message_end_time = max(t_max, stats.message_end_time)
            stats.message_count += sum(counts.values())
            stats.chunk_count += 1
            if compression == CompressionType.NONE:
                name, data = b"", raw
            elif compression == CompressionType.ZSTD:
                name, data = b"zstd", zstd_compressor().compress(raw)
            else:
                import lz4.frame  # lazily: an optional package

                name, data = b"lz4", lz4.frame.compress(raw)
            # the Chunk record (mcap spec), packed here: the library's record builder
            # costs more than the rest of a chunk together
            head = CHUNK_RECORD_HEAD.pack(
                OP_CHUNK,
                8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(data),
                t_min,
                t_max,
                len(raw),
                zlib.crc32(raw),
                len(name),
            )
            record = b"".join((head, name, U64.pack(len(data)), data))
            records.append(record)
            offsets: dict[int, int] = {}
            at = start + len(record)  # the message index records follow the chunk
            for channel, entries in index or ():
                offsets[channel] = at
                body = entries.astype("<u8", copy=False).tobytes()
                head = INDEX_RECORD_HEAD.pack(OP_MESSAGE_INDEX, 6 + len(body), channel, len(body))
                records.append(head + body)
                at += INDEX_RECORD_HEAD.size + len(body)
            self._Writer__chunk_indices.append(  # type: ignore[attr-defined]
                ChunkIndex(
                    message_start_time=t_min,
                    message_end_time=t_max,
                    chunk_start_offset=start,
                    chunk_length=len(record),
                    message_index_offsets=offsets,
                    message_index_length=at - start - len(record),
                    compression=name.decode(),
                    compressed_size=len(data),
                    uncompressed_size=len(raw),
                )
            )
            start = at
        out = b"".join(records)
        if self._Writer__enable_data_crcs:  # type: ignore[attr-defined]
            crc: int = self._Writer__data_section_crc  # type: ignore[has-type]
            self._Writer__data_section_crc = zlib.crc32(out, crc)
        stream.write(out)
