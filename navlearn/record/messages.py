"""navlearn's own protobuf messages (docs/recording.md), and the topic names of a recording.

The schema is built at import from a ``FileDescriptorProto`` written out below, so no
``protoc`` step is needed; the same descriptor is embedded in every recording, so any
protobuf-aware reader (Foxglove, rerun, ``mcap`` with ``mcap-protobuf-support``) decodes
the messages without this package. ``proto_source()`` gives the equivalent ``.proto``
text, for people and for ``protoc`` users (a test holds it to the embedded descriptors).
"""

from __future__ import annotations

from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from navlearn.codes import MODE_VALUE_NAMES, OUTCOME_VALUE_NAMES

PACKAGE = "navlearn"

# topics (docs/recording.md)
TOPIC_SONAR = "/sensor/sonar"
TOPIC_CAMERA = "/sensor/camera"
TOPIC_POSE = "/robot/pose"
TOPIC_STATE = "/state"
TOPIC_ACTION = "/action"
TOPIC_REWARD = "/reward"
TOPIC_EPISODE = "/episode"
TOPIC_WORLD = "/world"
METADATA_NAME = "navlearn"

F = descriptor_pb2.FieldDescriptorProto
_INT32, _UINT64, _DOUBLE, _BOOL, _STRING, _ENUM = (
    F.TYPE_INT32,
    F.TYPE_UINT64,
    F.TYPE_DOUBLE,
    F.TYPE_BOOL,
    F.TYPE_STRING,
    F.TYPE_ENUM,
)
_REP = F.LABEL_REPEATED

# the enums' value names by code, from navlearn.codes' Mode and Outcome
MODES = MODE_VALUE_NAMES  # MODE_UNSPECIFIED, POLICY, GREEDY, EXPLORE
OUTCOMES = OUTCOME_VALUE_NAMES  # OUTCOME_UNSPECIFIED, REACHED, COLLIDED, TIMEOUT, OUT_OF_FIELD

# (message, [(field, number, type, enum type or "", repeated)], [(enum, values)])
_MESSAGES: list[
    tuple[str, list[tuple[str, int, int, str, bool]], list[tuple[str, tuple[str, ...]]]]
] = [
    (
        "Camera",
        [
            ("episode", 1, _INT32, "", False),
            ("step", 2, _INT32, "", False),
            ("visible", 3, _BOOL, "", False),
            ("g_x", 4, _DOUBLE, "", False),  # -1 left edge .. 1 right edge of the image
            ("g_h", 5, _DOUBLE, "", False),  # image height of the target / image height
            ("side", 6, _INT32, "", False),  # +1 target to the left, -1 to the right
        ],
        [],
    ),
    (
        "State",
        [
            ("episode", 1, _INT32, "", False),
            ("step", 2, _INT32, "", False),
            ("index", 3, _INT32, "", False),
        ],
        [],
    ),
    (
        "Action",
        [
            ("episode", 1, _INT32, "", False),
            ("step", 2, _INT32, "", False),
            ("index", 3, _INT32, "", False),
            ("mode", 4, _ENUM, ".navlearn.Action.Mode", False),
        ],
        [("Mode", MODES)],
    ),
    (
        "Reward",
        [
            ("episode", 1, _INT32, "", False),
            ("step", 2, _INT32, "", False),
            ("reward", 3, _DOUBLE, "", False),
            ("next_state", 4, _INT32, "", False),
            ("terminated", 5, _BOOL, "", False),
            ("truncated", 6, _BOOL, "", False),
            ("learned", 7, _BOOL, "", False),
            ("ticks", 8, _INT32, "", False),  # sensing periods the action was held
        ],
        [],
    ),
    (
        "Episode",
        [
            ("index", 1, _INT32, "", False),
            ("world", 2, _STRING, "", False),
            ("seed", 3, _UINT64, "", False),
            ("outcome", 4, _ENUM, ".navlearn.Episode.Outcome", False),
            ("steps", 5, _INT32, "", False),  # decisions
            ("ticks", 6, _INT32, "", False),  # sensing periods
            ("duration", 7, _DOUBLE, "", False),  # seconds of simulated time
            ("start_x", 8, _DOUBLE, "", False),
            ("start_y", 9, _DOUBLE, "", False),
            ("start_heading", 10, _DOUBLE, "", False),
            ("end_x", 11, _DOUBLE, "", False),
            ("end_y", 12, _DOUBLE, "", False),
            ("end_heading", 13, _DOUBLE, "", False),
            # the episode's decisions as columns: what rebuilding needs, in one message
            ("states", 14, _INT32, "", True),
            ("actions", 15, _INT32, "", True),
            ("modes", 16, _INT32, "", True),
            ("learned", 17, _BOOL, "", True),
            ("rewards", 18, _DOUBLE, "", True),
            ("final_state", 19, _INT32, "", False),
            ("terminated", 20, _BOOL, "", False),
            ("truncated", 21, _BOOL, "", False),
        ],
        [("Outcome", OUTCOMES)],
    ),
]


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(name="navlearn.proto", package=PACKAGE, syntax="proto3")
    for name, fields, enums in _MESSAGES:
        m = fd.message_type.add(name=name)
        for ename, values in enums:
            e = m.enum_type.add(name=ename)
            for i, v in enumerate(values):
                e.value.add(name=v, number=i)
        for fname, number, ftype, type_name, repeated in fields:
            f = m.field.add(name=fname, number=number, type=ftype)
            f.label = _REP if repeated else F.LABEL_OPTIONAL
            if type_name:
                f.type_name = type_name
    return fd


_pool = descriptor_pool.DescriptorPool()
_classes = message_factory.GetMessages([_file_descriptor()], pool=_pool)  # adds it to _pool
# built at run time from the descriptor, so the type checker knows none of their fields
Camera: Any = _classes["navlearn.Camera"]
State: Any = _classes["navlearn.State"]
Action: Any = _classes["navlearn.Action"]
Reward: Any = _classes["navlearn.Reward"]
Episode: Any = _classes["navlearn.Episode"]


def proto_source() -> str:
    """The schema as ``.proto`` text (documentation; the descriptor above is the truth)."""
    names: dict[int, str] = {
        _INT32: "int32",
        _UINT64: "uint64",
        _DOUBLE: "double",
        _BOOL: "bool",
        _STRING: "string",
    }
    out = ['syntax = "proto3";', f"package {PACKAGE};", ""]
    for name, fields, enums in _MESSAGES:
        out.append(f"message {name} {{")
        for ename, values in enums:
            out.append(f"  enum {ename} {{")
            out += [f"    {v} = {i};" for i, v in enumerate(values)]
            out.append("  }")
        for fname, number, ftype, type_name, repeated in fields:
            t = type_name.rsplit(".", 1)[-1] if type_name else names[ftype]
            out.append(f"  {'repeated ' if repeated else ''}{t} {fname} = {number};")
        out.append("}")
        out.append("")
    return "\n".join(out)
