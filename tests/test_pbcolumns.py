"""The columnar encoder writes exactly the bytes the protobuf runtime writes, record by record."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan

from navlearn.codes import N_ACTIONS, Mode
from navlearn.record import messages as m
from navlearn.record.pbcolumns import RowTemplate, varint
from navlearn.record.recorder import (
    DECISION_TOPICS,
    FLOAT_COLUMNS,
    INT_COLUMNS,
    NS,
    decision_columns,
    decision_template,
    episode_rows,
)

CHANNELS = {t: 3 + i for i, t in enumerate(DECISION_TOPICS)}


def _reference(ints: np.ndarray, floats: np.ndarray) -> bytes:
    """One decision's six records the slow way: protobuf objects, struct headers."""
    out = []
    for iv, fv in zip(ints, floats, strict=True):
        i = dict(zip(INT_COLUMNS, (int(x) for x in iv), strict=True))
        f = dict(zip(FLOAT_COLUMNS, (float(x) for x in fv), strict=True))
        scan = LaserScan(frame_id="robot", start_angle=0.0, end_angle=2 * math.pi * 11 / 12)
        scan.pose.orientation.w = 1.0
        scan.timestamp.seconds, scan.timestamp.nanos = i["sec"], i["nanos"]
        scan.ranges[:] = [f[f"sonar{k}"] for k in range(12)]
        tf = FrameTransform(parent_frame_id="world", child_frame_id="robot")
        tf.timestamp.seconds, tf.timestamp.nanos = i["sec"], i["nanos"]
        tf.translation.x, tf.translation.y = f["x"], f["y"]
        tf.rotation.z, tf.rotation.w = f["qz"], f["qw"]
        ep, st = i["episode"], i["step"]
        msgs = [
            scan,
            m.Camera(
                episode=ep, step=st, visible=bool(i["visible"]), g_x=f["g_x"], g_h=f["g_h"],
                side=i["side"],
            ),
            tf,
            m.State(episode=ep, step=st, index=i["state"]),
            m.Action(episode=ep, step=st, index=i["action"], mode=i["mode"]),
            m.Reward(
                episode=ep, step=st, reward=f["reward"], next_state=i["next_state"],
                terminated=bool(i["terminated"]), truncated=bool(i["truncated"]),
                learned=bool(i["learned"]), ticks=i["ticks"],
            ),
        ]  # fmt: skip
        for topic, msg in zip(DECISION_TOPICS, msgs, strict=True):
            data = msg.SerializeToString()
            t = i["t1"] if topic == m.TOPIC_REWARD else i["t0"]
            out.append(struct.pack("<BQHIQQ", 5, 22 + len(data), CHANNELS[topic], 0, t, t))
            out.append(data)
    return b"".join(out)


def _random_rows(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    ints = np.zeros((n, len(INT_COLUMNS)), dtype=np.int64)
    col = {c: k for k, c in enumerate(INT_COLUMNS)}
    zero_some = rng.random((n, len(INT_COLUMNS))) < 0.2  # defaults are left out
    t0 = rng.integers(0, 10**13, n) * (rng.random(n) < 0.9)
    ints[:, col["t0"]] = t0
    ints[:, col["t1"]] = t0 + rng.integers(0, 10**9, n)
    ints[:, col["sec"]], ints[:, col["nanos"]] = np.divmod(t0, NS)
    ints[:, col["episode"]] = rng.integers(0, 2**31 - 1, n)
    ints[:, col["step"]] = rng.integers(0, 300, n)
    ints[:, col["visible"]] = rng.integers(0, 2, n)
    ints[:, col["side"]] = rng.choice([-1, 1], n)  # -1: a ten-byte varint
    for c in ("state", "next_state"):
        ints[:, col[c]] = rng.integers(0, 3060, n)
    ints[:, col["action"]] = rng.integers(0, 9, n)
    ints[:, col["mode"]] = rng.integers(0, 4, n)
    for c in ("learned", "terminated", "truncated"):
        ints[:, col[c]] = rng.integers(0, 2, n)
    ints[:, col["ticks"]] = rng.integers(1, 40, n)
    keep_times = [col[c] for c in ("t0", "t1", "sec", "nanos")]
    zero_some[:, keep_times] = False  # the times are made consistent above
    ints[zero_some] = 0
    floats = rng.normal(size=(n, len(FLOAT_COLUMNS))) * 3
    floats[rng.random(floats.shape) < 0.15] = 0.0
    floats[rng.random(floats.shape) < 0.05] = -0.0  # written: only +0.0 is the default
    return ints, floats


@pytest.mark.parametrize("n", [1, 2, 7, 64, 1100])  # 1100: blocks of the span product
def test_decision_records_are_byte_identical_to_protobuf(n: int) -> None:
    tpl = decision_template(CHANNELS)
    ints, floats = _random_rows(np.random.default_rng(n), n)
    assert tpl.encode(ints, floats) == _reference(ints, floats)


def test_small_values_and_positive_sides_use_narrow_varints() -> None:
    # no ten-byte varint in the episode: a narrower layout, still the same bytes
    tpl = decision_template(CHANNELS)
    ints, floats = _random_rows(np.random.default_rng(9), 20)
    ints[:, INT_COLUMNS.index("side")] = 1
    ints[:, INT_COLUMNS.index("episode")] = 5
    assert tpl.encode(ints, floats) == _reference(ints, floats)


def test_columns_of_a_real_episode_encode_like_the_readings_say() -> None:
    from navlearn.sim.env import NavigationEnv

    env = NavigationEnv("E1")
    _, info = env.reset(seed=4)
    readings, decisions = [info["reading"]], []
    for k in range(25):
        _, reward, term, trunc, info = env.step(k % 9)
        readings.append(info["reading"])
        decisions.append((k % N_ACTIONS, Mode.EXPLORE, k % 2 == 0, 1 + k % 3, reward))
        if term or trunc:
            break
    r, d = episode_rows(readings, decisions)
    ints, floats = decision_columns(r, d, world_time=7 * NS, episode=12)
    tpl = decision_template(CHANNELS)
    raw = tpl.encode(ints, floats)
    assert raw == _reference(ints, floats)
    # and the columns hold the readings: state, pose and float32-rounded sonar
    n = len(decisions)
    assert ints[:, INT_COLUMNS.index("state")].tolist() == [r.state for r in readings[:n]]
    assert ints[:, INT_COLUMNS.index("next_state")].tolist() == [r.state for r in readings[1:]]
    assert ints[0, INT_COLUMNS.index("t0")] == 7 * NS + round(readings[0].t * NS)
    x = floats[:, FLOAT_COLUMNS.index("x")]
    assert np.array_equal(x, [r.pose[0] for r in readings[:n]])
    sonar = floats[:, FLOAT_COLUMNS.index("sonar0") :]
    assert np.array_equal(sonar, np.float32([r.sonar for r in readings[:n]]))
    heading = 2 * np.arctan2(
        floats[:, FLOAT_COLUMNS.index("qz")], floats[:, FLOAT_COLUMNS.index("qw")]
    )
    assert np.allclose(np.angle(np.exp(1j * (heading - [r.pose[2] for r in readings[:n]]))), 0)


def test_varint_matches_protobuf() -> None:
    for v in (0, 1, 127, 128, 300, 2**31 - 1, -1, -(2**31)):
        assert varint(v) == m.State(index=v).SerializeToString()[1:] or v == 0


def test_a_sub_message_of_128_bytes_is_refused() -> None:
    tpl = RowTemplate(["a"], [f"f{i}" for i in range(15)])
    tpl.begin(1)
    for i in range(15):  # 15 doubles of 9 bytes: 135 bytes, no 1-byte length
        tpl.double_field(i + 1, f"f{i}")
    tpl.end()
    with pytest.raises(ValueError, match="128"):
        tpl.encode(np.zeros((2, 1), np.int64), np.ones((2, 15)))
    assert tpl.encode(np.zeros((0, 1), np.int64), np.ones((0, 15))) == b""


def test_only_fields_with_a_one_byte_key_can_be_left_out() -> None:
    tpl = RowTemplate(["a"], ["f"])
    tpl.varint_field(15, "a")  # key 0x78: one byte
    with pytest.raises(ValueError, match="16"):
        tpl.varint_field(16, "a")
    with pytest.raises(ValueError, match="16"):
        tpl.double_field(16, "f")


@pytest.mark.parametrize("n", [1, 3, 40])
def test_episode_message_is_byte_identical_to_protobuf(n: int) -> None:
    from navlearn.record.recorder import episode_message

    rng = np.random.default_rng(n)
    states = rng.integers(0, 3060, n).tolist()  # two-byte varints among them
    states[0] = 0
    actions = rng.integers(0, 9, n).tolist()
    modes = rng.integers(0, 4, n).tolist()
    learned = (rng.random(n) < 0.5).tolist()
    rewards = rng.choice([0.0, -0.0, 1.0, 0.25], n).tolist()
    scalars = dict(
        index=n, world="E1", seed=2**40 + n, outcome=2, steps=n, ticks=3 * n, duration=0.2 * n,
        start_x=1.5, start_y=0.0, start_heading=-0.5, end_x=3.0, end_y=5.1, end_heading=2.0,
    )  # fmt: skip
    end = dict(final_state=states[-1], terminated=True, truncated=False)
    full = m.Episode(
        **scalars, **end, states=states, actions=actions, modes=modes, learned=learned,
        rewards=rewards,
    )  # fmt: skip
    got = episode_message(
        m.Episode(**scalars), states, actions, modes, learned, rewards, m.Episode(**end)
    )
    assert got == full.SerializeToString()
    assert m.Episode.FromString(got) == full


@pytest.mark.parametrize("n", [1, 7, 300])
def test_the_two_codecs_write_the_same_records_and_lengths(n: int) -> None:
    """decision_codec's two implementations: the column-wise template and the reference
    through SerializeToString give the same bytes and the same record lengths (the
    message index is made from them), and both are the slow way's bytes above."""
    from navlearn.record.decision_codec import CODECS, ProtobufCodec, decision_codec

    assert CODECS == ("columns", "protobuf")
    ints, floats = _random_rows(np.random.default_rng(100 + n), n)
    fast = decision_codec("columns", CHANNELS)
    ref = decision_codec("protobuf", CHANNELS)
    assert isinstance(ref, ProtobufCodec)
    raw, lengths = fast.encode_with_lengths(ints, floats)
    ref_raw, ref_lengths = ref.encode_with_lengths(ints, floats)
    assert ref_raw == raw == _reference(ints, floats)
    assert ref_lengths.shape == (n, len(DECISION_TOPICS))
    assert np.array_equal(np.asarray(lengths).reshape(n, -1), ref_lengths)
    assert int(ref_lengths.sum()) + 9 * ref_lengths.size == len(raw)
    with pytest.raises(ValueError, match="codec must be one of"):
        decision_codec("json", CHANNELS)


def test_a_recording_is_the_same_file_with_either_codec(tmp_path) -> None:
    """Recorder(codec=...): the reference codec and the column-wise one write the same
    file, byte for byte (same seed, same actions, inline writer)."""
    from navlearn.record.recorder import Recorder
    from navlearn.sim.env import NavigationEnv

    files = {}
    for codec in ("columns", "protobuf"):
        path = tmp_path / f"{codec}.mcap"
        env = Recorder(NavigationEnv("E1"), path, metadata={"phase": "learning"}, codec=codec)
        for ep in range(2):
            env.reset(seed=ep)
            for k in range(300):
                _, _, term, trunc, _ = env.step(k % 9)
                if term or trunc:
                    break
        env.finish(attachments={}, result={})
        files[codec] = path.read_bytes()
    assert len(files["columns"]) > 10_000
    assert files["columns"] == files["protobuf"]
