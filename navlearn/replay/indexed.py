"""A recording's decisions as NumPy columns, found through its MCAP message indexes.

What :mod:`navlearn.replay.tables` reads: every decision's fields as columns, a batch of whole
episodes at a time, without an :class:`navlearn.replay.reader.Episode` object per episode.
Where :mod:`navlearn.replay.columns` walks each decision chunk record by record to find
its messages, this reader takes their offsets from the message indexes that follow
every chunk (written by default since issue 17), so a chunk costs one decompression
and a handful of NumPy operations for a whole batch:

- ``/sensor/sonar``: a navlearn LaserScan ends with its 12 ranges (field 6, 96 bytes of
  packed doubles, after the same constant fields every time); they are read at the end
  of each message, after checking that the bytes before them are that field's key and
  length and those constant fields.
- ``/robot/pose`` and ``/sensor/camera``: read field by field in field-number order
  (as protobuf writes them, each field optional), for all messages of a batch at once,
  and checked to end where the message ends.
- the log times come from the message indexes; states, actions, modes, learned flags
  and rewards from the ``/episode`` messages (their packed columns).

Anything else (no message indexes, the compact layout; a chunk laid out otherwise; a
sonar message that fails the check) raises :class:`navlearn.replay.wire.Unsupported`, and the
caller reads through ``Recording.episodes(sensors=True)`` instead. A cut or damaged
record ends the file as in the other readers, and sets ``Recording.truncated``.
"""

from __future__ import annotations

import math
import mmap
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from navlearn.record import messages as m
from navlearn.replay import layout, wire
from navlearn.replay.episode import Source
from navlearn.replay.wire import PAD, Unsupported, varint
from navlearn.sim.sensors import N_SONAR

_RANGES_KEY = bytes([6 << 3 | 2, 8 * N_SONAR])  # LaserScan.ranges: field 6, 96 bytes


@dataclass
class ColumnBatch:
    """Whole episodes: per-decision columns (n rows) and per-episode ones (k rows)."""

    # per decision
    t: np.ndarray  # float64 s, the decision's start on the file's clock
    episode_row: np.ndarray  # int64, the row of its episode in the per-episode columns
    step: np.ndarray  # int32
    state: np.ndarray  # int64
    action: np.ndarray  # int64
    mode: np.ndarray  # int64, codes.Mode values
    learned: np.ndarray  # bool
    reward: np.ndarray  # float64
    next_state: np.ndarray  # int64
    pose: np.ndarray  # (n, 3) float64: x m, y m, heading rad
    sonar: np.ndarray  # (n, 12) float64, metres
    camera: np.ndarray  # (n, 4) float64: visible, g_x, g_h, side
    # per episode
    index: np.ndarray  # int64
    world: list[str]
    seed: np.ndarray  # uint64
    outcome: np.ndarray  # int64, messages.OUTCOMES
    steps: np.ndarray  # int64
    ticks: np.ndarray  # int64
    duration: np.ndarray  # float64 s
    start_pose: np.ndarray  # (k, 3)
    end_pose: np.ndarray  # (k, 3)
    terminated: np.ndarray  # bool
    truncated: np.ndarray  # bool

    @property
    def decisions(self) -> int:
        return len(self.t)


def _sonar_prefix() -> bytes:
    """The constant LaserScan fields our recorder writes before the ranges."""
    # lazily: each Foxglove module builds every schema, and few readers come here
    from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan

    fixed = LaserScan(frame_id="robot", start_angle=0.0, end_angle=2 * math.pi * 11 / 12)
    fixed.pose.orientation.w = 1.0
    return fixed.SerializeToString() + _RANGES_KEY


class _Batch:
    """Decision chunks and /episode messages gathered until a batch is decoded."""

    def __init__(self) -> None:
        self.datas: list[bytes] = []
        # per chunk: channel -> (where its message index entries start in the file, count)
        self.offsets: list[dict[int, tuple[int, int]]] = []
        self.episodes: list[bytes] = []
        self.size = 0

    def __len__(self) -> int:
        return len(self.episodes)


def _equal(u8: np.ndarray, at: np.ndarray, const: bytes) -> bool:
    """Whether the bytes at every ``at`` are ``const`` (compared 8 bytes at a time)."""
    padded = const + bytes(-len(const) % 8)
    words = np.frombuffer(padded, "<u8")
    for i, w in enumerate(words):
        keep = min(8, len(const) - 8 * i)
        mask = np.uint64((1 << (8 * keep)) - 1)
        if np.any((u8[at + 8 * i] & mask) != (w & mask)):
            return False
    return True


class _Cursor:
    """Positions in many protobuf messages at once, read field by field in number order
    (as protobuf writes them), each field optional (proto3 leaves out a default)."""

    def __init__(self, b: np.ndarray, start: np.ndarray, stop: np.ndarray) -> None:
        self.b, self.pos, self.stop = b, start.copy(), stop

    def has(self, key: int) -> np.ndarray:
        return (self.pos < self.stop) & (self.b[np.minimum(self.pos, len(self.b) - 1)] == key)

    def varint(self, number: int) -> np.ndarray:
        """A varint field's values (0 where absent), as uint64."""
        here = np.flatnonzero(self.has(number << 3))
        out = np.zeros(len(self.pos), np.uint64)
        if here.size:
            val, size = varint(self.b, self.pos[here] + 1)
            out[here] = val
            self.pos[here] += 1 + size
        return out

    def double(self, number: int, f8: np.ndarray) -> np.ndarray:
        here = np.flatnonzero(self.has(number << 3 | 1))
        out = np.zeros(len(self.pos), np.float64)
        out[here] = f8[self.pos[here] + 1]
        self.pos[here] += 9
        return out

    def skip_short(self, number: int) -> None:
        """A length-delimited field under 128 bytes: skipped."""
        here = np.flatnonzero(self.has(number << 3 | 2))
        self.pos[here] += 2 + self.b[self.pos[here] + 1].astype(np.int64)

    def done(self, what: str) -> None:
        if np.any(self.pos != self.stop):
            raise Unsupported(f"{what} laid out otherwise than navlearn writes it")


_FRAMES = b"\x12\x05world\x1a\x05robot"  # FrameTransform fields 2 and 3, as navlearn writes them


def _pose(
    b: np.ndarray, u8: np.ndarray, f8: np.ndarray, start: np.ndarray, stop: np.ndarray
) -> np.ndarray:
    """(n, 3) x, y, heading of foxglove.FrameTransform messages ``b[start:stop]``."""
    c = _Cursor(b, start, stop)
    c.skip_short(1)  # timestamp
    if len(start) and not _equal(u8, c.pos, _FRAMES):
        raise Unsupported("a FrameTransform between other frames than world and robot")
    c.pos += len(_FRAMES)
    out = np.zeros((len(start), 4))
    for field, (a, z) in (
        (wire.FRAME_TRANSLATION, (wire.VECTOR_X, wire.VECTOR_Y)),
        (wire.FRAME_ROTATION, (wire.QUATERNION_Z, wire.QUATERNION_W)),
    ):
        here = c.has(field << 3 | 2)
        inner_stop = np.where(here, c.pos + 2 + b[c.pos + 1].astype(np.int64), c.pos)
        c.pos[here] += 2
        inner = _Cursor(b, c.pos, inner_stop)
        if field == wire.FRAME_TRANSLATION:
            out[:, 0], out[:, 1] = inner.double(a, f8), inner.double(z, f8)
        else:
            out[:, 2], out[:, 3] = inner.double(a, f8), inner.double(z, f8)
        inner.done("a FrameTransform")
        c.pos = inner_stop
    c.done("a FrameTransform")
    heading = 2.0 * np.arctan2(out[:, 2], out[:, 3])
    return np.stack([out[:, 0], out[:, 1], heading], axis=1)


def _camera(b: np.ndarray, f8: np.ndarray, start: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """(n, 4) visible, g_x, g_h, side of navlearn.Camera messages ``b[start:stop]``."""
    c = _Cursor(b, start, stop)
    c.varint(1)  # episode
    c.varint(2)  # step
    visible = c.varint(wire.CAMERA_VISIBLE) != 0
    g_x = c.double(wire.CAMERA_G_X, f8)
    g_h = c.double(wire.CAMERA_G_H, f8)
    side = c.varint(wire.CAMERA_SIDE).view(np.int64).astype(np.int32)  # int32: sign-extended
    c.done("a Camera message")
    return np.stack([visible.astype(np.float64), g_x, g_h, side.astype(np.float64)], axis=1)


def _decode(
    batch: _Batch, topics: dict[str, int], prefix: bytes, file_u8: np.ndarray
) -> ColumnBatch:
    """One batch's columns (the module docstring)."""
    k = len(batch.episodes)
    heads = [m.Episode.FromString(d) for d in batch.episodes]
    steps = np.fromiter((e.steps for e in heads), np.int64, k)
    if len(batch.offsets) != int(np.count_nonzero(steps)):
        raise Unsupported("an episode with decisions and no decision chunk, or the reverse")
    if not {m.TOPIC_SONAR, m.TOPIC_POSE, m.TOPIC_CAMERA} <= topics.keys() and len(batch.offsets):
        raise Unsupported("no sensor channels")
    n = int(steps.sum())
    states: list[int] = []
    actions: list[int] = []
    modes: list[int] = []
    learned: list[bool] = []
    rewards: list[float] = []
    for e in heads:
        if len(e.states) != e.steps:
            raise Unsupported("an /episode whose columns do not have its steps")
        states.extend(e.states)
        actions.extend(e.actions)
        modes.extend(e.modes)
        learned.extend(e.learned)
        rewards.extend(e.rewards)
    state = np.array(states, np.int64)
    ends = np.cumsum(steps)
    next_state = np.empty(n, np.int64)
    if n:
        next_state[:-1] = state[1:]
        finals = np.fromiter((e.final_state for e in heads), np.int64, k)
        has = steps > 0
        next_state[ends[has] - 1] = finals[has]

    # the sensor messages: their offsets in the batch, from the message indexes
    lengths = [len(d) for d in batch.datas]
    bases = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    raw = b"".join([*batch.datas, bytes(PAD)])
    b = np.frombuffer(raw, np.uint8)
    u8 = np.ndarray((len(raw) - 7,), dtype="<u8", buffer=raw, strides=(1,))
    f8 = np.ndarray((len(raw) - 7,), dtype="<f8", buffer=raw, strides=(1,))

    chunk_steps = steps[steps > 0]

    def where(topic: str) -> tuple[np.ndarray, np.ndarray]:
        """(log times, offsets in the batch) of a topic's messages, from the indexes."""
        cid = topics[topic]
        found = [off.get(cid, (0, 0)) for off in batch.offsets]
        first = np.fromiter((p for p, _ in found), np.int64, len(found))
        count = np.fromiter((c for _, c in found), np.int64, len(found))
        if np.any(count != chunk_steps):
            raise Unsupported(f"{topic}: a chunk's messages are not its episode's decisions")
        k = np.arange(n) - np.repeat(ends[steps > 0] - chunk_steps, chunk_steps)
        entry = (
            np.repeat(first, count) + layout.INDEX_ENTRY * k
        )  # (log time, offset) pairs of 8 bytes each
        at = file_u8[entry + 8].astype(np.int64) + np.repeat(bases[:-1], count)
        return file_u8[entry], at

    t_ns, at = where(m.TOPIC_SONAR)
    if n and (np.any(b[at] != layout.OP_MESSAGE)):
        raise Unsupported("a message index entry that is not a message")
    stop = at + 9 + u8[at + 1].astype(np.int64)
    ranges = stop - 8 * N_SONAR
    if n and (
        np.any(ranges - len(prefix) < at + layout.MESSAGE_HEADER)
        or not _equal(u8, ranges - len(prefix), prefix)
    ):
        raise Unsupported("a LaserScan laid out otherwise than navlearn writes it")
    sonar = f8[ranges[:, None] + 8 * np.arange(N_SONAR)]
    _, at = where(m.TOPIC_POSE)
    pose = _pose(b, u8, f8, at + layout.MESSAGE_HEADER, at + 9 + u8[at + 1].astype(np.int64))
    _, at = where(m.TOPIC_CAMERA)
    camera = _camera(b, f8, at + layout.MESSAGE_HEADER, at + 9 + u8[at + 1].astype(np.int64))
    row = np.repeat(np.arange(k), steps)
    return ColumnBatch(
        t=t_ns.astype(np.float64) / 1e9,
        episode_row=row,
        step=(np.arange(n) - np.repeat(ends - steps, steps)).astype(np.int32),
        state=state,
        action=np.array(actions, np.int64),
        mode=np.array(modes, np.int64),
        learned=np.array(learned, bool),
        reward=np.array(rewards, np.float64),
        next_state=next_state,
        pose=pose,
        sonar=sonar,
        camera=camera,
        index=np.fromiter((e.index for e in heads), np.int64, k),
        world=[e.world for e in heads],
        seed=np.fromiter((e.seed for e in heads), np.uint64, k),
        outcome=np.fromiter((e.outcome for e in heads), np.int64, k),
        steps=steps,
        ticks=np.fromiter((e.ticks for e in heads), np.int64, k),
        duration=np.fromiter((e.duration for e in heads), np.float64, k),
        start_pose=np.array(
            [(e.start_x, e.start_y, e.start_heading) for e in heads], np.float64
        ).reshape(-1, 3),
        end_pose=np.array([(e.end_x, e.end_y, e.end_heading) for e in heads], np.float64).reshape(
            -1, 3
        ),
        terminated=np.fromiter((e.terminated for e in heads), bool, k),
        truncated=np.fromiter((e.truncated for e in heads), bool, k),
    )


def _release(mm: mmap.mmap, upto: int) -> None:
    """Give back the pages of the map read so far: without it the whole file ends up in
    the process's resident memory (a 1M-decision file: 190 MB more at the peak)."""
    size = upto - upto % mmap.PAGESIZE
    if size and hasattr(mm, "madvise") and hasattr(mmap, "MADV_DONTNEED"):
        mm.madvise(mmap.MADV_DONTNEED, 0, size)


def column_batches(rec: Source, batch_bytes: int = 8 << 20) -> Iterator[ColumnBatch]:
    """The decisions of ``rec`` in batches of whole episodes (about ``batch_bytes`` of
    decision chunks each); :class:`Unsupported` where the file is not laid out for it
    (raised before the first batch for a compact file)."""
    prefix = _sonar_prefix()
    channels: dict[int, str] = {}
    topics: dict[str, int] = {}
    batch = _Batch()
    pending: tuple[bytes, dict[int, tuple[int, int]]] | None = None  # a decision chunk
    cut = True
    with open(rec.path, "rb") as f:
        size = f.seek(0, 2)
        if size < len(layout.MAGIC):
            raise Unsupported("shorter than the MCAP magic")
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    view = memoryview(mm)
    # the file as unaligned little-endian u64 at every byte (message index entries)
    file_u8 = np.ndarray((max(size - 7, 0),), dtype="<u8", buffer=mm, strides=(1,))
    try:
        if view[: len(layout.MAGIC)] != layout.MAGIC:
            raise Unsupported("no MCAP magic")
        pos = len(layout.MAGIC)
        while pos + 9 <= size:
            op, length = layout.REC.unpack_from(mm, pos)
            body = pos + 9
            end = body + length
            if end > size:
                break  # cut inside a record
            if op == layout.OP_CHUNK:
                t0, t1, usize, crc = layout.CHUNK_HEAD.unpack_from(mm, body)
                try:
                    data = layout.chunk_data(view[body + layout.CHUNK_HEAD.size : end], usize, crc)
                except layout.UnknownCompression:
                    data = None
                if data is None:
                    break  # a damaged chunk: the cut
                data = bytes(data)  # an uncompressed chunk is a view of the map
                # the message indexes right after it
                index: dict[int, tuple[int, int]] = {}
                nxt = end
                index_cut = False  # the file ends in the indexes
                while nxt + 9 <= size and mm[nxt] == layout.OP_MESSAGE_INDEX:
                    _, ilen = layout.REC.unpack_from(mm, nxt)
                    if nxt + 9 + ilen > size:
                        index_cut = True
                        break
                    cid, nbytes = layout.INDEX_HEAD.unpack_from(mm, nxt + 9)
                    if 6 + nbytes != ilen or nbytes % layout.INDEX_ENTRY:
                        raise Unsupported("a message index record of a wrong length")
                    index[cid] = (nxt + 15, nbytes // layout.INDEX_ENTRY)
                    nxt += 9 + ilen
                if index_cut or (t0 != t1 and not index and nxt + 9 > size):
                    break  # cut in or right after the chunk's indexes: no /episode follows
                if t0 != t1:  # a decision chunk
                    if not index:
                        raise Unsupported("a chunk without message indexes (the compact layout)")
                    if pending is not None:
                        raise Unsupported("two decision chunks for one episode")
                    pending = (data, index)
                else:
                    messages = layout.message_list(data, channels)
                    topics = {name: c for c, name in channels.items()}
                    for topic, _t, msg in messages:
                        if topic == m.TOPIC_EPISODE:
                            if pending is not None:
                                batch.datas.append(pending[0])
                                batch.offsets.append(pending[1])
                                batch.size += len(pending[0])
                                pending = None
                            batch.episodes.append(msg)
                        elif topic in (m.TOPIC_SONAR, m.TOPIC_POSE, m.TOPIC_CAMERA):
                            raise Unsupported("a sensor message in a single-instant chunk")
                    if batch.size >= batch_bytes:
                        yield _decode(batch, topics, prefix, file_u8)
                        batch = _Batch()
                        _release(mm, nxt)
                pos = nxt
                continue
            if op == layout.OP_FOOTER:
                cut = bytes(view[end : end + len(layout.MAGIC)]) != layout.MAGIC
                break
            if op == layout.OP_CHANNEL:
                layout.register_channel(bytes(view[body:end]), channels)
                topics = {name: c for c, name in channels.items()}
            elif op == layout.OP_MESSAGE:
                raise Unsupported("a message outside any chunk")
            pos = end
        if len(batch):
            yield _decode(batch, topics, prefix, file_u8)
    finally:
        del view, file_u8
        try:
            mm.close()
        except BufferError:  # a NumPy view of an index still alive: the GC closes it
            pass
    if cut:
        rec.truncated = True
