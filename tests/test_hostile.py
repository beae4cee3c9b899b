"""Hostile input (issue 16): each case the probe found, as a test of its fixed ending.

Every command ends in success, a one-line ``navlearn: error: ...`` (exit != 0) or a
signal's exit code; inputs are never changed; other MCAP writers' rewrites of a
recording read the same. ``tests/test_fuzz.py`` generates many more such cases.
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import cli, cli_process, one_line_error
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from navlearn.errors import RecordingError
from navlearn.learn.runs import graceful_stop, record_application, record_training
from navlearn.replay.reader import open_recording

ENV = {**os.environ, "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg"}


def usage_error(r) -> str:
    """A usage error (a bad flag or value): exit 2 and exactly one line, ``navlearn: error:
    navlearn COMMAND: WHAT (see navlearn COMMAND --help)``, no usage block, no traceback."""
    assert r.exit_code == 2, r.output
    assert isinstance(r.exception, SystemExit), repr(r.exception)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("navlearn: error: navlearn ") and "--help)" in lines[0], lines
    return lines[0]


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def recs(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("hostile")
    p1 = d / "p1.mcap"
    record_training("E1", p1, seed=0, trials=30)
    app = d / "p1_e2.mcap"
    record_application("E2", p1, app, seed=0, trials=30)
    return {"p1": p1, "app": app, "dir": d}


def copy(src: Path, dst: Path) -> Path:
    dst.write_bytes(src.read_bytes())
    return dst


def rewrite(
    src: Path,
    dst: Path,
    *,
    chunk_size: int = 1 << 20,
    compression: CompressionType = CompressionType.ZSTD,
    topics: set[str] | None = None,
    attachments: dict[str, bytes] | None = None,
    metadata: dict[str, str] | None = None,
    result: dict[str, str] | None = None,
    library: str = "rewriter 1.0",
) -> Path:
    """``src`` rewritten by the mcap library's Writer, as another MCAP tool would: its own
    chunking, compression and Header; optionally topics dropped, attachments or
    ``navlearn`` metadata (or result) values replaced."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        schemas, channels, messages = {}, {}, []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if topics is not None and channel.topic not in topics:
                continue
            schemas[schema.id] = schema
            channels[channel.id] = channel
            messages.append(message)
        atts = list(reader.iter_attachments())
        metas = list(reader.iter_metadata())
    with open(dst, "wb") as out:
        w = Writer(out, chunk_size=chunk_size, compression=compression)
        w.start(profile=header.profile, library=library)
        sid = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in schemas.values()}
        cid = {
            c.id: w.register_channel(c.topic, c.message_encoding, sid[c.schema_id], c.metadata)
            for c in channels.values()
        }
        for msg in messages:
            w.add_message(cid[msg.channel_id], msg.log_time, msg.data, msg.publish_time)
        done = set()
        for a in atts:
            data = (attachments or {}).get(a.name, a.data)
            done.add(a.name)
            w.add_attachment(a.log_time, a.create_time, a.name, a.media_type, data)
        for name, data in (attachments or {}).items():
            if name not in done:
                w.add_attachment(0, 0, name, "application/x-npy", data)
        for md in metas:
            values = dict(md.metadata)
            if md.name == "navlearn" and metadata:
                values.update(metadata)
            if md.name == "navlearn.result" and result:
                values.update(result)
            w.add_metadata(md.name, values)
        w.finish()
    return dst


def npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


# -- the probe's tracebacks ------------------------------------------------------------


def test_a_file_cut_before_its_initial_visits_still_gives_its_states(recs, tmp_path):
    cut = tmp_path / "t.mcap"
    cut.write_bytes(recs["app"].read_bytes()[:5000])
    assert open_recording(cut).attachment("visits_initial.npy") is None
    r = cli("states", cut, "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["n_s_u"] == 3060 and json.loads(r.stdout)["truncated"]


def test_a_world_nested_5000_deep_is_one_line(write_toml):
    path = write_toml("a = " + "[" * 5000 + "]" * 5000 + "\n")
    assert "nested too deeply" in one_line_error(cli("worlds", path))


def test_an_mcap_with_navlearn_metadata_but_foreign_payloads_is_one_line(recs, tmp_path):
    bad = tmp_path / "foreign.mcap"
    with open(bad, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="someone else")
        w.add_metadata("navlearn", {"phase": '"learning"', "world": '"E1"'})
        sid = w.register_schema("x.Y", "protobuf", b"")
        ch = w.register_channel("/episode", "protobuf", sid)
        w.add_message(ch, 1, b"\xff\xff\xff\xff", 1)
        w.finish()
    for cmd in ("inspect", "states"):
        assert "/episode 0: not a navlearn Episode" in one_line_error(cli(cmd, bad))
    one_line_error(cli("rebuild", bad, "-o", tmp_path / "q.npy"))


@pytest.mark.parametrize(
    "table, why",
    [
        (np.zeros((3060, 9), np.int64), "float array"),
        (np.zeros((3060, 8)), "shape (3060, 9)"),
        (np.full((3060, 9), np.nan), "finite"),
        (np.full((3060, 9), np.inf), "finite"),
    ],
)
def test_a_q_table_of_the_wrong_dtype_shape_or_values_is_refused(recs, tmp_path, table, why):
    pol = tmp_path / "q.npy"
    np.save(pol, table)
    out = tmp_path / "o.mcap"
    assert why in one_line_error(cli("run", "-w", "E2", "-p", pol, "-o", out, "--trials", "2"))
    assert why in one_line_error(cli("train", "--init", pol, "-o", out, "--trials", "2"))
    assert not out.exists()
    swapped = rewrite(recs["app"], tmp_path / "s.mcap", attachments={"q_final.npy": npy(table)})
    assert why in one_line_error(
        cli("relearn", swapped, "-o", out, "--preset", "paper-strict", "--relearn-trials", "2")
    )


def test_an_npy_header_claiming_terabytes_is_refused_before_numpy_allocates(recs, tmp_path):
    head = b"{'descr': '<f8', 'fortran_order': False, 'shape': (100000000000, 9), }"
    head += b" " * (117 - len(head)) + b"\n"
    data = b"\x93NUMPY\x01\x00" + len(head).to_bytes(2, "little") + head + b"\0" * 64
    pol = tmp_path / "huge.npy"
    pol.write_bytes(data)
    msg = one_line_error(cli("run", "-w", "E2", "-p", pol, "-o", tmp_path / "o.mcap"))
    assert "claims shape (100000000000, 9)" in msg
    swapped = rewrite(recs["p1"], tmp_path / "s.mcap", attachments={"visits_initial.npy": data})
    assert "claims shape" in one_line_error(cli("rebuild", swapped, "-o", tmp_path / "q.npy"))


@pytest.mark.parametrize(
    "key, value, why",
    [
        ("config", "{not json", "config must be a JSON object"),
        ("lineage", "5", "lineage must be a JSON array"),
        ("lineage", "[1]", "lineage[0] must be a JSON object"),
        ("world_data", '"E1"', "world_data must be a JSON object"),
        ("quantizer", "[]", "quantizer must be a JSON object"),
        ("config", "[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ],
)
def test_metadata_that_is_not_the_json_it_should_be_is_one_line(recs, tmp_path, key, value, why):
    bad = rewrite(recs["app"], tmp_path / "m.mcap", metadata={key: value})
    for args in (("inspect", bad), ("states", bad), ("rebuild", bad, "-o", tmp_path / "q")):
        assert why in one_line_error(cli(*args))


@pytest.mark.parametrize(
    "key, value, why",
    [
        ("reached_rs_d", '"yes"', "reached_rs_d must be true or false"),
        ("policy_trials", "1.5", "policy_trials must be an integer"),
        ("explore_restarts", "7", "explore_restarts must be a JSON array"),
        ("explore_restarts", '[100, "x"]', "explore_restarts[1] must be an integer"),
    ],
)
def test_a_forged_relearning_result_is_one_line(recs, tmp_path, key, value, why):
    """The result values ``inspect`` prints of a relearning are checked where read."""
    bad = rewrite(recs["app"], tmp_path / "r.mcap", result={key: value})
    assert why in one_line_error(cli("inspect", bad))


def test_world_data_in_a_recording_is_held_to_the_world_caps(recs, tmp_path):
    meta = open_recording(recs["app"]).metadata["world_data"]
    meta["time_limit"] = 1e9
    bad = rewrite(recs["app"], tmp_path / "w.mcap", metadata={"world_data": json.dumps(meta)})
    msg = one_line_error(
        cli(
            "relearn",
            bad,
            "-o",
            tmp_path / "o.mcap",
            "--preset",
            "paper-strict",
            "--relearn-trials",
            "2",
        )
    )
    assert "time_limit: at most 3600 s" in msg


@pytest.mark.parametrize(
    "args",
    [
        ["train", "--seed", "-1"],
        ["train", "--until", "nan"],
        ["train", "--until", "inf"],
        ["relearn", "x.mcap", "--beta", "nan"],
        ["rebuild", "x.mcap", "-o", "q.npy", "--offline", "--tol", "inf"],
    ],
)
def test_out_of_range_option_values_are_usage_errors(args, tmp_path):
    usage_error(cli(*args, *(["-o", tmp_path / "o.mcap"] if args[0] == "train" else [])))


def test_empty_lists_are_refused(recs, tmp_path):
    assert "--worlds" in one_line_error(cli("adapt", "--worlds", "", "-o", tmp_path / "r"))
    assert "--worlds" in one_line_error(cli("adapt", "--worlds", " , ", "-o", tmp_path / "r"))
    r = cli("view", recs["p1"], "--episodes", "", "--save", tmp_path / "a.rrd")
    assert "--episodes: empty" in one_line_error(r)
    r = cli("plot", "trajectories", recs["p1"], "--episodes", " ", "-o", tmp_path / "a.png")
    assert "--episodes: empty" in one_line_error(r)
    assert not list(tmp_path.iterdir())


def test_a_time_limit_above_an_hour_and_too_many_obstacles_are_refused(write_toml):
    base = (
        "[field]\nwidth = 6.0\nheight = 6.0\n[target]\nx = 3.0\ny = 5.3\n"
        "[start]\nx = [1.5, 4.5]\ny = [0.4, 1.0]\nheading = [45.0, 135.0]\n"
    )
    msg = one_line_error(cli("worlds", write_toml("time_limit = 1e9\n" + base)))
    assert "time_limit: at most 3600 s of simulated time, got 1e+09" in msg
    many = "".join(f"[[obstacles]]\nx = {0.3 + i % 20 * 0.01}\ny = 3.0\n" for i in range(300))
    assert "obstacles: at most 256" in one_line_error(cli("worlds", write_toml(base + many)))


def test_view_save_into_a_folder_rerun_cannot_write_is_one_line(recs, tmp_path):
    # even root cannot create files in /sys; rerun raised a RuntimeError there
    assert "cannot write the .rrd" in one_line_error(
        cli("view", recs["p1"], "--save", "/sys/a.rrd")
    )


# -- no output overwrites an input -----------------------------------------------------


def test_no_output_may_name_an_input_even_with_force(recs, tmp_path):
    p1 = copy(recs["p1"], tmp_path / "x.mcap")
    app = copy(recs["app"], tmp_path / "a.mcap")
    link = tmp_path / "link.mcap"
    os.link(p1, link)  # the same inode under another name
    sym = tmp_path / "sym.mcap"
    sym.symlink_to(app)
    npy_named = tmp_path / "r.npy"
    os.link(app, npy_named)  # rebuild writes exactly a name that ends in .npy
    before = {p: digest(p) for p in (p1, app)}
    for args in (
        ["relearn", app, "-o", app, "--force"],
        ["relearn", app, "-o", sym, "--force"],
        ["run", "-w", "E2", "--policy", p1, "-o", p1, "--force"],
        ["train", "--init", p1, "-o", link, "--force"],
        ["view", p1, "--save", p1, "--force"],
        ["view", app, p1, "--save", link, "--force"],
        ["plot", "trajectories", p1, "-o", p1, "--force"],
        ["plot", "curve", p1, "-o", link, "--force"],
        ["rebuild", p1, app, "-o", npy_named, "--force"],
    ):
        assert "is an input of this command" in one_line_error(cli(*args)), args
    assert {p: digest(p) for p in (p1, app)} == before


def test_a_world_file_is_an_input_too(tmp_path):
    world = tmp_path / "w.toml"
    world.write_text((Path(__file__).parent.parent / "navlearn/worlds/E1.toml").read_text())
    r = cli("train", "-w", world, "-o", world, "--force", "--trials", "2")
    assert "is an input" in one_line_error(r)
    assert "[target]" in world.read_text()


def test_rebuild_checks_the_npy_name_it_really_writes(recs, tmp_path):
    kept = tmp_path / "q.npy"
    kept.write_bytes(b"precious")
    assert "q.npy exists" in one_line_error(cli("rebuild", recs["p1"], "-o", tmp_path / "q"))
    assert kept.read_bytes() == b"precious"
    assert cli("rebuild", recs["p1"], "-o", tmp_path / "q", "--force").exit_code == 0
    assert np.load(kept).shape == (3060, 9)


def test_plot_and_demo_refuse_to_overwrite_without_force(recs, tmp_path):
    png = tmp_path / "t.png"
    png.write_bytes(b"mine")
    assert "exists" in one_line_error(cli("plot", "curve", recs["p1"], "-o", png))
    assert png.read_bytes() == b"mine"
    assert cli("plot", "curve", recs["p1"], "-o", png, "--force").exit_code == 0
    (tmp_path / "demo" / "demo_trajectories.png").parent.mkdir()
    (tmp_path / "demo" / "demo_trajectories.png").write_bytes(b"mine")
    assert "earlier demo" in one_line_error(cli("demo", "-o", tmp_path / "demo", "-q"))
    assert (tmp_path / "demo" / "demo_trajectories.png").read_bytes() == b"mine"


def test_a_second_writer_is_refused_before_it_truncates_the_first(recs, tmp_path):
    out = copy(recs["p1"], tmp_path / "busy.mcap")
    before = digest(out)
    with open(out, "rb+") as f:  # another process writing it holds this lock
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        r = cli_process("train", "-o", out, "--force", "--trials", 5, "-q")
    assert r.returncode == 1 and "another process is writing" in r.stderr, r.stderr
    assert digest(out) == before


@pytest.mark.slow
def test_a_sigkilled_run_leaves_its_episodes_where_inspect_finds_them(tmp_path):
    out = tmp_path / "k.mcap"
    p = subprocess.Popen(
        [sys.executable, "-m", "navlearn.cli", "train", "-o", out, "--trials", "100000",
         "--eval-every", "100000", "-q", "--writer", "inline"], env=ENV,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (
        not out.exists() or out.stat().st_size < 600_000
    ):  # past the initial tables
        time.sleep(0.1)
    p.kill()
    p.wait()
    r = cli("inspect", out, "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["truncated"] and s["episodes"] > 0


# -- signals -------------------------------------------------------------------------


@pytest.mark.parametrize("second", [signal.SIGINT, signal.SIGTERM])
def test_a_second_signal_of_either_kind_stops_at_once(second):
    with graceful_stop() as flag:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        assert flag.requested and flag.signal == signal.SIGTERM
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), second)
            time.sleep(1)


def test_ctrl_c_while_the_command_imports_is_one_line():
    # a signal before Python has imported its site module ends the interpreter before any
    # program code runs ("Fatal Python error: init_import_site"), which no program can
    # handle; on a loaded machine startup is slower, so the delay grows until the signal
    # lands after it: inside the imports (gymnasium, click), or after the command
    for delay in (0.15, 0.3, 0.6, 1.2):
        p = subprocess.Popen(
            [str(Path(sys.executable).parent / "navlearn"), "worlds"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, text=True,
        )  # fmt: skip
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
        if "init_import_site" not in err:
            break
    assert "init_import_site" not in err, err
    assert "Traceback" not in err, err
    if p.returncode != 0:  # the signal arrived in time
        assert p.returncode == 130 and err.strip().splitlines()[-1] == "navlearn: stopped", err


@pytest.mark.slow
def test_a_writer_process_that_stops_answering_is_killed_and_the_file_is_readable(
    tmp_path, monkeypatch
):
    import navlearn.record.writer_process as rp
    from navlearn.record.recorder import Recorder
    from navlearn.sim.env import NavigationEnv

    monkeypatch.setattr(rp, "FINISH_WITHIN", 1.0)
    out = tmp_path / "w.mcap"
    rec = Recorder(NavigationEnv(world="E1"), out, metadata={"phase": "learning"}, writer="process")
    rng = np.random.default_rng(0)
    for ep in range(2):
        rec.reset(seed=ep)
        while True:
            *_, term, trunc, _info = rec.step(int(rng.integers(9)))
            if term or trunc:
                break
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # the writer has written both episodes
        time.sleep(0.2)
        if out.stat().st_size and len(list(open_recording(out).episodes())) == 2:
            break
    os.kill(rec.writer_pid, signal.SIGSTOP)
    t = time.monotonic()
    with pytest.raises(RecordingError, match="writer process did not finish"):
        rec.finish()
    assert time.monotonic() - t < 5
    r = open_recording(out)
    assert len(list(r.episodes())) == 2 and r.truncated


# -- other MCAP writers' rewrites ----------------------------------------------------


def _counts(path: Path, tmp: Path) -> dict[str, int]:
    out = {}
    r = cli("inspect", path, "--json")
    assert r.exit_code == 0, r.output
    out["inspect"] = json.loads(r.stdout)["episodes"]
    r = cli("states", path, "--json")
    assert r.exit_code == 0, r.output
    out["states"] = json.loads(r.stdout)["episodes"]
    r = cli("rebuild", path, "-o", tmp / "q.npy", "--force", "--json")
    assert r.exit_code in (0, 1), r.output
    if r.exit_code == 0:
        out["rebuild"] = json.loads(r.stdout)["episodes"]
    from navlearn.view.viewer import view

    out["view"] = view([path], save=tmp / "v.rrd", spawn=False)["episodes"]
    return out


@pytest.mark.parametrize(
    "chunk_size, compression",
    [(1 << 20, CompressionType.ZSTD), (300, CompressionType.LZ4), (1, CompressionType.NONE)],
)
def test_a_recording_rewritten_by_another_mcap_writer_reads_the_same(
    recs, tmp_path, chunk_size, compression
):
    re = rewrite(recs["app"], tmp_path / "re.mcap", chunk_size=chunk_size, compression=compression)
    counts = _counts(re, tmp_path)
    assert set(counts.values()) == {30}, counts
    a, b = open_recording(recs["app"]), open_recording(re)
    for x, y in zip(a.episodes(sensors=True), b.episodes(sensors=True), strict=True):
        assert np.array_equal(x.states, y.states) and np.array_equal(x.sonar, y.sonar)
    r = cli("rebuild", re, "-o", tmp_path / "q.npy", "--force")
    assert r.exit_code == 0 and "equals q_final.npy" in r.stdout


def test_a_rewrite_that_keeps_navlearns_header_still_reads_the_same(recs, tmp_path):
    re = rewrite(recs["app"], tmp_path / "re.mcap", library="navlearn 0.1.0")
    assert set(_counts(re, tmp_path).values()) == {30}


def test_a_filtered_or_merged_recording_gives_a_clear_error(recs, tmp_path):
    kept = {"/state", "/action", "/reward", "/world"}
    filtered = rewrite(recs["app"], tmp_path / "f.mcap", topics=kept)
    for cmd in ("states", "rebuild"):
        args = (cmd, filtered) + (("-o", tmp_path / "q.npy") if cmd == "rebuild" else ())
        assert "no /episode channel" in one_line_error(cli(*args))
    no_sensors = rewrite(recs["app"], tmp_path / "n.mcap", topics={"/episode", "/world"})
    assert cli("states", no_sensors).exit_code == 0
    msg = one_line_error(cli("view", no_sensors, "--save", tmp_path / "n.rrd"))
    assert "no /sensor/sonar channel" in msg
    merged = tmp_path / "m.mcap"
    with open(merged, "wb") as out:
        w = Writer(out)
        w.start()
        for src in (recs["p1"], recs["app"]):
            for md in make_reader(open(src, "rb")).iter_metadata():
                w.add_metadata(md.name, md.metadata)
        w.finish()
    assert "merges several recordings" in one_line_error(cli("inspect", merged))


def test_every_command_counts_the_same_episodes_in_a_damaged_file(recs, tmp_path):
    data = bytearray(recs["app"].read_bytes())
    # a byte inside the compressed body of the fifth decision chunk (one spanning time)
    chunks = [c for c in make_reader(open(recs["app"], "rb")).get_summary().chunk_indexes]
    decision = [c for c in chunks if c.message_start_time != c.message_end_time][4]
    data[decision.chunk_start_offset + decision.chunk_length - 10] ^= 0xFF
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(bytes(data))
    counts = _counts(bad, tmp_path)
    assert len(set(counts.values())) == 1, counts
    assert counts["inspect"] == 30  # the flip lost sensor rows, not an episode
    r = cli("inspect", bad, "--json")
    assert json.loads(r.stdout)["damaged_chunks"] == 1


def _attachment_record(path: Path, name: str) -> tuple[int, int]:
    """(offset, length) of the attachment record called ``name``, from the summary."""
    for a in make_reader(open(path, "rb")).get_summary().attachment_indexes:
        if a.name == name:
            return a.offset, a.length
    raise AssertionError(f"no attachment {name}")


@pytest.mark.parametrize("where", ["media type length", "data"])
def test_a_damaged_attachment_is_lost_alone_and_named(recs, tmp_path, where):
    """A flip inside an attachment record (its frame intact) loses that attachment, not
    the episodes after it; a command that needs it names it as damaged."""
    at, _length = _attachment_record(recs["app"], "q_initial.npy")
    # record: opcode (1), length (8), log and create time (16), name (4 + 13), then the
    # media type's u32 length, whose second byte makes it overrun (the fuzz suite's case)
    offset = at + 9 + 16 + 4 + len("q_initial.npy") + (1 if where.startswith("media") else 200)
    data = bytearray(recs["app"].read_bytes())
    data[offset] ^= 0x01
    bad = copy(recs["app"], tmp_path / "bad.mcap")
    bad.write_bytes(bytes(data))
    counts = _counts(bad, tmp_path)
    assert counts == {"inspect": 30, "states": 30, "view": 30}, counts  # rebuild failed
    msg = one_line_error(cli("rebuild", bad, "-o", tmp_path / "q.npy", "--force"))
    assert "q_initial.npy" in msg and "damaged" in msg, msg
    # the policy (q_final.npy) is intact: a relearning from the file still runs
    r = cli(
        "relearn",
        bad,
        "-o",
        tmp_path / "r.mcap",
        "--preset",
        "paper-strict",
        "--relearn-trials",
        "1",
        "-q",
    )
    assert r.exit_code == 0, r.output


# -- terminal safety ---------------------------------------------------------------


def test_control_characters_in_world_names_are_escaped(write_toml):
    path = write_toml(
        'name = "E\\u001b[31mvil"\ndescription = "bell\\u0007"\n'
        + (Path(__file__).parent.parent / "navlearn/worlds/E1.toml")
        .read_text()
        .split("\n", 2)[2]
        .replace("name =", "#")
    )
    r = cli("worlds", path)
    assert r.exit_code == 0, r.output
    assert "\x1b" not in r.stdout and "\x07" not in r.stdout
    assert "\\x1b[31mvil" in r.stdout


def test_a_closed_stdout_pipe_ends_quietly(recs):
    p = subprocess.Popen(
        [sys.executable, "-m", "navlearn.cli", "states", recs["app"], "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV,
    )  # fmt: skip
    p.stdout.close()  # the reader went away (`| head`)
    err = p.stderr.read().decode()
    assert p.wait(timeout=60) == 141 and err == "", err
