"""A minimal streaming MCAP record walker: every reader's way through a file it cannot
trust to be whole (docs/recording.md).

The mcap library's readers need a file's summary to seek, or parse every record of every
chunk into objects as they stream; this walker reads record headers only, decodes just the
chunks and messages asked for, and stops cleanly at a cut (a crash, a full disk) or a
damaged record, so a file cut off at any byte yields every episode that ended before the
cut (docs/design.md, "Libraries: measured and chosen"). It also reads a complete file's
metadata and attachments through its summary's indexes.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from navlearn.errors import RecordingError
from navlearn.record import messages as m
from navlearn.replay.layout import (
    CHUNK_HEAD,
    FOOTER,
    LIBRARY_PREFIX,
    MAGIC,
    MSG,
    OP_ATTACHMENT,
    OP_ATTACHMENT_INDEX,
    OP_CHANNEL,
    OP_CHUNK,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_METADATA_INDEX,
    REC,
    UnknownCompression,
    chunk_data,
    chunk_messages,
    parse_attachment,
    parse_metadata,
    register_channel,
    string,
)


class _Layout:
    """What the walk knows of the chunk layout (LAYOUT): trusted only when the metadata
    claims it and navlearn's writer wrote the file (its Header's library); then every
    decision chunk (spanning time) must be followed by a single-instant chunk at its end
    time that holds the episode's /episode message. A file where that fails is walked
    again from the chunk in question as any MCAP file (every chunk read)."""

    def __init__(self, claimed: bool) -> None:
        self.claimed = claimed
        self.trusted = False
        self.header_seen = False
        # after a decision chunk: (its end time, its offset, whether it was skipped)
        self.expect: tuple[int, int, bool] | None = None

    def broken(self, f: Any) -> list[tuple[str, Any]]:
        """Stop trusting; go back to a skipped decision chunk (it may hold episodes)."""
        _t, offset, skipped = self.expect or (0, 0, False)
        self.trusted = False
        self.expect = None
        if skipped:
            f.seek(offset)
            return [("layout", None)]
        return []


def walk(
    path: Path,
    want_chunk,
    want_messages: bool,
    layout: bool = False,
    channels: dict[int, str] | None = None,
) -> Iterator[tuple[str, Any]]:
    """Yield ("metadata", (name, dict)), ("attachment", (name, bytes)),
    ("message", (topic, log_time, data)), ("damaged", offset) for a decision chunk that
    failed its check (the walk goes on: its episode's columns are in the next chunk),
    ("layout", None) where the walk stopped trusting the layout and, at a cut or a
    damaged record that may hold episodes, ("truncated", None).

    ``want_chunk((start, end))`` says which chunks a trusted layout needs decoded; with
    an untrusted one every chunk is (any may hold /episode messages)."""
    channels = {} if channels is None else channels
    size = path.stat().st_size
    state = _Layout(layout)
    with open(path, "rb") as f:
        if f.read(8) != MAGIC:
            yield "truncated", None
            return
        complete = False
        while True:
            try:
                items, done = _next_record(f, size, channels, want_chunk, want_messages, state)
            except RecordingError:
                raise
            except (struct.error, UnicodeDecodeError, ValueError, OverflowError, MemoryError):
                break  # a damaged record: everything from here on is lost
            yield from items
            if done is not None:
                complete = done
                break
        if not complete:
            yield "truncated", None


def _next_record(
    f: Any,
    size: int,
    channels: dict[int, str],
    want_chunk: Any,
    want_messages: bool,
    layout: _Layout,
) -> tuple[list[tuple[str, Any]], bool | None]:
    """Read one record: what it yields, and None to go on, True at an intact end of
    file (footer and closing magic), False at a cut."""
    head = f.read(9)
    if len(head) < 9:
        return [], False
    op, length = REC.unpack(head)
    at = f.tell()
    if at + length > size:
        return [], False
    if layout.expect is not None and op not in (OP_CHUNK, OP_MESSAGE_INDEX):
        return layout.broken(f), None  # something else after a decision chunk
    if op == OP_CHUNK:
        t0, t1, usize, crc = CHUNK_HEAD.unpack(f.read(28))
        expect = layout.expect
        if expect is not None:
            if t0 != t1 or t0 != expect[0]:
                out = layout.broken(f)
                if out:
                    return out, None
            else:
                layout.expect = None
        decision = layout.trusted and t0 != t1
        wanted = want_messages and (want_chunk((t0, t1)) or not layout.trusted)
        if decision:
            layout.expect = (t1, at - 9, not wanted)
        if not wanted:
            f.seek(at + length)
            return [], None
        messages = _read_chunk(f, at, length, usize, crc, channels)
        if messages is None:  # damaged: a decision chunk's sensors are lost, else the cut
            f.seek(at + length)
            return ([("damaged", at - 9)], None) if decision else ([], False)
        if expect is not None and layout.expect is None and layout.trusted:
            # its first message must be the episode's (in our layout it is the only one)
            first = messages[0][1] if messages else None
            if first is None or first[0] != m.TOPIC_EPISODE or first[1] != t0:
                layout.expect = expect
                return layout.broken(f), None
        return messages, None
    body = f.read(length)
    if op == OP_HEADER and not layout.header_seen:
        layout.header_seen = True
        profile, end = string(body, 0)
        library, _ = string(body, end)
        layout.trusted = layout.claimed and library.startswith(LIBRARY_PREFIX)
        return [("header", (profile, library))], None
    elif op == OP_CHANNEL:
        register_channel(body, channels)
    elif op == OP_MESSAGE and want_messages:
        cid, _seq, t, _pt = MSG.unpack_from(body, 0)
        if cid in channels:
            return [("message", (channels[cid], t, body[22:]))], None
    elif op in (OP_METADATA, OP_ATTACHMENT):
        # a damaged metadata or attachment record inside an intact frame is lost alone:
        # the episodes after it still read (and a command that needs it says it is missing)
        try:
            if op == OP_METADATA:
                return [("metadata", parse_metadata(body))], None
            return [("attachment", parse_attachment(body))], None
        except (struct.error, UnicodeDecodeError, ValueError):
            if op == OP_ATTACHMENT:
                try:  # its name, if that much is intact: the attachment reads as damaged
                    return [("attachment", (string(body, 16)[0], None))], None
                except (struct.error, UnicodeDecodeError, ValueError):
                    pass
            return [], None
    elif op == OP_FOOTER:
        return [], f.read(8) == MAGIC
    return [], None


def _read_chunk(
    f: Any, at: int, length: int, usize: int, crc: int, channels: dict[int, str]
) -> list[tuple[str, Any]] | None:
    """The messages of the chunk whose body starts at ``at``; None if it is damaged."""
    try:
        data = chunk_data(f.read(length - 28), usize, crc)
        return None if data is None else list(chunk_messages(data, channels))
    except UnknownCompression as exc:
        raise RecordingError(
            f"{f.name}: a chunk compressed with 'lz4'; install the lz4 package (pip install "
            "lz4) to read it"
            if exc.compression == "lz4"
            else f"{f.name}: a chunk compressed with {exc.compression!r}, which navlearn "
            "does not read (zstd, lz4 or none)"
        ) from None
    except (struct.error, UnicodeDecodeError, ValueError, OverflowError, MemoryError):
        return None


def scan_attachments(path: Path) -> Iterator[tuple[str, bytes | None]]:
    """(name, bytes) of every attachment (bytes None where damaged): through the summary
    of a complete file, else by walking it."""
    items = summary_items(path, path.stat().st_size, attachments=True)
    for kind, payload in items or walk(path, lambda c: False, want_messages=False):
        if kind == "attachment":
            yield payload


def summary_items(path: Path, size: int, attachments: bool = False) -> list[tuple[str, Any]] | None:
    """("metadata", (name, dict)) and ("attachment", (name, bytes or b"")) of a complete
    file, found through its summary's metadata and attachment indexes (an attachment's
    bytes only with ``attachments``); None where there is no usable summary (a cut-off
    file, or one written without those indexes): then the caller walks the file."""
    tail = FOOTER.size + len(MAGIC)
    if size < len(MAGIC) + tail:
        return None
    try:
        with open(path, "rb") as f:
            f.seek(size - tail)
            end = f.read(tail)
            op, length, start, _offsets, _crc = FOOTER.unpack_from(end, 0)
            if op != OP_FOOTER or length != 20 or end[FOOTER.size :] != MAGIC:
                return None
            if not len(MAGIC) <= start < size - tail:
                return None
            f.seek(start)
            summary = f.read(size - tail - start)
            found: list[tuple[int, int, str]] = []  # (offset, length, kind)
            at = 0
            while at + 9 <= len(summary):
                rop, rlen = REC.unpack_from(summary, at)
                body = summary[at + 9 : at + 9 + rlen]
                if len(body) < rlen:
                    return None
                if rop in (OP_ATTACHMENT_INDEX, OP_METADATA_INDEX):
                    off, ln = struct.unpack_from("<QQ", body, 0)
                    if off + ln > start or ln < 9:
                        return None
                    found.append(
                        (off, ln, "attachment" if rop == OP_ATTACHMENT_INDEX else "metadata")
                    )
                at += 9 + rlen
            if not any(k == "metadata" for *_, k in found):
                return None
            out: list[tuple[str, Any]] = []
            f.seek(len(MAGIC))  # the Header record: who wrote the file
            head = f.read(9)
            hop, hlen = REC.unpack_from(head, 0)
            if hop == OP_HEADER:
                body = f.read(hlen)
                profile, library_at = string(body, 0)
                out.append(("header", (profile, string(body, library_at)[0])))
            for off, ln, kind in sorted(found):
                f.seek(off)
                rec = f.read(ln)
                want = OP_ATTACHMENT if kind == "attachment" else OP_METADATA
                if len(rec) < ln or rec[0] != want:
                    return None
                if kind == "metadata":
                    out.append(("metadata", parse_metadata(rec[9:])))
                elif attachments:
                    out.append(("attachment", parse_attachment(rec[9:])))
                else:
                    name, _ = string(rec, 9 + 16)
                    out.append(("attachment", (name, b"")))
            return out
    except (OSError, struct.error, UnicodeDecodeError, ValueError):
        return None
