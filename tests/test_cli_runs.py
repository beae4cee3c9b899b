"""The train / run / inspect commands as users meet them (SPEC 6): what they print agrees
with what they wrote, a stopped run (SIGINT, SIGTERM) still closes a valid recording, a
killed one (SIGKILL) leaves a salvageable one, and bad input is one line on stderr.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import click
import numpy as np
import pytest
from conftest import cli, cli_process, one_line_error, reference_replay
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from navlearn.errors import RecordingError
from navlearn.learn.learner import LearnConfig, evaluate
from navlearn.learn.summaries import TrainingSummary
from navlearn.replay.reader import open_recording
from navlearn.replay.rebuild import rebuild_faithful
from navlearn.sim.world import load_world

pytestmark = pytest.mark.slow  # an integration module: the fast subset leaves it out

ENV = {**os.environ, "RERUN_ANALYTICS": "0"}
CLI = [sys.executable, "-m", "navlearn.cli"]
BUDGET = ["--trials", "40", "--eval-every", "20", "--eval-trials", "20"]
OUTCOMES = ("REACHED", "COLLIDED", "TIMEOUT", "OUT_OF_FIELD")


def stream_salvage(path: Path) -> tuple[int, list]:
    """With mcap's StreamReader alone: the /episode messages read before the file ends (or
    breaks off), and the learned transitions of those complete episodes, in log order."""
    factory = DecoderFactory()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders = {}
    decisions: dict[tuple[int, int], dict] = {}
    complete: set[int] = set()
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                    decoders[rec.id] = factory.decoder_for("protobuf", schemas[rec.schema_id])
                elif isinstance(rec, Message):
                    topic = channels[rec.channel_id].topic
                    if topic not in ("/state", "/action", "/reward", "/episode"):
                        continue
                    m = decoders[rec.channel_id](rec.data)
                    if topic == "/episode":
                        complete.add(m.index)
                        continue
                    d = decisions.setdefault((m.episode, m.step), {})
                    if topic == "/state":
                        d["s"] = m.index
                    elif topic == "/action":
                        d["a"] = m.index
                    else:
                        d.update(t=rec.log_time, r=m.reward, s2=m.next_state, term=m.terminated)
                        d["learned"] = m.learned
        except Exception:  # noqa: BLE001 - the cut: mcap raises at the broken end
            pass
    rows = sorted(
        (d for (ep, _step), d in decisions.items() if ep in complete and "t" in d),
        key=lambda d: d["t"],
    )
    return len(complete), [
        (d["s"], d["a"], d["r"], d["s2"], d["term"]) for d in rows if d["learned"]
    ]


# -- train / run / inspect agree -----------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    out = d / "p1.mcap"
    p = cli_process("train", "-w", "E1", *BUDGET, "--seed", 2, "-o", out, "--json")
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr
    return out, json.loads(p.stdout)


def test_train_json_matches_the_recording(trained):
    out, s = trained
    assert s["output"] == str(out)
    assert (s["phase"], s["world"], s["seed"], s["trials"]) == ("learning", "E1", 2, 40)
    assert s["interrupted"] is False
    assert [c["trials"] for c in s["curve"]] == [20, 40]
    assert s["greedy_success_rate"] == s["curve"][-1]["success_rate"]
    p = cli_process("inspect", out, "--json")
    assert p.returncode == 0, p.stderr
    ins = json.loads(p.stdout)
    assert ins["truncated"] is False
    for k in ("phase", "world", "seed", "episodes", "decisions", "outcomes"):
        assert ins[k] == s[k], k
    assert ins["success_rate"] == pytest.approx(s["success_rate"], abs=1e-12)
    assert sum(ins["outcomes"].values()) == 40
    assert ins["outcomes"]["REACHED"] / 40 == pytest.approx(s["success_rate"])
    assert ins["channels"]["/state"] == s["decisions"] and ins["channels"]["/episode"] == 40
    assert set(ins["attachments"]) >= {
        "q_initial.npy",
        "q_final.npy",
        "visits_initial.npy",
        "visits_final.npy",
    }
    assert ins["states"] == 3060
    assert ins["result"]["trials"] == 40
    # the human form says the same
    p = cli_process("inspect", out)
    assert p.returncode == 0 and "learning in E1" in p.stdout and "CUT OFF" not in p.stdout


def test_printed_greedy_rate_is_that_of_the_saved_q_table(trained):
    out, s = trained
    rec = open_recording(out)
    q = rec.attachment("q_final.npy")
    policy = [int(np.flatnonzero(row == row.max())[0]) for row in q]
    config = LearnConfig(**rec.metadata["config"])  # as recorded: eval starts, dt, hold
    assert config.eval_trials == 20
    ev = evaluate(policy, load_world("E1"), rec.spec(), config)
    assert ev.trials == 20
    assert ev.success_rate == s["greedy_success_rate"]


def test_run_json_matches_the_recording(trained, tmp_path):
    out, _ = trained
    run = tmp_path / "p1_e2.mcap"
    p = cli_process(
        "run", "-w", "E2", "--policy", out, "--trials", 8, "--seed", 4, "-o", run, "--json"
    )
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert (s["phase"], s["world"], s["trials"], s["interrupted"]) == (
        "application",
        "E2",
        8,
        False,
    )
    rec = open_recording(run)
    eps = list(rec.episodes())
    assert len(eps) == 8 == s["episodes"]
    assert sum(e.steps for e in eps) == s["decisions"]
    assert s["success_rate"] == pytest.approx(sum(e.reached for e in eps) / 8, abs=1e-12)
    assert {k: s["outcomes"][k] for k in OUTCOMES} == {
        k: sum(e.outcome == k for e in eps) for k in OUTCOMES
    }
    assert rec.metadata["phase"] == "application" and rec.world == "E2"
    assert rec.metadata["parent"] == out.name
    assert all(e.world == "E2" for e in eps)
    # a .npy Q-table is a policy too
    npy = tmp_path / "q.npy"
    np.save(npy, open_recording(out).attachment("q_final.npy"))
    run2 = tmp_path / "from_npy.mcap"
    p = cli_process(
        "run", "-w", "E2", "--policy", npy, "--trials", 8, "--seed", 4, "-o", run2, "--json"
    )
    assert p.returncode == 0, p.stderr
    s2 = json.loads(p.stdout)
    # the same Q-table on the same starts: the same episodes
    assert s2["outcomes"] == s["outcomes"] and s2["decisions"] == s["decisions"]
    assert [e.actions.tolist() for e in open_recording(run2).episodes()] == [
        e.actions.tolist() for e in eps
    ]


def test_train_from_a_policy_and_until(trained, tmp_path):
    out, _ = trained
    child = tmp_path / "p1b.mcap"
    p = cli_process(
        "train", "-w", "E1", *BUDGET, "--until", 0.0, "--init", out, "-o", child, "--json", "-q"
    )
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["trials"] == 20  # --until 0: the first evaluation is good enough
    rec = open_recording(child)
    parent = open_recording(out)
    assert np.array_equal(rec.attachment("q_initial.npy"), parent.attachment("q_final.npy"))
    assert np.array_equal(
        rec.attachment("visits_initial.npy"), parent.attachment("visits_final.npy")
    )
    assert rec.metadata["parent"] == out.name
    assert rebuild_faithful([out, child]).matches is True
    # --min-trials holds --until back: evaluations at 20 and 40 pass, the stop waits for 60
    held = tmp_path / "held.mcap"
    p = cli_process(
        "train", "-w", "E1", *BUDGET, "--trials", 100, "--until", 0.0, "--min-trials", 50,
        "-o", held, "--json", "-q",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["trials"] == 60
    assert open_recording(held).metadata["min_trials"] == 50


def test_progress_goes_to_a_log_as_lines(monkeypatch, capsys, tmp_path):
    """Off a terminal (stderr a file or pipe) a long run prints a line per tenth of its
    budget, with the latest greedy rate; --quiet prints none; stdout stays the JSON."""
    from navlearn.cli.progress import ProgressBar

    monkeypatch.setattr(ProgressBar, "LINE_EVERY", 0.0)
    bar = ProgressBar(100, "x", quiet=False)
    assert not bar.enabled  # pytest's stderr is no terminal
    for done in range(1, 101):
        bar(done, 0.5 if done == 50 else None)
    bar.close()
    lines = capsys.readouterr().err.splitlines()
    assert [ln.split(" trials")[0] for ln in lines] == [f"x: {n}/100" for n in range(10, 101, 10)]
    assert "success" not in lines[3] and all("success 50.0%" in ln for ln in lines[4:])
    # one line when a call jumps several tenths; the command's calls come every 20 here
    r = cli("train", "-w", "E1", *BUDGET, "-o", tmp_path / "a.mcap", "--json")
    assert r.exit_code == 0, r.output
    lines = r.stderr.strip().splitlines()
    assert [ln.split(" trials")[0] for ln in lines] == ["train E1: 20/40", "train E1: 40/40"]
    assert all(", success " in ln for ln in lines)
    assert json.loads(r.stdout)["trials"] == 40
    q = cli("train", "-w", "E1", *BUDGET, "-o", tmp_path / "b.mcap", "-q")
    assert q.exit_code == 0 and q.stderr == ""


def test_train_in_another_state_space(trained, tmp_path):
    from navlearn.state.quantizer import auto_spec

    out, run = tmp_path / "gh.mcap", tmp_path / "gh_run.mcap"
    r = cli("train", "-w", "E1", *BUDGET, "--features", "g_h, theta_min,d_diff", "-o", out, "-q")
    assert r.exit_code == 0, r.output
    spec = open_recording(out).spec()
    assert spec == auto_spec(["g_h", "theta_min", "d_diff"]) and spec.n_states != 3060
    q = open_recording(out).attachment("q_final.npy")
    assert q.shape == (spec.n_states, 9)
    # the policy travels with its space: run and relearn read it from the recording
    r = cli("run", "-w", "E2", "--policy", out, "--trials", 5, "-o", run, "-q", "--json")
    assert r.exit_code == 0, r.output
    assert open_recording(run).spec() == spec
    assert rebuild_faithful([out]).matches is True
    src, _ = trained
    bad = tmp_path / "bad.mcap"
    msg = one_line_error(cli("train", *BUDGET, "--features", "g_h,loudness", "-o", bad))
    assert "loudness" in msg and "theta_min" in msg  # names the known ones
    msg = one_line_error(cli("train", *BUDGET, "--features", "g_h", "--init", src, "-o", bad))
    assert "--init" in msg
    assert not bad.exists()


def _train_interrupted_at(monkeypatch, tmp_path, method: str, when) -> tuple[Path, TrainingSummary]:
    """A short learning run in this process in which ``Recorder.<method>`` raises
    KeyboardInterrupt, as a second Ctrl-C does (``graceful_stop``), once ``when(rec)``."""
    from navlearn.learn.runs import record_training
    from navlearn.record.recorder import Recorder

    orig = getattr(Recorder, method)

    def interrupted(self, *args, **kwargs):
        if when(self):
            raise KeyboardInterrupt
        return orig(self, *args, **kwargs)

    monkeypatch.setattr(Recorder, method, interrupted)
    out = tmp_path / "ki.mcap"
    cfg = LearnConfig(eval_every=20, eval_trials=20)
    s = record_training("E1", out, seed=0, trials=40, config=cfg)
    monkeypatch.undo()
    assert s.interrupted is True
    return out, s


def test_a_second_ctrl_c_mid_episode_leaves_no_trace(monkeypatch, tmp_path):
    # after 30 episodes (Q is no longer all zero near the target), five decisions into one
    out, s = _train_interrupted_at(
        monkeypatch,
        tmp_path,
        "step",
        lambda r: r.episodes_written >= 30 and r.episode_decisions == 5,
    )
    assert 30 <= s.episodes == s.trials < 40
    rec = open_recording(out)
    assert len(list(rec.episodes())) == s.episodes and not rec.truncated
    rb = rebuild_faithful([out])
    assert rb.matches is True  # the interrupted episode's updates were undone
    assert np.array_equal(rb.visits, rec.attachment("visits_final.npy"))


def test_a_second_ctrl_c_while_an_episode_is_written(monkeypatch, tmp_path):
    out, s = _train_interrupted_at(
        monkeypatch, tmp_path, "_flush", lambda r: r.episodes_written == 2
    )
    rec = open_recording(out)
    assert len(list(rec.episodes())) == s.episodes
    assert rebuild_faithful([out]).matches is True


# -- 6. interruption -------------------------------------------------------------------------------


# name: (signal, writer, to the whole process group as a terminal's Ctrl-C is)
STOPS = {
    "SIGINT": (signal.SIGINT, "process", True),
    "SIGTERM": (signal.SIGTERM, "inline", False),
    "SIGKILL": (signal.SIGKILL, "inline", False),
    "SIGKILL-writer-process": (signal.SIGKILL, "process", False),
}


@pytest.fixture(scope="module")
def stopped(tmp_path_factory):
    """Four long learning runs, started together; after ~2 s and some episodes, one gets
    SIGINT (to its process group, with a writer process beside it), one SIGTERM and two
    SIGKILL (one writing inline, one through a writer process)."""
    d = tmp_path_factory.mktemp("stop")
    procs = {}
    t0 = time.monotonic()
    for k, (name, (_sig, writer, _group)) in enumerate(STOPS.items()):
        out = d / f"{name}.mcap"
        cmd = [*CLI, "train", "--trials", "1000000", "--eval-every", "1000000"]
        cmd += ["--seed", str(k), "-o", str(out), "--json", "-q", "--writer", writer]
        procs[name] = (out, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, start_new_session=True))  # fmt: skip
    results = {}
    try:
        for name, (sig, _writer, group) in STOPS.items():
            out, p = procs[name]
            deadline = time.monotonic() + 60
            while True:  # some complete episodes on disk, and at least 2 s of running
                assert p.poll() is None, p.communicate()
                n = 0
                if out.exists():
                    try:
                        n = sum(1 for _ in open_recording(out).episodes())
                    except RecordingError:
                        n = 0
                if n >= 5 and time.monotonic() - t0 >= 2.0:
                    break
                assert time.monotonic() < deadline, "no episodes written in 60 s"
                time.sleep(0.05)
            if group:
                os.killpg(p.pid, sig)
            else:
                p.send_signal(sig)
        for name in STOPS:
            out, p = procs[name]
            stdout, stderr = p.communicate(timeout=60)
            with open(out, "rb") as f:  # a writer process may still be writing: wait for it
                fcntl.flock(f, fcntl.LOCK_SH)
            results[name] = (out, p.returncode, stdout, stderr)
    finally:
        for _out, p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    return results


@pytest.mark.parametrize("name", ["SIGINT", "SIGTERM"])
def test_a_stopped_run_closes_its_recording(stopped, name):
    out, rc, stdout, stderr = stopped[name]
    sig = STOPS[name][0]
    assert rc == 128 + sig  # cli.py: an interrupted run exits 128 + the signal
    assert "Traceback" not in stderr
    assert "stopped early" in stderr
    s = json.loads(stdout)
    assert s["interrupted"] is True
    assert 0 < s["trials"] < 1_000_000
    # a whole MCAP file: the seeking reader finds its footer and summary
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        names = {a.name for a in reader.iter_attachments()}
        n_episodes = sum(1 for _ in reader.iter_messages(topics=["/episode"]))
    assert {"q_final.npy", "visits_final.npy"} <= names
    assert n_episodes == s["episodes"] == s["trials"]
    rec = open_recording(out)
    assert rec.truncated is False
    assert rec.result["interrupted"] is True
    rb = rebuild_faithful([out])
    assert rb.matches is True
    assert rb.episodes == n_episodes
    # the same, replayed here from the plain messages
    n, transitions = stream_salvage(out)
    assert n == n_episodes
    q = reference_replay(rec.attachment("q_initial.npy"), transitions, 0.25, 0.9)
    assert np.max(np.abs(q - rec.attachment("q_final.npy"))) <= 1e-12
    visits = rec.attachment("visits_final.npy")
    assert visits.sum() == s["decisions"] == rb.decisions


@pytest.mark.parametrize("name", ["SIGKILL", "SIGKILL-writer-process"])
def test_a_killed_run_leaves_a_salvageable_recording(stopped, name, tmp_path):
    out, rc, _stdout, stderr = stopped[name]
    assert rc == -signal.SIGKILL
    rec = open_recording(out)
    eps = list(rec.episodes())
    assert rec.truncated is True
    assert len(eps) >= 5
    assert [e.index for e in eps] == list(range(len(eps)))
    assert rec.attachment("q_final.npy") is None
    rb = rebuild_faithful([out])
    assert rb.matches is None and rb.truncated
    assert rb.episodes == len(eps)
    # the episodes a plain streaming reader finds before the break are those, and
    # replaying their learned transitions gives the rebuilt Q-table
    n, transitions = stream_salvage(out)
    assert n == len(eps)
    q = reference_replay(rec.attachment("q_initial.npy"), transitions, 0.25, 0.9)
    assert np.max(np.abs(q - rb.q)) <= 1e-12
    assert q.any()
    if STOPS[name][1] == "process":
        # the writer outlived the run and wrote every episode it was handed: the file
        # ends with a whole episode, not in the middle of a record
        data = out.read_bytes()
        at, opcodes = 8, []  # after the magic: opcode (1), length (8), body
        while at < len(data):
            opcodes.append(data[at])
            at += 9 + int.from_bytes(data[at + 1 : at + 9], "little")
        # a Chunk (an episode's /episode) and the message index that follows it
        assert at == len(data) and opcodes[-2:] == [0x06, 0x07]
    # the tools say it was cut off, and it still serves as a policy
    p = cli_process("inspect", out, "--json")
    assert p.returncode == 0, p.stderr
    ins = json.loads(p.stdout)
    assert ins["truncated"] is True and ins["episodes"] == len(eps)
    run = tmp_path / "from_killed.mcap"
    p = cli_process("run", "-w", "E1", "--policy", out, "--trials", 2, "-o", run, "-q")
    assert p.returncode == 0, p.stderr
    assert np.array_equal(open_recording(run).attachment("q_initial.npy"), rb.q)


# -- 7. bad input -----------------------------------------------------------------------------------


def test_existing_output_is_refused_without_force(trained, tmp_path):
    src, _ = trained
    out = tmp_path / "taken.mcap"
    out.write_bytes(src.read_bytes())
    before = out.read_bytes()
    msg = one_line_error(cli_process("train", *BUDGET, "-o", out, "--seed", 7))
    assert "exists" in msg and "--force" in msg
    assert out.read_bytes() == before
    msg = one_line_error(cli_process("run", "-w", "E1", "--policy", src, "--trials", 2, "-o", out))
    assert "exists" in msg
    assert out.read_bytes() == before
    p = cli_process("train", *BUDGET, "-o", out, "--seed", 7, "--force", "--json")
    assert p.returncode == 0, p.stderr
    assert out.read_bytes() != before
    assert open_recording(out).metadata["seed"] == 7


def _bad_policies(d: Path) -> dict[str, Path]:
    rng = np.random.default_rng(0)
    files = {}

    def npy(name: str, arr: np.ndarray) -> None:
        files[name] = d / name
        np.save(files[name], arr)

    npy("few_states.npy", np.zeros((10, 9)))
    npy("eight_actions.npy", np.zeros((3060, 8)))
    npy("integers.npy", np.zeros((3060, 9), np.int64))
    npy("three_d.npy", np.zeros((3060, 9, 1)))
    for name in ("random.npy", "random.mcap", "random_bytes"):
        files[name] = d / name
        files[name].write_bytes(rng.bytes(5000))
    files["half.npy"] = d / "half.npy"
    np.save(files["half.npy"], np.zeros((3060, 9)))
    files["half.npy"].write_bytes(files["half.npy"].read_bytes()[:1000])
    files["foreign.mcap"] = d / "foreign.mcap"
    from mcap.writer import Writer

    with open(files["foreign.mcap"], "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/x", message_encoding="json", schema_id=sid)
        w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    files["empty.npy"] = d / "empty.npy"
    files["empty.npy"].write_bytes(b"")
    files["npz_inside.npy"] = d / "npz_inside.npy"
    with open(files["npz_inside.npy"], "wb") as f:
        np.savez(f, q=np.zeros((3060, 9)))
    files["missing.mcap"] = d / "missing.mcap"
    files["a_directory"] = d
    return files


BAD_POLICY_CASES = [
    "few_states.npy",
    "eight_actions.npy",
    "integers.npy",
    "three_d.npy",
    "random.npy",
    "random.mcap",
    "random_bytes",
    "half.npy",
    "foreign.mcap",
    "missing.mcap",
    "a_directory",
    "empty.npy",
    "npz_inside.npy",
]


@pytest.mark.parametrize("name", BAD_POLICY_CASES)
def test_a_bad_policy_is_one_line(tmp_path, name):
    files = _bad_policies(tmp_path)
    out = tmp_path / "out.mcap"
    msg = one_line_error(cli("run", "-w", "E1", "--policy", files[name], "-o", out, "-q"))
    assert files[name].name in msg
    assert not out.exists()  # no half-made recording is left behind
    if name in ("few_states.npy", "random.mcap", "missing.mcap"):
        msg = one_line_error(cli("train", *BUDGET, "--init", files[name], "-o", out, "-q"))
        assert files[name].name in msg
        assert not out.exists()


def test_a_bad_policy_is_one_line_in_a_real_process(tmp_path):
    files = _bad_policies(tmp_path)
    out = tmp_path / "out.mcap"
    for name in ("random.mcap", "eight_actions.npy"):
        msg = one_line_error(cli_process("run", "-w", "E1", "--policy", files[name], "-o", out))
        assert name in msg
    assert not out.exists()


def test_unknown_world_is_one_line(trained, tmp_path):
    src, _ = trained
    out = tmp_path / "out.mcap"
    msg = one_line_error(cli_process("train", "-w", "Atlantis", *BUDGET, "-o", out))
    assert "Atlantis" in msg
    msg = one_line_error(cli("run", "-w", "Atlantis", "--policy", src, "-o", out))
    assert "Atlantis" in msg
    msg = one_line_error(cli("train", "-w", tmp_path / "nowhere.toml", *BUDGET, "-o", out))
    assert "nowhere.toml" in msg
    assert not out.exists()


def test_a_bad_flag_is_an_error_without_traceback(tmp_path):
    out = tmp_path / "out.mcap"
    for args in (
        ["train", "--trials", "0", "-o", out],
        ["train", "--trials", "many", "-o", out],
        ["train", "--no-such-flag", "-o", out],
        ["run", "-w", "E1", "-o", out],  # --policy is required
        ["train", "-o", tmp_path],  # the output is a directory
    ):
        r = cli(*args)
        assert r.exit_code == 2, (args, r.stderr)
        assert isinstance(r.exception, SystemExit)
        lines = r.stderr.strip().splitlines()  # one line, no usage block (issue 9)
        assert len(lines) == 1 and lines[0].startswith("navlearn: error: navlearn "), lines
    assert not out.exists()


@pytest.mark.parametrize(
    "command",
    [
        ["run", "-w", "E2", "--policy", "{rec}", "--trials", 3, "-o", "{blocked}/x.mcap"],
        ["rebuild", "{rec}", "-o", "{blocked}/q.npy"],
        ["view", "{rec}", "--save", "{blocked}/x.rrd"],
        ["plot", "curve", "{rec}", "-o", "{blocked}/c.png"],
        ["adapt", "--learn-trials", 5, "-o", "{blocked}/seq"],
        ["demo", "-o", "{blocked}/d"],
        ["experiment", "table2", "--seeds", 1, "-o", "{blocked}/t"],
    ],
    ids=lambda c: " ".join(str(x) for x in c[:2]),
)
def test_an_output_under_a_file_is_one_line(trained, tmp_path, command):
    """An output whose folder is a file (a typo such as -o p1.mcap/x) is a one-line error
    that names the path, from every command that writes."""
    rec, _ = trained
    blocked = tmp_path / "notafolder"
    blocked.write_text("a file")
    args = [str(a).format(rec=rec, blocked=blocked) for a in command]
    msg = one_line_error(cli(*args))
    assert str(blocked) in msg and "Errno" not in msg
    assert blocked.read_text() == "a file"


def test_view_save_makes_its_folder(trained, tmp_path):
    rec, _ = trained
    out = tmp_path / "new" / "folder" / "run.rrd"
    r = cli("view", rec, "--save", out)
    assert r.exit_code == 0, r.output
    assert out.stat().st_size > 0


def test_help_lists_every_command_without_importing_any():
    """``navlearn --help`` lists every command with its own summary, and imports none of
    the command modules (nor the library behind them); a command's --help imports its
    module only."""
    script = (
        "import sys\n"
        "from navlearn.cli.app import main\n"
        "try:\n"
        "    main(sys.argv[1:], prog_name='navlearn')\n"
        "except SystemExit:\n"
        "    pass\n"
        "print(sorted(m for m in sys.modules if m.startswith('navlearn.')), file=sys.stderr)\n"
    )
    for args, modules in ((["--help"], []), (["worlds", "--help"], ["worlds"])):
        p = subprocess.run(
            [sys.executable, "-c", script, *args], capture_output=True, text=True, env=ENV
        )
        assert p.returncode == 0, p.stderr
        loaded = eval(p.stderr.strip().splitlines()[-1])  # noqa: S307 - our own list
        cli_modules = {m.split(".")[2] for m in loaded if m.startswith("navlearn.cli.")}
        assert cli_modules == {"app", *modules}, (args, loaded)
        for heavy in ("navlearn.learn.runs", "navlearn.replay.reader", "navlearn.adapt.relearn"):
            assert heavy not in loaded, (args, heavy)
    listing = cli("--help").output.split("Commands:\n")[1].splitlines()
    from navlearn.cli.app import COMMANDS, Main, main

    assert [ln.split()[0] for ln in listing] == sorted(COMMANDS)
    lazy = Main("navlearn", lazy=COMMANDS)  # none loaded: it lists the summaries
    eager = click.Group("navlearn")  # the commands themselves
    ctx = click.Context(main, info_name="navlearn")
    for name, (_target, summary) in COMMANDS.items():
        command = main.get_command(ctx, name)
        assert " ".join(command.help.split("\n\n")[0].split()) == summary, name
        eager.add_command(command, name)
    for width in (60, 80, 120):
        listed = [ctx.make_formatter(), ctx.make_formatter()]
        for group, formatter in zip((lazy, eager), listed, strict=True):
            formatter.width = width
            group.format_commands(ctx, formatter)
        assert listed[0].getvalue() == listed[1].getvalue(), width
    assert not lazy.commands


def test_unknown_command_suggests_one_not_yet_loaded():
    msg = one_line_error(cli_process("trian"))
    assert "No such command 'trian'" in msg and "Did you mean 'train'?" in msg


def test_option_defaults_are_the_library_s():
    """Every default a library config holds is the config's, as --help shows it."""
    from navlearn.adapt.monitor import K
    from navlearn.cli.app import main
    from navlearn.learn.learner import APPLY_TRIALS, TRAIN_TRIALS

    ctx = click.Context(main, info_name="navlearn")
    experiment = main.get_command(ctx, "experiment")
    expected = {
        ("train", "trials"): TRAIN_TRIALS,
        ("train", "eval_every"): LearnConfig.eval_every,
        ("train", "eval_trials"): LearnConfig.eval_trials,
        ("run", "trials"): APPLY_TRIALS,
        ("states", "k"): K,
        ("transfer", "scratch_trials"): TRAIN_TRIALS,
    }
    for (name, param), value in expected.items():
        command = main.get_command(ctx, name) or experiment.get_command(ctx, name)
        (p,) = [p for p in command.params if p.name == param]
        assert p.default == value and (p.show_default or p.is_flag), (name, param)
    assert TRAIN_TRIALS == 20_000 and APPLY_TRIALS == 500 and K == 3  # the help's figures


def test_every_setting_has_its_option_and_its_default():
    """The method's options are made from the settings' fields: each one's flag changes
    that setting, and --print-config of the bare loop gives the dataclasses' defaults."""
    import tomllib

    from navlearn.adapt.config import AdaptConfig
    from navlearn.adapt.runfile import preset
    from navlearn.settings import all_sections, to_tables

    def plain(table: dict) -> dict:
        return {
            k: list(v) if isinstance(v, tuple) else v for k, v in table.items() if v is not None
        }

    printed = tomllib.loads(cli("adapt", "--preset", "paper-strict", "--print-config").output)
    defaults = {k: plain(t) for k, t in to_tables(AdaptConfig()).items() if k != "adapt"}
    assert {k: v for k, v in printed.items() if k != "run" and isinstance(v, dict)} == defaults
    oracle = {k: plain(t) for k, t in to_tables(preset("oracle")).items()}
    for _, cls in all_sections(AdaptConfig):
        for key, tp, rule, _help in cls.keys():
            flag, now = cls.option(key), oracle.get(cls.name, {}).get(key)
            if "bool" in str(tp):
                args = [flag if not now else "--no-" + flag[2:]]
            elif isinstance(now, list):
                args = [flag, "out_of_field"]
            elif isinstance(now, str):
                args = [flag, next(c for c in rule.choices if c != now)]
            else:
                args = [flag, "0.37" if isinstance(now, float) else "7"]
            r = cli("adapt", "--preset", "oracle", *args, "--print-config")
            assert r.exit_code == 0, (args, r.output)
            assert tomllib.loads(r.output)[cls.name].get(key) != now, args


def test_a_preset_is_the_options_it_replaces(monkeypatch, tmp_path):
    """--preset oracle gives the config its options spelt out over paper-strict give, and
    paper (the default) those of the amended reading; an option given beside a preset
    wins; table2 takes it too; an unknown name is a one-line error with a suggestion."""
    import navlearn.cli.adapt as adapt_cli
    import navlearn.cli.experiments as experiments_cli
    from navlearn.adapt.runfile import preset

    got: list = []

    class Captured(BaseException):
        pass

    def capture(*_a, config, **_k):
        got.append(config)
        raise Captured

    monkeypatch.setattr(adapt_cli, "adapt", capture)
    out = tmp_path / "run"
    amended = "--values-everywhere --confirm 2 --cycles 3 --reference rs --fallback-on timeout"
    paper = amended + " --learn-restarts 2"
    oracle = amended + (
        " --widen-on collided,timeout --judge-drop 0.05 --consolidate --rehearse 1 "
        "--rehearse-by shortfall --explore-again 10"
    )

    def config_of(*args: object):
        with pytest.raises(Captured):  # a BaseException: the command's handler lets it by
            cli("adapt", "-o", out, "-q", *args)
        return got[-1]

    strict = ["--preset", "paper-strict"]
    assert (
        config_of("--preset", "oracle") == config_of(*strict, *oracle.split()) == preset("oracle")
    )
    assert config_of() == config_of(*strict, *paper.split()) == preset("paper")
    assert config_of(*strict) != preset("paper")
    given = config_of("--preset", "oracle", "--judge-drop", "0.02", "--no-cycles")
    assert given.judges.drop == 0.02 and given.cycles is None
    assert given.relearn == preset("oracle").relearn

    def sweep_capture(_sweep, _name, _fn, config, **_k):
        got.append(config)

    monkeypatch.setattr(experiments_cli.Sweep, "run", sweep_capture)
    r = cli("experiment", "table2", "-o", tmp_path / "t2", "--preset", "oracle")
    assert r.exit_code == 0, r.output
    assert got[-1] == preset("oracle")
    line = one_line_error(cli("adapt", "-o", out, "--preset", "papr"))
    assert "'papr': no such preset" in line and "did you mean paper?" in line
