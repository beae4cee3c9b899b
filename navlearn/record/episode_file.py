"""The MCAP file of a recording: the episode codec and the file it writes.

:class:`EpisodeFile` writes a recording one whole episode at a time (the attachments
and the world at the start, then each episode as one chunk, then the final attachments
and the result), whether it runs in the recording process (``writer="inline"``) or in
the writer process (:mod:`navlearn.record.writer_process`). :class:`navlearn.record.recorder.Recorder`
is the Gymnasium wrapper that feeds it.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import signal
import struct
from collections.abc import Sequence
from itertools import chain
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

import numpy as np
from mcap.writer import CompressionType, IndexType
from mcap_protobuf.schema import register_schema

from navlearn import __version__
from navlearn.record import messages as m
from navlearn.record.decision_codec import (
    DECISION_TOPICS,
    FLOAT_COLUMNS,
    INT_COLUMNS,
    DecisionCodec,
    decision_codec,
    foxglove_classes,
)
from navlearn.record.mcap_writer import EpisodeWriter, RawChunk
from navlearn.record.pbcolumns import tag, varint
from navlearn.replay.layout import MESSAGE_RECORD_HEAD, MSG, OP_MESSAGE
from navlearn.sim.world import World

NS = 1_000_000_000  # nanoseconds per second
_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}
PROFILE = "navlearn"
# Each episode is two chunks: its decisions (log times t0 < t1), then its /episode message
# alone (start time == end time). A reader that only needs episodes reads the second kind.
LAYOUT = "episode-chunks-v1"


def npy_bytes(array: np.ndarray) -> bytes:
    """An array as the bytes of a ``.npy`` file."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file, for lineage."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def scene_update(world: World) -> Any:
    """The world as a ``foxglove.SceneUpdate``: field outline, target and obstacles."""
    _, _, SceneUpdate = foxglove_classes()
    # lazily, as foxglove_classes: each Foxglove module builds every schema
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive

    msg = SceneUpdate()
    field = msg.entities.add(id="field", frame_id="world")
    field.metadata.add(key="width", value=repr(world.width))
    field.metadata.add(key="height", value=repr(world.height))
    field.metadata.add(key="world", value=json.dumps(world.to_dict()))
    line = field.lines.add(type=LinePrimitive.Type.LINE_LOOP, thickness=0.02)
    line.pose.orientation.w = 1.0
    for x, y in ((0, 0), (world.width, 0), (world.width, world.height), (0, world.height)):
        p = line.points.add()
        p.x, p.y = float(x), float(y)
    line.color.r = line.color.g = line.color.b = 0.3
    line.color.a = 1.0
    for kind, circles, rgb in (
        ("target", [world.target], (0.1, 0.7, 0.2)),
        ("obstacle", list(world.obstacles), (0.5, 0.5, 0.5)),
    ):
        for i, c in enumerate(circles):
            ent = msg.entities.add(
                id=kind if kind == "target" else f"obstacle/{i}", frame_id="world"
            )
            ent.metadata.add(key="kind", value=kind)
            ent.metadata.add(key="radius", value=repr(c.radius))
            cyl = ent.cylinders.add()
            cyl.pose.position.x, cyl.pose.position.y, cyl.pose.position.z = c.x, c.y, 0.3
            cyl.pose.orientation.w = 1.0
            cyl.size.x = cyl.size.y = 2 * c.radius
            cyl.size.z = 0.6
            cyl.bottom_scale = cyl.top_scale = 1.0
            cyl.color.r, cyl.color.g, cyl.color.b = rgb
            cyl.color.a = 1.0
    return msg


_I = {c: i for i, c in enumerate(INT_COLUMNS)}
_F = {c: i for i, c in enumerate(FLOAT_COLUMNS)}
# runs of columns filled by one slice each
assert INT_COLUMNS[6:9] == ["visible", "side", "state"]
assert INT_COLUMNS[10:14] == ["action", "mode", "learned", "ticks"]
assert FLOAT_COLUMNS[:4] == ["g_x", "g_h", "x", "y"]


READING_FIELDS = 21  # a row of episode_rows' r: t, visible, side, state, g_x, g_h, x, y,
# heading, 12 sonar ranges
DECISION_FIELDS = 5  # a row of its d: action, mode, learned, ticks, reward


def episode_rows(readings: list, decisions: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
    """An episode as two float64 matrices, all that its records are made from.

    A row of ``r`` a reading (one more than the decisions: the last is where the episode
    ended): t, visible, side, state, g_x, g_h, x, y, heading, 12 sonar ranges. A row of
    ``d`` a decision: action, mode, learned, ticks, reward. Two ``np.fromiter`` calls:
    this is the part of an episode's end that runs in the training process whichever
    writer is used (:class:`Recorder`).
    """
    n = len(decisions)
    rows = ((x.t, x.visible, x.side, x.state, x.g_x, x.g_h, *x.pose, *x.sonar) for x in readings)
    r = np.fromiter(chain.from_iterable(rows), np.float64, READING_FIELDS * len(readings))
    d = np.fromiter(chain.from_iterable(decisions), np.float64, DECISION_FIELDS * n)
    return r.reshape(-1, READING_FIELDS), d.reshape(n, DECISION_FIELDS)


def decision_columns(
    r: np.ndarray, d: np.ndarray, world_time: int, episode: int
) -> tuple[np.ndarray, np.ndarray]:
    """The (ints, floats) matrices of :data:`INT_COLUMNS`/:data:`FLOAT_COLUMNS` for one episode.

    ``r`` and ``d`` are :func:`episode_rows`' matrices; ``world_time`` the episode's start
    on the file's clock (ns). ``terminated``/``truncated`` come back 0.

    Few NumPy calls, each on a block of columns: they run once an episode, after 1-2 ms
    of simulation, and it is their number more than their size that costs there.
    """
    n = len(d)
    ints = np.zeros((n, len(INT_COLUMNS)), dtype=np.int64)
    t = np.rint(r[:, 0] * NS).astype(np.int64)
    t += world_time
    ints[:, _I["t0"]] = t[:-1]
    ints[:, _I["t1"]] = t[1:]
    ints[:, _I["sec"]], ints[:, _I["nanos"]] = np.divmod(t[:-1], NS)
    ints[:, _I["episode"]] = episode
    ints[:, _I["step"]] = np.arange(n)
    ints[:, 6:9] = r[:-1, 1:4]  # visible, side, state
    ints[:, _I["next_state"]] = r[1:, 3]
    ints[:, 10:14] = d[:, :4]  # action, mode, learned, ticks
    floats = np.empty((n, len(FLOAT_COLUMNS)), dtype=np.float64)
    floats[:, :4] = r[:-1, 4:8]  # g_x, g_h, x, y
    half = r[:-1, 8] * 0.5
    np.sin(half, out=floats[:, _F["qz"]])
    np.cos(half, out=floats[:, _F["qw"]])
    floats[:, _F["reward"]] = d[:, 4]
    # float32 precision (sub-micrometre) is all a sonar has, and it compresses 3x better
    floats[:, _F["sonar0"] :] = r[:-1, 9:].astype(np.float32)
    return ints, floats


# the keys of Episode's packed columns (fields 14..18, wire type 2)
_EPISODE_COLUMN_KEYS = [tag(m.Episode.DESCRIPTOR.fields_by_name[f].number, 2) for f in
                        ("states", "actions", "modes", "learned", "rewards")]  # fmt: skip


def packed_varints(values: Sequence[int]) -> bytes:
    """The payload of a packed repeated int32/bool field (non-negative values)."""
    if not values:
        return b""
    if 0 <= min(values) and max(values) < 128:
        return bytes(values)  # one byte each
    return b"".join(varint(int(v)) for v in values)


def episode_message(
    head: Any,
    states: Sequence[int],
    actions: Sequence[int],
    modes: Sequence[int],
    learned: Sequence[bool],
    rewards: Sequence[float],
    tail: Any,
) -> bytes:
    """The ``/episode`` message: ``head`` (an Episode with fields 1-13 set), the decision
    columns (fields 14-18), ``tail`` (fields 19-21), exactly as ``SerializeToString`` of
    the whole message writes it (fields in number order; tests hold it to that).

    Building the five repeated fields through the protobuf runtime cost more, at each
    episode's end in a training run, than the rest of the message's way to the file.
    """
    parts = [head.SerializeToString()]
    columns = (
        packed_varints(states),
        packed_varints(actions),
        packed_varints(modes),
        packed_varints(learned),
        struct.pack(f"<{len(rewards)}d", *rewards),
    )
    for key, payload in zip(_EPISODE_COLUMN_KEYS, columns, strict=True):
        if payload:  # an empty repeated field is left out
            parts += (key, varint(len(payload)), payload)
    parts.append(tail.SerializeToString())
    return b"".join(parts)


class EpisodeEnd(NamedTuple):
    """What an episode's records need beyond :func:`episode_rows`' matrices."""

    index: int  # type: ignore[assignment]  # a field named as tuple.index, on purpose
    seed: int
    outcome: int
    terminated: bool
    truncated: bool
    world_time: int  # ns: the episode's start on the file's clock
    ticks: int  # physics ticks from reset to the end


class EpisodeFile:
    """The file side of a recording (docs/recording.md): header, channels, metadata, the initial
    attachments and the world at the start; then a whole episode at a time; the final
    attachments, the result and the summary at :meth:`finish`.

    :class:`Recorder` drives one in its own process (``writer="inline"``) or in a writer
    process (``writer="process"``, :mod:`navlearn.record.writer_process`): the same code
    writes the same bytes either way.
    """

    def __init__(
        self,
        file: BinaryIO,
        *,
        metadata: dict[str, str],
        attachments: dict[str, bytes],
        scene: bytes,
        world: str,
        compression: str = "zstd",
        durable: bool = False,
        message_indexes: bool = True,
        codec: str = "columns",
    ) -> None:
        self._file = file
        self.durable = durable
        self.message_indexes = message_indexes
        comp = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }
        # Message indexes (16 bytes a message, uncompressed: about twice the file) are what
        # MCAP's indexed readers need (@mcap/core, which Foxglove uses, and the C++ one);
        # without them (the compact layout) only readers that walk whole chunks read the
        # file (docs/recording.md). navlearn's own reader finds episodes by LAYOUT either way.
        index_types = IndexType.CHUNK | IndexType.ATTACHMENT | IndexType.METADATA
        if message_indexes:
            index_types |= IndexType.MESSAGE
        self._writer = w = EpisodeWriter(
            file, compression=comp[compression], chunk_size=1 << 22, index_types=index_types
        )
        w.start(profile=PROFILE, library=f"navlearn {__version__}")
        LaserScan, FrameTransform, SceneUpdate = foxglove_classes()
        ch = {}
        for topic, cls in (
            (m.TOPIC_WORLD, SceneUpdate),
            (m.TOPIC_SONAR, LaserScan),
            (m.TOPIC_CAMERA, m.Camera),
            (m.TOPIC_POSE, FrameTransform),
            (m.TOPIC_STATE, m.State),
            (m.TOPIC_ACTION, m.Action),
            (m.TOPIC_REWARD, m.Reward),
            (m.TOPIC_EPISODE, m.Episode),
        ):
            sid = register_schema(w, cls)
            ch[topic] = w.register_channel(topic=topic, message_encoding="protobuf", schema_id=sid)
        self._ch = ch
        self._decision_channels = [ch[t] for t in DECISION_TOPICS]
        w.add_metadata(m.METADATA_NAME, metadata)
        for name, data in attachments.items():
            w.add_attachment(0, 0, name, "application/x-npy", data)
        # how the decisions' records are encoded (decision_codec: the same bytes either way)
        self._codec: DecisionCodec = decision_codec(codec, ch)
        self._world_name = world
        w.add_message(ch[m.TOPIC_WORLD], 0, scene, 0)
        self.flush()

    def episode(self, r: np.ndarray, d: np.ndarray, end: EpisodeEnd) -> None:
        """Write one episode (:func:`episode_rows`' matrices): its decisions' records in
        one chunk, its ``/episode`` message in a second, both in one write (not flushed:
        :meth:`flush`)."""
        n = len(d)
        ints, floats = decision_columns(r, d, end.world_time, end.index)
        ints[-1, _I["terminated"]] = end.terminated
        ints[-1, _I["truncated"]] = end.truncated
        t0, t1 = int(ints[0, _I["t0"]]), int(ints[-1, _I["t1"]])
        sx, sy, sh = r[0, 6:9].tolist()
        ex, ey, eh = r[-1, 6:9].tolist()
        head = m.Episode(
            index=end.index,
            world=self._world_name,
            seed=end.seed,
            outcome=end.outcome,
            steps=n,
            ticks=end.ticks,
            duration=float(r[-1, 0]),
            start_x=sx,
            start_y=sy,
            start_heading=sh,
            end_x=ex,
            end_y=ey,
            end_heading=eh,
        )
        tail = m.Episode(
            final_state=int(r[-1, 3]), terminated=end.terminated, truncated=end.truncated
        )
        actions, modes, learned = d[:, :3].astype(np.int64).T.tolist()
        states = ints[:, _I["state"]].tolist()
        data = episode_message(head, states, actions, modes, learned, d[:, 4].tolist(), tail)
        raw, lengths = self._codec.encode_with_lengths(ints, floats)
        ch = self._ch[m.TOPIC_EPISODE]
        episode = MESSAGE_RECORD_HEAD.pack(OP_MESSAGE, MSG.size + len(data), ch, 0, t1, t1) + data
        counts = dict.fromkeys(self._decision_channels, n)
        if self.message_indexes:
            decisions = RawChunk(raw, counts, t0, max(t0, t1), self._index(ints, lengths))
            last = RawChunk(episode, {ch: 1}, t1, t1, [(ch, np.array([[t1, 0]], np.uint64))])
        else:
            decisions = RawChunk(raw, counts, t0, max(t0, t1))
            last = RawChunk(episode, {ch: 1}, t1, t1)
        self._writer.add_raw_chunks([decisions, last])

    def _index(self, ints: np.ndarray, lengths: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """A decision chunk's message index: per topic, each message's (log time, offset).

        ``lengths`` are the (n, 6) record lengths the encoder wrote (the MCAP record's
        length field, so a record is 9 bytes more), in the order of DECISION_TOPICS."""
        size = lengths.reshape(-1) + 9
        offsets = (np.cumsum(size) - size).reshape(lengths.shape)
        t0, t1 = ints[:, _I["t0"]], ints[:, _I["t1"]]
        out = []
        for k, (topic, channel) in enumerate(
            zip(DECISION_TOPICS, self._decision_channels, strict=True)
        ):
            entries = np.empty((len(ints), 2), np.uint64)
            entries[:, 0] = t1 if topic == m.TOPIC_REWARD else t0
            entries[:, 1] = offsets[:, k]
            out.append((channel, entries))
        return out

    def flush(self) -> None:
        """Hand what was written to the operating system (and to the disk when durable)."""
        self._writer.flush()
        if self.durable:
            os.fsync(self._file.fileno())

    def finish(
        self,
        attachments: dict[str, bytes],
        result: dict[str, str] | None,
        log_time: int,
        run: dict[str, str] | None = None,
    ) -> None:
        """The final attachments (at ``log_time``: the last message's), the result
        metadata, the run file's record (``navlearn.run``) and the summary; closes the
        file."""
        w = self._writer
        for name, data in attachments.items():
            w.add_attachment(log_time, log_time, name, "application/x-npy", data)
        # the run file before the result, whose length varies with its wall-clock text
        if run:
            w.add_metadata(m.METADATA_NAME + ".run", run)
        if result:
            w.add_metadata(m.METADATA_NAME + ".result", result)
        w.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
