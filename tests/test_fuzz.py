"""A Hypothesis fuzz suite over hostile input (issue 16).

Generated world files (TOML with numbers outside every range, wrong types, unknown keys,
deep nesting, byte-level damage), recordings (cut at any offset, bytes flipped,
attachments and metadata swapped for other values) and option values of every command.
Every case must end in one of the three ways (success; one ``navlearn: error:`` line,
or click's one ``Error:`` usage line with exit 2; a signal's code), leave every input
unchanged (by hash), and take bounded time; commands that succeed on one damaged file
must agree on its number of episodes. ``test_memory_is_bounded`` runs the largest
inputs in a child process and reads its peak memory.

The default profile takes well under a minute; ``NAVLEARN_FUZZ=long`` runs about 20x
as many cases, not derandomised (a new sample every run).

Budgets (--trials, --eval-trials ...) are fuzzed with invalid values and small valid
ones: a valid large budget is a long run, which is what the user asked for.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from navlearn.cli.app import main
from navlearn.errors import EXPECTED
from navlearn.learn.runs import record_application, record_training
from navlearn.sim.world import MAX_OBSTACLES, MAX_TIME_LIMIT, load_world

pytestmark = pytest.mark.slow  # an integration module: the fast subset leaves it out

LONG = os.environ.get("NAVLEARN_FUZZ", "") == "long"
CASE_SECONDS = 30.0  # one command on one hostile input, on a loaded 2-core machine


def examples(fast: int) -> settings:
    return settings(
        max_examples=fast * 20 if LONG else fast,
        deadline=None,
        derandomize=not LONG,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    )


def digest(path: Path) -> str | None:
    if not path.is_file():
        return None
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run(args: list[object], inputs: list[Path]) -> object:
    """Run one command in-process; assert its ending, its inputs and its time."""
    before = {p: digest(p) for p in inputs}
    t0 = time.monotonic()
    r = CliRunner().invoke(main, [str(a) for a in args], env={"RERUN_ANALYTICS": "0"})
    took = time.monotonic() - t0
    assert took < CASE_SECONDS, (args, took)
    assert r.exception is None or isinstance(r.exception, SystemExit), (args, repr(r.exception))
    assert "Traceback" not in r.output, (args, r.output)
    err = r.stderr.strip().splitlines()
    if r.exit_code == 2:  # a usage error: one line too, naming the command
        assert len(err) == 1 and err[0].startswith("navlearn: error: navlearn "), (args, err)
    elif r.exit_code != 0:
        assert r.exit_code == 1, (args, r.exit_code, r.stderr)
        assert len(err) == 1 and err[0].startswith("navlearn: error: "), (args, r.stderr)
        assert "internal error" not in err[0], (args, err[0])
    assert {p: digest(p) for p in inputs} == before, args
    return r


# -- world files ---------------------------------------------------------------------

BASE_WORLD = {
    "name": "W",
    "time_limit": 60.0,
    "field": {"width": 6.0, "height": 6.0},
    "target": {"x": 3.0, "y": 5.3},
    "obstacles": [{"x": 3.0, "y": 3.0}],
    "start": {"x": [1.5, 4.5], "y": [0.4, 1.0], "heading": [45.0, 135.0]},
}

hostile_numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, -1.0, 1e-300, 1e9, 1e300, 3600.0, 3600.0001, 1000.0, 1e3 + 1]),
    st.integers(min_value=-(10**30), max_value=10**30),
)
scalars = st.one_of(
    hostile_numbers,
    st.booleans(),
    st.text(max_size=8),
    st.builds(list),
    st.builds(lambda: {"a": 1}),
)


def toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return (
            "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        )
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def to_toml(d: dict) -> str:
    return "".join(f"{json.dumps(k)} = {toml_value(v)}\n" for k, v in d.items())


@st.composite
def world_texts(draw) -> str:
    d = json.loads(json.dumps(BASE_WORLD))
    for _ in range(draw(st.integers(0, 4))):
        section = draw(st.sampled_from(sorted(d)))
        if isinstance(d[section], dict):
            key = draw(st.sampled_from([*sorted(d[section]), "radius", "extra"]))
            d[section][key] = draw(st.one_of(scalars, st.lists(hostile_numbers, max_size=3)))
        elif isinstance(d[section], list):
            n = draw(st.sampled_from([0, 2, MAX_OBSTACLES + 1]))
            d[section] = [{"x": 0.3 + (i % 50) * 0.1, "y": 0.3 + (i // 50) * 0.5} for i in range(n)]
        else:
            d[section] = draw(scalars)
    if draw(st.booleans()):
        d.pop(draw(st.sampled_from(sorted(d))))
    if draw(st.integers(0, 9)) == 0:
        d["deep"] = "DEEP"
    text = to_toml(d)
    if "DEEP" in text:
        depth = draw(st.sampled_from([10, 1000, 5000]))
        text = text.replace('"DEEP"', "[" * depth + "]" * depth)
    raw = bytearray(text.encode())
    for _ in range(draw(st.integers(0, 2))):
        raw[draw(st.integers(0, len(raw) - 1))] = draw(st.integers(0, 255))
    if draw(st.booleans()):
        raw = raw[: draw(st.integers(0, len(raw)))]
    return raw.decode("utf-8", errors="replace") if draw(st.booleans()) else bytes(raw)


@examples(40)
@given(world_texts())
def test_generated_world_files(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("w") / "w.toml"
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    try:
        w = load_world(path)
    except EXPECTED:
        w = None
    if w is not None:  # what is accepted is inside every cap
        assert 0 < w.time_limit <= MAX_TIME_LIMIT and len(w.obstacles) <= MAX_OBSTACLES
    run(["worlds", path], [path])
    if w is not None and w.time_limit <= 120:  # one trial: its time is the time limit's
        out = path.with_name("o.mcap")
        run(["train", "-w", path, "-o", out, "--trials", "1", "--eval-every", "1",
             "--eval-trials", "1", "-q", "--writer", "inline"], [path])  # fmt: skip


# -- recordings ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("fuzzbase")
    p1 = d / "p1.mcap"
    record_training("E1", p1, seed=0, trials=25)
    app = d / "app.mcap"
    record_application("E2", p1, app, seed=0, trials=25)
    return {"p1": p1, "app": app}


def npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


attachment_values = st.one_of(
    st.sampled_from(
        [
            npy(np.full((3060, 9), np.nan)),
            npy(np.zeros((3060, 9), np.int8)),
            npy(np.zeros((9, 3060))),
            npy(np.full((3060, 9), -1, np.int64)),
            npy(np.array([5000, -1])),
            npy(np.zeros(0)),
            b"\x93NUMPY\x01\x00\x76\x00{'descr': '<f8', 'fortran_order': False, "
            b"'shape': (100000000000, 9), }" + b" " * 44 + b"\n",
            b"\x93NUMPY\x01\x00\x10\x00{'descr': 'O'}\n",
        ]
    ),
    st.binary(max_size=64),
)
metadata_values = st.one_of(
    st.sampled_from(
        ["{", "[]", "{}", "5", "null", '"x"', "NaN", "[1, 2]", '{"a": {}}', "[" * 3000 + "]" * 3000]
    ),  # fmt: skip
    st.text(max_size=20),
)


@st.composite
def damaged(draw, size: int) -> dict:
    kind = draw(st.sampled_from(["cut", "flip", "attachment", "metadata"]))
    if kind == "cut":
        return {"cut": draw(st.integers(0, size))}
    if kind == "flip":
        flips = draw(st.lists(st.tuples(st.integers(0, size - 1), st.integers(1, 255)),
                              min_size=1, max_size=4))  # fmt: skip
        return {"flips": flips}
    if kind == "attachment":
        name = draw(st.sampled_from(["q_final.npy", "q_initial.npy", "visits_final.npy",
                                     "visits_initial.npy", "relearn_states.npy"]))  # fmt: skip
        return {"attachments": {name: draw(attachment_values)}}
    key = draw(st.sampled_from(["config", "lineage", "world_data", "quantizer", "seed",
                                "alpha", "phase", "rs_p", "layout", "world"]))  # fmt: skip
    return {"metadata": {key: draw(metadata_values)}}


def apply(src: Path, dst: Path, change: dict) -> None:
    data = bytearray(src.read_bytes())
    if "cut" in change:
        data = data[: change["cut"]]
    for at, x in change.get("flips", []):
        data[at] ^= x
    dst.write_bytes(bytes(data))
    if "attachments" in change or "metadata" in change:
        from test_hostile import rewrite

        rewrite(src, dst, attachments=change.get("attachments"), metadata=change.get("metadata"),
                library="navlearn 0.1.0")  # fmt: skip


def episodes_of(r) -> int | None:
    return json.loads(r.stdout)["episodes"] if r.exit_code == 0 else None


@examples(14)
@given(st.data())
def test_damaged_recordings(tmp_path_factory, base, data):
    src = base["app"]
    change = data.draw(damaged(src.stat().st_size))
    d = tmp_path_factory.mktemp("r")
    rec = d / "x.mcap"
    apply(src, rec, change)
    counts = {}
    counts["inspect"] = episodes_of(run(["inspect", rec, "--json"], [rec]))
    counts["states"] = episodes_of(run(["states", rec, "--json"], [rec]))
    r = run(["rebuild", rec, "-o", d / "q.npy", "--force", "--json"], [rec])
    counts["rebuild"] = episodes_of(r)
    r = run(["view", rec, "--save", d / "v.rrd", "--force", "--json"], [rec])
    counts["view"] = json.loads(r.stdout)["episodes"] if r.exit_code == 0 else None
    run(["run", "-w", "E2", "-p", rec, "-o", d / "o.mcap", "--trials", "2", "--force", "-q",
         "--writer", "inline"], [rec])  # fmt: skip
    if LONG:
        run(["plot", "trajectories", rec, "-o", d / "t.png", "--force"], [rec])
        run(
            [
                "relearn",
                rec,
                "-o",
                d / "rl.mcap",
                "--preset",
                "paper-strict",
                "--relearn-trials",
                "1",
                "--force",
                "-q",
            ],
            [rec],
        )
    seen = {v for v in counts.values() if v is not None}
    assert len(seen) <= 1, (change, counts)  # all commands agree on how many episodes


# -- option values of every command --------------------------------------------------

bad_ints = st.sampled_from(["0", "-1", "", "nan", "1.5", "x", "-9223372036854775809",
                            "99999999999999999999999"])  # fmt: skip
bad_floats = st.sampled_from(["nan", "-nan", "inf", "-inf", "", "1e400", "-0", "2", "-1", "x",
                              "0.5", "1"])  # fmt: skip
bad_text = st.one_of(
    st.sampled_from(["", ",", " , ", "E1,,E9", "\x1b[31m", "E1\n", ":", "5:2", "-3", "a:b"]),
    st.text(max_size=12),
)


def paths(d: Path, inputs: dict[str, Path]) -> st.SearchStrategy:
    return st.sampled_from([d / "new.out", d, inputs["rec"], inputs["world"], Path("/sys/x"),
                            Path(""), d / "sub" / "deep" / "n.mcap"])  # fmt: skip


def commands(d: Path, inputs: dict[str, Path]) -> st.SearchStrategy:
    rec, world = inputs["rec"], inputs["world"]
    small = ["--trials", "2", "--eval-every", "1", "--eval-trials", "1", "-q", "--writer",
             "inline"]  # fmt: skip
    p = paths(d, inputs)
    return st.one_of(
        st.builds(
            lambda o, s, u: [
                "train",
                "-w",
                world,
                "-o",
                o,
                "--seed",
                s,
                "--until",
                u,
                "--force",
                *small,
            ],
            p,
            bad_ints,
            bad_floats,
        ),  # fmt: skip
        st.builds(
            lambda o, t: ["train", "-o", o, "--trials", t, "--eval-trials", "1", "-q"], p, bad_ints
        ),  # fmt: skip
        st.builds(lambda f, o: ["train", "--features", f, "-o", o, *small], bad_text, p),
        st.builds(
            lambda o, w: ["run", "-w", w, "-p", rec, "-o", o, "--trials", "2", "-q"], p, bad_text
        ),  # fmt: skip
        st.builds(lambda o, k: ["states", rec, "--k", k], p, bad_ints),
        st.builds(
            lambda o, a, g, t: [
                "rebuild",
                rec,
                "-o",
                o,
                "--offline",
                "--alpha",
                a,
                "--gamma",
                g,
                "--tol",
                t,
            ],
            p,
            bad_floats,
            bad_floats,
            bad_floats,
        ),  # fmt: skip
        st.builds(
            lambda o, b, r: [
                "relearn",
                rec,
                "-o",
                o,
                "--beta",
                b,
                "--rs-prev",
                r,
                "--preset",
                "paper-strict",
                "--relearn-trials",
                "0",
            ],
            p,
            bad_floats,
            bad_floats,
        ),  # fmt: skip
        st.builds(
            lambda o, w: ["adapt", "--worlds", w, "-o", o, "--learn-trials", "0"], p, bad_text
        ),  # fmt: skip
        st.builds(
            lambda o, e, s: ["view", rec, "--episodes", e, "--stride", s, "--save", o],
            p,
            bad_text,
            bad_ints,
        ),  # fmt: skip
        st.builds(
            lambda o, e: ["plot", "trajectories", rec, "--episodes", e, "-o", o], p, bad_text
        ),  # fmt: skip
        st.builds(lambda o: ["plot", "curve", rec, "-o", o, "--force"], p),
        st.builds(lambda o: ["plot", "table2", rec, "-o", o], p),
        st.builds(lambda w: ["worlds", w], bad_text),
        st.builds(lambda o, s: ["demo", "-o", o, "--seed", s], p, st.sampled_from(["-1", "x"])),
        st.builds(
            lambda o, n: ["experiment", "table2", "-o", o, "--seeds", n, "--worlds", ""],
            p,
            bad_ints,
        ),  # fmt: skip
    )


@pytest.fixture(scope="module")
def option_inputs(tmp_path_factory, base) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("opts")
    rec = d / "rec.mcap"
    rec.write_bytes(base["p1"].read_bytes())
    world = d / "w.toml"
    world.write_text(to_toml(BASE_WORLD))
    return {"rec": rec, "world": world, "dir": d, "rec_bytes": rec.read_bytes(),
            "world_bytes": world.read_bytes()}  # fmt: skip


@examples(40)
@given(st.data())
def test_option_values_of_every_command(option_inputs, data):
    d = option_inputs["dir"]
    args = data.draw(commands(d, option_inputs))
    # the files this command reads must be unchanged; a file it is only told to write
    # (``plot curve rec -o w.toml --force``) is the user's to overwrite, and is put back
    files = {option_inputs["rec"]: option_inputs["rec_bytes"],
             option_inputs["world"]: option_inputs["world_bytes"]}  # fmt: skip
    try:
        run(args, [f for f in files if reads(args, f)])
    finally:
        for f, content in files.items():
            if not f.is_file() or f.read_bytes() != content:
                f.write_bytes(content)
        for leftover in ("new.out", "new.out.npy"):
            (d / leftover).unlink(missing_ok=True)


OUTPUT_FLAGS = {"-o", "--output", "--save"}


def reads(args: list[object], path: Path) -> bool:
    """Whether ``path`` is one of the command's inputs: it appears other than as an output."""
    return any(
        a == path and (i == 0 or str(args[i - 1]) not in OUTPUT_FLAGS) for i, a in enumerate(args)
    )


def test_an_output_argument_is_not_counted_as_read(tmp_path):
    rec, world = tmp_path / "rec.mcap", tmp_path / "w.toml"
    args = ["plot", "curve", rec, "-o", world, "--force"]
    assert reads(args, rec) and not reads(args, world)
    assert reads(["train", "-w", world, "-o", world], world)


# -- memory --------------------------------------------------------------------------


# Linux keeps a process's peak memory across exec, and a child started by vfork (as
# subprocess does) takes its parent's at exec: a child of this test process would report
# at least pytest's own peak, which grows past 1 GB over the long profile. So a small
# Python forks the command and reports the command's own peak.
_MEASURE = """
import os, sys
pid = os.fork()
if pid == 0:
    os.execv(sys.executable, [sys.executable, "-m", "navlearn.cli", *sys.argv[1:]])
_, status, usage = os.wait4(pid, 0)
print(os.waitstatus_to_exitcode(status), usage.ru_maxrss)
"""


def _peak_mb(args: list[str]) -> tuple[int, float, str]:
    """Exit code, peak resident memory (MB) and stderr of one command in a child."""
    p = subprocess.run([sys.executable, "-c", _MEASURE, *args], capture_output=True, text=True,
                       env={**os.environ, "RERUN_ANALYTICS": "0"})  # fmt: skip
    rc, kb = p.stdout.split()[-2:]
    return int(rc), int(kb) / 1024, p.stderr


def test_memory_is_bounded_for_large_hostile_inputs(tmp_path, base):
    """A 100 MB world file and a 100 MB recording (a 100 MB attachment beside its
    episodes): each command stays far under 1 GB."""
    world = tmp_path / "big.toml"
    with open(world, "w") as f:
        f.write('name = "' + "x" * (100 << 20) + '"\n')
    from test_hostile import rewrite

    big = tmp_path / "big.mcap"
    rewrite(base["app"], big, attachments={"junk.npy": npy(np.zeros(100 << 17))},
            library="navlearn 0.1.0")  # fmt: skip
    assert big.stat().st_size > 100 << 20
    for args in (
        ["worlds", str(world)],
        ["train", "-w", str(world), "-o", str(tmp_path / "o.mcap")],
        ["inspect", str(big)],
        ["states", str(big)],
        ["rebuild", str(big), "-o", str(tmp_path / "q.npy")],
    ):
        rc, mb, err = _peak_mb(args)
        assert "Traceback" not in err and mb < 1000, (args, rc, mb, err)


# -- run files (issue 29): generated tables, keys and values --------------------------------


def _run_file_values() -> st.SearchStrategy:
    scalars = st.one_of(
        st.none(), st.booleans(), st.integers(-(2**70), 2**70),
        st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
    )  # fmt: skip
    return st.one_of(
        scalars,
        st.lists(scalars, max_size=4),
        st.dictionaries(st.text(max_size=6), scalars, max_size=3),
    )


def _run_files() -> st.SearchStrategy:
    from navlearn.adapt.config import AdaptConfig
    from navlearn.settings import all_sections

    tables = ["run", *(name for name, _ in all_sections(AdaptConfig)), "judgs", "kind"]
    keys = ["seed", "worlds", "noise", "beta", "k", "trials", "batch", "s_r_from", "radius",
            "use_s_u", "on", "stuck", "evaluations", "max", "drop", "after", "episodes", "by",
            "rs", "reference", "min_trials", "attempts", "x"]  # fmt: skip
    return st.dictionaries(
        st.sampled_from(tables),
        st.one_of(
            _run_file_values(),
            st.dictionaries(st.sampled_from(keys), _run_file_values(), max_size=4),
        ),
        max_size=5,
    )


def _toml(data: dict) -> str:
    """A TOML text of generated tables (values JSON-encoded; what cannot be TOML, as
    None, is left out, as a user's file could not hold it either)."""
    out = []
    for name, value in data.items():
        if isinstance(value, dict):
            out.append(f"[{json.dumps(name)}]")
            out += [f"{json.dumps(k)} = {_value(v)}" for k, v in value.items() if _value(v)]
        elif _value(value):
            out.insert(0, f"{json.dumps(name)} = {_value(value)}")
    return "\n".join(out) + "\n"


def _value(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list):
        items = [_value(x) for x in v]
        return "[" + ", ".join(items) + "]" if all(items) else ""
    if isinstance(v, dict):
        items = [f"{json.dumps(k)} = {_value(x)}" for k, x in v.items()]
        return "{" + ", ".join(items) + "}" if all(_value(x) for x in v.values()) else ""
    return json.dumps(v)


@examples(60)
@given(_run_files())
def test_generated_run_files(tmp_path_factory, data):
    """Any run file is a resolved run or one line naming the file; never a traceback."""
    from navlearn.adapt.runfile import RunFileError, read_run_file

    path = tmp_path_factory.mktemp("rf") / "run.toml"
    path.write_text(_toml(data))
    try:
        rf = read_run_file(path, "adapt")
    except RunFileError as exc:
        assert str(exc).startswith(str(path)) and "\n" not in str(exc), str(exc)
        return
    assert read_run_file(path, "adapt") == rf  # the same file, the same run
    text = rf.toml()
    again = path.with_name("again.toml")
    again.write_text(text)
    assert read_run_file(again, "adapt").config == rf.config  # printed, it reads back


# -- paths that are not files, forged values, resumed runs (issue 29) -----------------------

NOT_FILES = ["fifo", "dir", "socket", "device"]
NOT_FILE_USES = [
    ["worlds", "{p}"],
    ["train", "--world", "{p}", "--trials", "1", "-o", "{d}/o.mcap"],
    ["train", "--world", "E1", "--noise", "{p}", "--trials", "1", "-o", "{d}/o.mcap"],
    ["adapt", "--worlds", "E1,{p}", "-o", "{d}/run"],
    ["adapt", "--config", "{p}", "-o", "{d}/run"],
    ["relearn", "{p}", "-o", "{d}/o.mcap"],
    ["inspect", "{p}"],
    ["export", "{p}", "-o", "{d}/o.parquet"],
    ["repack", "{p}", "-o", "{d}/o.mcap"],
    ["rebuild", "{p}", "-o", "{d}/q.npy"],
    ["run", "--world", "E2", "--policy", "{p}", "--trials", "1", "-o", "{d}/o.mcap"],
    ["plot", "table2", "{p}", "-o", "{d}/o.png"],
    ["table", "{d}"],
    ["export", "{base}", "-o", "{p}", "--force"],
    ["repack", "{base}", "-o", "{p}", "--force"],
]


def _not_a_file(kind: str, path: Path) -> object:
    import socket
    import stat

    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "dir":
        path.mkdir()
    elif kind == "socket":
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(path))
        return s
    else:
        try:
            os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 3))  # a private /dev/null
        except PermissionError:
            pytest.skip("mknod needs root")
    return None


@examples(30)
@given(
    st.sampled_from(NOT_FILES),
    st.sampled_from(NOT_FILE_USES),
    st.sampled_from(["x.toml", "eval_P1_E1.mcap"]),
)
def test_paths_that_are_not_files(tmp_path_factory, base, kind, use, name):
    """Any use of a FIFO, folder, socket or device where a file is read or written: one
    line or a correct result, at once, and the path is what it was."""
    d = tmp_path_factory.mktemp("nf")
    path = d / name
    held = _not_a_file(kind, path)
    try:
        mode = os.stat(path).st_mode
        args = [a.format(p=path, d=d, base=base["app"]) for a in use]
        r = run(args, [base["app"]])
        if "-o" in use and use[use.index("-o") + 1] == "{p}":
            assert r.exit_code != 0, args  # never written onto
        assert os.stat(path).st_mode == mode, args
    finally:
        if held is not None:
            held.close()


FORGED_KEYS = [
    ("navlearn", "rs_p"), ("navlearn", "rs_c"), ("navlearn", "policy_label"),
    ("navlearn", "purpose"), ("navlearn", "noise"), ("navlearn", "world"),
    ("navlearn.result", "greedy_success_rate"), ("navlearn.result", "policy_success_rate"),
    ("navlearn.result", "final_success_rate"), ("navlearn.result", "policy"),
    ("navlearn.run", "toml"), ("navlearn.run", "kind"),
]  # fmt: skip
forged_values = st.one_of(
    hostile_numbers, st.booleans(), st.none(), st.text(max_size=24),
    st.lists(hostile_numbers, max_size=3), st.dictionaries(st.text(max_size=6), hostile_numbers, max_size=2),
)  # fmt: skip


@examples(40)
@given(st.sampled_from(FORGED_KEYS), forged_values, st.sampled_from(["p1", "app"]))
def test_forged_values_read_back(tmp_path_factory, base, where, value, which):
    """A recording with one forged metadata value: every reader gives one line or a
    correct result, never an internal error, and no input changes."""
    from conftest import forged

    d = tmp_path_factory.mktemp("fv")
    bad = forged(base[which], d / "bad.mcap", where[0], where[1], value)
    for args in (["inspect", bad], ["export", bad, "-o", d / "o.parquet", "--force"],
                 ["rebuild", bad, "-o", d / "q.npy", "--force"],
                 ["run", "--world", "E2", "--policy", bad, "--trials", "1", "-o", d / "r.mcap",
                  "--force"],
                 ["relearn", bad, "-o", d / "rl.mcap", "--relearn-trials", "1", "--force", "-q"]):  # fmt: skip
        run(args, [bad])


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("resume") / "run"
    r = CliRunner().invoke(main, [str(a) for a in ["adapt", *RESUME_TINY, "-o", out]])
    assert r.exit_code == 0, r.output
    return out


RESUME_TINY = (
    "--worlds E1,E2 --seed 3 --noise off --learn-trials 30 --apply-trials 20 --min-apply 10 "
    "--relearn-trials 20 --eval-trials 10 --reference rs -q --preset paper-strict"
).split()


@examples(25)
@given(st.data())
def test_a_finished_run_resumed_with_a_setting_changed(finished_run, data):
    """Any one setting given anew: the same value resumes (nothing to do), another is
    refused in one line naming it; the folder's files never change."""
    import tomllib

    from navlearn.adapt.runfile import resolve

    tables = resolve("adapt", preset_name="paper-strict").tables()
    keys = [(t, k) for t, table in tables.items() if t != "run" for k in table]
    section, key = data.draw(st.sampled_from(keys))
    value = data.draw(forged_values)
    text = json.dumps(value) if not isinstance(value, float) or math.isfinite(value) else "nan"
    files = sorted(p for p in finished_run.iterdir())
    r = run(["adapt", *RESUME_TINY, "-o", finished_run, "--set", f"{section}.{key}={text}"], files)
    printed = tomllib.loads((finished_run / "run.toml").read_text())
    if r.exit_code == 1 and "differs" in r.stderr:
        assert f"{section}.{key} differs" in r.stderr or f"[{section}]" in r.stderr, r.stderr
    elif r.exit_code == 0:
        assert printed[section].get(key) is not None  # the same value: the run stands
