"""The MCAP record layout, in one place: magic, opcodes, record structs, chunk bodies and
their decompression, the small records (channel, metadata, attachment) and the message
records of a decompressed chunk.

The writer (:mod:`navlearn.record.episode_file`), the readers (:mod:`navlearn.replay.walk`,
:mod:`navlearn.replay.columns`, :mod:`navlearn.replay.indexed`), :mod:`navlearn.record.repack`
and the tests take the layout from here; it is the public MCAP format (the mcap spec),
nothing navlearn-specific. A leaf: it imports only the standard library.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from typing import Any

MAGIC = b"\x89MCAP0\r\n"
# MCAP opcodes (mcap spec)
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_MESSAGE_INDEX, OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 0x06, 0x07, 0x09, 0x0C, 0x0F
OP_ATTACHMENT_INDEX, OP_METADATA_INDEX = 0x0A, 0x0D
# the Header's library as navlearn's writer sets it: only such a file is trusted to keep
# navlearn's chunk layout (a file rewritten by another MCAP writer says that writer's name)
LIBRARY_PREFIX = "navlearn "

U16, U32, U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
REC = struct.Struct("<BQ")  # a record's opcode and length
MSG = struct.Struct("<HIQQ")  # a Message's channel id, sequence, log time, publish time
MESSAGE_HEADER = REC.size + MSG.size  # 31: a Message record's bytes before its payload
CHUNK_HEAD = struct.Struct("<QQQI")  # a Chunk's start, end, uncompressed size and crc
INDEX_HEAD = struct.Struct("<HI")  # a MessageIndex's channel id, byte length of its entries
INDEX_ENTRY = 16  # a MessageIndex entry: log time, offset in the chunk (u64 each)
FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, crc

# whole record heads as the writers pack them
MESSAGE_RECORD_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, times
# opcode, length, start and end time, uncompressed size and crc, len(compression)
CHUNK_RECORD_HEAD = struct.Struct("<BQQQQII")
INDEX_RECORD_HEAD = struct.Struct("<BQHI")  # opcode, length, channel, entries' bytes

# A chunk may not claim to grow more than this when decompressed, nor beyond a size
# no writer uses (navlearn's are tens of KB, the mcap library's default 1 MB): a
# "compression bomb" is a damaged chunk, not gigabytes of memory (docs/design.md).
MAX_CHUNK_BYTES = 256 << 20
MAX_CHUNK_RATIO = 1000
COMPRESSIONS = ("zstd", "lz4", "")  # what decompress knows

_ZSTD: list[Any] = []


def _zstd() -> Any:
    """One zstd decompressor, reused for every chunk."""
    if not _ZSTD:
        import zstandard  # lazily: only a file with zstd chunks needs it

        _ZSTD.extend((zstandard.ZstdDecompressor(), zstandard.frame_content_size))
    return _ZSTD[0]


def have_lz4() -> bool:
    """Whether the optional lz4 package is installed."""
    try:
        import lz4.frame  # noqa: F401 - lazily: an optional package
    except ImportError:
        return False
    return True


def decompress(compression: str, raw: bytes | memoryview, usize: int) -> bytes | None:
    """A chunk's records from its compressed bytes; None if they are damaged (or claim
    more than MAX_CHUNK_BYTES, or MAX_CHUNK_RATIO times their size)."""
    if usize > MAX_CHUNK_BYTES or usize > MAX_CHUNK_RATIO * len(raw) + 4096:
        return None
    try:
        if compression == "zstd":
            zstd = _zstd()
            if _ZSTD[1](raw) not in (usize, -1):
                return None  # the frame claims another size than the chunk
            return zstd.decompress(raw, max_output_size=usize)
        if compression == "lz4":
            import lz4.frame  # lazily: an optional package

            return lz4.frame.LZ4FrameDecompressor().decompress(raw, max_length=usize)
        if compression == "":
            return raw  # type: ignore[return-value]
    except Exception:  # noqa: BLE001 - any decoder failure is a damaged chunk
        return None
    return None


def chunk_records(body: bytes | memoryview, at: int = 0) -> tuple[str, int, int]:
    """(compression, where its records start, their length) of the Chunk body at ``at``
    (after its CHUNK_HEAD); struct.error or UnicodeDecodeError if that runs off the body."""
    (clen,) = U32.unpack_from(body, at)
    compression = bytes(body[at + 4 : at + 4 + clen]).decode()
    (rlen,) = U64.unpack_from(body, at + 4 + clen)
    return compression, at + 12 + clen, rlen


class UnknownCompression(Exception):
    """A chunk compressed with something :func:`decompress` does not read (or lz4 without
    the lz4 package)."""

    def __init__(self, compression: str) -> None:
        super().__init__(compression)
        self.compression = compression


def chunk_data(body: bytes | memoryview, usize: int, crc: int, at: int = 0) -> bytes | None:
    """The decompressed records of the Chunk whose body after CHUNK_HEAD starts at ``at``,
    checked against its CRC; None if they are damaged. :class:`UnknownCompression` for a
    compression not read here; struct.error or UnicodeDecodeError where the body is cut."""
    compression, start, rlen = chunk_records(body, at)
    if start + rlen > len(body):
        return None
    if compression not in COMPRESSIONS or (compression == "lz4" and not have_lz4()):
        raise UnknownCompression(compression)
    data = decompress(compression, body[start : start + rlen], usize)
    if data is None or (crc and zlib.crc32(data) != crc):
        return None
    return data


def string(buf: bytes, at: int) -> tuple[str, int]:
    """The length-prefixed string at ``at`` and where it ends."""
    (n,) = U32.unpack_from(buf, at)
    return buf[at + 4 : at + 4 + n].decode(), at + 4 + n


def register_channel(body: bytes, channels: dict[int, str]) -> None:
    """Note a Channel record's id and topic in ``channels``."""
    (cid,) = U16.unpack_from(body, 0)
    topic, _ = string(body, 4)  # after id (2) and schema id (2)
    channels[cid] = topic


def chunk_messages(data: bytes, channels: dict[int, str]) -> Iterator[tuple[str, Any]]:
    """("message", (topic, log time, payload)) of each message record of a decompressed
    chunk on a known channel; the channels it holds are registered on the way."""
    pos, end = 0, len(data)
    unpack_rec, unpack_msg = REC.unpack_from, MSG.unpack_from
    while pos + 9 <= end:
        op, length = unpack_rec(data, pos)
        body_at = pos + 9
        pos = body_at + length
        if op == OP_MESSAGE:
            cid, _seq, t, _pt = unpack_msg(data, body_at)
            topic = channels.get(cid)
            if topic is not None:
                yield "message", (topic, t, data[body_at + MSG.size : pos])
        elif op == OP_CHANNEL:
            register_channel(data[body_at:pos], channels)


def message_list(data: bytes, channels: dict[int, str]) -> list[tuple[str, int, bytes]]:
    """The (topic, log time, payload) messages of a small decompressed chunk."""
    return [message for _kind, message in chunk_messages(data, channels)]


def parse_metadata(body: bytes) -> tuple[str, dict[str, str]]:
    """(name, key-value pairs) of a Metadata record's body."""
    name, at = string(body, 0)
    (nbytes,) = U32.unpack_from(body, at)
    if nbytes > 16 << 20:  # navlearn's are a few KB: millions of pairs would be GBs of dict
        raise ValueError("a metadata record too large")
    at += 4
    stop = at + nbytes
    out: dict[str, str] = {}
    while at < stop:
        k, at = string(body, at)
        v, at = string(body, at)
        out[k] = v
    return name, out


def parse_attachment(body: bytes) -> tuple[str, bytes]:
    """(name, data) of an attachment record's body; ValueError if it is damaged (its
    fields overrun the record, or its CRC, when written, does not match)."""
    at = 16  # log_time, create_time
    name, at = string(body, at)
    _media, at = string(body, at)
    (n,) = U64.unpack_from(body, at)
    end = at + 8 + n
    if end + 4 > len(body):
        raise ValueError("an attachment that overruns its record")
    (crc,) = U32.unpack_from(body, end)
    if crc and zlib.crc32(body[:end]) != crc:
        raise ValueError(f"attachment {name!r}: CRC mismatch")
    return name, body[at + 8 : end]
