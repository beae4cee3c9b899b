"""Recording: a Gymnasium wrapper that writes every decision to MCAP (SPEC 5).

Like Minari's DataCollector and Gymnasium's RecordVideo, :class:`Recorder` sees each
``reset`` and ``step`` of whatever acts on the environment. One ``step`` of the wrapped
env is one decision (with :class:`navlearn.wrappers.HoldAction` below it, one held
action). A learner's own fields, the action mode and whether a Q-update was applied,
reach the recorder through :meth:`Recorder.note`, so the environment knows nothing of
learning.

Durability: an episode's messages are buffered and written as one chunk when the episode
ends, then flushed to the operating system (and ``fsync``-ed when ``durable=True``), so
a killed process loses at most the episode in progress. ``q_initial.npy`` and
``visits_initial.npy`` are attached at the start, so even a cut-off file can be replayed.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import struct
import zlib
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from mcap.records import Chunk, ChunkIndex
from mcap.writer import CompressionType, IndexType, Writer
from mcap_protobuf.schema import register_schema

from navlearn import __version__
from navlearn import messages as m
from navlearn.robot import Outcome
from navlearn.world import World

NS = 1_000_000_000  # nanoseconds per second
PROFILE = "navlearn"
# Each episode is two chunks: its decisions (log times t0 < t1), then its /episode message
# alone (start time == end time). A reader that only needs episodes reads the second kind.
LAYOUT = "episode-chunks-v1"


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, times
_F32x12 = struct.Struct("<12f")


_ZSTD: list[Any] = []


def _zstd_compressor() -> Any:
    """One zstd compressor for every chunk (making one per call costs ~150 us)."""
    if not _ZSTD:
        import zstandard

        _ZSTD.append(zstandard.ZstdCompressor())
    return _ZSTD[0]


class EpisodeWriter(Writer):
    """The ``mcap`` library's Writer, plus one fast path for a whole episode of messages.

    ``Writer.add_message`` costs about 3.7 us a message in Python (a record object, the
    statistics, per-message index bookkeeping); at six messages a decision that alone was
    half the cost of a training step. :meth:`add_chunk` packs the message records of one
    chunk with ``struct`` and keeps the library's chunk index and statistics, so the file
    is the one ``add_message`` + ``flush`` would write, without message indexes
    (``tests/test_recording.py`` reads every file with the plain ``mcap`` reader). It
    uses the Writer's private state, so ``pyproject.toml`` pins mcap below 2.
    """

    def add_chunk(self, messages: list[tuple[int, int, bytes]]) -> None:
        """Write ``messages`` (channel id, log time ns, data) as one chunk, log time = publish time."""
        if not messages:
            return
        self.flush()  # whatever add_message left pending goes first
        stats = self._Writer__statistics  # type: ignore[attr-defined]
        counts = stats.channel_message_counts
        pack = _MESSAGE_HEAD.pack
        parts = []
        t_min = t_max = messages[0][1]
        for channel, t, data in messages:
            parts.append(pack(0x05, 22 + len(data), channel, 0, t, t))
            parts.append(data)
            counts[channel] += 1
            if t < t_min:
                t_min = t
            elif t > t_max:
                t_max = t
        raw = b"".join(parts)
        if stats.message_count == 0:
            stats.message_start_time = t_min
        else:
            stats.message_start_time = min(t_min, stats.message_start_time)
        stats.message_end_time = max(t_max, stats.message_end_time)
        stats.message_count += len(messages)
        stats.chunk_count += 1
        compression = self._Writer__compression  # type: ignore[attr-defined]
        if compression == CompressionType.ZSTD:
            name, data = "zstd", _zstd_compressor().compress(raw)
        elif compression == CompressionType.LZ4:
            import lz4.frame

            name, data = "lz4", lz4.frame.compress(raw)
        else:
            name, data = "", raw
        chunk = Chunk(
            compression=name,
            data=data,
            message_start_time=t_min,
            message_end_time=t_max,
            uncompressed_crc=zlib.crc32(raw),
            uncompressed_size=len(raw),
        )
        builder = self._Writer__record_builder  # type: ignore[attr-defined]
        start = self._Writer__stream.tell()  # type: ignore[attr-defined]
        chunk.write(builder)
        length = builder.count
        self._Writer__flush()  # type: ignore[attr-defined]
        self._Writer__chunk_indices.append(  # type: ignore[attr-defined]
            ChunkIndex(
                message_start_time=t_min,
                message_end_time=t_max,
                chunk_start_offset=start,
                chunk_length=length,
                message_index_offsets={},
                message_index_length=0,
                compression=name,
                compressed_size=len(data),
                uncompressed_size=len(raw),
            )
        )


def npy_bytes(array: np.ndarray) -> bytes:
    """An array as the bytes of a ``.npy`` file."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file, for lineage."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _foxglove():
    # imported lazily: these modules pull in every Foxglove schema
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    return LaserScan, FrameTransform, SceneUpdate


def scene_update(world: World) -> Any:
    """The world as a ``foxglove.SceneUpdate``: field outline, target and obstacles."""
    _, _, SceneUpdate = _foxglove()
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


class Recorder(gym.Wrapper):
    """Records each decision of the wrapped environment to an MCAP file.

    The wrapped env's ``info`` must carry ``reading`` (a :class:`navlearn.env.Reading`)
    and ``state``, as :class:`navlearn.env.NavigationEnv` and its wrappers do.
    """

    def __init__(
        self,
        env: gym.Env,
        path: str | Path,
        *,
        metadata: dict[str, Any],
        attachments: dict[str, np.ndarray] | None = None,
        force: bool = False,
        durable: bool = False,
        compression: str = "zstd",
    ) -> None:
        super().__init__(env)
        self.path = Path(path)
        if self.path.exists() and not force:
            raise FileExistsError(f"{self.path} exists (use --force to overwrite)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.durable = durable
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in finish()
        comp = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }
        # No per-message indexes: at 7 messages a decision they would double the file
        # (16 bytes each, uncompressed). Readers find messages through the chunk indexes;
        # navlearn's own reader finds episodes by the layout below (LAYOUT).
        self._writer = EpisodeWriter(
            self._file,
            compression=comp[compression],
            chunk_size=1 << 22,
            index_types=IndexType.CHUNK | IndexType.ATTACHMENT | IndexType.METADATA,
        )
        self._writer.start(profile=PROFILE, library=f"navlearn {__version__}")
        LaserScan, FrameTransform, SceneUpdate = _foxglove()
        w = self._writer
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
        meta = {k: v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()}
        meta.setdefault("version", __version__)
        meta["layout"] = LAYOUT
        w.add_metadata(m.METADATA_NAME, meta)
        for name, arr in (attachments or {}).items():
            w.add_attachment(0, 0, name, "application/x-npy", npy_bytes(arr))
        # reusable messages: filling a message is cheaper than building one
        self._scan = LaserScan(frame_id="robot", start_angle=0.0, end_angle=2 * math.pi * 11 / 12)
        self._scan.pose.orientation.w = 1.0
        self._tf = FrameTransform(parent_frame_id="world", child_frame_id="robot")
        self._world_time = 0  # ns, start of the current episode on the file's clock
        self._clock_ns = 0  # ns, last log time written
        self._episode_index = -1
        self._buffer: list[tuple[int, int, bytes]] = []
        self._columns: dict[str, list] = {}
        self._reading = None
        self._mode = m.MODE_GREEDY
        self._learned = False
        self._episode_seed = 0
        self._step = 0
        self.episodes_written = 0
        self.decisions_written = 0
        self.finished = False
        world = self.env.unwrapped.world
        self._world_name = world.name
        w.add_message(self._ch[m.TOPIC_WORLD], 0, scene_update(world).SerializeToString(), 0)
        self._flush()

    # -- the learner's side channel ------------------------------------------------------
    def note(self, mode: int, learned: bool) -> None:
        """Set the action mode (``messages.MODE_*``) and the learned flag of the next step."""
        self._mode = mode
        self._learned = learned

    # -- Gymnasium -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._buffer.clear()  # an episode abandoned by a reset is not recorded
        self._episode_index += 1
        self._episode_seed = int(seed or 0)
        self._step = 0
        self._reading = info["reading"]
        self._start_pose = self._reading.pose
        self._columns = {"states": [], "actions": [], "modes": [], "learned": [], "rewards": []}
        self._world_time = self._clock_ns + (NS // 5 if self._clock_ns else 0)
        return obs, info

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        r0 = self._reading
        r1 = info["reading"]
        t0 = self._world_time + int(round(r0.t * NS))
        t1 = self._world_time + int(round(r1.t * NS))
        ep, st, a = self._episode_index, self._step, int(action)
        buf = self._buffer
        ch = self._ch
        x, y, h = r0.pose
        scan = self._scan
        sec, nanos = divmod(t0, NS)
        scan.timestamp.seconds, scan.timestamp.nanos = sec, nanos
        # float32 precision (sub-micrometre) is all a sonar has, and it compresses 3x better
        scan.ranges[:] = _F32x12.unpack(_F32x12.pack(*r0.sonar))
        buf.append((ch[m.TOPIC_SONAR], t0, scan.SerializeToString()))
        buf.append(
            (
                ch[m.TOPIC_CAMERA],
                t0,
                m.Camera(
                    episode=ep, step=st, visible=r0.visible, g_x=r0.g_x, g_h=r0.g_h, side=r0.side
                ).SerializeToString(),
            )
        )
        tf = self._tf
        tf.timestamp.seconds, tf.timestamp.nanos = sec, nanos
        tf.translation.x, tf.translation.y = x, y
        tf.rotation.z, tf.rotation.w = math.sin(h / 2), math.cos(h / 2)
        buf.append((ch[m.TOPIC_POSE], t0, tf.SerializeToString()))
        buf.append(
            (
                ch[m.TOPIC_STATE],
                t0,
                m.State(episode=ep, step=st, index=r0.state).SerializeToString(),
            )
        )
        buf.append(
            (
                ch[m.TOPIC_ACTION],
                t0,
                m.Action(episode=ep, step=st, index=a, mode=self._mode).SerializeToString(),
            )
        )
        buf.append(
            (
                ch[m.TOPIC_REWARD],
                t1,
                m.Reward(
                    episode=ep,
                    step=st,
                    reward=reward,
                    next_state=r1.state,
                    terminated=terminated,
                    truncated=truncated,
                    learned=self._learned,
                    ticks=int(info.get("ticks", 1)),
                ).SerializeToString(),
            )
        )
        cols = self._columns
        cols["states"].append(r0.state)
        cols["actions"].append(a)
        cols["modes"].append(self._mode)
        cols["learned"].append(self._learned)
        cols["rewards"].append(reward)
        self._step += 1
        self._reading = r1
        self._clock_ns = t1
        if terminated or truncated:
            self._end_episode(info["outcome"], r1, terminated, truncated, t1)
        return obs, reward, terminated, truncated, info

    def _end_episode(
        self, outcome: Outcome, r1, terminated: bool, truncated: bool, t1: int
    ) -> None:
        sx, sy, sh = self._start_pose
        ex, ey, eh = r1.pose
        cols = self._columns
        msg = m.Episode(
            index=self._episode_index,
            world=self._world_name,
            seed=self._episode_seed,
            outcome=int(outcome),
            steps=self._step,
            ticks=int(round(r1.t / self.env.unwrapped.dt)),
            duration=r1.t,
            start_x=sx,
            start_y=sy,
            start_heading=sh,
            end_x=ex,
            end_y=ey,
            end_heading=eh,
            final_state=r1.state,
            terminated=terminated,
            truncated=truncated,
            **cols,
        )
        w = self._writer
        w.add_chunk(self._buffer)
        w.add_chunk([(self._ch[m.TOPIC_EPISODE], t1, msg.SerializeToString())])
        # from here the episode is part of the file: an interrupt must not undo it in Q
        self.episodes_written += 1
        self.decisions_written += self._step
        self._buffer.clear()
        self._flush()

    def _flush(self) -> None:
        self._writer.flush()
        if self.durable:
            os.fsync(self._file.fileno())

    def finish(
        self, attachments: dict[str, np.ndarray] | None = None, result: dict[str, Any] | None = None
    ) -> None:
        """Write the final attachments and the result metadata, and close the file."""
        if self.finished:
            return
        self.finished = True
        w = self._writer
        for name, arr in (attachments or {}).items():
            w.add_attachment(
                self._clock_ns, self._clock_ns, name, "application/x-npy", npy_bytes(arr)
            )
        if result:
            w.add_metadata(
                m.METADATA_NAME + ".result",
                {k: v if isinstance(v, str) else json.dumps(v) for k, v in result.items()},
            )
        w.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()

    def close(self) -> None:
        if not self.finished:
            self.finish()
        super().close()
