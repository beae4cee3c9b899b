"""Decision chunks decoded in batches with NumPy: the sensor columns of a recording.

:meth:`navlearn.replay.reader.Recording.episodes` with ``sensors=True`` reads through here.
The message-by-message decoder of :mod:`navlearn.replay.reader` costs about 15 us a decision in
Python (docs/viewer.md); this reader walks the file once and decodes whole batches of
decision chunks: their records are walked in lockstep, all chunks at once, and the three
sensor messages (foxglove LaserScan and FrameTransform, navlearn Camera) are decoded by a
vectorised scanner of the protobuf wire format. It uses the public format only (MCAP
records, protobuf, the docs/recording.md schemas) and yields what the message-by-message reader
yields, with the same rules (sensor rows pending since the previous /episode message, the
last ``steps`` of them attached; a cut or a damaged chunk ends the file and sets
``truncated``); tests hold the two equal. Where a file holds something it does not
decode, :class:`Unsupported` hands the rest to the message-by-message reader
(``Recording.fast_sensors`` turns False).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from navlearn.record import messages as m
from navlearn.replay.episode import (
    SENSOR_TOPICS,
    Episode,
    Source,
    check_columns,
    decode_episode,
    pad_sensors,
)
from navlearn.replay.layout import (
    CHUNK_HEAD,
    LIBRARY_PREFIX,
    MAGIC,
    OP_CHANNEL,
    OP_CHUNK,
    OP_FOOTER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    REC,
    U64,
    UnknownCompression,
    chunk_data,
    message_list,
    register_channel,
)
from navlearn.replay.wire import (
    CAMERA_G_H,
    CAMERA_G_X,
    CAMERA_SIDE,
    CAMERA_VISIBLE,
    FRAME_ROTATION,
    FRAME_TRANSLATION,
    LASERSCAN_RANGES,
    PAD,
    QUATERNION_W,
    QUATERNION_Z,
    VECTOR_X,
    VECTOR_Y,
    Unsupported,
)
from navlearn.replay.wire import varint as _varint  # the name tests/test_viewer.py reaches
from navlearn.sim.sensors import N_SONAR

_MAGIC = MAGIC  # the name tests/test_viewer.py compares with the layout's
_LOCKSTEP_MIN = 32  # chunks still to walk below which the plain loop is cheaper


@dataclass
class _Sensors:
    """Sensor rows of one decision chunk, per topic (the counts may differ)."""

    t_ns: np.ndarray  # (k,) log times of the sonar messages
    sonar: np.ndarray  # (k, 12)
    pose: np.ndarray  # (k', 3)
    camera: np.ndarray  # (k'', 4)


def _walk_records(data: bytes | memoryview, base: int) -> list[int]:
    """The offsets (from ``base``) of the records of one chunk body, one after another."""
    pos, end = 0, len(data)
    unpack = U64.unpack_from
    out: list[int] = []
    append = out.append
    while pos + 9 <= end:
        append(base + pos)
        pos += 9 + unpack(data, pos + 1)[0]
    if pos != end:
        raise Unsupported("a record runs past its chunk")
    return out


def _records(raw: bytes, u8: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """The record offsets of chunk bodies laid end to end in ``raw`` (``bounds``: their
    edges; ``u8``: ``raw`` as unaligned u64 at every byte).

    Records can only be found one after another, so the chunks are walked in lockstep: one
    NumPy step advances every chunk by one record. A plain Python loop costs about 0.2 us a
    record and a lockstep step about 10 us, so the last few long chunks are walked plainly.
    """
    pos, end = bounds[:-1], bounds[1:]
    live = pos < end
    pos, end = pos[live], end[live]
    out = []
    while pos.size > _LOCKSTEP_MIN:
        out.append(pos)
        size = u8[pos + 1]
        if np.any(size > np.uint64(1 << 40)):
            raise Unsupported("a record length beyond any chunk")
        pos = pos + 9 + size.astype(np.int64)
        live = pos < end
        if not live.all():
            if np.any(pos[~live] != end[~live]):
                raise Unsupported("a record runs past its chunk")
            pos, end = pos[live], end[live]
    view = memoryview(raw)
    for a, z in zip(pos.tolist(), end.tolist(), strict=True):
        out.append(np.array(_walk_records(view[a:z], a), np.int64))
    return np.sort(np.concatenate(out)) if out else np.zeros(0, np.int64)


def _fields(
    b: np.ndarray, start: np.ndarray, stop: np.ndarray, wanted: Sequence[int]
) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Top-level fields of protobuf messages ``b[start:stop]``: for each wanted field
    number, (value offset or -1 if absent, value length, wire type)."""
    n = len(start)
    res = {
        f: (np.full(n, -1, np.int64), np.zeros(n, np.int64), np.zeros(n, np.int8)) for f in wanted
    }
    seen = {f: np.zeros(n, np.int32) for f in wanted}
    idx = np.flatnonzero(start < stop)
    pos = start[idx]
    while idx.size:
        tag, tlen = _varint(b, pos)
        wt = (tag & np.uint64(7)).astype(np.int8)
        num = (tag >> np.uint64(3)).astype(np.int64)
        vpos = pos + tlen
        vlen = np.zeros(len(idx), np.int64)
        m0, m2 = wt == 0, wt == 2
        if not np.all(m0 | m2 | (wt == 1) | (wt == 5)):
            raise Unsupported("a protobuf group or a bad wire type")
        if m0.any():
            vlen[m0] = _varint(b, vpos[m0])[1]
        vlen[wt == 1] = 8
        vlen[wt == 5] = 4
        if m2.any():
            size, slen = _varint(b, vpos[m2])
            if np.any(size > np.uint64(1 << 30)):
                raise Unsupported("a length-delimited field too long")
            vpos[m2] += slen
            vlen[m2] = size.astype(np.int64)
        for f in wanted:
            sel = num == f
            if sel.any():
                at = idx[sel]
                res[f][0][at], res[f][1][at], res[f][2][at] = vpos[sel], vlen[sel], wt[sel]
                seen[f][at] += 1
        pos = vpos + vlen
        end = stop[idx]
        if np.any(pos > end):
            raise Unsupported("a protobuf field runs past its message")
        live = pos < end
        idx, pos = idx[live], pos[live]
    for f in wanted:
        # a repeated scalar is last-one-wins and a repeated packed field concatenates:
        # neither is written by navlearn, so neither is decoded here
        if np.any(seen[f] > 1):
            raise Unsupported(f"field {f} repeated")
    return res


def _present(fld: tuple[np.ndarray, np.ndarray, np.ndarray], wire: int, what: str) -> np.ndarray:
    """Where a field is present, checked to have wire type ``wire``."""
    at, _, wt = fld
    present = at >= 0
    if np.any(wt[present] != wire):
        raise Unsupported(f"a {what} field with another wire type")
    return present


def _doubles(f8: np.ndarray, fld: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """A double field's values (0.0 where absent)."""
    present = _present(fld, 1, "double")
    out = np.zeros(len(present), np.float64)
    out[present] = f8[fld[0][present]]
    return out


def _ints(b: np.ndarray, fld: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """A varint field's values as int64 (0 where absent; int32 negatives sign-extended)."""
    present = _present(fld, 0, "varint")
    out = np.zeros(len(present), np.int64)
    if present.any():
        out[present] = _varint(b, fld[0][present])[0].view(np.int64)
    return out


def _submessage(fld: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(start, stop) of an embedded message field (empty where absent)."""
    present = _present(fld, 2, "embedded message")
    start = np.where(present, fld[0], 0)
    return start, start + np.where(present, fld[1], 0)


def _decode_sensors(datas: list[bytes], channels: dict[int, str]) -> list[_Sensors]:
    """The sensor rows of each decision chunk of a batch, decoded with NumPy."""
    bounds = np.concatenate([[0], np.cumsum([len(d) for d in datas])]).astype(np.int64)
    raw = b"".join([*datas, bytes(PAD)])
    b = np.frombuffer(raw, np.uint8)
    # every byte offset as the start of an unaligned little-endian u16 / u64 / f64
    u2 = np.ndarray((len(raw) - 1,), dtype="<u2", buffer=raw, strides=(1,))
    u8 = np.ndarray((len(raw) - 7,), dtype="<u8", buffer=raw, strides=(1,))
    f8 = np.ndarray((len(raw) - 7,), dtype="<f8", buffer=raw, strides=(1,))
    rec = _records(raw, u8, bounds)
    ops = b[rec]
    for at in rec[ops == OP_CHANNEL].tolist():
        register_channel(raw[at + 9 : at + 9 + int(u8[at + 1])], channels)
    msg = rec[ops == OP_MESSAGE]
    cid = u2[msg + 9].astype(np.int64)
    cols = {}
    for topic in SENSOR_TOPICS:
        o = msg[np.isin(cid, [c for c, name in channels.items() if name == topic])]
        start, stop = o + 31, o + 9 + u8[o + 1].astype(np.int64)  # after ids and times
        counts = np.bincount(np.searchsorted(bounds, o, side="right") - 1, minlength=len(datas))
        cols[topic] = (o, start, stop, np.concatenate([[0], np.cumsum(counts)]))

    o, start, stop, edges_s = cols[m.TOPIC_SONAR]
    t_ns = u8[o + 15].astype(np.int64)  # log time
    fl = _fields(b, start, stop, (LASERSCAN_RANGES,))[LASERSCAN_RANGES]
    present = fl[0] >= 0
    if np.any(fl[2][present] != 2) or np.any(fl[1][present] != 8 * N_SONAR) or not present.all():
        raise Unsupported("sonar ranges that are not 12 packed doubles")
    sonar = f8[fl[0][:, None] + 8 * np.arange(N_SONAR)]

    _, start, stop, edges_p = cols[m.TOPIC_POSE]
    top = _fields(b, start, stop, (FRAME_TRANSLATION, FRAME_ROTATION))
    tr = _fields(b, *_submessage(top[FRAME_TRANSLATION]), (VECTOR_X, VECTOR_Y))
    ro = _fields(b, *_submessage(top[FRAME_ROTATION]), (QUATERNION_Z, QUATERNION_W))
    heading = 2.0 * np.arctan2(_doubles(f8, ro[QUATERNION_Z]), _doubles(f8, ro[QUATERNION_W]))
    pose = np.stack([_doubles(f8, tr[VECTOR_X]), _doubles(f8, tr[VECTOR_Y]), heading], axis=1)

    _, start, stop, edges_c = cols[m.TOPIC_CAMERA]
    cam = _fields(b, start, stop, (CAMERA_VISIBLE, CAMERA_G_X, CAMERA_G_H, CAMERA_SIDE))
    camera = np.stack(
        [
            (_ints(b, cam[CAMERA_VISIBLE]) != 0).astype(np.float64),
            _doubles(f8, cam[CAMERA_G_X]),
            _doubles(f8, cam[CAMERA_G_H]),
            _ints(b, cam[CAMERA_SIDE]).astype(np.int32).astype(np.float64),
        ],
        axis=1,
    )
    return [
        _Sensors(
            t_ns[edges_s[k] : edges_s[k + 1]],
            sonar[edges_s[k] : edges_s[k + 1]],
            pose[edges_p[k] : edges_p[k + 1]],
            camera[edges_c[k] : edges_c[k + 1]],
        )
        for k in range(len(datas))
    ]


_LOST = _Sensors(np.zeros(0, np.int64), np.zeros((0, 12)), np.zeros((0, 3)), np.zeros((0, 4)))


def _attach(ep: Episode, pending: list[_Sensors]) -> None:
    _attach_rows(ep, pending)
    pad_sensors(ep, any(s is _LOST for s in pending))


def _attach_rows(ep: Episode, pending: list[_Sensors]) -> None:
    """The last ``steps`` sensor rows pending since the previous episode, as in replay."""
    n = ep.steps
    if len(pending) == 1:
        s = pending[0]
        t_ns, sonar, pose, camera = s.t_ns, s.sonar, s.pose, s.camera
    else:
        t_ns = np.concatenate([s.t_ns for s in pending]) if pending else np.zeros(0, np.int64)
        sonar = np.concatenate([s.sonar for s in pending]) if pending else np.zeros((0, 12))
        pose = np.concatenate([s.pose for s in pending]) if pending else np.zeros((0, 3))
        camera = np.concatenate([s.camera for s in pending]) if pending else np.zeros((0, 4))
    keep = slice(len(t_ns) - min(n, len(t_ns)), None)
    ep.t = t_ns[keep].astype(np.float64) / 1e9
    ep.sonar = sonar[len(sonar) - min(n, len(sonar)) :]
    ep.pose = pose[len(pose) - min(n, len(pose)) :]
    ep.camera = camera[len(camera) - min(n, len(camera)) :]


def _fast_reader(
    rec: Source, start: int, stop: int | None, batch_bytes: int
) -> Iterator[tuple[int, list[Episode]]]:
    """Batches of episodes with sensors, each with the position of its first episode."""
    channels: dict[int, str] = {}
    items: list[tuple[int, Any]] = []  # (0, decision chunk number) or (1, (t, data))
    datas: list[bytes] = []
    size, pos, first = 0, 0, start
    path = rec.path
    total = path.stat().st_size
    if not (rec.layout_known and rec.library.startswith(LIBRARY_PREFIX)):
        raise Unsupported("not navlearn's own chunk layout (rewritten by another program?)")
    n_states = rec.spec().n_states
    expect: int | None = None  # after a decision chunk: the end time the next must have
    damaged = 0

    def batch() -> list[Episode]:
        sensors = _decode_sensors(datas, channels) if datas else []
        out, pending = [], []
        for kind, item in items:
            if kind == 0:
                pending.append(sensors[item])
            elif kind == 2:
                pending.append(_LOST)
            else:
                ep = decode_episode(item[1], item[0], n_states, (path, item[2]))
                _attach(ep, pending)
                out.append(ep)
                pending = []
        firsts = [item[2] for kind, item in items if kind == 1]
        check_columns(out, n_states, lambda i: f"{path}: /episode {firsts[i]}")
        if m.TOPIC_SONAR not in channels.values() and any(e.steps for e in out):
            raise Unsupported("no sonar channel")  # the public reader says so in its words
        return out

    with open(path, "rb") as f:
        if f.read(8) != MAGIC:
            raise Unsupported("no MCAP magic")
        cut = True
        while stop is None or pos < stop:
            try:
                head = f.read(9)
                if len(head) < 9:
                    break
                op, length = REC.unpack(head)
                at = f.tell()
                if at + length > total:
                    break
                if expect is not None and op not in (OP_CHUNK, OP_MESSAGE_INDEX):
                    raise Unsupported("a decision chunk not followed by its episode's chunk")
                if op != OP_CHUNK:
                    body = f.read(length)
                    if op == OP_FOOTER:
                        cut = f.read(8) != MAGIC  # intact only with the closing magic
                        break
                    if op == OP_CHANNEL:
                        register_channel(body, channels)
                    elif op == OP_MESSAGE:
                        raise Unsupported("a message outside any chunk")
                    continue
                t0, t1, usize, crc = CHUNK_HEAD.unpack(f.read(28))
                if expect is not None and (t0 != t1 or t0 != expect):
                    raise Unsupported("a decision chunk not followed by its episode's chunk")
                following, expect = expect, (t1 if t0 != t1 else None)
                if t0 != t1 and pos < start:
                    f.seek(at + length)  # the decisions of an episode before the first wanted
                    continue
                body = f.read(length - 28)
                try:
                    data = chunk_data(body, usize, crc)
                except UnknownCompression as exc:
                    raise Unsupported(f"compression {exc.compression!r}") from None
                except (struct.error, UnicodeDecodeError, ValueError, OverflowError):
                    data = None
                if data is None:  # a damaged chunk (the walker's rule)
                    if t0 == t1:
                        break  # it may hold episodes: the cut
                    items.append((2, None))  # its sensor rows are lost; the episode stands
                    damaged += 1
                    rec.damaged = max(rec.damaged, damaged)
                    continue
                if t0 != t1:
                    items.append((0, len(datas)))
                    datas.append(data)
                    size += len(data)
                    continue
                messages = message_list(data, channels)
                if following is not None and not any(
                    tp == m.TOPIC_EPISODE and t == t0 for tp, t, _d in messages
                ):
                    raise Unsupported("a decision chunk not followed by its episode's chunk")
            except (struct.error, UnicodeDecodeError, ValueError, OverflowError, MemoryError):
                break  # a damaged record: everything from here on is lost, as in replay
            for topic, t, msg in messages:
                if topic == m.TOPIC_EPISODE:
                    if pos >= start:
                        items.append((1, (t, msg, pos)))
                    else:
                        items.clear()
                        datas.clear()
                    pos += 1
                    if size >= batch_bytes or (stop is not None and pos >= stop):
                        yield first, batch()
                        items, datas, size, first = [], [], 0, pos
                    if stop is not None and pos >= stop:
                        break
                elif pos >= start and topic in SENSOR_TOPICS:
                    raise Unsupported("a sensor message in a single-instant chunk")
        if stop is not None and pos >= stop:
            cut = False  # stopped at ``stop``: what follows is not read
    if items:
        yield first, batch()
    if cut:
        rec.truncated = True


def episodes_with_sensors(
    rec: Source,
    start: int = 0,
    stop: int | None = None,
    batch_bytes: int = 8 << 20,
) -> Iterator[Episode]:
    """The episodes of ``rec`` with their sensor columns, as
    ``rec.episodes(sensors=True, fast=False)`` yields them, decoded in batches of about
    ``batch_bytes`` of decision chunks."""
    pos = start
    try:
        for first, eps in _fast_reader(rec, start, stop, batch_bytes):
            pos = first
            for ep in eps:
                yield ep
                pos += 1
    except Unsupported:
        rec.fast_sensors = False
        yield from rec.episodes(sensors=True, start=pos, stop=stop, fast=False)
