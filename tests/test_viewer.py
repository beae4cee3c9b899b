"""The rerun viewer: its pure helpers, its fast reader against navlearn.replay.reader, and the
.rrd it writes, read back with rerun's own reader and held against the MCAP recording.

No test spawns a viewer, opens a window or a port: every view goes to an .rrd file.
"""

from __future__ import annotations

import collections
import io
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from click.testing import CliRunner
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from mcap.opcode import Opcode
from mcap.writer import CompressionType, Writer
from rerun.chunk import RrdReader

from navlearn.cli.app import main
from navlearn.codes import Mode
from navlearn.errors import RecordingError, ViewerError
from navlearn.learn.learner import LearnConfig
from navlearn.learn.runs import record_training
from navlearn.record import messages as m
from navlearn.replay import columns as replay_columns
from navlearn.replay import layout as replay
from navlearn.replay.reader import open_recording
from navlearn.sim.noise import OFF
from navlearn.sim.sensors import SensorGeometry, sonar_ranges
from navlearn.sim.world import world_from_dict
from navlearn.state.quantizer import default_spec
from navlearn.view import drawing, scene, viewer

os.environ.pop("FORCE_RERUN_ANALYTICS", None)  # rerun 0.41's only analytics switch; keep it off

EPISODE_FIELDS = (
    "index world seed outcome steps ticks duration start_pose end_pose terminated truncated "
    "end_time_ns"
).split()
COLUMNS = "states actions modes learned rewards next_states t pose sonar camera".split()


# -- recordings ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def runs(small_runs: dict[str, Path]) -> dict[str, Path]:
    """A tiny training run in E1, its policy applied in E2 (with collisions), and the
    relearning run made from that application (conftest's ``small_runs``)."""
    return small_runs


def assert_same_episodes(a: list, b: list) -> None:
    """Two lists of Episodes are equal field by field (heading to 1e-12 rad)."""
    assert [e.index for e in a] == [e.index for e in b]
    for x, y in zip(a, b, strict=True):
        for f in EPISODE_FIELDS:
            assert getattr(x, f) == getattr(y, f), (x.index, f)
        for f in COLUMNS:
            u, v = getattr(x, f), getattr(y, f)
            assert u.shape == v.shape, (x.index, f)
            if f == "pose":  # atan2 of the same doubles, scalar vs vector loop
                assert np.array_equal(u[:, :2], v[:, :2]), (x.index, f)
                assert np.allclose(u[:, 2], v[:, 2], rtol=0, atol=1e-12), (x.index, f)
            else:
                assert np.array_equal(u, v), (x.index, f)


# -- pure helpers ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, expected",
    [
        (None, None),
        ("", None),
        (":", None),
        ("0:20", slice(0, 20)),
        ("5:", slice(5, None)),
        (":10", slice(0, 10)),
        ("7", slice(7, 8)),
        (" 2 : 4 ", slice(2, 4)),
    ],
)
def test_parse_episodes(text: str | None, expected: slice | None) -> None:
    assert viewer.parse_episodes(text) == expected


@pytest.mark.parametrize("text", ["abc", "3:1", "2:2", "-1:4", "1:2:3", "1.5"])
def test_parse_episodes_refuses(text: str) -> None:
    with pytest.raises(ValueError, match="episodes"):
        viewer.parse_episodes(text)


def test_entity_prefixes() -> None:
    assert viewer.entity_prefixes(["a/rec.mcap"]) == [""]
    assert viewer.entity_prefixes(["x/p1 e4.mcap", "y/p5_e4.mcap", "z/p5_e4.mcap"]) == [
        "p1_e4",
        "p5_e4",
        "p5_e4_2",
    ]


def test_running_success_matches_a_plain_loop() -> None:
    rng = np.random.default_rng(1)
    reached = rng.random(300) < 0.6
    cum, win = drawing.running_success(
        reached[100:], (int(reached[:100].sum()), 100), reached[50:100]
    )
    for k in range(100, 300):
        assert cum[k - 100] == pytest.approx(reached[: k + 1].mean())
        lo = max(0, k + 1 - drawing.SUCCESS_WINDOW)
        assert win[k - 100] == pytest.approx(reached[lo : k + 1].mean())


def test_sonar_rays_start_at_the_surface_and_end_at_the_reading() -> None:
    rng = np.random.default_rng(2)
    pose = np.column_stack([rng.uniform(0, 6, 50), rng.uniform(0, 6, 50), rng.uniform(-4, 4, 50)])
    sonar = rng.uniform(0, 3, (50, 12))
    rays = drawing.sonar_rays(pose, sonar)
    ang = pose[:, 2:3] + np.radians(30.0) * np.arange(12)
    u = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    assert np.allclose(rays[:, :, 0], pose[:, None, :2] + 0.2 * u, atol=1e-5)
    assert np.allclose(rays[:, :, 1], pose[:, None, :2] + (0.2 + sonar[..., None]) * u, atol=1e-5)


def test_q_pictures() -> None:
    q = np.zeros((3060, 9))
    q[10, 4] = 0.7
    q[11, [2, 5]] = 0.3  # a tie: the lowest index wins
    cls = drawing.greedy_classes(q)
    assert cls[10] == 4 and cls[11] == 2 and cls[0] == drawing.UNLEARNED
    grid = drawing.q_grid(np.arange(3060), default_spec().radices)
    assert grid.shape == (17, 180)
    assert grid[1, 0] == 180  # the image block is the most significant digit
    rgb = drawing.colormap(np.array([0.0, 0.5, 1.0]))
    assert rgb.dtype == np.uint8 and rgb.shape == (3, 3)
    assert tuple(rgb[0]) == (68, 1, 84) and tuple(rgb[2]) == (253, 231, 37)


@pytest.mark.parametrize("value", [1, 127, 128, 300, 2**31 - 1, -1, -300])
def test_varint_decodes_what_protobuf_writes(value: int) -> None:
    data = m.State(index=value).SerializeToString()
    assert data[0] == 0x18  # field 3, wire type 0; the varint follows (negatives: 10 bytes)
    enc = data[1:]
    buf = np.frombuffer(b"\x07" + enc + b"\xff" * 12, np.uint8)
    val, n = replay_columns._varint(buf, np.array([1]))
    assert n[0] == len(enc) and int(val.view(np.int64)[0]) == value


def test_varint_decodes_many_lengths_at_once() -> None:
    values = [5, 300, -1, 2**40, 0, 127, 16384]
    raw, pos = b"", []
    for v in values:
        pos.append(len(raw))
        raw += _encode_varint(v)
    val, n = replay_columns._varint(np.frombuffer(raw + bytes(16), np.uint8), np.array(pos))
    assert val.view(np.int64).tolist() == values
    assert n.tolist() == [len(_encode_varint(v)) for v in values]


def _encode_varint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        b, v = v & 0x7F, v >> 7
        out.append(b | (0x80 if v else 0))
        if not v:
            return bytes(out)


# -- the fast reader against the public one -----------------------------------------------


@pytest.mark.parametrize("lockstep", [0, 10**9], ids=["lockstep", "plain-walk"])
@pytest.mark.parametrize("name", ["train", "app", "relearn"])
def test_fast_reader_equals_the_public_reader(
    runs: dict[str, Path], name: str, lockstep: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(replay_columns, "_LOCKSTEP_MIN", lockstep)  # both ways of finding records
    rec = open_recording(runs[name])
    fast = list(replay_columns.episodes_with_sensors(rec, batch_bytes=20_000))
    assert rec.fast_sensors, "the batch decoder handed over to the message-by-message one"
    public = open_recording(runs[name]).episodes(sensors=True, fast=False)
    assert_same_episodes(fast, list(public))
    # and it is what the public API gives
    assert_same_episodes(fast, list(open_recording(runs[name]).episodes(sensors=True)))


@pytest.mark.parametrize("start, stop", [(0, 1), (3, 9), (10, None), (25, 26), (40, None)])
def test_fast_reader_selects_like_the_public_reader(
    runs: dict[str, Path], start: int, stop: int | None
) -> None:
    rec = open_recording(runs["train"])
    fast = list(replay_columns.episodes_with_sensors(rec, start, stop, batch_bytes=5_000))
    public = list(
        open_recording(runs["train"]).episodes(sensors=True, start=start, stop=stop, fast=False)
    )
    assert_same_episodes(fast, public)


def _chunk_span(data: bytes) -> tuple[int, int]:
    """Where an MCAP file's chunks start and end (attachments sit before and after)."""
    pos, spans = 8, []
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            spans.append((pos, pos + 9 + length))
        pos += 9 + length
    return spans[0][0], spans[-1][1]


@pytest.mark.parametrize("fraction", [0.05, 0.5, 0.61, 0.999])
def test_fast_reader_on_a_cut_off_file(
    runs: dict[str, Path], tmp_path: Path, fraction: float
) -> None:
    data = runs["train"].read_bytes()
    a, z = _chunk_span(data)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: a + int((z - a) * fraction)])
    fast_rec, public_rec = open_recording(cut), open_recording(cut)
    fast = list(fast_rec.episodes(sensors=True))
    public = list(public_rec.episodes(sensors=True, fast=False))
    assert len(public) < 30 and (fraction < 0.1 or public)
    assert_same_episodes(fast, public)
    assert fast_rec.truncated and public_rec.truncated


def test_fast_reader_hands_over_to_the_public_reader(
    runs: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = collections.Counter()

    def refuse(datas: list, channels: dict) -> list:
        calls["batch"] += 1
        if calls["batch"] > 1:  # the first batch decodes, the second one does not
            raise replay_columns.Unsupported("test")
        return real(datas, channels)

    real = replay_columns._decode_sensors
    monkeypatch.setattr(replay_columns, "_decode_sensors", refuse)
    rec = open_recording(runs["train"])
    got = list(replay_columns.episodes_with_sensors(rec, batch_bytes=20_000))
    assert not rec.fast_sensors and calls["batch"] == 2
    public = open_recording(runs["train"]).episodes(sensors=True, fast=False)
    assert_same_episodes(got, list(public))


# -- the .rrd against the recording ---------------------------------------------------------


class Rrd:
    """An .rrd read back with rerun's reader: per entity, static and temporal record batches."""

    def __init__(self, path: Path) -> None:
        reader = RrdReader(path)
        self.blueprints = reader.blueprints()
        self.static: dict[str, list] = collections.defaultdict(list)
        self.temporal: dict[str, list] = collections.defaultdict(list)
        for chunk in reader.stream():
            if chunk.is_empty:
                continue
            target = self.static if chunk.is_static else self.temporal
            target[chunk.entity_path].append(chunk.to_record_batch())

    def rows(self, entity: str) -> int:
        return sum(b.num_rows for b in self.temporal.get(entity, []))

    def column(self, entity: str, name: str) -> list:
        """A temporal column over all chunks of an entity, as Python values, in step order."""
        values, steps = [], []
        for b in self.temporal[entity]:
            values += b.column(name).to_pylist()
            steps += b.column("step").to_pylist()
        return [values[i] for i in np.argsort(steps, kind="stable")]

    def times(self, entity: str, timeline: str) -> np.ndarray:
        """A timeline's values (sim_time in nanoseconds), in step order."""
        values, steps = [], []
        for b in self.temporal[entity]:
            col = b.column(timeline)
            if pa.types.is_duration(col.type):
                col = col.cast(pa.int64())
            values.append(col.to_numpy(zero_copy_only=False))
            steps.append(b.column("step").to_numpy())
        order = np.argsort(np.concatenate(steps), kind="stable")
        return np.concatenate(values)[order]


def _view(paths: list[Path], out: Path, **kw) -> tuple[dict, Rrd]:
    s = viewer.view(paths, save=out, spawn=False, **kw)
    return s, Rrd(out)


def test_view_draws_the_true_sonar_beside_the_sensed(runs: dict[str, Path], tmp_path: Path):
    """A noisy recording (the default) shows the true ranges, exact from the pose, beside
    the sensed ones; a recording made with noise off has nothing to show beside them."""
    rec = open_recording(runs["train"])
    world = world_from_dict(rec.world_data())
    assert world.noise.enabled
    _, rrd = _view([runs["train"]], tmp_path / "noisy.rrd")
    eps = list(rec.episodes(sensors=True))
    pose = np.vstack([e.pose for e in eps])
    sensed = np.vstack([e.sonar for e in eps])
    geom = SensorGeometry.of(world)
    true = np.array([sonar_ranges(geom, *p) for p in pose.tolist()])
    rays = np.array(rrd.column("/world/sonar_true", "LineStrips2D:strips"), dtype=np.float64)
    length = np.linalg.norm(rays[:, :, 1] - rays[:, :, 0], axis=-1)
    assert np.allclose(length, true, atol=2e-6)
    assert not np.allclose(true, sensed, atol=1e-4)  # the noise is there to be seen
    near = np.array(rrd.column("/sonar", "Scalars:scalars"))
    # the true ranges are the scalar sensor's, to the bit (the viewer computes them batched)
    assert np.array_equal(near, np.stack([sensed.min(1), true.min(1)], axis=1))
    quiet = tmp_path / "quiet.mcap"
    record_training("E1", quiet, trials=3, config=LearnConfig(eval_every=10**6, noise=OFF))
    _, rrd = _view([quiet], tmp_path / "quiet.rrd")
    assert rrd.rows("/world/sonar") > 0
    assert rrd.rows("/world/sonar_true") == rrd.rows("/sonar") == 0


def test_view_matches_the_recording(runs: dict[str, Path], tmp_path: Path) -> None:
    s, rrd = _view([runs["train"]], tmp_path / "train.rrd")
    eps = list(open_recording(runs["train"]).episodes(sensors=True))
    n = sum(e.steps for e in eps)
    assert s["decisions"] == s["rows"] == n and s["episodes"] == len(eps) == 30
    assert rrd.blueprints, "no default blueprint in the file"
    # the robot track: one row per decision, at the recorded pose, on every timeline
    assert rrd.rows("/world/robot") == n
    pos = np.array([p[0] for p in rrd.column("/world/robot", "Points2D:positions")])
    pose = np.vstack([e.pose for e in eps])
    assert np.array_equal(pos, pose[:, :2].astype(np.float32))
    assert np.array_equal(rrd.times("/world/robot", "step"), np.arange(n))
    assert np.array_equal(
        rrd.times("/world/robot", "episode"),
        np.repeat([e.index for e in eps], [e.steps for e in eps]),
    )
    t_ns = np.round(np.concatenate([e.t for e in eps]) * 1e9).astype(np.int64)
    assert np.array_equal(rrd.times("/world/robot", "sim_time"), t_ns)
    heading = np.array([v[0] for v in rrd.column("/world/robot/heading", "Arrows2D:vectors")])
    assert np.allclose(
        np.arctan2(heading[:, 1], heading[:, 0]), np.angle(np.exp(1j * pose[:, 2])), atol=1e-5
    )
    # sonar: 12 rays per decision, each as long as its reading
    strips = rrd.column("/world/sonar", "LineStrips2D:strips")
    assert len(strips) == n and all(len(r) == 12 for r in strips)
    rays = np.array(strips, dtype=np.float64)  # (n, 12, 2, 2)
    length = np.linalg.norm(rays[:, :, 1] - rays[:, :, 0], axis=-1)
    assert np.allclose(length, np.vstack([e.sonar for e in eps]), atol=2e-6)
    # the series are the recorded columns
    state = np.array(rrd.column("/state", "Scalars:scalars"))[:, 0]
    assert np.array_equal(state, np.concatenate([e.states for e in eps]))
    action = np.array(rrd.column("/action", "Scalars:scalars"))
    assert np.array_equal(action[:, 0], np.concatenate([e.actions for e in eps]))
    assert np.array_equal(action[:, 1], np.concatenate([e.modes for e in eps]))
    cam = np.vstack([e.camera for e in eps])
    assert np.array_equal(np.array(rrd.column("/camera", "Scalars:scalars")), cam[:, [1, 2, 0]])
    reward = np.array(rrd.column("/reward", "Scalars:scalars"))
    assert np.array_equal(reward[:, 0], np.concatenate([e.rewards for e in eps]))
    assert np.array_equal(reward[:, 1], np.concatenate([e.learned for e in eps]))
    # the episode timeline: one outcome per episode, the running success rate
    assert rrd.rows("/episodes/outcome") == len(eps)
    codes = np.array(rrd.column("/episodes/outcome", "Scalars:scalars"))[:, 0]
    assert list(codes) == [scene.OUTCOME_CODES[e.outcome] for e in eps]
    assert sorted(set(rrd.times("/episodes/outcome", "episode"))) == [e.index for e in eps]
    rate = np.array(rrd.column("/episodes/success_rate", "Scalars:scalars"))
    assert rate[-1, 0] == pytest.approx(np.mean([e.reached for e in eps]))
    assert rrd.rows("/episodes/log") == rrd.rows("/world/trajectory") == len(eps)
    assert rrd.rows("/world/collisions") == sum(e.outcome == "COLLIDED" for e in eps)
    # the learning curve of the training run
    curve = open_recording(runs["train"]).result["curve"]
    assert rrd.rows("/episodes/greedy_success") == len(curve)


def test_world_and_pictures_are_static(runs: dict[str, Path], tmp_path: Path) -> None:
    _, rrd = _view([runs["train"]], tmp_path / "w.rrd")
    for e in ("/world", "/world/field", "/world/target", "/world/obstacles", "/world/start_region"):
        assert rrd.static[e] and e not in rrd.temporal, e
    for e in ("/q/max_q", "/q/greedy_action", "/info"):
        assert rrd.static[e] and e not in rrd.temporal, e
    target = rrd.static["/world/target"][0].column("Points2D:positions").to_pylist()[0]
    assert target == [[3.0, 5.300000190734863]]  # E1's target, float32
    img = rrd.static["/q/greedy_action"]
    assert any("SegmentationImage:buffer" in b.schema.names for b in img)


def _points(batch: pa.RecordBatch) -> list[int]:
    """The points of each row of a LineStrips2D chunk (a row: a list of strips of points)."""
    return [sum(len(s) for s in row) for row in batch.column("LineStrips2D:strips").to_pylist()]


def test_line_strips_are_sent_in_chunks_of_bounded_points(
    runs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """rerun's verifier decodes a line-strip chunk's every point for each of its rows, so
    the sonar rays and trajectories go out in chunks of about CHUNK_POINTS points (a row
    longer than that alone); every other entity in chunks of at most CHUNK_ROWS rows. The
    rows read back are the same, whatever the cuts."""
    from navlearn.view import rerun_log

    monkeypatch.setattr(rerun_log, "CHUNK_POINTS", 100)
    monkeypatch.setattr(rerun_log, "CHUNK_ROWS", 50)
    _, small = _view([runs["train"]], tmp_path / "small.rrd")
    monkeypatch.setattr(rerun_log, "CHUNK_POINTS", 10**9)
    monkeypatch.setattr(rerun_log, "CHUNK_ROWS", 10**9)
    _, whole = _view([runs["train"]], tmp_path / "whole.rrd")
    for e in ("/world/sonar", "/world/sonar_true", "/world/trajectory"):
        assert len(small.temporal[e]) > len(whole.temporal[e]) == 1, e
        for b in small.temporal[e]:  # the chunk's last row starts before its 100th point
            assert sum(_points(b)[:-1]) < 100, e
        assert small.column(e, "LineStrips2D:strips") == whole.column(e, "LineStrips2D:strips")
        assert np.array_equal(small.times(e, "sim_time"), whole.times(e, "sim_time"))
    for e in ("/world/robot", "/state", "/reward"):
        assert all(b.num_rows <= 50 for b in small.temporal[e]), e
        assert small.column(e, "step") == whole.column(e, "step")
    assert rerun_log.chunk_cuts(0).tolist() == [0]
    monkeypatch.setattr(rerun_log, "CHUNK_POINTS", 10)
    cuts = rerun_log.chunk_cuts(6, np.array([4, 4, 4, 30, 1, 1]))
    assert cuts.tolist() == [0, 3, 4, 6]


def rerun_cli() -> str | None:
    """The rerun CLI that rerun-sdk installs (on PATH or beside this Python)."""
    return shutil.which("rerun") or shutil.which("rerun", path=str(Path(sys.executable).parent))


@pytest.mark.skipif(rerun_cli() is None, reason="no rerun CLI installed beside rerun-sdk")
def test_reruns_own_verify_accepts_a_view(runs: dict[str, Path], tmp_path: Path) -> None:
    """`rerun rrd verify` (rerun's own loader and type checks) accepts the .rrd of two
    recordings side by side, and quickly: it took time in the square of each chunk's rows
    when a batch of 20,000 decisions was one chunk (docs/viewer.md)."""
    out = tmp_path / "two.rrd"
    viewer.view([runs["train"], runs["relearn"]], save=out, spawn=False)
    res = subprocess.run(
        [str(rerun_cli()), "rrd", "verify", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "RERUN_ANALYTICS": "0"},
    )
    assert res.returncode == 0, res.stderr
    assert "verified without error" in res.stderr


def test_view_with_episodes_and_stride(runs: dict[str, Path], tmp_path: Path) -> None:
    s, rrd = _view([runs["train"]], tmp_path / "s.rrd", episodes=slice(3, 9), stride=3)
    all_eps = list(open_recording(runs["train"]).episodes())
    first = sum(e.steps for e in all_eps[:3])
    steps = np.arange(first, first + sum(e.steps for e in all_eps[3:9]))
    kept = steps[steps % 3 == 0]
    assert s["episodes"] == 6 and s["rows"] == len(kept)
    assert np.array_equal(rrd.times("/world/robot", "step"), kept)
    assert np.array_equal(rrd.times("/state", "step"), kept)
    assert rrd.rows("/episodes/outcome") == 6
    assert sorted(rrd.times("/episodes/outcome", "episode")) == [e.index for e in all_eps[3:9]]


def test_two_recordings_side_by_side(runs: dict[str, Path], tmp_path: Path) -> None:
    s, rrd = _view([runs["train"], runs["app"]], tmp_path / "two.rrd")
    assert s["prefixes"] == ["train_e1", "p1_e2"]
    for prefix, name in (("train_e1", "train"), ("p1_e2", "app")):
        eps = list(open_recording(runs[name]).episodes())
        assert rrd.rows(f"/{prefix}/world/robot") == sum(e.steps for e in eps)
        assert rrd.rows(f"/{prefix}/episodes/outcome") == len(eps)
        assert rrd.static[f"/{prefix}/world/field"]
    assert not rrd.rows("/world/robot")
    world = {e for e in rrd.static if e.endswith("/world/obstacles")}
    assert world == {"/train_e1/world/obstacles", "/p1_e2/world/obstacles"}


def test_relearning_run_shows_s_r(runs: dict[str, Path], tmp_path: Path) -> None:
    _, rrd = _view([runs["relearn"]], tmp_path / "r.rrd")
    rec = open_recording(runs["relearn"])
    s_r = rec.attachment("relearn_states.npy")
    assert s_r is not None and len(s_r)
    eps = list(rec.episodes())
    states = np.concatenate([e.states for e in eps])
    in_sr = np.array(rrd.column("/relearn/in_s_r", "Scalars:scalars"))[:, 0]
    assert np.array_equal(in_sr, np.isin(states, s_r).astype(float))
    modes = np.array(rrd.column("/action", "Scalars:scalars"))[:, 1]
    assert set(modes) <= {Mode.POLICY, Mode.GREEDY, Mode.EXPLORE}
    assert rrd.static["/q/relearn_states"]
    info = rrd.static["/info"][0].column("TextDocument:text").to_pylist()[0][0]
    assert f"S_r: {len(s_r)} states" in info and f"- {int(s_r[0])}: " in info


def test_view_refuses_bad_input(runs: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="no such file"):
        viewer.view([tmp_path / "missing.mcap"], save=tmp_path / "x.rrd")
    foreign = tmp_path / "foreign.mcap"
    _write_foreign_mcap(foreign)
    with pytest.raises(RecordingError, match="not a navlearn recording"):
        viewer.view([foreign], save=tmp_path / "x.rrd")
    with pytest.raises(ValueError, match="nothing to show"):
        viewer.view([runs["app"]], spawn=False)
    with pytest.raises(ValueError, match="stride"):
        viewer.view([runs["app"]], save=tmp_path / "x.rrd", stride=0)
    assert not (tmp_path / "x.rrd").exists()


def _write_foreign_mcap(path: Path) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        w.finish()


# -- the command line -------------------------------------------------------------------------


def test_cli_view_save(runs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "cli.rrd"
    res = CliRunner().invoke(
        main,
        ["view", str(runs["train"]), str(runs["app"]), "--episodes", "0:5", "--save", str(out)],
    )
    assert res.exit_code == 0, res.output
    assert "train_e1" in res.output and out.exists()
    rrd = Rrd(out)
    assert rrd.rows("/train_e1/episodes/outcome") == 5 and rrd.rows("/p1_e2/episodes/outcome") == 5
    again = CliRunner().invoke(main, ["view", str(runs["train"]), "--save", str(out)])
    assert again.exit_code == 1 and "exists" in again.output


def test_a_long_run_is_bounded_and_says_what_it_left_out(
    runs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Past ``detail`` decisions, the last episodes that fit are shown in full and the
    earlier ones as trajectories and outcomes only, which the result, the info page and
    the command's output say; --all (detail=None) and a selection show every decision."""
    eps = list(open_recording(runs["train"]).episodes())
    steps = [e.steps for e in eps]
    budget = sum(steps[-4:])  # exactly the last four episodes fit
    s, rrd = _view([runs["train"]], tmp_path / "bounded.rrd", detail=budget)
    (r,) = s["recordings"]
    assert r["summarised"] == len(eps) - 4
    assert r["summarised_decisions"] == sum(steps[:-4])
    assert r["rows"] == rrd.rows("/world/robot") == rrd.rows("/state") == budget
    assert rrd.times("/world/robot", "episode").min() == eps[-4].index
    first = sum(steps[:-4])  # the global index of the first decision shown in full
    assert np.array_equal(rrd.times("/world/robot", "step"), first + np.arange(budget))
    # every episode's trajectory, outcome and log line are there all the same
    assert rrd.rows("/world/trajectory") == rrd.rows("/episodes/outcome") == len(eps)
    assert f"episodes 0-{len(eps) - 5}" in r["left_out"] and "--all" in r["left_out"]
    (info,) = rrd.static["/info"][0].column("TextDocument:text").to_pylist()[0]
    assert "left out: episodes 0-" in info
    s, rrd = _view([runs["train"]], tmp_path / "all.rrd", detail=None)
    assert s["recordings"][0]["left_out"] is None
    assert rrd.rows("/world/robot") == sum(steps)
    s, _ = _view([runs["train"]], tmp_path / "sel.rrd", episodes=slice(0, 6), detail=1)
    assert s["recordings"][0]["summarised"] == 0 and s["rows"] == sum(steps[:6])
    assert detail_start_cases()
    # the command: bounded by default (a tiny bound here), --all for everything
    monkeypatch.setattr(viewer, "DETAIL_DECISIONS", budget)
    from navlearn.cli import view as cli_view

    monkeypatch.setattr(cli_view, "DETAIL_DECISIONS", budget)
    out = tmp_path / "cli.rrd"
    res = CliRunner().invoke(main, ["view", str(runs["train"]), "--save", str(out)])
    assert res.exit_code == 0, res.output
    assert "left out: episodes 0-" in res.output
    assert Rrd(out).rows("/world/robot") == budget
    res = CliRunner().invoke(
        main, ["view", str(runs["train"]), "--save", str(out), "--all", "--force"]
    )
    assert res.exit_code == 0 and "left out" not in res.output
    assert Rrd(out).rows("/world/robot") == sum(steps)


def detail_start_cases() -> bool:
    from navlearn.view.rerun_log import detail_start

    assert detail_start([5, 5, 5], 1, 100) == 0  # all fit
    assert detail_start([5, 5, 5], 1, 10) == 1  # the last two
    assert detail_start([5, 5, 5], 1, 9) == 2
    assert detail_start([5, 5, 5], 1, 4) == 3  # none
    assert detail_start([10, 10, 10], 5, 4) == 1  # two rows an episode at stride 5
    return True


@pytest.mark.parametrize(
    "args, message",
    [
        (["view", "/nonexistent/missing.mcap", "--save", "{out}"], "no such file"),
        (["view", "{app}", "--episodes", "9:3", "--save", "{out}"], "--episodes"),
        (["view", "{app}", "--episodes", "x", "--save", "{out}"], "--episodes"),
        (["view", "{app}", "--save", "{out}", "--web"], "exclude"),
        (["view", "{notmcap}", "--save", "{out}"], "not an MCAP file"),
    ],
)
def test_cli_view_errors_are_one_line(
    runs: dict[str, Path], tmp_path: Path, args: list[str], message: str
) -> None:
    notmcap = tmp_path / "notes.txt"
    notmcap.write_text("hello")
    out = tmp_path / "o.rrd"
    args = [a.format(app=runs["app"], notmcap=notmcap, out=out) for a in args]
    res = CliRunner().invoke(main, args)
    assert res.exit_code != 0
    assert message in res.output
    assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1


def test_field_numbers_match_the_schemas() -> None:
    def number(cls, name: str) -> int:
        return cls.DESCRIPTOR.fields_by_name[name].number

    assert replay_columns.LASERSCAN_RANGES == number(LaserScan, "ranges")
    assert replay_columns.FRAME_TRANSLATION == number(FrameTransform, "translation")
    assert replay_columns.FRAME_ROTATION == number(FrameTransform, "rotation")
    assert (replay_columns.VECTOR_X, replay_columns.VECTOR_Y) == (
        number(Vector3, "x"),
        number(Vector3, "y"),
    )
    assert replay_columns.QUATERNION_Z == number(Quaternion, "z")
    assert replay_columns.QUATERNION_W == number(Quaternion, "w")
    for name in ("visible", "g_x", "g_h", "side"):
        assert getattr(replay_columns, f"CAMERA_{name.upper()}") == number(m.Camera, name)


def test_the_readers_record_layout_is_the_mcap_librarys() -> None:
    """The hand-written readers' layout (replay, which replay_columns takes it from)
    against the mcap library: its opcodes, the magic its writer opens and closes a file
    with, and a message record it writes, unchunked, parsed with replay's layout."""
    for name in ("HEADER", "FOOTER", "SCHEMA", "CHANNEL", "MESSAGE", "CHUNK", "MESSAGE_INDEX",
                 "ATTACHMENT", "METADATA", "DATA_END", "ATTACHMENT_INDEX", "METADATA_INDEX"):  # fmt: skip
        assert getattr(replay, f"OP_{name}") == Opcode[name].value, name
    buf = io.BytesIO()
    w = Writer(buf, use_chunking=False, compression=CompressionType.NONE)
    w.start()
    ch = w.register_channel("/t", "raw", w.register_schema("s", "raw", b""))
    w.add_message(ch, log_time=123456789, data=b"xyz", publish_time=987654321, sequence=7)
    w.finish()
    data = buf.getvalue()
    assert data[:8] == data[-8:] == replay.MAGIC == replay_columns._MAGIC
    # the message record: opcode u8, length u64, then channel id, sequence, log and
    # publish time, then the data
    at = 8
    while data[at] != replay.OP_MESSAGE:
        at += 9 + struct.unpack_from("<Q", data, at + 1)[0]
    length = struct.unpack_from("<Q", data, at + 1)[0]
    assert replay.MSG.unpack_from(data, at + 9) == (ch, 7, 123456789, 987654321)
    assert data[at + 9 + replay.MSG.size : at + 9 + length] == b"xyz"


def test_reruns_own_mcap_importer_decodes_a_recording(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    """`rerun mcap convert` (rerun's importer, not navlearn's viewer) reads a recording
    through its embedded schemas: every topic, every decision, the same states, actions
    and outcomes as navlearn's reader (SPEC 5: rerun can decode them)."""
    out = tmp_path / "converted.rrd"
    p = subprocess.run(
        [sys.executable, "-m", "rerun", "mcap", "convert", str(runs["relearn"]), "-o", str(out)],
        capture_output=True,
        text=True,
        env={**os.environ, "RERUN_ANALYTICS": "0"},
        timeout=120,
    )
    assert p.returncode == 0, p.stderr
    rows: dict[str, list] = collections.defaultdict(list)
    for chunk in RrdReader(out).stream():
        if chunk.is_empty or chunk.is_static:
            continue
        b = chunk.to_record_batch()
        col = next((n for n in b.schema.names if n.endswith(":message")), None)
        if col is not None:
            times = b.column("message_log_time").cast("int64").to_pylist()
            rows[chunk.entity_path] += zip(times, b.column(col).to_pylist(), strict=True)
    msgs = {topic: [m[0] for _t, m in sorted(r, key=lambda x: x[0])] for topic, r in rows.items()}
    eps = list(open_recording(runs["relearn"]).episodes())
    n = sum(e.steps for e in eps)
    assert {t: len(v) for t, v in msgs.items() if t != "/world"} == {
        "/sensor/sonar": n, "/sensor/camera": n, "/state": n, "/action": n, "/reward": n,
        "/episode": len(eps),
    }  # fmt: skip
    assert [s["index"] for s in msgs["/state"]] == [int(s) for e in eps for s in e.states]
    assert [a["index"] for a in msgs["/action"]] == [int(a) for e in eps for a in e.actions]
    modes = [a["mode"]["name"] for a in msgs["/action"]]
    assert modes == [m.MODES[k] for e in eps for k in e.modes]
    assert {"POLICY", "EXPLORE"} <= set(modes)  # a relearning run has both
    assert [x["outcome"]["name"] for x in msgs["/episode"]] == [e.outcome for e in eps]


# -- spawning a viewer: every path checked without starting one ------------------------------


@pytest.fixture
def no_viewer_started(monkeypatch: pytest.MonkeyPatch) -> list[dict]:
    """rerun.spawn replaced by a recorder of its arguments: nothing is started."""
    calls: list[dict] = []
    monkeypatch.setattr(rr, "spawn", lambda **kw: calls.append(kw))
    return calls


def test_no_display_is_one_line_and_starts_nothing(
    runs: dict[str, Path], monkeypatch: pytest.MonkeyPatch, no_viewer_started: list[dict]
) -> None:
    monkeypatch.setattr("sys.platform", "linux")
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)
    r = CliRunner().invoke(main, ["view", str(runs["train"])])
    assert r.exit_code == 1 and isinstance(r.exception, SystemExit)
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("navlearn: error: no display") and "--save" in line
    assert no_viewer_started == []


def test_the_viewer_is_found_beside_python_when_not_on_path(
    runs: dict[str, Path], monkeypatch: pytest.MonkeyPatch, no_viewer_started: list[dict]
) -> None:
    """A venv used without activating it: rerun's own lookup (PATH only) fails there."""
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setenv("PATH", "/nonexistent")
    beside = Path(sys.executable).parent
    assert shutil.which("rerun", path=str(beside)), "rerun-sdk installs `rerun` beside python"
    s = viewer.view([runs["train"]], spawn=True)
    assert s["decisions"] > 0
    (call,) = no_viewer_started
    assert Path(call["executable_path"]).parent == beside
    monkeypatch.setattr(shutil, "which", lambda *a, **k: None)
    with pytest.raises(ViewerError, match="no rerun viewer on PATH"):
        viewer.view([runs["train"]], spawn=True)


def test_a_viewer_that_dies_is_one_line(
    runs: dict[str, Path], monkeypatch: pytest.MonkeyPatch, no_viewer_started: list[dict]
) -> None:
    def lost(self, *a, **k):
        raise RuntimeError("gRPC has been unable to connect for 6s\nmore detail")

    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(rr.RecordingStream, "flush", lost)
    r = CliRunner().invoke(main, ["view", str(runs["train"])])
    (line,) = r.stderr.strip().splitlines()
    assert line == (
        "navlearn: error: the rerun viewer stopped answering (gRPC has been unable to connect "
        "for 6s); save the run with --save FILE.rrd, or serve it with --web"
    )
    assert r.exit_code == 1 and len(no_viewer_started) == 1


def test_the_web_viewer_page_is_told_where_the_stream_is() -> None:
    """The page `view --web` prints: rerun's web viewer with the gRPC address as ?url=,
    its '+' escaped (a bare '+' in a query string reads as a space)."""
    grpc = "rerun+http://127.0.0.1:9876/proxy"
    page = urlsplit(viewer.web_viewer_url(grpc))
    assert (page.scheme, page.port) == ("http", viewer.WEB_PORT)
    assert parse_qs(page.query) == {"url": [grpc]}


def test_a_save_that_fails_names_the_file(
    runs: dict[str, Path], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    def full(self, *a, **k):
        raise RuntimeError("No space left on device (os error 28)")

    monkeypatch.setattr(rr.RecordingStream, "flush", full)
    out = tmp_path / "x.rrd"
    r = CliRunner().invoke(main, ["view", str(runs["train"]), "--save", str(out)])
    (line,) = r.stderr.strip().splitlines()
    assert (
        line
        == f"navlearn: error: {out}: writing the .rrd failed (No space left on device (os error 28))"
    )
