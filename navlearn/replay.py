"""Reading recordings: episodes as NumPy columns, metadata, attachments (SPEC 5).

:func:`open_recording` checks that a file is a navlearn recording and reads its
metadata; :meth:`Recording.episodes` is a generator over its complete episodes, each
with its per-decision columns as arrays. Reading streams the file chunk by chunk, so a
recording of any size is read in bounded memory, and a file cut off at any byte (a
crash, a full disk) yields every episode that ended before the cut, with
``Recording.truncated`` set.

Speed: an episode's decision columns travel in its ``/episode`` message, which sits
alone in its own chunk (``recording.LAYOUT``), so listing episodes or rebuilding a
Q-table decompresses one small chunk per episode and skips the sensor data. With
``sensors=True`` the decision chunks are decoded too (sonar, pose, camera).
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from navlearn import messages as m
from navlearn.errors import RecordingError

MAGIC = b"\x89MCAP0\r\n"
# MCAP opcodes (mcap spec)
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 0x06, 0x09, 0x0C, 0x0F
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_REC = struct.Struct("<BQ")  # opcode, length
_MSG = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed crc


@dataclass
class Episode:
    """One recorded trial: its summary and its decisions as columns."""

    index: int
    world: str
    seed: int
    outcome: str  # REACHED, COLLIDED, TIMEOUT or OUT_OF_FIELD
    steps: int  # decisions
    ticks: int  # sensing periods
    duration: float  # seconds
    start_pose: tuple[float, float, float]
    end_pose: tuple[float, float, float]
    states: np.ndarray  # (steps,) int64, the state each decision was taken in
    actions: np.ndarray  # (steps,) int64
    modes: np.ndarray  # (steps,) int64, messages.MODE_*
    learned: np.ndarray  # (steps,) bool
    rewards: np.ndarray  # (steps,) float64
    next_states: np.ndarray  # (steps,) int64
    terminated: bool
    truncated: bool
    end_time_ns: int = 0
    # with sensors=True: per-decision sensor columns at the start of each decision
    t: np.ndarray | None = None  # (steps,) seconds on the file's clock
    pose: np.ndarray | None = None  # (steps, 3) x m, y m, heading rad
    sonar: np.ndarray | None = None  # (steps, 12) metres
    camera: np.ndarray | None = None  # (steps, 4) visible, g_x, g_h, side

    @property
    def reached(self) -> bool:
        return self.outcome == "REACHED"

    @property
    def terminals(self) -> np.ndarray:
        """(steps,) bool: which decisions ended in a terminal state (no bootstrap)."""
        out = np.zeros(self.steps, dtype=bool)
        if self.steps and self.terminated:
            out[-1] = True
        return out


@dataclass
class Recording:
    """An opened recording: metadata, attachments, and a generator of episodes."""

    path: Path
    metadata: dict[str, Any]
    result: dict[str, Any] = field(default_factory=dict)
    attachment_names: list[str] = field(default_factory=list)
    truncated: bool = False
    channel_counts: dict[str, int] = field(default_factory=dict)
    # every attachment's bytes by name (the last of each name), read in one walk of the
    # file at the first look-up: a few tables of a few hundred KB
    _attachments: dict[str, bytes] | None = field(default=None, repr=False, compare=False)
    # False once the batch sensor decoder (replay_columns) handed a read over to the
    # message-by-message one
    fast_sensors: bool = True
    # the navlearn.repack metadata of a file written by `navlearn repack` (its source,
    # whether that was cut off), else empty
    repack: dict[str, Any] = field(default_factory=dict)

    @property
    def phase(self) -> str:
        return str(self.metadata.get("phase", ""))

    @property
    def world(self) -> str:
        return str(self.metadata.get("world", ""))

    def spec(self):
        """The quantiser spec the recording was made with."""
        from navlearn.quantizer import QuantizerSpec, default_spec

        raw = self.metadata.get("quantizer")
        if raw is None:
            return default_spec()
        return QuantizerSpec.from_dict(raw)

    def world_data(self) -> dict[str, Any] | None:
        return self.metadata.get("world_data")

    def attachment(self, name: str) -> np.ndarray | None:
        """A ``.npy`` attachment by name (the last one of that name), or None."""
        if self._attachments is None:
            self._attachments = dict(_scan_attachments(self.path))
        found = self._attachments.get(name)
        if found is None:
            return None
        try:
            return np.load(io.BytesIO(found), allow_pickle=False)
        except ValueError as exc:
            raise RecordingError(
                f"{self.path}: attachment {name} is not a .npy array: {exc}"
            ) from None

    def episodes(
        self, sensors: bool = False, start: int = 0, stop: int | None = None, fast: bool = True
    ) -> Iterator[Episode]:
        """The complete episodes, in order (``start``..``stop`` by episode position).

        With ``sensors=True`` the sensor columns are decoded in batches with NumPy
        (:mod:`navlearn.replay_columns`); ``fast=False`` decodes them message by message.
        """
        if sensors and fast:
            from navlearn.replay_columns import episodes_with_sensors

            yield from episodes_with_sensors(self, start, stop)
        else:
            yield from _iter_episodes(self, sensors, start, stop)

    def to_arrow(self):
        """Every decision as a ``pyarrow.Table``, one row each (:mod:`navlearn.export`)."""
        from navlearn.export import to_arrow

        return to_arrow(self)

    def episodes_table(self):
        """Every complete episode as a ``pyarrow.Table``, one row each (:mod:`navlearn.export`)."""
        from navlearn.export import episodes_table

        return episodes_table(self)

    def scan(self) -> dict[str, Any]:
        """One pass over the whole file: message counts per topic, episodes, truncation."""
        counts: dict[str, int] = {}
        outcomes: dict[str, int] = {}
        n_ep = decisions = 0
        for kind, payload in _walk(self.path, lambda c: True, want_messages=True):
            if kind == "message":
                topic, _t, data = payload
                counts[topic] = counts.get(topic, 0) + 1
                if topic == m.TOPIC_EPISODE:
                    e = m.Episode.FromString(data)
                    name = m.OUTCOMES[e.outcome]
                    outcomes[name] = outcomes.get(name, 0) + 1
                    n_ep += 1
                    decisions += e.steps
            elif kind == "truncated":
                self.truncated = True
        self.channel_counts = counts
        return {"channels": counts, "episodes": n_ep, "decisions": decisions, "outcomes": outcomes}


def open_recording(path: str | Path) -> Recording:
    """Open a navlearn recording; :class:`RecordingError` if it is not one."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: no such file")
    if p.is_dir():
        raise RecordingError(f"{p}: is a directory, not a recording")
    size = p.stat().st_size
    if size == 0:
        raise RecordingError(f"{p}: empty file, not an MCAP recording")
    with open(p, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC[: len(head)] or len(head) < len(MAGIC):
        raise RecordingError(f"{p}: not an MCAP file")
    meta: dict[str, Any] | None = None
    result: dict[str, Any] = {}
    names: list[str] = []
    truncated = False
    repack: dict[str, str] = {}
    # a complete file lists its metadata and attachments in its summary: a few reads
    # instead of a walk over every record (with message indexes, nine an episode)
    for kind, payload in _summary_items(p, size) or _walk(p, lambda c: False, want_messages=False):
        if kind == "metadata":
            name, data = payload
            if name == m.METADATA_NAME and meta is None:
                meta = data
            elif name == m.METADATA_NAME + ".result":
                result = data
            elif name == m.METADATA_NAME + ".repack":
                repack = data
        elif kind == "attachment":
            names.append(payload[0])
        elif kind == "truncated":
            truncated = True
    if meta is None:
        raise RecordingError(
            f"{p}: an MCAP file but not a navlearn recording (no 'navlearn' metadata)"
        )
    rec = Recording(p, _decode_meta(meta), _decode_meta(result), names, truncated)
    rec.repack = dict(repack)
    return rec


def _decode_meta(data: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in data.items():
        try:
            out[k] = json.loads(v)
        except (json.JSONDecodeError, TypeError):
            out[k] = v
    return out


def _iter_episodes(
    rec: Recording, sensors: bool, start: int, stop: int | None
) -> Iterator[Episode]:
    layout_known = rec.metadata.get("layout") == "episode-chunks-v1"
    if sensors or not layout_known:
        want = lambda c: True  # noqa: E731 - every chunk
    else:
        want = lambda c: c[0] == c[1]  # noqa: E731 - single-instant chunks: episodes, world
    pending: dict[str, list] = _new_pending() if sensors else {}
    pos = 0
    for kind, payload in _walk(rec.path, want, want_messages=True):
        if kind == "truncated":
            rec.truncated = True
            continue
        if kind != "message":
            continue
        topic, t, data = payload
        if topic == m.TOPIC_EPISODE:
            if pos >= start and (stop is None or pos < stop):
                ep = episode_from_message(m.Episode.FromString(data), t)
                if sensors:
                    _attach_sensors(ep, pending)
                yield ep
            pos += 1
            if sensors:
                pending = _new_pending()
            if stop is not None and pos >= stop:
                return
        elif sensors and topic in _SENSOR_TOPICS and pos >= start:
            _collect_sensor(pending, topic, t, data)


def episode_from_message(e: Any, t: int) -> Episode:
    """An Episode from a decoded ``/episode`` message logged at ``t`` (ns)."""
    states = np.array(e.states, dtype=np.int64)
    nxt = np.empty_like(states)
    if len(states):
        nxt[:-1] = states[1:]
        nxt[-1] = e.final_state
    return Episode(
        index=e.index,
        world=e.world,
        seed=e.seed,
        outcome=m.OUTCOMES[e.outcome],
        steps=e.steps,
        ticks=e.ticks,
        duration=e.duration,
        start_pose=(e.start_x, e.start_y, e.start_heading),
        end_pose=(e.end_x, e.end_y, e.end_heading),
        states=states,
        actions=np.array(e.actions, dtype=np.int64),
        modes=np.array(e.modes, dtype=np.int64),
        learned=np.array(e.learned, dtype=bool),
        rewards=np.array(e.rewards, dtype=np.float64),
        next_states=nxt,
        terminated=e.terminated,
        truncated=e.truncated,
        end_time_ns=t,
    )


def _new_pending() -> dict[str, list]:
    return {"t": [], "pose": [], "sonar": [], "camera": []}


_SENSOR_TOPICS = frozenset((m.TOPIC_SONAR, m.TOPIC_POSE, m.TOPIC_CAMERA))
_FOX: dict[str, Any] = {}


def _foxglove_classes() -> dict[str, Any]:
    """LaserScan and FrameTransform, imported once (they pull in every Foxglove schema)."""
    if not _FOX:
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan

        _FOX.update(LaserScan=LaserScan, FrameTransform=FrameTransform)
    return _FOX


def _collect_sensor(pending: dict[str, list], topic: str, t: int, data: bytes) -> None:
    if topic == m.TOPIC_SONAR:
        pending["sonar"].append(list(_foxglove_classes()["LaserScan"].FromString(data).ranges))
        pending["t"].append(t)
    elif topic == m.TOPIC_POSE:
        tf = _foxglove_classes()["FrameTransform"].FromString(data)
        heading = 2.0 * np.arctan2(tf.rotation.z, tf.rotation.w)
        pending["pose"].append((tf.translation.x, tf.translation.y, heading))
    elif topic == m.TOPIC_CAMERA:
        c = m.Camera.FromString(data)
        pending["camera"].append((float(c.visible), c.g_x, c.g_h, float(c.side)))


def _attach_sensors(ep: Episode, pending: dict[str, list]) -> None:
    n = ep.steps
    # the episode's decisions are the last n of what its chunks held (n may be 0)
    take = slice(len(pending["t"]) - n, None)
    ep.t = np.array(pending["t"][take], dtype=np.float64) / 1e9
    ep.pose = np.array(pending["pose"][take], dtype=np.float64).reshape(-1, 3)
    ep.sonar = np.array(pending["sonar"][take], dtype=np.float64).reshape(-1, 12)
    ep.camera = np.array(pending["camera"][take], dtype=np.float64).reshape(-1, 4)


# -- a minimal streaming MCAP record walker --------------------------------------------
# The mcap library's StreamReader parses every record of every chunk into objects; this
# walker reads record headers only and decodes just the chunks and messages asked for,
# which is what makes reading a million decisions fast. It stops cleanly at a cut.


def _walk(path: Path, want_chunk, want_messages: bool) -> Iterator[tuple[str, Any]]:
    """Yield ("metadata", (name, dict)), ("attachment", (name, bytes)),
    ("message", (topic, log_time, data)) and, at a cut, ("truncated", None)."""
    channels: dict[int, str] = {}
    size = path.stat().st_size
    with open(path, "rb") as f:
        if f.read(8) != MAGIC:
            yield "truncated", None
            return
        complete = False
        while True:
            try:
                items, done = _next_record(f, size, channels, want_chunk, want_messages)
            except (struct.error, UnicodeDecodeError, ValueError, OverflowError, MemoryError):
                break  # a damaged record: everything from here on is lost
            yield from items
            if done is not None:
                complete = done
                break
        if not complete:
            yield "truncated", None


def _next_record(
    f: Any, size: int, channels: dict[int, str], want_chunk: Any, want_messages: bool
) -> tuple[list[tuple[str, Any]], bool | None]:
    """Read one record: what it yields, and None to go on, True at an intact end of
    file (footer and closing magic), False at a cut."""
    head = f.read(9)
    if len(head) < 9:
        return [], False
    op, length = _REC.unpack(head)
    if f.tell() + length > size:
        return [], False
    if op == OP_CHUNK:
        t0, t1, usize, crc = _CHUNK_HEAD.unpack(f.read(28))
        if not want_messages or not want_chunk((t0, t1)):
            f.seek(length - 28, 1)
            return [], None
        rest = f.read(length - 28)
        clen = _U32.unpack_from(rest, 0)[0]
        compression = rest[4 : 4 + clen].decode()
        (rlen,) = _U64.unpack_from(rest, 4 + clen)
        raw = rest[12 + clen : 12 + clen + rlen]
        data = _decompress(compression, raw, usize)
        if data is None or (crc and zlib.crc32(data) != crc):
            return [], False  # a damaged chunk: treat as the cut
        return list(_chunk_messages(data, channels)), None
    body = f.read(length)
    if op == OP_CHANNEL:
        _register_channel(body, channels)
    elif op == OP_MESSAGE and want_messages:
        cid, _seq, t, _pt = _MSG.unpack_from(body, 0)
        if cid in channels:
            return [("message", (channels[cid], t, body[22:]))], None
    elif op == OP_METADATA:
        return [("metadata", _parse_metadata(body))], None
    elif op == OP_ATTACHMENT:
        return [("attachment", _parse_attachment(body))], None
    elif op == OP_FOOTER:
        return [], f.read(8) == MAGIC
    return [], None


_ZSTD: list[Any] = []


def _zstd() -> Any:
    """One zstd decompressor, reused for every chunk."""
    if not _ZSTD:
        import zstandard

        _ZSTD.append(zstandard.ZstdDecompressor())
    return _ZSTD[0]


def _decompress(compression: str, raw: bytes, usize: int) -> bytes | None:
    try:
        if compression == "zstd":
            return _zstd().decompress(raw, max_output_size=usize)
        if compression == "lz4":
            import lz4.frame

            return lz4.frame.decompress(raw)
        if compression == "":
            return raw
    except Exception:  # noqa: BLE001 - any decoder failure is a damaged chunk
        return None
    return None


def _chunk_messages(data: bytes, channels: dict[int, str]) -> Iterator[tuple[str, Any]]:
    pos, end = 0, len(data)
    unpack_rec, unpack_msg = _REC.unpack_from, _MSG.unpack_from
    while pos + 9 <= end:
        op, length = unpack_rec(data, pos)
        body_at = pos + 9
        pos = body_at + length
        if op == OP_MESSAGE:
            cid, _seq, t, _pt = unpack_msg(data, body_at)
            topic = channels.get(cid)
            if topic is not None:
                yield "message", (topic, t, data[body_at + 22 : pos])
        elif op == OP_CHANNEL:
            _register_channel(data[body_at:pos], channels)


def _string(buf: bytes, at: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, at)
    return buf[at + 4 : at + 4 + n].decode(), at + 4 + n


def _register_channel(body: bytes, channels: dict[int, str]) -> None:
    (cid,) = _U16.unpack_from(body, 0)
    topic, _ = _string(body, 4)  # after id (2) and schema id (2)
    channels[cid] = topic


def _parse_metadata(body: bytes) -> tuple[str, dict[str, str]]:
    name, at = _string(body, 0)
    (nbytes,) = _U32.unpack_from(body, at)
    at += 4
    stop = at + nbytes
    out: dict[str, str] = {}
    while at < stop:
        k, at = _string(body, at)
        v, at = _string(body, at)
        out[k] = v
    return name, out


def _parse_attachment(body: bytes) -> tuple[str, bytes]:
    at = 16  # log_time, create_time
    name, at = _string(body, at)
    _media, at = _string(body, at)
    (n,) = _U64.unpack_from(body, at)
    return name, body[at + 8 : at + 8 + n]


def _scan_attachments(path: Path) -> Iterator[tuple[str, bytes]]:
    items = _summary_items(path, path.stat().st_size, attachments=True)
    for kind, payload in items or _walk(path, lambda c: False, want_messages=False):
        if kind == "attachment":
            yield payload


OP_ATTACHMENT_INDEX, OP_METADATA_INDEX = 0x0A, 0x0D
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, crc


def _summary_items(
    path: Path, size: int, attachments: bool = False
) -> list[tuple[str, Any]] | None:
    """("metadata", (name, dict)) and ("attachment", (name, bytes or b"")) of a complete
    file, found through its summary's metadata and attachment indexes (an attachment's
    bytes only with ``attachments``); None where there is no usable summary (a cut-off
    file, or one written without those indexes): then the caller walks the file."""
    tail = _FOOTER.size + len(MAGIC)
    if size < len(MAGIC) + tail:
        return None
    try:
        with open(path, "rb") as f:
            f.seek(size - tail)
            end = f.read(tail)
            op, length, start, _offsets, _crc = _FOOTER.unpack_from(end, 0)
            if op != OP_FOOTER or length != 20 or end[_FOOTER.size :] != MAGIC:
                return None
            if not len(MAGIC) <= start < size - tail:
                return None
            f.seek(start)
            summary = f.read(size - tail - start)
            found: list[tuple[int, int, str]] = []  # (offset, length, kind)
            at = 0
            while at + 9 <= len(summary):
                rop, rlen = _REC.unpack_from(summary, at)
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
            for off, ln, kind in sorted(found):
                f.seek(off)
                rec = f.read(ln)
                want = OP_ATTACHMENT if kind == "attachment" else OP_METADATA
                if len(rec) < ln or rec[0] != want:
                    return None
                if kind == "metadata":
                    out.append(("metadata", _parse_metadata(rec[9:])))
                elif attachments:
                    out.append(("attachment", _parse_attachment(rec[9:])))
                else:
                    name, _ = _string(rec, 9 + 16)
                    out.append(("attachment", (name, b"")))
            return out
    except (OSError, struct.error, UnicodeDecodeError, ValueError):
        return None
