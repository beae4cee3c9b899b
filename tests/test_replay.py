"""navlearn's reader (``navlearn.replay.reader``) against the plain ``mcap`` reader, on whole files
and on files cut off at hundreds of bytes (SPEC 5: a cut file yields every episode that
ended before its last complete chunk, and the tools say it was cut off), plus files that
are not recordings at all, and the faithful rebuild.
"""

from __future__ import annotations

import io
import json
import math
import struct
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from conftest import cli_process, one_line_error
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from navlearn.errors import RecordingError
from navlearn.replay.reader import open_recording
from navlearn.replay.rebuild import rebuild_faithful

MAGIC = b"\x89MCAP0\r\n"
MODE_NUMBER = {"POLICY": 1, "GREEDY": 2, "EXPLORE": 3}


def enum_name(msg, field: str) -> str:
    name = msg.DESCRIPTOR.fields_by_name[field].enum_type.values_by_number[getattr(msg, field)].name
    for s in ("POLICY", "GREEDY", "EXPLORE", "REACHED", "COLLIDED", "TIMEOUT", "OUT_OF_FIELD"):
        if name == s or name.endswith("_" + s):
            return s
    raise AssertionError(name)


def plain_episodes(path: Path) -> list[dict]:
    """Each episode's columns, built from the per-decision topics with the plain reader."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        msgs = [
            (ch.topic, m.log_time, d)
            for _s, ch, m, d in reader.iter_decoded_messages(log_time_order=False)
        ]
    dec: dict[tuple[int, int], dict] = defaultdict(dict)
    at: dict[int, tuple[int, int]] = {}
    for topic, t, d in msgs:
        if topic == "/state":
            dec[(d.episode, d.step)].update(state=d.index, t=t)
            at[t] = (d.episode, d.step)
    for topic, t, d in msgs:
        if topic == "/action":
            dec[(d.episode, d.step)].update(action=d.index, mode=MODE_NUMBER[enum_name(d, "mode")])
        elif topic == "/reward":
            dec[(d.episode, d.step)].update(
                reward=d.reward, next_state=d.next_state, learned=d.learned
            )
        elif topic == "/sensor/camera":
            dec[(d.episode, d.step)]["camera"] = (float(d.visible), d.g_x, d.g_h, float(d.side))
        elif topic == "/sensor/sonar":
            dec[at[t]]["sonar"] = list(d.ranges)
        elif topic == "/robot/pose":
            heading = 2 * math.atan2(d.rotation.z, d.rotation.w)
            dec[at[t]]["pose"] = (d.translation.x, d.translation.y, heading)
    out = []
    for topic, t, e in msgs:
        if topic != "/episode":
            continue
        rows = [dec[(e.index, i)] for i in range(e.steps)]
        cols = {
            k: [r[k] for r in rows]
            for k in (
                "state",
                "action",
                "mode",
                "learned",
                "reward",
                "next_state",
                "pose",
                "sonar",
                "camera",
                "t",
            )
        }
        out.append(dict(episode=e, end_time=t, outcome=enum_name(e, "outcome"), **cols))
    return out


def same_episode(a, b) -> None:
    """Two navlearn Episodes are the same episode, column for column."""
    for k in ("index", "world", "seed", "outcome", "steps", "ticks", "terminated", "truncated"):
        assert getattr(a, k) == getattr(b, k), k
    for k in ("states", "actions", "modes", "learned", "rewards", "next_states"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    for k in ("pose", "sonar", "camera", "t"):
        x, y = getattr(a, k), getattr(b, k)
        assert (x is None) == (y is None), k
        if x is not None:
            assert np.array_equal(x, y), k


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("replay") / "train.mcap"
    p = cli_process(
        "train",
        "--trials",
        40,
        "--eval-every",
        20,
        "--eval-trials",
        20,
        "--seed",
        1,
        "-o",
        out,
        "--json",
    )
    assert p.returncode == 0, p.stderr
    return out, json.loads(p.stdout)


@pytest.fixture(scope="module")
def full(recording):
    path, _ = recording
    rec = open_recording(path)
    return list(rec.episodes()), list(rec.episodes(sensors=True))


# -- 3. navlearn's reader agrees with the plain reader ------------------------------------------


@pytest.mark.slow
def test_reader_agrees_with_plain_mcap(recording, full):
    path, summary = recording
    rec = open_recording(path)
    assert not rec.truncated
    assert rec.phase == "learning" and rec.world == "E1"
    assert rec.metadata["seed"] == 1 and rec.metadata["alpha"] == 0.25
    plain = plain_episodes(path)
    fast, with_sensors = full
    assert len(plain) == len(fast) == len(with_sensors) == summary["episodes"] == 40
    for p, e, s in zip(plain, fast, with_sensors, strict=True):
        pe = p["episode"]
        assert (e.index, e.seed, e.steps, e.outcome) == (pe.index, pe.seed, pe.steps, p["outcome"])
        assert e.end_time_ns == p["end_time"]
        assert e.start_pose == (pe.start_x, pe.start_y, pe.start_heading)
        assert e.end_pose == (pe.end_x, pe.end_y, pe.end_heading)
        assert e.states.tolist() == p["state"]
        assert e.actions.tolist() == p["action"]
        assert e.modes.tolist() == p["mode"]
        assert e.learned.tolist() == p["learned"]
        assert e.rewards.tolist() == p["reward"]
        assert e.next_states.tolist() == p["next_state"]
        assert e.terminals.tolist() == [False] * (e.steps - 1) + [e.terminated]
        assert e.reached == (p["outcome"] == "REACHED")
        assert e.pose is None and e.sonar is None  # sensors=False reads no sensor chunk
        same_episode_columns = ("states", "actions", "modes", "learned", "rewards", "next_states")
        for k in same_episode_columns:
            assert np.array_equal(getattr(s, k), getattr(e, k)), k
        assert s.pose.shape == (e.steps, 3) and s.sonar.shape == (e.steps, 12)
        assert np.array_equal(s.pose[:, :2], np.array(p["pose"])[:, :2])
        assert np.allclose(s.pose[:, 2], np.array(p["pose"])[:, 2], atol=1e-12)
        assert np.array_equal(s.sonar, np.array(p["sonar"]))
        assert np.array_equal(s.camera, np.array(p["camera"]))
        assert np.array_equal(s.t, np.array(p["t"]) / 1e9)


def test_reader_slices_episodes(recording, full):
    path, _ = recording
    fast, with_sensors = full
    rec = open_recording(path)
    for start, stop in ((0, 1), (3, 7), (38, None), (39, 40), (10, 10)):
        got = list(rec.episodes(start=start, stop=stop))
        assert [e.index for e in got] == [e.index for e in fast[start:stop]]
        for a, b in zip(got, fast[start:stop], strict=True):
            same_episode(a, b)
    for a, b in zip(rec.episodes(sensors=True, start=5, stop=8), with_sensors[5:8], strict=True):
        same_episode(a, b)


def test_scan_counts_channels(recording):
    path, summary = recording
    rec = open_recording(path)
    scan = rec.scan()
    n = summary["decisions"]
    assert scan["episodes"] == 40 and scan["decisions"] == n
    assert scan["channels"]["/episode"] == 40
    for topic in ("/sensor/sonar", "/sensor/camera", "/robot/pose", "/state", "/action", "/reward"):
        assert scan["channels"][topic] == n
    assert sum(scan["outcomes"].values()) == 40
    assert scan["outcomes"].get("REACHED", 0) / 40 == pytest.approx(summary["success_rate"])


def test_attachments_by_name(recording):
    path, _ = recording
    rec = open_recording(path)
    assert rec.attachment("no_such.npy") is None
    q1 = rec.attachment("q_final.npy")
    with open(path, "rb") as f:
        plain = {a.name: a.data for a in make_reader(f).iter_attachments()}
    assert np.array_equal(q1, np.load(io.BytesIO(plain["q_final.npy"]), allow_pickle=False))
    assert rec.result["trials"] == 40


def test_faithful_rebuild_matches(recording):
    path, _ = recording
    rb = rebuild_faithful([path])
    assert rb.matches is True
    rec = open_recording(path)
    assert np.array_equal(rb.q, rec.attachment("q_final.npy"))
    assert np.array_equal(rb.visits, rec.attachment("visits_final.npy"))
    assert rb.episodes == 40 and rb.updates == rb.decisions > 0


# -- 5. cut-off files ---------------------------------------------------------------------------


def _layout(path: Path):
    """From mcap's summary: end offsets of each episode's own chunk, the end of the first
    metadata record and the start of the summary section."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        ends = [
            m.log_time for _s, ch, m, _d in reader.iter_decoded_messages() if ch.topic == "/episode"
        ]
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    episode_chunk_end = []
    for t in ends:
        [c] = [c for c in chunks if c.message_start_time == c.message_end_time == t]
        episode_chunk_end.append(c.chunk_start_offset + c.chunk_length)
    meta = [m for m in summary.metadata_indexes if m.name == "navlearn"][0]
    att = {a.name: a.offset + a.length for a in summary.attachment_indexes}
    return chunks, episode_chunk_end, meta.offset + meta.length, att


def _cut_points(path: Path) -> tuple[list[int], int]:
    size = path.stat().st_size
    chunks, ep_end, meta_end, _ = _layout(path)
    points: set[int] = set()
    # every byte near the end of a few chunks: the world chunk, the first decision chunk,
    # the first three episode chunks, one in the middle and the last one
    for c in [chunks[0], chunks[1], chunks[len(chunks) // 2], chunks[-2]]:
        end = c.chunk_start_offset + c.chunk_length
        points.update(range(end - 30, end + 3))
    for end in [*ep_end[:3], ep_end[-1]]:
        points.update(range(end - 30, end + 3))
    # the metadata's end, and the start of the first chunk's header
    points.update(range(meta_end - 2, meta_end + 3))
    points.update(range(chunks[0].chunk_start_offset - 2, chunks[0].chunk_start_offset + 40))
    # the end of the data section and the summary section (but not the closing magic)
    points.update(range(ep_end[-1], size - 8, max(1, (size - 8 - ep_end[-1]) // 60)))
    points.update(range(size - 40, size - 8))
    # and a sample across the whole file
    rng = np.random.default_rng(2024)
    points.update(int(x) for x in rng.integers(meta_end, size - 8, 80))
    return sorted(p for p in points if meta_end <= p < size - 8), size


@pytest.mark.slow
def test_cut_files_yield_the_complete_episodes(recording, full, tmp_path):
    path, _ = recording
    fast, with_sensors = full
    data = path.read_bytes()
    cuts, size = _cut_points(path)
    chunks, ep_end, _, att = _layout(path)
    assert len(cuts) >= 200
    seen_k = set()
    cut_file = tmp_path / "cut.mcap"
    for i, cut in enumerate(cuts):
        cut_file.write_bytes(data[:cut])
        k = sum(end <= cut for end in ep_end)  # episodes whose own chunk is whole
        seen_k.add(k)
        rec = open_recording(cut_file)
        assert rec.truncated, cut
        got = list(rec.episodes())
        assert rec.truncated, cut
        assert len(got) == k, (cut, len(got), k)
        for a, b in zip(got, fast[:k], strict=True):
            same_episode(a, b)
        if i % 4 == 0 or k in (0, 1, 2, 3):
            got = list(rec.episodes(sensors=True))
            assert len(got) == k, (cut, "sensors")
            for a, b in zip(got, with_sensors[:k], strict=True):
                same_episode(a, b)
        # rebuild from what survived: complete episodes, no q_final to check against
        if i % 5 == 0 and cut >= chunks[0].chunk_start_offset:  # q_initial.npy is whole
            rb = rebuild_faithful([cut_file])
            assert rb.truncated and rb.episodes == k
            assert rb.matches is (None if cut < att["q_final.npy"] else True)
    assert {0, 1, 2, 3, 40} <= seen_k


@pytest.mark.slow
def test_inspect_says_a_file_was_cut(recording, tmp_path):
    path, _ = recording
    data = path.read_bytes()
    _, ep_end, _, _ = _layout(path)
    for cut, k in ((ep_end[2], 3), (ep_end[2] - 1, 2), ((ep_end[10] + ep_end[11]) // 2, 11)):
        cut_file = tmp_path / f"cut_{cut}.mcap"
        cut_file.write_bytes(data[:cut])
        p = cli_process("inspect", cut_file, "--json")
        assert p.returncode == 0, p.stderr
        out = json.loads(p.stdout)
        assert out["truncated"] is True
        assert out["episodes"] == k
        p = cli_process("inspect", cut_file)
        assert p.returncode == 0 and "CUT OFF" in p.stdout
    p = cli_process("inspect", path, "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["truncated"] is False


def test_a_file_cut_in_its_closing_magic_is_cut_off(recording, tmp_path):
    path, _ = recording
    data = path.read_bytes()
    cut_file = tmp_path / "cut_magic.mcap"
    cut_file.write_bytes(data[:-1])
    with pytest.raises(Exception):  # noqa: B017 - the plain reader: not a whole MCAP file
        with open(cut_file, "rb") as f:
            make_reader(f).get_summary()
    for cut in range(len(data) - 8, len(data)):
        cut_file.write_bytes(data[:cut])
        rec = open_recording(cut_file)
        list(rec.episodes())
        assert rec.truncated, len(data) - cut


def test_cut_before_the_metadata_is_a_recording_error(recording, tmp_path):
    path, _ = recording
    data = path.read_bytes()
    _, _, meta_end, _ = _layout(path)
    cut_file = tmp_path / "early.mcap"
    for cut in [*range(0, 12), *range(meta_end - 20, meta_end)]:
        cut_file.write_bytes(data[:cut])
        with pytest.raises(RecordingError):
            open_recording(cut_file)


def _foreign_mcap(path: Path) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="someone else")
        sid = w.register_schema(name="chatter", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/chatter", message_encoding="json", schema_id=sid)
        for i in range(5):
            w.add_message(cid, log_time=i, data=json.dumps({"i": i}).encode(), publish_time=i)
        w.add_metadata("other", {"k": "v"})
        w.finish()


@pytest.mark.slow
def test_inspect_rejects_what_is_not_a_recording(recording, tmp_path):
    path, _ = recording
    data = path.read_bytes()
    cases = {
        "magic3.mcap": data[:3],
        "magic7.mcap": data[:7],
        "empty.mcap": b"",
        "random.mcap": np.random.default_rng(3).bytes(4096),
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
    _foreign_mcap(tmp_path / "foreign.mcap")
    with open(tmp_path / "foreign.mcap", "rb") as f:  # a valid MCAP file, to the plain reader
        assert make_reader(f).get_summary().statistics.message_count == 5
    for name in [*cases, "foreign.mcap"]:
        msg = one_line_error(cli_process("inspect", tmp_path / name))
        assert name in msg
        with pytest.raises(RecordingError):
            open_recording(tmp_path / name)
    assert "navlearn" in one_line_error(cli_process("inspect", tmp_path / "foreign.mcap"))
    one_line_error(cli_process("inspect", tmp_path / "missing.mcap"))
    one_line_error(cli_process("inspect", tmp_path))  # a directory


def _garbage_after_magic() -> list[bytes]:
    rng = np.random.default_rng(9)
    out = [MAGIC + rng.bytes(2000)]
    # a record whose length runs far past the end of the file
    out.append(MAGIC + struct.pack("<BQ", 0x0C, 2**63 - 5) + b"x" * 100)
    # a metadata record whose name length points past its body
    body = struct.pack("<I", 1000) + b"nav"
    out.append(MAGIC + struct.pack("<BQ", 0x0C, len(body)) + body)
    return out


@pytest.mark.slow
def test_inspect_rejects_damaged_records_after_the_magic(tmp_path):
    for i, content in enumerate(_garbage_after_magic()):
        f = tmp_path / f"garbage{i}.mcap"
        f.write_bytes(content)
        one_line_error(cli_process("inspect", f))


@pytest.mark.slow
def test_rebuild_follows_one_lineage(recording, tmp_path):
    path, _ = recording
    run = tmp_path / "run.mcap"
    p = cli_process("run", "-w", "E1", "--policy", path, "--trials", 3, "-o", run, "-q")
    assert p.returncode == 0, p.stderr
    rb = rebuild_faithful([path, run])
    assert rb.matches is True and rb.updates == rebuild_faithful([path]).updates
    assert np.array_equal(rb.q, open_recording(run).attachment("q_final.npy"))
    with pytest.raises(RecordingError):
        rebuild_faithful([run, path])  # not in order: the lineage breaks
