"""The recording contract (SPEC 5), checked from the file alone with the plain ``mcap``
reader and ``mcap-protobuf-support``: topics and schemas, one message per decision,
enums, clocks, metadata, attachments, the Q-table replay invariant, the success rates the
commands print, determinism, the Recorder wrapper on its own, and ``rerun mcap convert``.

Nothing here uses navlearn's reader: the point is that an outside tool with only the
file can check it.
"""

from __future__ import annotations

import os

os.environ["RERUN_ANALYTICS"] = "0"  # rerun runs below: keep its analytics off

import hashlib  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from collections import Counter, defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import cli_process, learned_transitions, reference_replay  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap.records import Channel, Message  # noqa: E402
from mcap.stream_reader import StreamReader  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402

SPEC_TOPICS = {
    "/sensor/sonar": "foxglove.LaserScan",
    "/sensor/camera": "navlearn.Camera",
    "/robot/pose": "foxglove.FrameTransform",
    "/state": "navlearn.State",
    "/action": "navlearn.Action",
    "/reward": "navlearn.Reward",
    "/episode": "navlearn.Episode",
    "/world": "foxglove.SceneUpdate",
}
PER_DECISION = ["/sensor/sonar", "/sensor/camera", "/robot/pose", "/state", "/action", "/reward"]
MODES = ("POLICY", "GREEDY", "EXPLORE")
OUTCOMES = ("REACHED", "COLLIDED", "TIMEOUT", "OUT_OF_FIELD")
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}
BUDGET = ["--trials", "40", "--eval-every", "20", "--eval-trials", "20"]


# -- helpers: a plain-mcap view of a recording ---------------------------------------------


def enum_name(msg, field: str, allowed: tuple[str, ...]) -> str:
    """The SPEC name of an enum field's value (a common prefix such as MODE_ is allowed)."""
    name = msg.DESCRIPTOR.fields_by_name[field].enum_type.values_by_number[getattr(msg, field)].name
    for s in allowed:
        if name == s or name.endswith("_" + s):
            return s
    raise AssertionError(f"{field}={name!r} is none of {allowed}")


class Plain:
    """Everything in a recording, read with mcap's SeekingReader and protobuf decoder."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            self.header = reader.get_header()
            self.summary = reader.get_summary()
            # (topic, schema name, log_time, data, decoded), in file order
            self.messages = [
                (ch.topic, sch.name, msg.log_time, msg.data, dec)
                for sch, ch, msg, dec in reader.iter_decoded_messages(log_time_order=False)
            ]
            self.metadata = {}
            for md in reader.iter_metadata():
                assert md.name not in self.metadata, f"two metadata records named {md.name}"
                self.metadata[md.name] = dict(md.metadata)
            self.attachments = {}
            for a in reader.iter_attachments():
                self.attachments[a.name] = a  # the last of a name wins

    def npy(self, name: str) -> np.ndarray:
        return np.load(io.BytesIO(self.attachments[name].data), allow_pickle=False)

    def topic(self, topic: str) -> list:
        return [(t, d) for tp, _s, t, _raw, d in self.messages if tp == topic]

    def decisions(self) -> dict[tuple[int, int], dict]:
        """(episode, step) -> the decision's fields, joined across topics."""
        out: dict[tuple[int, int], dict] = defaultdict(dict)
        by_time: dict[int, tuple[int, int]] = {}
        for t, s in self.topic("/state"):
            key = (s.episode, s.step)
            assert "state" not in out[key], f"two /state messages for {key}"
            out[key].update(state=s.index, t0=t)
            by_time[t] = key
        for t, a in self.topic("/action"):
            d = out[(a.episode, a.step)]
            assert d.get("t0") == t, "an /action is not at its /state's log time"
            d.update(action=a.index, mode=enum_name(a, "mode", MODES))
        for t, r in self.topic("/reward"):
            out[(r.episode, r.step)].update(
                t1=t,
                reward=r.reward,
                next_state=r.next_state,
                terminated=r.terminated,
                truncated=r.truncated,
                learned=r.learned,
                ticks=r.ticks,
            )
        for t, c in self.topic("/sensor/camera"):
            out[(c.episode, c.step)].update(camera=(c.visible, c.g_x, c.g_h, c.side), tc=t)
        for t, scan in self.topic("/sensor/sonar"):
            out[by_time[t]]["scan"] = scan
        for t, tf in self.topic("/robot/pose"):
            out[by_time[t]]["tf"] = tf
        return dict(out)

    def episodes(self) -> list:
        return [e for _t, e in self.topic("/episode")]

    def learned_transitions(self) -> list[tuple[int, int, float, int, bool]]:
        """(s, a, r, s', terminated) of every learned decision, in log order of /reward."""
        return learned_transitions(sorted(self.decisions().values(), key=lambda x: x["t1"]))


def file_order_messages(path: Path) -> list[tuple[str, int, bytes]]:
    """(topic, log_time, data) of every message in the order of the bytes of the file."""
    channels: dict[int, str] = {}
    out = []
    with open(path, "rb") as f:
        for rec in StreamReader(f).records:
            if isinstance(rec, Channel):
                channels[rec.id] = rec.topic
            elif isinstance(rec, Message):
                out.append((channels[rec.channel_id], rec.log_time, rec.data))
    return out


def greedy(row: np.ndarray) -> int:
    """argmax with ties to the lowest action index (SPEC 3)."""
    return int(np.flatnonzero(row == row.max())[0])


# -- fixtures ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One learning run (seed 3), the same seed again, another seed, all at once; then an
    application run of the first one's policy."""
    d = tmp_path_factory.mktemp("rec")
    procs = {}
    # "train" is written by a writer process, "again" (the same run) inline: the tests
    # below read the first; test_same_seed_same_recording holds the two to each other
    for name, seed, writer in (
        ("train", 3, "process"),
        ("again", 3, "inline"),
        ("other", 4, "auto"),
    ):
        out = d / f"{name}.mcap"
        procs[name] = (
            out,
            subprocess.Popen(
                [sys.executable, "-m", "navlearn.cli", "train", *BUDGET]
                + ["--seed", str(seed), "-o", str(out), "--json", "-q", "--writer", writer],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env=ENV,
            ),
        )
    result = {}
    for name, (out, p) in procs.items():
        stdout, stderr = p.communicate(timeout=120)
        assert p.returncode == 0, stderr
        result[name] = (out, json.loads(stdout))
    run_out = d / "run.mcap"
    p = cli_process(
        "run", "-w", "E1", "--policy", result["train"][0], "--trials", 15, "-o", run_out, "--json"
    )
    assert p.returncode == 0, p.stderr
    result["run"] = (run_out, json.loads(p.stdout))
    return result


@pytest.fixture(scope="module")
def train(runs):
    path, summary = runs["train"]
    return Plain(path), summary


@pytest.fixture(scope="module")
def run(runs):
    path, summary = runs["run"]
    return Plain(path), summary


# -- 1. round trip with the plain reader -----------------------------------------------------


def test_every_spec_topic_with_its_schema(train):
    plain, _ = train
    assert plain.header.profile == "navlearn"
    chans = {c.topic: c for c in plain.summary.channels.values()}
    assert set(SPEC_TOPICS) <= set(chans)
    for topic, schema in SPEC_TOPICS.items():
        ch = chans[topic]
        assert ch.message_encoding == "protobuf"
        sch = plain.summary.schemas[ch.schema_id]
        assert (sch.name, sch.encoding) == (schema, "protobuf")
        assert sch.data, f"{topic}: no embedded schema"
    # decoded from the embedded descriptors, every message has the declared type
    for topic, schema_name, _t, _raw, dec in plain.messages:
        assert dec.DESCRIPTOR.full_name == SPEC_TOPICS[topic] == schema_name


def test_the_proto_text_is_the_schema_in_the_file(train):
    """``messages.proto_source()`` (the .proto for people, docs/recording.md) declares
    exactly the fields, numbers, types and labels of the descriptors a recording embeds."""
    from google.protobuf import descriptor_pb2

    from navlearn.record.messages import proto_source

    text = proto_source()
    F = descriptor_pb2.FieldDescriptorProto
    seen = 0
    plain, _ = train
    for sch in plain.summary.schemas.values():
        if not sch.name.startswith("navlearn."):
            continue
        fds = descriptor_pb2.FileDescriptorSet.FromString(sch.data)
        (msg,) = [m for f in fds.file for m in f.message_type if f"navlearn.{m.name}" == sch.name]
        block = text.split(f"message {msg.name} {{\n", 1)[1].split("\n}\n", 1)[0]
        # field lines: "[repeated] type name = n;" (an enum's values are "NAME = n;")
        declared = [ln.strip() for ln in block.splitlines() if len(ln.split()) >= 4]
        expected = []
        for fd in msg.field:
            t = fd.type_name.rsplit(".", 1)[-1] if fd.type_name else (
                F.Type.Name(fd.type)[len("TYPE_"):].lower()
            )  # fmt: skip
            rep = "repeated " if fd.label == F.LABEL_REPEATED else ""
            expected.append(f"{rep}{t} {fd.name} = {fd.number};")
        assert declared == expected, msg.name
        seen += 1
    assert seen == 5  # Camera, State, Action, Reward, Episode


def test_one_message_per_decision(train):
    plain, summary = train
    counts = Counter(tp for tp, *_ in plain.messages)
    episodes = plain.episodes()
    n_decisions = sum(e.steps for e in episodes)
    assert n_decisions == summary["decisions"] > 0
    assert counts["/episode"] == len(episodes) == summary["episodes"] == summary["trials"] == 40
    for topic in PER_DECISION:
        assert counts[topic] == n_decisions, topic
    assert counts["/world"] == 1
    # the summary statistics agree with what is in the chunks
    stats = plain.summary.statistics
    by_id = {c.id: c.topic for c in plain.summary.channels.values()}
    assert {by_id[k]: v for k, v in stats.channel_message_counts.items()} == dict(counts)
    # every (episode, step) has one message on each per-decision topic, steps 0..n-1
    dec = plain.decisions()
    assert len(dec) == n_decisions
    for e in episodes:
        for step in range(e.steps):
            d = dec[(e.index, step)]
            assert {"state", "action", "t1", "camera", "scan", "tf"} <= set(d)
        assert (e.index, e.steps) not in dec


def test_laserscan_twelve_ranges_in_metres(train):
    plain, _ = train
    scans = [s for _t, s in plain.topic("/sensor/sonar")]
    all_ranges = np.array([list(s.ranges) for s in scans])
    assert all_ranges.shape == (len(scans), 12)
    assert all(s.frame_id == "robot" for s in scans)
    # metres: the sonar's 0-300 cm is 0-3 m; near the target and the walls some are short
    assert all_ranges.min() >= 0.0 and all_ranges.max() <= 3.0 + 1e-6
    assert all_ranges.max() > 1.0, "ranges look like they are not in metres"
    assert (all_ranges < 1.0).any()
    s = scans[0]
    # 12 sensors every 30 degrees
    assert math.isclose((s.end_angle - s.start_angle) / 11, math.radians(30), rel_tol=1e-9)
    # the scan's timestamp is its log time
    for t, scan in plain.topic("/sensor/sonar"):
        assert scan.timestamp.ToNanoseconds() == t


def test_pose_is_world_to_robot_rotation_about_z(train):
    plain, _ = train
    dec = plain.decisions()
    for e in plain.episodes():
        first = dec[(e.index, 0)]["tf"]
        # the first decision's pose is the episode's start pose
        assert math.isclose(first.translation.x, e.start_x, abs_tol=1e-12)
        assert math.isclose(first.translation.y, e.start_y, abs_tol=1e-12)
        heading = 2 * math.atan2(first.rotation.z, first.rotation.w)
        assert abs(math.remainder(heading - e.start_heading, 2 * math.pi)) < 1e-9
    for t, tf in plain.topic("/robot/pose"):
        assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "robot")
        assert tf.rotation.x == 0.0 and tf.rotation.y == 0.0  # about z only
        assert math.isclose(tf.rotation.z**2 + tf.rotation.w**2, 1.0, rel_tol=1e-12)
        assert 0.0 <= tf.translation.x <= 6.0 and 0.0 <= tf.translation.y <= 6.0
        assert tf.timestamp.ToNanoseconds() == t


def test_camera_fields(train):
    plain, _ = train
    cams = [c for _t, c in plain.topic("/sensor/camera")]
    assert any(c.visible for c in cams)  # training starts near the target
    assert not all(c.visible for c in cams)  # and turns away from it
    for c in cams:
        assert -1.0 <= c.g_x <= 1.0 and 0.0 <= c.g_h <= 1.0


def test_enums_decode_with_spec_names(train, run):
    plain, _ = train
    # the schema in the file declares the SPEC names
    _t, a = plain.topic("/action")[0]
    _t, e = plain.topic("/episode")[0]
    declared_modes = {
        enum_name_of(v.name, MODES)
        for v in a.DESCRIPTOR.fields_by_name["mode"].enum_type.values
        if v.number
    }
    declared_outcomes = {
        enum_name_of(v.name, OUTCOMES)
        for v in e.DESCRIPTOR.fields_by_name["outcome"].enum_type.values
        if v.number
    }
    assert declared_modes == set(MODES)
    assert declared_outcomes == set(OUTCOMES)
    # and the values used decode to them: learning explores and acts greedily,
    # application only follows the policy
    train_modes = Counter(enum_name(a, "mode", MODES) for _t, a in plain.topic("/action"))
    assert set(train_modes) == {"GREEDY", "EXPLORE"}
    run_modes = Counter(enum_name(a, "mode", MODES) for _t, a in run[0].topic("/action"))
    assert set(run_modes) == {"POLICY"}
    for p in (plain, run[0]):
        for e in p.episodes():
            enum_name(e, "outcome", OUTCOMES)  # raises on an unknown value


def enum_name_of(name: str, allowed: tuple[str, ...]) -> str | None:
    for s in allowed:
        if name == s or name.endswith("_" + s):
            return s
    return None


def test_episode_outcome_agrees_with_its_last_decision(train, run):
    for plain in (train[0], run[0]):
        dec = plain.decisions()
        for e in plain.episodes():
            last = dec[(e.index, e.steps - 1)]
            outcome = enum_name(e, "outcome", OUTCOMES)
            rewards = [dec[(e.index, i)]["reward"] for i in range(e.steps)]
            assert rewards[:-1] == [0.0] * (e.steps - 1)
            assert last["reward"] == (1.0 if outcome == "REACHED" else 0.0)
            assert last["terminated"] == (outcome in ("REACHED", "COLLIDED", "OUT_OF_FIELD"))
            assert last["truncated"] == (outcome == "TIMEOUT")
            assert (e.terminated, e.truncated) == (last["terminated"], last["truncated"])
            assert not any(
                dec[(e.index, i)]["terminated"] or dec[(e.index, i)]["truncated"]
                for i in range(e.steps - 1)
            )
            # the decision chain: each next_state is the next decision's state
            for i in range(e.steps - 1):
                assert dec[(e.index, i)]["next_state"] == dec[(e.index, i + 1)]["state"]
            assert e.final_state == last["next_state"]
            # the episode's columns are the decisions
            assert list(e.states) == [dec[(e.index, i)]["state"] for i in range(e.steps)]
            assert list(e.actions) == [dec[(e.index, i)]["action"] for i in range(e.steps)]
            assert list(e.learned) == [dec[(e.index, i)]["learned"] for i in range(e.steps)]
            assert list(e.rewards) == rewards
            assert e.ticks == sum(dec[(e.index, i)]["ticks"] for i in range(e.steps))
            assert math.isclose(e.duration, 0.2 * e.ticks, abs_tol=1e-9)
            assert e.world == "E1"


def test_log_time_is_simulation_time(train):
    plain, _ = train
    msgs = file_order_messages(plain.path)
    times = [t for _tp, t, _d in msgs]
    assert all(a <= b for a, b in zip(times, times[1:], strict=False)), "log_time goes back"
    per_topic = defaultdict(list)
    for tp, t, _d in msgs:
        per_topic[tp].append(t)
    for tp, ts in per_topic.items():
        assert all(a < b for a, b in zip(ts, ts[1:], strict=False)), f"{tp}: not increasing"
    # a decision lasts its ticks of 0.2 s; an episode its duration
    dec = plain.decisions()
    for d in dec.values():
        assert abs((d["t1"] - d["t0"]) - d["ticks"] * 200_000_000) <= 2
        assert d["tc"] == d["t0"]
    for t, e in plain.topic("/episode"):
        t_first = dec[(e.index, 0)]["t0"]
        assert t == dec[(e.index, e.steps - 1)]["t1"]
        assert abs((t - t_first) - round(e.duration * 1e9)) <= 2
    # the file-order messages are the ones the seeking reader decodes
    assert [(tp, t, d) for tp, _s, t, d, _x in plain.messages] == msgs


def test_world_scene(train):
    from navlearn.sim.world import load_world

    plain, _ = train
    [(t, scene)] = plain.topic("/world")
    assert t == 0
    world = load_world("E1")
    ents = {e.id: e for e in scene.entities}
    assert "field" in ents and "target" in ents
    obstacles = [e for k, e in ents.items() if k.startswith("obstacle")]
    assert len(obstacles) == len(world.obstacles)
    cyl = ents["target"].cylinders[0]
    assert (cyl.pose.position.x, cyl.pose.position.y) == (world.target.x, world.target.y)
    assert math.isclose(cyl.size.x, 2 * world.target.radius)
    got = sorted(
        (e.cylinders[0].pose.position.x, e.cylinders[0].pose.position.y) for e in obstacles
    )
    assert got == sorted((o.x, o.y) for o in world.obstacles)


def test_metadata_record(train, run):
    from navlearn.state.quantizer import QuantizerSpec

    for plain, phase, seed in ((train[0], "learning", 3), (run[0], "application", 0)):
        meta = plain.metadata["navlearn"]
        for key in ("version", "phase", "world", "seed", "alpha", "gamma", "epsilon", "quantizer"):
            assert key in meta, key
            assert isinstance(meta[key], str)
        assert meta["phase"] == phase
        assert meta["world"] == "E1"
        assert meta["version"]
        assert json.loads(meta["seed"]) == seed
        assert json.loads(meta["alpha"]) == 0.25  # the paper's
        assert json.loads(meta["gamma"]) == 0.9
        assert isinstance(json.loads(meta["epsilon"]), dict | float)
        spec = QuantizerSpec.from_dict(json.loads(meta["quantizer"]))
        assert spec.n_states == 3060
    # lineage: the application run names its parent and its SHA-256
    meta = run[0].metadata["navlearn"]
    parent = train[0].path
    assert meta["parent"] == parent.name
    assert meta["parent_sha256"] == hashlib.sha256(parent.read_bytes()).hexdigest()


def test_metadata_has_beta(train):
    assert "beta" in train[0].metadata["navlearn"]


def test_attachments_load_without_pickle(train):
    plain, summary = train
    names = set(plain.attachments)
    assert {"q_initial.npy", "q_final.npy", "visits_initial.npy", "visits_final.npy"} <= names
    for a in plain.attachments.values():
        assert a.media_type == "application/x-npy"
    q0, q1 = plain.npy("q_initial.npy"), plain.npy("q_final.npy")
    v0, v1 = plain.npy("visits_initial.npy"), plain.npy("visits_final.npy")
    assert q0.shape == q1.shape == v0.shape == v1.shape == (3060, 9)
    assert q0.dtype == q1.dtype == np.float64
    assert np.issubdtype(v0.dtype, np.integer)
    assert not q0.any() and not v0.any()  # the paper's Q = 0, nothing visited
    assert q1.any(), "nothing was learned: the replay test below would be vacuous"
    # the visit counts are the recorded (state, action) pairs
    counts = np.zeros((3060, 9), np.int64)
    for d in plain.decisions().values():
        counts[d["state"], d["action"]] += 1
    assert np.array_equal(v1 - v0, counts)
    assert counts.sum() == summary["decisions"]


# -- 2. SPEC 5 invariants, checked independently -----------------------------------------------


def test_replaying_learned_transitions_gives_q_final(train):
    plain, _ = train
    meta = plain.metadata["navlearn"]
    alpha, gamma = json.loads(meta["alpha"]), json.loads(meta["gamma"])
    transitions = plain.learned_transitions()
    dec = plain.decisions()
    assert len(transitions) == len(dec)  # learning learns from every decision
    assert any(t[4] for t in transitions) and not all(t[4] for t in transitions)
    q = reference_replay(plain.npy("q_initial.npy"), transitions, alpha, gamma)
    q_final = plain.npy("q_final.npy")
    assert np.max(np.abs(q - q_final)) <= 1e-12
    # the check has teeth: leaving out the first rewarded update does not give q_final
    first = next(i for i, t in enumerate(transitions) if t[2] == 1.0)
    short = transitions[:first] + transitions[first + 1 :]
    q_short = reference_replay(plain.npy("q_initial.npy"), short, alpha, gamma)
    assert np.max(np.abs(q_short - q_final)) > 1e-12


def test_printed_success_rate_is_the_episode_outcomes(train, run):
    for plain, summary in (train, run):
        outcomes = Counter(enum_name(e, "outcome", OUTCOMES) for e in plain.episodes())
        n = sum(outcomes.values())
        assert n == summary["trials"]
        assert summary["success_rate"] == pytest.approx(outcomes["REACHED"] / n, abs=1e-12)
        assert {k: summary["outcomes"].get(k, 0) for k in OUTCOMES} == {
            k: outcomes.get(k, 0) for k in OUTCOMES
        }
    # the 40-trial run starts near the target (the curriculum): it does reach it
    assert train[1]["success_rate"] > 0


def _assert_policy_run(plain: Plain) -> None:
    q0 = plain.npy("q_initial.npy")
    dec = plain.decisions()
    assert dec
    for d in dec.values():
        assert d["mode"] == "POLICY"
        assert d["action"] == greedy(q0[d["state"]])
        assert not d["learned"]
    assert plain.learned_transitions() == []
    assert np.array_equal(plain.npy("q_final.npy"), q0)
    v0, v1 = plain.npy("visits_initial.npy"), plain.npy("visits_final.npy")
    assert (v1 - v0).sum() == len(dec)


def test_run_recording_follows_the_policy(train, run):
    plain, summary = run
    assert summary["phase"] == "application"
    _assert_policy_run(plain)
    # the policy is the learning run's final Q-table
    assert np.array_equal(plain.npy("q_initial.npy"), train[0].npy("q_final.npy"))


@pytest.mark.slow
def test_run_from_npy_breaks_ties_to_the_lowest_action(tmp_path):
    # a Q-table full of ties, so the lowest-index rule decides most actions
    rng = np.random.default_rng(11)
    q = rng.integers(0, 3, size=(3060, 9)).astype(np.float64)
    q[:, 0] = -1.0  # action 0 never wins: a plain argmax over a zero row would pick it
    policy = tmp_path / "ties.npy"
    np.save(policy, q)
    out = tmp_path / "ties_run.mcap"
    p = cli_process("run", "-w", "E1", "--policy", policy, "--trials", 6, "-o", out, "--json")
    assert p.returncode == 0, p.stderr
    plain = Plain(out)
    assert np.array_equal(plain.npy("q_initial.npy"), q)
    _assert_policy_run(plain)
    ties = sum((q[d["state"]] == q[d["state"]].max()).sum() > 1 for d in plain.decisions().values())
    assert ties > 0
    meta = plain.metadata["navlearn"]
    assert meta["parent_sha256"] == hashlib.sha256(policy.read_bytes()).hexdigest()


# -- 4. determinism ----------------------------------------------------------------------------


def test_same_seed_same_recording(runs):
    # a (writer process) and b (inline): the same seed, so the same file but for the
    # result's wall-clock field, whichever process wrote it
    a, b, c = (runs[k][0] for k in ("train", "again", "other"))
    ma, mb, mc = (file_order_messages(p) for p in (a, b, c))
    assert len(ma) > 100
    assert ma == mb
    assert ma != mc
    pa, pb, pc = Plain(a), Plain(b), Plain(c)
    for name in ("q_initial.npy", "q_final.npy", "visits_initial.npy", "visits_final.npy"):
        assert pa.attachments[name].data == pb.attachments[name].data
    assert pa.attachments["q_final.npy"].data != pc.attachments["q_final.npy"].data
    assert pa.metadata["navlearn"] == pb.metadata["navlearn"]
    assert pa.metadata["navlearn"]["seed"] != pc.metadata["navlearn"]["seed"]
    # the result differs only in its wall-clock field
    ra, rb = dict(pa.metadata["navlearn.result"]), dict(pb.metadata["navlearn.result"])
    ra.pop("wall_time", None)
    rb.pop("wall_time", None)
    assert ra == rb


# -- 8. the Recorder wraps any agent -----------------------------------------------------------


@pytest.mark.parametrize("writer", ["inline", "process"])
def test_recorder_wraps_a_plain_random_agent(tmp_path, writer):
    from navlearn.codes import Mode
    from navlearn.record.recorder import Recorder
    from navlearn.replay.reader import open_recording
    from navlearn.sim.env import NavigationEnv
    from navlearn.sim.wrappers import HoldAction

    path = tmp_path / "random.mcap"
    env = Recorder(
        HoldAction(NavigationEnv("E1", observation="state")),
        path,
        metadata={"phase": "random-walk", "world": "E1", "seed": 5},
        writer=writer,
    )
    rng = np.random.default_rng(5)
    expected = []  # per complete episode: its decisions as the agent saw them
    names = {Mode.POLICY: "POLICY", Mode.GREEDY: "GREEDY", Mode.EXPLORE: "EXPLORE"}
    for episode in range(5):
        obs, info = env.reset(seed=100 + episode)
        rows = []
        reading = info["reading"]
        while True:
            a = int(rng.integers(9))
            mode = int(rng.choice([Mode.POLICY, Mode.GREEDY, Mode.EXPLORE]))
            learned = bool(rng.integers(2))
            env.note(mode, learned)
            obs2, r, terminated, truncated, info = env.step(a)
            rows.append(
                dict(
                    state=obs,
                    action=a,
                    mode=names[mode],
                    learned=learned,
                    reward=r,
                    next_state=obs2,
                    pose=reading.pose,
                    sonar=reading.sonar,
                    camera=(reading.visible, reading.g_x, reading.g_h, reading.side),
                    terminated=terminated,
                    truncated=truncated,
                )
            )
            obs, reading = obs2, info["reading"]
            if episode == 2 and len(rows) == 3:
                break  # abandoned: a reset in mid-episode; it must leave no trace
            if terminated or truncated:
                break
        if episode != 2:
            expected.append((100 + episode, info["outcome"].name, rows))
    env.close()

    # the plain reader sees the agent's decisions, with its modes and learned flags
    plain = Plain(path)
    assert plain.metadata["navlearn"]["phase"] == "random-walk"
    assert plain.metadata["navlearn"]["version"]
    dec = plain.decisions()
    episodes = plain.episodes()
    assert len(episodes) == len(expected) == 4
    assert len(dec) == sum(len(rows) for *_x, rows in expected)
    for e, (seed, outcome, rows) in zip(episodes, expected, strict=True):
        assert e.seed == seed
        assert enum_name(e, "outcome", OUTCOMES) == outcome
        assert e.steps == len(rows)
        for i, row in enumerate(rows):
            d = dec[(e.index, i)]
            for key in ("state", "action", "mode", "learned", "reward", "next_state"):
                assert d[key] == row[key], (e.index, i, key)
            assert (d["terminated"], d["truncated"]) == (row["terminated"], row["truncated"])
            assert list(d["scan"].ranges) == list(np.float32(row["sonar"]).astype(float))
            tf = d["tf"]
            x, y, h = row["pose"]
            assert (tf.translation.x, tf.translation.y) == (x, y)
            assert math.isclose(tf.rotation.z, math.sin(h / 2), abs_tol=1e-15)
            assert math.isclose(tf.rotation.w, math.cos(h / 2), abs_tol=1e-15)
            assert d["camera"] == row["camera"]
    # both modes and both learned values occurred, so the comparison above means something
    assert {d["mode"] for d in dec.values()} == set(MODES)
    assert {d["learned"] for d in dec.values()} == {True, False}
    # clocks stay monotone across the abandoned episode
    msgs = file_order_messages(path)
    per_topic = defaultdict(list)
    for tp, t, _d in msgs:
        per_topic[tp].append(t)
    for tp, ts in per_topic.items():
        assert all(a < b for a, b in zip(ts, ts[1:], strict=False)), tp

    # navlearn's reader reads it too, although no learner made it
    rec = open_recording(path)
    assert not rec.truncated
    got = list(rec.episodes(sensors=True))
    assert [len(e.states) for e in got] == [len(rows) for *_x, rows in expected]
    for e, (_seed, outcome, rows) in zip(got, expected, strict=True):
        assert e.outcome == outcome
        assert e.learned.tolist() == [r["learned"] for r in rows]
        assert e.states.tolist() == [r["state"] for r in rows]
        assert e.next_states.tolist() == [r["next_state"] for r in rows]
        assert np.allclose(e.pose, [r["pose"] for r in rows], atol=1e-12)


def test_recorder_refuses_to_overwrite(tmp_path):
    from navlearn.record.recorder import Recorder
    from navlearn.sim.env import NavigationEnv

    path = tmp_path / "taken.mcap"
    path.write_bytes(b"keep me")
    with pytest.raises(FileExistsError):
        Recorder(NavigationEnv("E1", observation="state"), path, metadata={"phase": "x"})
    assert path.read_bytes() == b"keep me"
    rec = Recorder(
        NavigationEnv("E1", observation="state"), path, metadata={"phase": "x"}, force=True
    )
    rec.close()
    assert Plain(path).metadata["navlearn"]["phase"] == "x"


# -- 9. rerun reads it ---------------------------------------------------------------------------


def _rerun_cli() -> str | None:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else shutil.which("rerun")


def test_rerun_converts_a_recording(train, tmp_path):
    rerun = _rerun_cli()
    if rerun is None:
        pytest.skip("the rerun command line is not installed")
    rr_chunk = pytest.importorskip("rerun.chunk")
    plain, summary = train
    rrd = tmp_path / "train.rrd"
    try:
        p = subprocess.run(
            [rerun, "mcap", "convert", str(plain.path), "-o", str(rrd)],
            capture_output=True,
            text=True,
            timeout=120,
            env=ENV,
            stdin=subprocess.DEVNULL,
        )
    except subprocess.TimeoutExpired:
        pytest.skip("rerun mcap convert did not finish in 120 s (needs a viewer or network?)")
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr and "panicked" not in p.stderr
    assert rrd.stat().st_size > 0
    reader = rr_chunk.RrdReader(rrd)
    assert reader.recordings()
    rows: Counter = Counter()
    for chunk in reader.stream().to_chunks():
        rows[chunk.entity_path] += chunk.num_rows
    for topic in SPEC_TOPICS:
        assert topic in rows, f"{topic} not in the .rrd: {sorted(rows)}"
    # every decision made it (plus rerun's own per-channel rows)
    for topic in ("/state", "/sensor/sonar", "/robot/pose"):
        assert rows[topic] >= summary["decisions"]


# -- 10. the writer process ----------------------------------------------------------------------


def _small_recorder(path, writer: str):
    """A Recorder over the held-action E1 env, for the tests of the writer itself."""
    from navlearn.record.recorder import Recorder
    from navlearn.sim.env import NavigationEnv
    from navlearn.sim.wrappers import HoldAction

    env = HoldAction(NavigationEnv("E1", observation="state"))
    return Recorder(env, path, metadata={"phase": "x"}, writer=writer)


def _random_episodes(rec, n: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for episode in range(n):
        rec.reset(seed=episode)
        while True:
            *_, terminated, truncated, _info = rec.step(int(rng.integers(9)))
            if terminated or truncated:
                break


@pytest.mark.parametrize("writer", ["inline", "process"])
def test_a_recording_is_locked_while_it_is_written(tmp_path, writer):
    import fcntl

    path = tmp_path / "locked.mcap"
    rec = _small_recorder(path, writer)
    assert (rec.writer_pid is not None) == (writer == "process")
    _random_episodes(rec, 3)
    with open(path, "rb") as f:
        with pytest.raises(BlockingIOError):
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
        rec.close()
        fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)  # settled: the lock is free
    assert len(Plain(path).episodes()) == 3


def test_a_writer_process_that_dies_is_one_error(tmp_path):
    import os
    import signal

    from navlearn.errors import RecordingError

    rec = _small_recorder(tmp_path / "orphan.mcap", "process")
    _random_episodes(rec, 2)
    os.kill(rec.writer_pid, signal.SIGKILL)
    with pytest.raises(RecordingError, match="writer process failed: killed by SIGKILL"):
        _random_episodes(rec, 50)  # the next episode handed over finds the pipe broken
        rec.finish()
    with pytest.raises(RecordingError, match="writer process failed: killed by SIGKILL"):
        rec.finish()  # asked again, the same one line


def test_a_writer_process_that_writes_much_to_stderr_does_not_hang(tmp_path, monkeypatch):
    """A child whose stderr outgrows a pipe (here 256 KiB of warnings at its start) must
    not wait for a parent that waits for it."""
    import os
    import signal

    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text("import sys\nsys.stderr.write('w' * 262144)\n")
    monkeypatch.setenv(
        "PYTHONPATH", os.pathsep.join(filter(None, [str(site), os.environ.get("PYTHONPATH")]))
    )
    path = tmp_path / "chatty.mcap"

    def hung(*_):
        raise TimeoutError("the writer process hung")

    old = signal.signal(signal.SIGALRM, hung)
    signal.alarm(60)
    try:
        rec = _small_recorder(path, "process")
        _random_episodes(rec, 3)
        rec.close()
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    assert len(Plain(path).episodes()) == 3


def test_the_writer_choice(tmp_path, monkeypatch):
    from navlearn.record import recorder as recording
    from navlearn.record.recorder import Recorder
    from navlearn.sim.env import NavigationEnv

    def make(name: str, **kw):
        env = NavigationEnv("E1", observation="state")
        return Recorder(env, tmp_path / f"{name}.mcap", metadata={"phase": "x"}, **kw)

    with pytest.raises(ValueError, match="writer must be one of"):
        make("bad", writer="thread")
    with pytest.raises(ValueError, match="durable"):
        make("durable", writer="process", durable=True)
    monkeypatch.setattr(recording, "usable_cpus", lambda: 1)
    one = make("one", writer="auto")
    monkeypatch.setattr(recording, "usable_cpus", lambda: 2)
    two, durable = make("two", writer="auto"), make("two_durable", writer="auto", durable=True)
    assert (one.writer, two.writer, durable.writer) == ("inline", "process", "inline")
    for r in (one, two, durable):
        r.close()
    assert not (tmp_path / "bad.mcap").exists()


def test_the_mcap_writer_state_navlearn_writes_through_is_there():
    """EpisodeWriter writes packed chunks through mcap's Writer's private state: every
    attribute it uses exists in the installed mcap (else pyproject.toml's pin is wrong),
    and a Writer without one is refused before a file is written, naming it."""
    import mcap
    from mcap.writer import Writer

    from navlearn.errors import RecordingError
    from navlearn.record import mcap_writer

    w = mcap_writer.EpisodeWriter(io.BytesIO())
    missing = [n for n in mcap_writer.PRIVATE_STATE if not hasattr(w, f"_Writer__{n}")]
    assert not missing, f"mcap {mcap.__version__} lacks Writer.__{missing}: fix the pin"
    assert len(mcap_writer.PRIVATE_STATE) == 8
    # the pin in pyproject.toml is the installed minor version
    pyproject = (Path(__file__).parent.parent / "pyproject.toml").read_text()
    major, minor = mcap.__version__.split(".")[:2]
    assert f'"mcap>={major}.{minor},<{major}.{int(minor) + 1}"' in pyproject

    class Older(Writer):  # a Writer whose private state is named otherwise
        pass

    saved = Writer.__init__

    def init(self, *args, **kwargs):
        saved(self, *args, **kwargs)
        del self._Writer__chunk_indices

    Older.__init__ = init
    with pytest.raises(RecordingError, match="chunk_indices"):
        type("Probe", (mcap_writer.EpisodeWriter, Older), {})(io.BytesIO())
