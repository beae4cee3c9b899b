"""Shared fixtures and helpers for the navlearn test suite."""

from __future__ import annotations

import os

os.environ["RERUN_ANALYTICS"] = "0"  # never phone home from a test run

import subprocess  # noqa: E402
import sys  # noqa: E402
from collections.abc import Callable, Iterable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import TYPE_CHECKING, Any  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from navlearn.sim.world import BUILTIN_WORLDS, Circle, StartRegion, World, load_world  # noqa: E402

if TYPE_CHECKING:
    from click.testing import Result

    from navlearn.adapt.config import AdaptConfig

# -- helpers the test files import (``from conftest import ...``) --------------------------


def cli(*args: object) -> Result:
    """Run navlearn's command line in this process (click's runner): faster than a
    subprocess, and an exception that escapes the command is kept, not printed."""
    from click.testing import CliRunner

    from navlearn.cli.app import main

    return CliRunner().invoke(main, [str(a) for a in args], env={"RERUN_ANALYTICS": "0"})


def cli_process(*args: object, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run navlearn's command line in a fresh interpreter."""
    return subprocess.run(
        [sys.executable, "-m", "navlearn.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "RERUN_ANALYTICS": "0"},
    )


def no_traceback(r: Result | subprocess.CompletedProcess) -> None:
    """No exception escaped the command (of ``cli``) and no traceback was printed."""
    if not isinstance(r, subprocess.CompletedProcess):
        assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert "Traceback" not in r.stdout + r.stderr, r.stderr


def one_line_error(r: Result | subprocess.CompletedProcess) -> str:
    """The command (of ``cli`` or ``cli_process``) failed with exactly one line on stderr,
    ``navlearn: error: ...``, and no traceback; that line."""
    if isinstance(r, subprocess.CompletedProcess):
        assert r.returncode != 0, r.stdout
    else:
        assert r.exit_code != 0, r.output
        assert isinstance(r.exception, SystemExit), repr(r.exception)
    no_traceback(r)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("navlearn: error: "), lines[0]
    return lines[0]


def budgets(
    learn: int, apply: int, min_apply: int, relearn: int, evals: int, **relearn_kw: object
) -> AdaptConfig:
    """The paper's loop with no extension (``paper-strict``) on tiny budgets: learning,
    application (at least ``min_apply``), relearning and evaluation trials."""
    from dataclasses import replace

    from navlearn.adapt.config import (
        AdaptConfig,
        Evaluations,
        FirstWorld,
        Monitoring,
        RelearnConfig,
    )

    return AdaptConfig(
        learn=FirstWorld(trials=learn),
        monitor=Monitoring(apply_trials=apply, min_apply=min_apply),
        evaluation=Evaluations(trials=evals),
        relearn=replace(RelearnConfig(), trials=relearn, **relearn_kw),
    )


def forged(src: Path, dst: Path, record: str, key: str, value: object) -> Path:
    """``src`` written again by another MCAP writer with one value of one metadata record
    replaced (JSON-encoded, as navlearn writes its values)."""
    import json

    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    with open(src, "rb") as f:
        records = list(StreamReader(f, skip_magic=False).records)
    with open(dst, "wb") as out:
        w = Writer(out)
        w.start(profile="", library="forger")
        for r in records:
            kind = type(r).__name__
            if kind == "Metadata":
                meta = dict(r.metadata)
                if r.name == record:
                    meta[key] = json.dumps(value)
                w.add_metadata(r.name, meta)
            elif kind == "Schema":
                w.register_schema(r.name, r.encoding, r.data)
            elif kind == "Channel":
                w.register_channel(r.topic, r.message_encoding, r.schema_id, dict(r.metadata))
            elif kind == "Message":
                w.add_message(r.channel_id, r.log_time, r.data, r.publish_time, r.sequence)
            elif kind == "Attachment":
                w.add_attachment(r.log_time, r.create_time, r.name, r.media_type, r.data)
        w.finish()
    return dst


def tweak(config: Any, **tables: Any) -> Any:
    """``config`` with run-file tables over it (``cycles={"max": 3}``; None turns an
    extension off, ``{}`` on), as ``--config`` would give it."""
    from navlearn.settings import from_tables

    return from_tables(type(config), tables, config)


def reference_replay(
    q0: np.ndarray, transitions: Iterable, alpha: float, gamma: float
) -> np.ndarray:
    """The Q-learning rule written out here, not taken from navlearn: from ``q0`` through
    each (s, a, r, s', terminated) in order, Q <- (1-a) Q + a (r + g max Q(s')), with no
    bootstrap from a terminal state."""
    q = np.array(q0, dtype=np.float64, copy=True)
    for s, a, r, s2, terminated in transitions:
        target = r if terminated else r + gamma * float(np.max(q[s2]))
        q[s, a] = (1.0 - alpha) * q[s, a] + alpha * target
    return q


def learned_transitions(decisions: Iterable[dict]) -> list[tuple[int, int, float, int, bool]]:
    """(s, a, r, s', terminated) of each learned decision, in the order given; a decision is
    a dict with state, action, reward, next_state, terminated and learned."""
    return [
        (d["state"], d["action"], d["reward"], d["next_state"], d["terminated"])
        for d in decisions
        if d["learned"]
    ]


def make_crowded_world(seed: int = 7, n: int = 30, size: float = 6.0) -> World:
    """A field packed with ``n`` non-overlapping circles of mixed radii (target first)."""
    rng = np.random.default_rng(seed)
    circles: list[Circle] = []
    while len(circles) < n + 1:
        r = float(rng.uniform(0.1, 0.45))
        x, y = (float(v) for v in rng.uniform(r, size - r, 2))
        if all(np.hypot(x - c.x, y - c.y) >= r + c.radius + 0.05 for c in circles):
            circles.append(Circle(x, y, r))
    start = StartRegion((0.0, size), (0.0, size), (0.0, 360.0))
    return World("crowded", size, size, circles[0], tuple(circles[1:]), start)


@pytest.fixture(scope="session")
def crowded_world() -> World:
    """A 6 x 6 m field with 30 obstacles of radius 0.1-0.45 m and a target, all apart."""
    return make_crowded_world()


@pytest.fixture(scope="session")
def builtin_worlds() -> dict[str, World]:
    return {name: load_world(name) for name in BUILTIN_WORLDS}


@pytest.fixture
def write_toml(tmp_path: Path) -> Callable[..., Path]:
    """Write a world file into the test's temporary directory and return its path."""

    def write(text: str, name: str = "world.toml") -> Path:
        path = tmp_path / name
        path.write_text(text, encoding="utf-8")
        return path

    return write


@pytest.fixture(scope="session")
def small_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Every kind of recording navlearn writes, tiny: a training run in E1, its policy
    applied in E2 (with a collision), and the relearning run made from that application."""
    from navlearn.adapt.relearn import RelearnConfig, relearn, relearn_config
    from navlearn.learn.learner import LearnConfig
    from navlearn.learn.runs import record_application, record_training

    d = tmp_path_factory.mktemp("small_runs")
    train = d / "train_e1.mcap"
    record_training(
        world="E1", out=train, trials=30, config=LearnConfig(eval_every=15, eval_trials=10)
    )
    app = d / "p1_e2.mcap"
    for seed in range(20):  # a P1 that collides in E2, so that S_r is not empty
        a = record_application("E2", train, app, trials=12, seed=seed, force=True)
        if a.outcomes["COLLIDED"]:
            break
    assert a.outcomes["COLLIDED"], "no seed gave a collision of P1 in E2"
    from navlearn.codes import Mode
    from navlearn.replay.reader import open_recording

    rel = d / "p2_e2.mcap"
    cfg = relearn_config(LearnConfig(eval_every=10, eval_trials=10))
    for seed in range(2, 12):  # a relearning that meets S_r, so it has both kinds of mode
        relearn(app, rel, RelearnConfig(trials=20, batch=10), learn=cfg, seed=seed, force=True)
        modes = {int(k) for e in open_recording(rel).episodes() for k in e.modes}
        if modes - {Mode.POLICY}:
            break
    assert modes - {Mode.POLICY}, "no seed's relearning met a state of S_r"
    return {"train": train, "app": app, "relearn": rel}


# -- the fast subset: ``python -m pytest -m "not slow"`` ------------------------------------
# Integration tests are marked slow where they are written: a whole module with
# ``pytestmark = pytest.mark.slow`` (those that drive the command line, a browser, Node,
# Ray or sweeps), a single test with ``@pytest.mark.slow``. One rule stays here: a test
# that uses a fixture recording real runs is slow too, wherever it is.
SLOW_FIXTURES = {"changed", "exported", "lineage", "noisy_run", "recs", "runs", "small_runs"}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
