"""An episode's decisions as MCAP message records: the columns they are made from and
the codecs that encode them.

:class:`DecisionCodec` is the interface: (ints, floats) column matrices of an episode in,
its six topics' message records (SPEC 5) and their record lengths out.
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
    """One decision's six MCAP message records (SPEC 5), laid out for :mod:`pbcolumns`."""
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
    """The reference codec: a protobuf object per message, ``SerializeToString``, and a
    ``struct``-packed record head."""

    def __init__(self, channels: dict[str, int]) -> None:
        self.channels = [channels[t] for t in DECISION_TOPICS]
        self._times = ["t1" if t == m.TOPIC_REWARD else "t0" for t in DECISION_TOPICS]

    def messages(self, i: dict[str, int], f: dict[str, float]) -> list[Any]:
        """One decision's six protobuf messages, from its row of each matrix by name."""
        LaserScan, FrameTransform, _ = foxglove_classes()
        scan = LaserScan(frame_id="robot", start_angle=0.0, end_angle=2 * math.pi * 11 / 12)
        scan.pose.orientation.w = 1.0
        scan.timestamp.seconds, scan.timestamp.nanos = i["sec"], i["nanos"]
        scan.ranges[:] = [f[c] for c in SONAR_COLUMNS]
        tf = FrameTransform(parent_frame_id="world", child_frame_id="robot")
        tf.timestamp.seconds, tf.timestamp.nanos = i["sec"], i["nanos"]
        tf.translation.x, tf.translation.y = f["x"], f["y"]
        tf.rotation.z, tf.rotation.w = f["qz"], f["qw"]
        ep, st = i["episode"], i["step"]
        camera = m.Camera(episode=ep, step=st, visible=bool(i["visible"]), g_x=f["g_x"],
                          g_h=f["g_h"], side=i["side"])  # fmt: skip
        reward = m.Reward(episode=ep, step=st, reward=f["reward"], next_state=i["next_state"],
                          terminated=bool(i["terminated"]), truncated=bool(i["truncated"]),
                          learned=bool(i["learned"]), ticks=i["ticks"])  # fmt: skip
        state = m.State(episode=ep, step=st, index=i["state"])
        action = m.Action(episode=ep, step=st, index=i["action"], mode=i["mode"])
        return [scan, camera, tf, state, action, reward]

    def encode_with_lengths(self, ints: np.ndarray, floats: np.ndarray) -> tuple[bytes, np.ndarray]:
        out = []
        lengths = np.zeros((len(ints), len(DECISION_TOPICS)), np.int64)
        for row, (iv, fv) in enumerate(zip(ints.tolist(), floats.tolist(), strict=True)):
            i = dict(zip(INT_COLUMNS, iv, strict=True))
            f = dict(zip(FLOAT_COLUMNS, fv, strict=True))
            for k, msg in enumerate(self.messages(i, f)):
                data = msg.SerializeToString()
                t = i[self._times[k]]
                lengths[row, k] = MSG.size + len(data)
                out.append(
                    MESSAGE_RECORD_HEAD.pack(OP_MESSAGE, lengths[row, k], self.channels[k], 0, t, t)
                )
                out.append(data)
        return b"".join(out), lengths


CODECS = ("columns", "protobuf")  # decision_codec's names


def decision_codec(name: str, channels: dict[str, int]) -> DecisionCodec:
    """The codec by name: ``columns`` (:func:`decision_template`, what recordings use) or
    ``protobuf`` (:class:`ProtobufCodec`, the reference)."""
    if name == "columns":
        return decision_template(channels)
    if name == "protobuf":
        return ProtobufCodec(channels)
    raise ValueError(f"codec must be one of {', '.join(CODECS)}, not {name!r}")
