"""An episode's decisions as MCAP message records: the columns they are made from and
the codecs that encode them.

:class:`DecisionCodec` is the interface: (ints, floats) column matrices of an episode in,
its six topics' message records (docs/recording.md) and their record lengths out.
:class:`ProtobufCodec` is the reference, the protobuf runtime's ``SerializeToString`` per
message; :func:`decision_template` (``navlearn.record.pbcolumns``) writes the same bytes
column-wise, for all of an episode's decisions at once, and is what recordings use
(``tests/test_pbcolumns.py`` holds the two equal byte for byte; docs/design.md has the
measurements that keep it).
"""

from __future__ import annotations

import math
import struct
from typing import Any, Protocol

import numpy as np

from navlearn.record import messages as m
from navlearn.record.pbcolumns import RowTemplate
from navlearn.replay.layout import MESSAGE_RECORD_HEAD, MSG, OP_MESSAGE


def foxglove_classes() -> tuple[Any, Any, Any]:
    """LaserScan, FrameTransform and SceneUpdate (imported lazily: these modules pull in
    every Foxglove schema)."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    return LaserScan, FrameTransform, SceneUpdate


# a decision's messages, in the order they follow each other in a chunk
DECISION_TOPICS = (
    m.TOPIC_SONAR,
    m.TOPIC_CAMERA,
    m.TOPIC_POSE,
    m.TOPIC_STATE,
    m.TOPIC_ACTION,
    m.TOPIC_REWARD,
)


# the columns of an episode's decisions (decision_columns), as pbcolumns encodes them
INT_COLUMNS = [
    "t0",  # log time of the decision's start, ns on the file's clock
    "t1",  # log time of its end (the reward's)
    "sec",  # t0 as a header stamp
    "nanos",
    "episode",
    "step",
    "visible",
    "side",
    "state",
    "next_state",
    "action",
    "mode",
    "learned",
    "ticks",
    "terminated",
    "truncated",
]
SONAR_COLUMNS = [f"sonar{i}" for i in range(12)]
# in the order the template takes them (camera, pose, reward doubles, then the ranges), so
# the encoder uses the matrix as it is
FLOAT_COLUMNS = ["g_x", "g_h", "x", "y", "qz", "qw", "reward", *SONAR_COLUMNS]


def decision_template(channels: dict[str, int]) -> RowTemplate:
    """One decision's six MCAP message records (docs/recording.md), laid out for :mod:`pbcolumns`."""
    LaserScan, FrameTransform, _ = foxglove_classes()

    def number(cls: Any, name: str) -> int:
        return cls.DESCRIPTOR.fields_by_name[name].number

    def stamp(cls: Any) -> None:  # header stamp: a touched Timestamp, so always present
        t.begin(number(cls, "timestamp"))
        t.varint_field(1, "sec")
        t.varint_field(2, "nanos")
        t.end()

    def fields(cls: Any, names: list[str], columns: list[str] | None = None) -> None:
        for name, col in zip(names, columns or names, strict=True):
            f = cls.DESCRIPTOR.fields_by_name[name]
            if f.type == f.TYPE_DOUBLE:
                t.double_field(f.number, col)
            else:
                t.varint_field(f.number, col)

    t = RowTemplate(INT_COLUMNS, FLOAT_COLUMNS)
    for topic in DECISION_TOPICS:
        time = "t1" if topic == m.TOPIC_REWARD else "t0"
        t.const(bytes([OP_MESSAGE]))
        t.begin(size=8)  # record length: everything after it
        t.const(struct.pack("<HI", channels[topic], 0))  # channel id, sequence
        t.uint64(time)  # log time
        t.uint64(time)  # publish time
        if topic == m.TOPIC_SONAR:
            stamp(LaserScan)
            fixed = LaserScan(frame_id="robot", start_angle=0.0, end_angle=2 * math.pi * 11 / 12)
            fixed.pose.orientation.w = 1.0
            t.const(fixed.SerializeToString())  # frame_id, pose, start/end angle
            t.packed_doubles(number(LaserScan, "ranges"), SONAR_COLUMNS)
        elif topic == m.TOPIC_POSE:
            stamp(FrameTransform)
            frames = FrameTransform(parent_frame_id="world", child_frame_id="robot")
            t.const(frames.SerializeToString())
            t.begin(number(FrameTransform, "translation"))
            t.double_field(1, "x")
            t.double_field(2, "y")
            t.end()
            t.begin(number(FrameTransform, "rotation"))
            t.double_field(3, "qz")
            t.double_field(4, "qw")
            t.end()
        elif topic == m.TOPIC_CAMERA:
            fields(m.Camera, ["episode", "step", "visible", "g_x", "g_h", "side"])
        elif topic == m.TOPIC_STATE:
            fields(m.State, ["episode", "step", "index"], ["episode", "step", "state"])
        elif topic == m.TOPIC_ACTION:
            fields(
                m.Action,
                ["episode", "step", "index", "mode"],
                ["episode", "step", "action", "mode"],
            )
        else:
            names = ["episode", "step", "reward", "next_state", "terminated", "truncated"]
            fields(m.Reward, [*names, "learned", "ticks"])
        t.end()
    return t


class DecisionCodec(Protocol):
    """Encodes an episode's decision columns (:data:`INT_COLUMNS`, :data:`FLOAT_COLUMNS`)."""

    def encode_with_lengths(self, ints: np.ndarray, floats: np.ndarray) -> tuple[bytes, np.ndarray]:
        """The six topics' message records of every decision, in :data:`DECISION_TOPICS`
        order, and their MCAP record lengths, (n, 6) int64."""
        ...


class ProtobufCodec:
    """The reference codec: a protobuf message per record, ``SerializeToString``, and a
    ``struct``-packed record head. The two Foxglove messages are reused from decision to
    decision (every field set each time), as the Recorder did before ``pbcolumns``."""

    def __init__(self, channels: dict[str, int]) -> None:
        self.channels = [channels[t] for t in DECISION_TOPICS]
        LaserScan, FrameTransform, _ = foxglove_classes()
        self._scan = LaserScan(frame_id="robot", start_angle=0.0, end_angle=2 * math.pi * 11 / 12)
        self._scan.pose.orientation.w = 1.0
        self._tf = FrameTransform(parent_frame_id="world", child_frame_id="robot")

    def messages(self, iv: list[int], fv: list[float]) -> list[Any]:
        """One decision's six protobuf messages, in DECISION_TOPICS order, from its row of
        each matrix (``ints[k].tolist()``, ``floats[k].tolist()``)."""
        i, f = _I, _F
        scan, tf = self._scan, self._tf
        sec, nanos, ep, st = iv[i["sec"]], iv[i["nanos"]], iv[i["episode"]], iv[i["step"]]
        scan.timestamp.seconds, scan.timestamp.nanos = sec, nanos
        scan.ranges[:] = fv[f["sonar0"] :]
        tf.timestamp.seconds, tf.timestamp.nanos = sec, nanos
        tf.translation.x, tf.translation.y = fv[f["x"]], fv[f["y"]]
        tf.rotation.z, tf.rotation.w = fv[f["qz"]], fv[f["qw"]]
        camera = m.Camera(episode=ep, step=st, visible=bool(iv[i["visible"]]), g_x=fv[f["g_x"]],
                          g_h=fv[f["g_h"]], side=iv[i["side"]])  # fmt: skip
        state = m.State(episode=ep, step=st, index=iv[i["state"]])
        action = m.Action(episode=ep, step=st, index=iv[i["action"]], mode=iv[i["mode"]])
        reward = m.Reward(episode=ep, step=st, reward=fv[f["reward"]],
                          next_state=iv[i["next_state"]], terminated=bool(iv[i["terminated"]]),
                          truncated=bool(iv[i["truncated"]]), learned=bool(iv[i["learned"]]),
                          ticks=iv[i["ticks"]])  # fmt: skip
        return [scan, camera, tf, state, action, reward]

    def encode_with_lengths(self, ints: np.ndarray, floats: np.ndarray) -> tuple[bytes, np.ndarray]:
        out: list[bytes] = []
        lengths = np.zeros((len(ints), len(DECISION_TOPICS)), np.int64)
        pack, channels = MESSAGE_RECORD_HEAD.pack, self.channels
        t0, t1, reward = _I["t0"], _I["t1"], DECISION_TOPICS.index(m.TOPIC_REWARD)
        for row, (iv, fv) in enumerate(zip(ints.tolist(), floats.tolist(), strict=True)):
            for k, msg in enumerate(self.messages(iv, fv)):
                data = msg.SerializeToString()
                t = iv[t1 if k == reward else t0]
                size = MSG.size + len(data)
                lengths[row, k] = size
                out += (pack(OP_MESSAGE, size, channels[k], 0, t, t), data)
        return b"".join(out), lengths


_I = {c: i for i, c in enumerate(INT_COLUMNS)}
_F = {c: i for i, c in enumerate(FLOAT_COLUMNS)}


CODECS = ("columns", "protobuf")  # decision_codec's names


def decision_codec(name: str, channels: dict[str, int]) -> DecisionCodec:
    """The codec by name: ``columns`` (:func:`decision_template`, what recordings use) or
    ``protobuf`` (:class:`ProtobufCodec`, the reference)."""
    if name == "columns":
        return decision_template(channels)
    if name == "protobuf":
        return ProtobufCodec(channels)
    raise ValueError(f"codec must be one of {', '.join(CODECS)}, not {name!r}")
