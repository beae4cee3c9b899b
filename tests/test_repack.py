"""Message indexes (written by default) and ``navlearn repack``, checked with the ``mcap``
library: every index entry points at a message of its channel and log time, the compact
layout has none, repack converts both ways and salvages a cut-off file."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest
import zstandard
from click.testing import CliRunner
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message, MessageIndex
from mcap.stream_reader import StreamReader, breakup_chunk

from navlearn.cli.app import main
from navlearn.replay.reader import open_recording

pytestmark = pytest.mark.slow  # an integration module: the fast subset leaves it out


def messages(path: Path) -> list[tuple[int, int, bytes]]:
    """(channel, log time, data) of every message, read with the seeking reader."""
    with open(path, "rb") as f:
        return [(c.id, m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages()]


def check_indexes(path: Path) -> int:
    """Every chunk's message indexes hold each of its messages once, at its offset; the
    number of messages indexed."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        data = path.read_bytes()
    n = 0
    for ci in summary.chunk_indexes:
        assert ci.message_index_length > 0, "a chunk without message indexes"
        stream = ReadDataStream(io.BytesIO(data[ci.chunk_start_offset + 9 :]))
        chunk = Chunk.read(stream)
        found = {}
        for cid, offset in ci.message_index_offsets.items():
            rec = StreamReader(io.BytesIO(data[offset:]), skip_magic=True).records
            idx = next(iter(rec))
            assert isinstance(idx, MessageIndex) and idx.channel_id == cid
            found[cid] = idx.records
        msgs = [r for r in breakup_chunk(chunk) if isinstance(r, Message)]
        assert sum(len(v) for v in found.values()) == len(msgs)
        raw = zstandard.ZstdDecompressor().decompress(
            chunk.data, max_output_size=chunk.uncompressed_size
        )
        for cid, entries in found.items():
            for t, off in entries:
                rec = next(iter(StreamReader(io.BytesIO(raw[off:]), skip_magic=True).records))
                assert isinstance(rec, Message)
                assert (rec.channel_id, rec.log_time) == (cid, t)
                n += 1
    return n


def test_a_recording_has_message_indexes_that_point_at_its_messages(small_runs):
    for name in ("train", "app", "relearn"):
        n = check_indexes(small_runs[name])
        assert (
            n
            == len(messages(small_runs[name]))
            == sum(open_recording(small_runs[name]).scan()["channels"].values())
        )


def test_repack_compact_and_back(small_runs, tmp_path):
    src = small_runs["train"]
    compact, back = tmp_path / "compact.mcap", tmp_path / "back.mcap"
    r = CliRunner().invoke(main, ["repack", str(src), "-o", str(compact), "--compact", "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    assert not s["truncated"] and not s["message_indexes"]
    with open(compact, "rb") as f:
        assert all(c.message_index_length == 0 for c in make_reader(f).get_summary().chunk_indexes)
    assert CliRunner().invoke(main, ["repack", str(compact), "-o", str(back)]).exit_code == 0
    assert check_indexes(back) > 0
    # the same messages in all three, and the same episodes for navlearn
    assert messages(src) == messages(compact) == messages(back)
    eps = [(e.index, e.outcome, e.states.tolist()) for e in open_recording(src).episodes()]
    for p in (compact, back):
        assert [
            (e.index, e.outcome, e.states.tolist()) for e in open_recording(p).episodes()
        ] == eps
        assert open_recording(p).attachment_names == open_recording(src).attachment_names


@pytest.mark.parametrize("cut", [0.3, 0.6, 0.95])
def test_repack_salvages_a_cut_off_file(small_runs, tmp_path, cut):
    src = small_runs["app"]
    data = src.read_bytes()
    cut_file, out = tmp_path / "cut.mcap", tmp_path / "salvaged.mcap"
    with open(src, "rb") as f:  # cut that far into the chunks (the episodes)
        chunks = make_reader(f).get_summary().chunk_indexes
    a, b = chunks[0].chunk_start_offset, chunks[-1].chunk_start_offset + chunks[-1].chunk_length
    cut_file.write_bytes(data[: a + int((b - a) * cut)])
    want = list(open_recording(cut_file).episodes(sensors=True))
    assert open_recording(cut_file).truncated and 0 < len(want) < 12
    r = CliRunner().invoke(main, ["repack", str(cut_file), "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "salvaged" in r.output and "cut off at byte" in r.output
    rec = open_recording(out)
    got = list(rec.episodes(sensors=True))
    assert not rec.truncated
    assert [(e.index, e.outcome, e.steps) for e in got] == [
        (e.index, e.outcome, e.steps) for e in want
    ]
    assert check_indexes(out) == sum(rec.scan()["channels"].values())
    # every decision message belongs to a whole episode
    assert rec.scan()["channels"].get("/state", 0) == sum(e.steps for e in want)
    meta = {m.name: m.metadata for m in make_reader(open(out, "rb")).iter_metadata()}
    assert meta["navlearn.repack"]["source_truncated"] == "true"
    assert meta["navlearn.repack"]["source"] == "cut.mcap"
    r = CliRunner().invoke(main, ["inspect", str(out)])
    assert "repacked     from cut.mcap (cut off: its complete episodes, salvaged)" in r.output
    assert "CUT OFF" not in r.output


def test_repack_refuses_its_input_an_existing_output_and_a_non_recording(small_runs, tmp_path):
    src = tmp_path / "a.mcap"
    src.write_bytes(small_runs["train"].read_bytes())
    r = CliRunner().invoke(main, ["repack", str(src), "-o", str(src)])
    assert r.exit_code == 1 and "is the input" in r.output
    assert src.read_bytes() == small_runs["train"].read_bytes()
    other = tmp_path / "b.mcap"
    other.write_bytes(b"x")
    r = CliRunner().invoke(main, ["repack", str(src), "-o", str(other)])
    assert r.exit_code == 1 and "exists (use --force" in r.output
    r = CliRunner().invoke(main, ["repack", str(other), "-o", str(tmp_path / "c.mcap")])
    assert r.exit_code == 1 and r.output.startswith("navlearn: error: ")
    assert "Traceback" not in r.output and not (tmp_path / "c.mcap").exists()


def test_the_seeking_reader_gives_navlearns_decisions(small_runs):
    """mcap's make_reader(f).iter_messages() (log-time order), decoded with the schemas in
    the file: the same states, actions, modes and outcomes as navlearn's reader."""
    from mcap_protobuf.decoder import DecoderFactory

    from navlearn.record import messages as m

    for name in ("train", "app", "relearn"):
        got: dict[str, list] = {"/state": [], "/action": [], "/episode": []}
        with open(small_runs[name], "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _s, ch, _m, msg in reader.iter_decoded_messages(topics=list(got)):
                if ch.topic == "/state":
                    got["/state"].append((msg.episode, msg.step, msg.index))
                elif ch.topic == "/action":
                    got["/action"].append((msg.episode, msg.step, msg.index, msg.mode))
                else:
                    got["/episode"].append((msg.index, m.OUTCOMES[msg.outcome], msg.steps))
        eps = list(open_recording(small_runs[name]).episodes())
        assert got["/episode"] == [(e.index, e.outcome, e.steps) for e in eps]
        assert got["/state"] == [(e.index, i, int(s)) for e in eps for i, s in enumerate(e.states)]
        assert got["/action"] == [
            (e.index, i, int(a), int(md))
            for e in eps
            for i, (a, md) in enumerate(zip(e.actions, e.modes, strict=True))
        ]
