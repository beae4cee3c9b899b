"""Paths that are not regular files: a FIFO, a device node, a socket or a folder where a
file is read is refused at once in one line (an open of a FIFO would block for ever), and
nothing is written onto anything but a regular file or a new path."""

from __future__ import annotations

import os
import shutil
import socket
import stat
from pathlib import Path

import pytest
from conftest import cli, cli_process, one_line_error

from navlearn.adapt.sequence import table_from_recordings


@pytest.fixture
def fifo(tmp_path: Path) -> Path:
    path = tmp_path / "world.toml"
    os.mkfifo(path)
    return path


@pytest.mark.parametrize(
    "args",
    [
        ["worlds", "{f}"],
        ["train", "--world", "{f}", "--trials", "1", "-o", "{d}/t.mcap"],
        ["adapt", "--worlds", "E1,{f}", "-o", "{d}/run"],
        ["train", "--world", "E1", "--noise", "{f}", "--trials", "1", "-o", "{d}/n.mcap"],
        ["adapt", "--config", "{f}", "-o", "{d}/run"],
        ["inspect", "{f}"],
        ["rebuild", "{f}", "-o", "{d}/q.npy"],
        ["evaluate", "--policy", "{f}", "--recordings", "{d}"],
    ],
)
def test_a_fifo_given_as_an_input_is_refused_at_once(fifo, tmp_path, args):
    """In a fresh interpreter with a time-out: a hang fails the test instead of the suite."""
    cmd = [a.format(f=fifo, d=tmp_path) for a in args]
    line = one_line_error(cli_process(*cmd, timeout=60))
    assert f"{fifo}: a FIFO, not a" in line, line
    assert not (tmp_path / "run").exists() and not list(tmp_path.glob("*.mcap"))


def test_a_fifo_or_socket_in_a_run_folder_is_said_and_never_written(tmp_path, small_runs):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(small_runs["app"], run / "eval_P1_E2.mcap")
    os.mkfifo(run / "eval_P1_E1.mcap")
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(run / "eval_P2_E1.mcap"))
    try:
        with pytest.raises(Exception, match="no evaluation recordings"):
            table_from_recordings(run)  # no cell, but no hang either; each one said
        r = cli_process("table", run, timeout=60)
        assert "eval_P1_E1.mcap: a FIFO, not a recording" in r.stderr
    finally:
        sock.close()
    assert stat.S_ISFIFO(os.stat(run / "eval_P1_E1.mcap").st_mode)


def test_nothing_is_written_onto_a_device_node(tmp_path, small_runs):
    dev, npy = tmp_path / "null", tmp_path / "q.npy"
    try:
        for d in (dev, npy):
            os.mknod(d, stat.S_IFCHR | 0o666, os.makedev(1, 3))  # a private /dev/null
    except PermissionError:
        pytest.skip("mknod needs root")
    line = one_line_error(cli("rebuild", small_runs["app"], "-o", npy, "--force"))
    assert f"{npy}: a character device" in line and stat.S_ISCHR(os.stat(npy).st_mode)
    for args in (
        ["export", small_runs["app"], "-o", dev, "--force"],
        ["repack", small_runs["app"], "-o", dev, "--force"],
        ["run", "--world", "E2", "--policy", small_runs["train"], "--trials", "1", "-o", dev,
         "--force"],
    ):  # fmt: skip
        line = one_line_error(cli(*args))
        assert f"{dev}: a character device; navlearn writes only regular files" in line, line
        assert stat.S_ISCHR(os.stat(dev).st_mode)


def test_a_ray_address_that_is_not_one_is_one_line(tmp_path):
    pytest.importorskip("ray")
    r = cli("experiment", "table2", "--seeds", "1", "--ray", "!!", "-o", tmp_path / "t")
    line = one_line_error(r)
    assert (
        "--ray !!: an address is auto, local, a cluster name, HOST:PORT or ray://HOST:PORT" in line
    )
    assert "internal error" not in line


def test_a_damaged_chunk_is_never_exported_as_rows(tmp_path, small_runs):
    """A compact recording with 32 bytes flipped where inspect finds a damaged decision
    chunk: export refuses it, or exports only whole rows (no lost sensor value as NaN)."""
    import numpy as np
    import pyarrow.parquet as pq

    from navlearn.replay.reader import open_recording

    compact = tmp_path / "compact.mcap"
    assert cli("repack", small_runs["train"], "-o", compact, "--compact").exit_code == 0
    data = compact.read_bytes()
    tried = 0
    for percent in range(5, 96, 3):
        d = bytearray(data)
        at = len(d) * percent // 100
        d[at : at + 32] = bytes(b ^ 0xFF for b in d[at : at + 32])
        bad = tmp_path / f"bad{percent}.mcap"
        bad.write_bytes(bytes(d))
        try:
            if not open_recording(bad).scan()["damaged_chunks"]:
                continue
        except Exception:  # noqa: BLE001 - damage the opening already refuses
            continue
        tried += 1
        r = cli("view", bad, "--save", tmp_path / f"v{percent}.rrd")
        assert r.exit_code == 0 and "DAMAGED: 1 decision chunk(s)" in r.output, r.output
        out = tmp_path / f"x{percent}.parquet"
        r = cli("export", bad, "-o", out)
        if r.exit_code != 0:
            assert "damaged" in one_line_error(r) and not out.exists()
            continue
        t = pq.read_table(out)
        sonar = np.array([t.column(f"sonar_{i}").to_numpy(zero_copy_only=False)
                          for i in range(12)])  # fmt: skip
        assert not np.isnan(sonar).any(), f"lost values exported as data ({percent} %)"
    if not tried:
        pytest.skip("no flip damaged a decision chunk of this recording")


def test_an_mcap_file_of_another_program_is_said_for_what_it_is(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("x", "jsonschema", b"{}")
        channel = w.register_channel("/odom", "json", schema)
        for t in range(3):
            w.add_message(channel, t, b"{}", t)
        w.finish()
    for args in (["inspect", path], ["export", path, "-o", tmp_path / "o.parquet"],
                 ["view", path, "--save", tmp_path / "o.rrd"]):  # fmt: skip
        line = one_line_error(cli(*args))
        assert "not a navlearn recording (no 'navlearn' metadata)" in line
        assert "it holds 1 channel(s): /odom (3)" in line
    assert not list(tmp_path.glob("o.*"))
