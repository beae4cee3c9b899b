"""What recording every decision to MCAP costs (issue 3): time, bytes, durability.

(a) overhead: the same training run (same seed, same trials, E1,
    ``LearnConfig(eval_every=10**9, eval_trials=1)`` so that greedy evaluation does not
    dominate: the one evaluation ``train`` runs at its last trial has a single trial) with
    and without the :class:`navlearn.record.recorder.Recorder`, attached exactly as
    ``navlearn.learn.runs.record_training`` does it (``Recorder(make_env(...))``), interleaved
    repeat by repeat. Times are end to end: the recorded run includes opening the file,
    the initial attachments and ``Recorder.finish`` (final attachments, summary, fsync).
    Reported: decisions/s of each and the cost ratio 1 - rec/plain (target <= 25 %).
(b) size: bytes per recorded decision with the default compression (zstd, one chunk per
    episode), with and without the fixed-size attachments (q/visits tables of 3060 x 9
    float64/int64, four of them), and the raw (uncompressed) message bytes per decision
    of each topic, read with the ``mcap`` library. Measured on every recording this
    script writes; the figure that matters is the one of full training runs from (c).
(c) wall time of ``navlearn train --world E1 --until 0.9 -o ...`` (the command line,
    recording on, default evaluation: 500 trials every 500), pinned to one core with
    ``taskset``, for a few seeds: median and range.
(d) fsync per episode (``Recorder(durable=True)``) against the default flush to the OS,
    same run, interleaved: the time ratio.
(f) where the recording time goes (``--breakdown``), in microseconds per decision, each
    part of ``Recorder._end_episode`` timed alone on the episodes of the (a) recording:
    the columns from the readings, the columnar encoding of the six decision topics
    (``navlearn.record.pbcolumns``), zstd, the ``/episode`` message; and, for comparison, the
    six protobuf objects a decision that the Recorder serialised before; set against the
    measured cost 1/rec - 1/plain of (a); and the writer process's work a decision with
    each codec (``--codec``: ``Recorder(codec=...)``), set against a plain decision.
(e) layout ablation, for the reasons in ``navlearn/record/recorder.py``: the largest recording
    rewritten message for message with the mcap library's Writer in other layouts (with
    per-message indexes; one 4 MiB chunk for many episodes instead of two chunks per
    episode; lz4 and no compression), bytes per decision of each.
(g) this Recorder against earlier commits' (``--against REV ...``), in one process: each
    commit's package is extracted with ``git archive`` and imported beside this one, and
    every repeat runs plain and each Recorder, in an order rotated from repeat to repeat,
    so all meet the same machine speed.

Reproduce (from the repository root; about 12 minutes on a shared 2-core machine):

    python tools/bench_recording.py --trials 1500 --repeats 5 \
        --until-seeds 0 1 2 --durable-trials 1000 --durable-repeats 3 --ablation --breakdown
    python tools/bench_recording.py --json ...   # machine-readable
    python tools/bench_recording.py --repeats 9 --until-seeds \
        --durable-repeats 0 --against 5b909ff                   # (a) and (g) only
"""

from __future__ import annotations

import argparse
import functools
import importlib
import io
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tarfile
import time
from pathlib import Path
from typing import Any

from navlearn.learn.learner import LearnConfig, make_env, train
from navlearn.learn.qlearning import new_q, new_visits
from navlearn.learn.runs import initial_attachments, run_metadata
from navlearn.record.recorder import Recorder
from navlearn.sim.world import load_world
from navlearn.state.quantizer import default_spec

TARGET_COST = 0.25  # recording may cost at most 25 % of the decision rate
TARGET_BYTES = 150  # bytes per recorded decision
# an MCAP Message record: opcode (1) + length (8) + channel (2) + sequence (4) + 2 times (16)
MESSAGE_RECORD_OVERHEAD = 31


# the CPUs a writer process (Recorder(writer="process")) is pinned to; None: as inherited
WRITER_CPUS: set[int] | None = None


def pin_to_one_core(cpu: int | None, writer_cpus: str) -> str:
    """Pin this process to one CPU, and choose the writer process's CPUs (``spare``: the
    others this process could use; ``same``: this one); what was done, for the report."""
    global WRITER_CPUS
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (no sched_setaffinity)"
    allowed = os.sched_getaffinity(0)
    cpu = min(allowed) if cpu is None else cpu
    os.sched_setaffinity(0, {cpu})
    WRITER_CPUS = (allowed - {cpu}) or {cpu} if writer_cpus == "spare" else {cpu}
    return f"pinned to CPU {cpu}; a writer process on {sorted(WRITER_CPUS)}"


def one_run(
    world: str,
    seed: int,
    trials: int,
    out: Path | None,
    durable: bool | None = None,
    recorder_cls: type = Recorder,
    writer: str = "auto",
    codec: str = "columns",
) -> dict[str, Any]:
    """One training run, recorded to ``out`` (or not, when ``out`` is None).

    ``durable=None`` builds the Recorder as ``record_training`` does (what ``navlearn
    train`` does, with ``writer``, by default ``auto`` as there: a writer process when
    there are two CPUs, pinned to :data:`WRITER_CPUS`), with ``codec``
    (``Recorder(codec=...)``); True/False builds it with that ``durable``, inline, and
    so is ``recorder_cls`` (another commit's Recorder, see :func:`recorder_at`).
    """
    if recorder_cls is not Recorder and durable is None:
        durable = False  # another commit's Recorder, or this one with other options
    w = load_world(world)
    spec = default_spec()
    config = LearnConfig(eval_every=10**9, eval_trials=1)
    q0, v0 = new_q(spec.n_states), new_visits(spec.n_states)
    rec: Any = None
    t0 = time.perf_counter()
    c0 = time.process_time()
    if out is not None:
        meta = run_metadata("learning", w, seed, config, spec, trials=trials)
        env, atts = make_env(w, spec, config), initial_attachments(q0, v0)
        if durable is None:  # as record_training builds it, with this writer and codec
            rec = Recorder(env, out, metadata=meta, attachments=atts, force=True,
                           writer=writer, codec=codec)  # fmt: skip
        else:
            rec = recorder_cls(env, out, metadata=meta, attachments=atts, force=True,
                               durable=durable)  # fmt: skip
        if getattr(rec, "writer_pid", None) is not None and WRITER_CPUS is not None:
            os.sched_setaffinity(rec.writer_pid, WRITER_CPUS)
    res = train(
        w,
        spec=spec,
        config=config,
        seed=seed,
        trials=trials,
        q_init=q0,
        visits_init=v0,
        env=rec,
    )
    if rec is not None:
        rec.finish(
            attachments={"q_final.npy": res.q, "visits_final.npy": res.visits},
            result={"trials": res.trials, "decisions": res.decisions},
        )
    seconds = time.perf_counter() - t0
    cpu = time.process_time() - c0
    return {
        "seconds": seconds,
        "cpu_seconds": cpu,
        "decisions_per_cpu_s": res.decisions / cpu,
        "train_seconds": res.wall_time,
        "decisions": res.decisions,
        "decisions_per_s": res.decisions / seconds,
    }


def overhead(
    world: str,
    seed: int,
    trials: int,
    repeats: int,
    work: Path,
    writer: str,
    codec: str = "columns",
) -> dict[str, Any]:
    """(a): plain and recorded runs of the same training, interleaved."""
    one_run(world, seed, min(trials, 200), None)  # warm-up: imports, caches
    one_run(world, seed, min(trials, 200), work / "warmup.mcap", writer=writer, codec=codec)
    plain: list[float] = []
    rec: list[float] = []
    plain_cpu: list[float] = []
    rec_cpu: list[float] = []
    decisions = set()
    path = work / f"overhead_{world}_s{seed}.mcap"
    for r in range(repeats):
        # alternate which goes first, so a drift in machine speed hits both
        order = ("plain", "rec") if r % 2 == 0 else ("rec", "plain")
        for kind in order:
            out = None if kind == "plain" else path
            x = one_run(world, seed, trials, out, writer=writer, codec=codec)
            (plain if kind == "plain" else rec).append(x["decisions_per_s"])
            (plain_cpu if kind == "plain" else rec_cpu).append(x["decisions_per_cpu_s"])
            decisions.add(x["decisions"])
    assert len(decisions) == 1, f"recording changed the run: decisions {decisions}"
    p, q = statistics.median(plain), statistics.median(rec)
    # the cost ratio within each repeat too, since machine speed drifts between repeats
    per_repeat = [1 - b / a for a, b in zip(plain, rec, strict=True)]
    return {
        "world": world,
        "seed": seed,
        "trials": trials,
        "repeats": repeats,
        "writer": writer,
        "decisions": decisions.pop(),
        "plain_decisions_per_s": plain,
        "recorded_decisions_per_s": rec,
        "plain_median": p,
        "recorded_median": q,
        "cost": 1 - q / p,
        "cost_per_repeat": per_repeat,
        "cost_per_repeat_median": statistics.median(per_repeat),
        # the same per CPU-second of this process: less sensitive to other tenants
        "plain_decisions_per_cpu_s": plain_cpu,
        "recorded_decisions_per_cpu_s": rec_cpu,
        "cost_cpu": 1 - statistics.median(rec_cpu) / statistics.median(plain_cpu),
        "file": str(path),
    }


def sizes(path: Path) -> dict[str, Any]:
    """(b): bytes per decision with and without attachments, and per topic (raw)."""
    from mcap.reader import make_reader

    size = path.stat().st_size
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, f"{path}: no summary section"
        att_bytes = sum(a.length for a in summary.attachment_indexes)
        chunk_c = sum(c.compressed_size for c in summary.chunk_indexes)
        chunk_u = sum(c.uncompressed_size for c in summary.chunk_indexes)
        n_chunks = len(summary.chunk_indexes)
        topic_bytes: dict[str, int] = {}
        topic_count: dict[str, int] = {}
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            t = channel.topic
            topic_bytes[t] = topic_bytes.get(t, 0) + len(message.data)
            topic_count[t] = topic_count.get(t, 0) + 1
    decisions = topic_count.get("/action", 0)
    per_topic = {
        t: {
            "messages": topic_count[t],
            "payload_bytes_per_decision": topic_bytes[t] / decisions,
            "record_bytes_per_decision": (topic_bytes[t] + MESSAGE_RECORD_OVERHEAD * topic_count[t])
            / decisions,
        }
        for t in sorted(topic_bytes)
    }
    return {
        "file": str(path),
        "file_bytes": size,
        "decisions": decisions,
        "episodes": topic_count.get("/episode", 0),
        "attachment_bytes": att_bytes,
        "bytes_per_decision": size / decisions,
        "bytes_per_decision_without_attachments": (size - att_bytes) / decisions,
        "chunks": n_chunks,
        "chunk_compressed_bytes": chunk_c,
        "chunk_uncompressed_bytes": chunk_u,
        "compression_ratio": chunk_u / chunk_c,
        "raw_payload_bytes_per_decision": sum(topic_bytes.values()) / decisions,
        "per_topic": per_topic,
    }


def until_runs(world: str, seeds: list[int], until: float, cpu: int | None, work: Path):
    """(c): the command line's wall time to the first evaluation >= ``until``."""
    exe = Path(sys.executable).with_name("navlearn")
    cmd0 = [str(exe)] if exe.exists() else [shutil.which("navlearn") or "navlearn"]
    pin: list[str] = []
    if shutil.which("taskset"):
        c = min(os.sched_getaffinity(0)) if cpu is None else cpu
        pin = ["taskset", "-c", str(c)]
    rows = []
    for seed in seeds:
        out = work / f"until_{world}_s{seed}.mcap"
        cmd = (
            pin
            + cmd0
            + [
                "train",
                "--world",
                world,
                "--until",
                str(until),
                "--seed",
                str(seed),
                "-o",
                str(out),
                "--force",
                "--json",
                "--quiet",
            ]
        )
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=True)
        wall = time.perf_counter() - t0
        s = json.loads(proc.stdout)
        rows.append(
            {
                "seed": seed,
                "wall_seconds": wall,
                "train_seconds": s["wall_time"],
                "trials": s["trials"],
                "decisions": s["decisions"],
                "greedy_success_rate": s["greedy_success_rate"],
                "file": str(out),
                "command": " ".join(cmd),
            }
        )
    walls = [r["wall_seconds"] for r in rows]
    return {
        "world": world,
        "until": until,
        "pinned": " ".join(pin) or "not pinned",
        "runs": rows,
        "median_wall_seconds": statistics.median(walls),
        "min_wall_seconds": min(walls),
        "max_wall_seconds": max(walls),
    }


def durability(world: str, seed: int, trials: int, repeats: int, work: Path) -> dict[str, Any]:
    """(d): durable=True (fsync per episode) against durable=False, interleaved."""
    fast: list[float] = []
    slow: list[float] = []
    for r in range(repeats):
        order = (False, True) if r % 2 == 0 else (True, False)
        for durable in order:
            x = one_run(world, seed, trials, work / f"durable_{durable}.mcap", durable=durable)
            (slow if durable else fast).append(x["seconds"])
    ratios = [b / a for a, b in zip(fast, slow, strict=True)]
    return {
        "trials": trials,
        "repeats": repeats,
        "flush_seconds": fast,
        "fsync_seconds": slow,
        "ratio_per_repeat": ratios,
        "ratio_median": statistics.median(ratios),
    }


def breakdown(path: Path, repeats: int = 3) -> dict[str, float]:
    """(f): microseconds per decision of the parts of recording an episode at its end.

    The episodes of ``path`` are read back (sensors included) and turned into the
    readings and decisions the Recorder holds when an episode ends; each part of
    ``Recorder._end_episode`` is then timed alone over all of them: the columns, the
    columnar encoding of the six decision topics (``navlearn.record.pbcolumns``), zstd, and the
    ``/episode`` message. For comparison, the per-message path the Recorder used before
    (six protobuf objects serialised a decision) on the same values.
    """
    import math

    import numpy as np
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan

    from navlearn.record import messages as m
    from navlearn.record.decision_codec import (
        DECISION_TOPICS,
        FLOAT_COLUMNS,
        INT_COLUMNS,
        decision_template,
    )
    from navlearn.record.episode_file import decision_columns, episode_rows
    from navlearn.record.mcap_writer import zstd_compressor
    from navlearn.replay.reader import open_recording
    from navlearn.sim.env import Reading

    episodes = []
    for ep in open_recording(path).episodes(sensors=True):
        cam = ep.camera
        readings = [
            Reading(float(ep.t[i] - ep.t[0]), tuple(ep.pose[i]), tuple(ep.sonar[i]),
                    bool(cam[i, 0]), float(cam[i, 1]), float(cam[i, 2]), int(cam[i, 3]),
                    int(ep.states[i]))
            for i in range(ep.steps)
        ]  # fmt: skip
        readings.append(
            Reading(readings[-1].t + 0.2, ep.end_pose, readings[-1].sonar, False, 0.0, 0.0, 1,
                    int(ep.next_states[-1]))
        )  # fmt: skip
        decisions = [
            (int(a), int(mo), bool(le), 1, float(r))
            for a, mo, le, r in zip(ep.actions, ep.modes, ep.learned, ep.rewards, strict=True)
        ]
        episodes.append((ep.index, readings, decisions))
    decisions_total = sum(len(d) for _, _, d in episodes)
    template = decision_template({t: i + 1 for i, t in enumerate(DECISION_TOPICS)})
    rows = [episode_rows(r, d) for _, r, d in episodes]
    columns = [
        decision_columns(a, b, 0, i) for (i, _, _), (a, b) in zip(episodes, rows, strict=True)
    ]
    raws = [template.encode(a, b) for a, b in columns]
    zstd = zstd_compressor()

    def columns_pass() -> None:
        for i, r, d in episodes:
            a, b = episode_rows(r, d)
            decision_columns(a, b, 0, i)

    def encode_pass() -> None:
        for a, b in columns:
            template.encode(a, b)

    def zstd_pass() -> None:
        for raw in raws:
            zstd.compress(raw)

    I = {c: k for k, c in enumerate(INT_COLUMNS)}  # noqa: E741
    F = {c: k for k, c in enumerate(FLOAT_COLUMNS)}

    def episode_pass() -> None:
        for (i, r, d), (a, b) in zip(episodes, columns, strict=True):
            m.Episode(
                index=i, world="E1", steps=len(d), states=a[:, I["state"]].tolist(),
                actions=a[:, I["action"]].tolist(), modes=a[:, I["mode"]].tolist(),
                learned=a[:, I["learned"]].astype(bool).tolist(), rewards=b[:, F["reward"]].tolist(),
                final_state=r[-1].state, terminated=True,
            ).SerializeToString()  # fmt: skip

    scan = LaserScan(frame_id="robot", start_angle=0.0, end_angle=2 * math.pi * 11 / 12)
    scan.pose.orientation.w = 1.0
    tf = FrameTransform(parent_frame_id="world", child_frame_id="robot")

    def per_message_pass() -> None:  # the Recorder before pbcolumns, on the same values
        for ep, readings, decisions in episodes:
            for st, (r0, dec) in enumerate(zip(readings, decisions, strict=False)):
                t0 = int(round(r0.t * 1e9))
                sec, nanos = divmod(t0, 1_000_000_000)
                scan.timestamp.seconds, scan.timestamp.nanos = sec, nanos
                scan.ranges[:] = np.asarray(r0.sonar, np.float32).tolist()
                scan.SerializeToString()
                m.Camera(episode=ep, step=st, visible=r0.visible, g_x=r0.g_x, g_h=r0.g_h,
                         side=r0.side).SerializeToString()  # fmt: skip
                tf.timestamp.seconds, tf.timestamp.nanos = sec, nanos
                tf.translation.x, tf.translation.y = r0.pose[0], r0.pose[1]
                tf.rotation.z = math.sin(r0.pose[2] / 2)
                tf.rotation.w = math.cos(r0.pose[2] / 2)
                tf.SerializeToString()
                m.State(episode=ep, step=st, index=r0.state).SerializeToString()
                m.Action(episode=ep, step=st, index=dec[0], mode=dec[1]).SerializeToString()
                m.Reward(episode=ep, step=st, reward=dec[4], next_state=r0.state,
                         learned=dec[2], ticks=dec[3]).SerializeToString()  # fmt: skip

    out: dict[str, float] = {"decisions": decisions_total, "episodes": len(episodes)}
    for name, fn in (
        ("columns", columns_pass),
        ("encode_6_topics", encode_pass),
        ("zstd", zstd_pass),
        ("episode_message", episode_pass),
        ("before_per_message_protobuf", per_message_pass),
    ):
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        out[name + "_us_per_decision"] = statistics.median(ts) / decisions_total * 1e6
    out.update(writer_work(rows, episodes, repeats))
    return out


def writer_work(rows: list, episodes: list, repeats: int) -> dict[str, float]:
    """What the writer process does per decision with each codec: ``EpisodeFile.episode``
    (columns, the codec, the message index, zstd, the /episode message) on the episodes
    of (f), to /dev/null, CPU time (us a decision). With a writer process the training
    process does not wait only while this stays under its own time a decision."""
    import numpy as np

    from navlearn.record.decision_codec import CODECS
    from navlearn.record.episode_file import EpisodeEnd, EpisodeFile

    ends = [
        EpisodeEnd(i, 0, 1, False, True, 0, int(np.sum(d[:, 3]))) for (i, _, _), (_, d) in
        zip(episodes, rows, strict=True)
    ]  # fmt: skip
    n = sum(len(d) for _, d in rows)
    out = {}
    for codec in CODECS:
        ts = []
        for _ in range(repeats):
            with open(os.devnull, "wb") as sink:
                ef = EpisodeFile(sink, metadata={}, attachments={}, scene=b"", world="E1",
                                 codec=codec)  # fmt: skip
                c0 = time.process_time()
                for (r, d), end in zip(rows, ends, strict=True):
                    ef.episode(r, d, end)
                ts.append(time.process_time() - c0)
        out[f"writer_{codec}_us_per_decision"] = statistics.median(ts) / n * 1e6
    return out


def recorder_at(rev: str, work: Path) -> type:
    """The Recorder of navlearn as of git revision ``rev``, imported beside this code.

    ``git archive`` extracts that commit's package under ``work/packages`` as
    ``navlearn_<rev>`` (its imports of itself renamed), so both recorders run in one
    process against the same simulator, which is what (g) compares.
    """
    root = Path(__file__).resolve().parent.parent
    git = ["git", "-C", str(root)]
    short = subprocess.run(
        [*git, "rev-parse", "--short", rev], capture_output=True, text=True, check=True
    ).stdout.strip()
    name = f"navlearn_{short}"
    dest = work / "packages"
    if not (dest / name).exists():
        tmp = dest / f"{name}.partial"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        archive = subprocess.run(
            [*git, "archive", short, "navlearn"], capture_output=True, check=True
        )
        with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
            tar.extractall(tmp, filter="data")
        for f in (tmp / "navlearn").rglob("*.py"):
            text = re.sub(
                r"^(\s*)(from|import) navlearn\b", rf"\1\2 {name}", f.read_text(), flags=re.M
            )
            f.write_text(text)
        (tmp / "navlearn").rename(dest / name)
        tmp.rmdir()
    if str(dest) not in sys.path:
        sys.path.insert(0, str(dest))
    try:  # the layout since issue 15's subpackages, then the flat one before it
        return importlib.import_module(f"{name}.record.recorder").Recorder
    except ModuleNotFoundError:
        return importlib.import_module(f"{name}.recording").Recorder


def against(
    world: str, seed: int, trials: int, repeats: int, work: Path, revs: list[str]
) -> dict[str, Any]:
    """(g): this code's Recorder (inline and with a writer process) and those of ``revs``
    (inline), against plain runs, in one process.

    Repeat by repeat: a plain run and one recorded run with each Recorder, the order
    rotated each repeat (a run's place in the repeat was measured to matter by a few us
    a decision), so that every Recorder meets the same drift of machine speed.
    """
    variants: dict[str, tuple[Any, str] | None] = {
        "plain": None,
        "this code, inline": (Recorder, "inline"),
        "this code, writer process": (Recorder, "process"),
        # the compact layout (no message indexes, issue 17), with the same code
        "this code, compact, inline": (
            functools.partial(Recorder, message_indexes=False, writer="inline"),
            "inline",
        ),
        "this code, compact, writer process": (
            functools.partial(Recorder, message_indexes=False, writer="process"),
            "process",
        ),
    }
    variants.update({rev: (recorder_at(rev, work), "inline") for rev in revs})
    us: dict[str, list[float]] = {k: [] for k in variants}
    path = work / "against.mcap"
    order = list(variants.items())
    for r in range(repeats):
        k = r % len(order)
        for name, v in order[k:] + order[:k]:
            if v is None:
                x = one_run(world, seed, trials, None)
            elif v[0] is Recorder:
                x = one_run(world, seed, trials, path, writer=v[1])
            else:
                x = one_run(world, seed, trials, path, recorder_cls=v[0])
            us[name].append(1e6 / x["decisions_per_s"])
    plain = statistics.median(us["plain"])
    rows = {}
    for name, v in us.items():
        per_repeat = [1 - p / r for p, r in zip(us["plain"], v, strict=True)]
        rows[name] = {
            "us_per_decision": v,
            "median_us_per_decision": statistics.median(v),
            "cost": 1 - plain / statistics.median(v),
            "cost_per_repeat_median": statistics.median(per_repeat),
        }
    return {"world": world, "seed": seed, "trials": trials, "repeats": repeats, "runs": rows}


LAYOUTS = {
    # name: (compression, one chunk per episode part, per-message indexes)
    "as recorded (rewritten): zstd, episode chunks, no message index": ("zstd", True, False),
    "zstd, episode chunks, message indexes": ("zstd", True, True),
    "zstd, 4 MiB chunks, no message index": ("zstd", False, False),
    "zstd, 4 MiB chunks, message indexes (mcap default)": ("zstd", False, True),
    "lz4, episode chunks, no message index": ("lz4", True, False),
    "none, episode chunks, no message index": ("none", True, False),
}


def rewrite(src: Path, dst: Path, compression: str, episode_chunks: bool, msg_index: bool):
    """Copy every record of ``src`` into ``dst`` in another layout; its size in bytes."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, IndexType, Writer

    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[
        compression
    ]
    index = IndexType.CHUNK | IndexType.ATTACHMENT | IndexType.METADATA
    if msg_index:
        index |= IndexType.MESSAGE
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        w = Writer(g, compression=comp, chunk_size=1 << 22, index_types=index)
        w.start(profile="navlearn", library="bench_recording rewrite")
        sids = {
            sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()
        }
        cids = {
            cid: w.register_channel(
                c.topic, c.message_encoding, sids.get(c.schema_id, 0), dict(c.metadata)
            )
            for cid, c in summary.channels.items()
        }
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        atts = list(reader.iter_attachments())
        for a in atts[:2]:  # the initial tables, written first as the Recorder does
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            episode = channel.topic == "/episode"
            if episode and episode_chunks:
                w.flush()  # the decisions of the episode are one chunk
            w.add_message(cids[channel.id], message.log_time, message.data, message.publish_time)
            if episode and episode_chunks:
                w.flush()  # and its /episode message another
        for a in atts[2:]:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        w.finish()
    return dst.stat().st_size


def ablation(src: Path, work: Path, decisions: int, att_bytes: int) -> list[dict[str, Any]]:
    rows = []
    for name, (comp, per_ep, idx) in LAYOUTS.items():
        dst = work / f"ablation_{len(rows)}.mcap"
        size = rewrite(src, dst, comp, per_ep, idx)
        rows.append(
            {
                "layout": name,
                "file_bytes": size,
                "bytes_per_decision": size / decisions,
                "bytes_per_decision_without_attachments": (size - att_bytes) / decisions,
            }
        )
        dst.unlink()
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--world", default="E1")
    parser.add_argument("--seed", type=int, default=0, help="seed of the (a) and (d) runs")
    parser.add_argument("--trials", type=int, default=1500, help="(a) trials per run")
    parser.add_argument("--repeats", type=int, default=5, help="(a) interleaved repeats")
    parser.add_argument(
        "--until-seeds", type=int, nargs="*", default=[0, 1, 2], help="(c) seeds (none: skip)"
    )
    parser.add_argument("--until", type=float, default=0.9, help="(c) target greedy rate")
    parser.add_argument("--durable-trials", type=int, default=1000, help="(d) trials per run")
    parser.add_argument("--durable-repeats", type=int, default=3, help="(d) repeats (0: skip)")
    parser.add_argument("--ablation", action="store_true", help="(e) rewrite in other layouts")
    parser.add_argument("--breakdown", action="store_true", help="(f) where the time goes")
    parser.add_argument(
        "--against",
        nargs="*",
        metavar="REV",
        default=None,
        help="(g) this Recorder, inline and with a writer process, against plain runs and "
        "the Recorders of these git revisions (none: only this code's), in one process",
    )
    parser.add_argument("--cpu", type=int, default=None, help="CPU to pin to (default: lowest)")
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one CPU")
    parser.add_argument(
        "--writer",
        choices=["auto", "inline", "process"],
        default="auto",
        help="(a)'s Recorder writer; auto: as navlearn train resolves it before pinning",
    )
    parser.add_argument(
        "--codec",
        choices=["columns", "protobuf"],
        default="columns",
        help="(a)'s Recorder codec: column-wise (the default) or SerializeToString (reference)",
    )
    parser.add_argument(
        "--writer-cpus",
        choices=["spare", "same"],
        default="spare",
        help="pin a writer process to the other CPUs (spare) or to this one (same)",
    )
    parser.add_argument(
        "--dir", type=Path, default=Path("recordings/bench_recording"), help="where files go"
    )
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args(argv)
    if args.trials <= 0 or args.repeats <= 0:
        parser.error("--trials and --repeats must be positive")
    args.dir.mkdir(parents=True, exist_ok=True)
    from navlearn.record.recorder import usable_cpus

    writer = args.writer
    if writer == "auto":  # as navlearn train decides it, on this machine before pinning
        writer = "process" if usable_cpus() >= 2 else "inline"
    pinned = "not pinned (--no-pin)" if args.no_pin else pin_to_one_core(args.cpu, args.writer_cpus)
    say = (lambda *a: print(*a, file=sys.stderr, flush=True)) if args.json else print
    out: dict[str, Any] = {
        "machine": {
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "cpu": pinned,
            "writer": writer,
            "note": "2 vCPUs shared with other workers; compare within one run",
        }
    }
    say(
        f"(a) overhead: {args.world}, seed {args.seed}, {args.trials} trials x {args.repeats} "
        f"interleaved repeats, {pinned}, writer {writer}, codec {args.codec}"
    )
    a = overhead(args.world, args.seed, args.trials, args.repeats, args.dir, writer, args.codec)
    out["overhead"] = a
    say(f"  {'run':<10} {'median decisions/s':>19} {'min..max':>17}")
    for name, key in (("plain", "plain_decisions_per_s"), ("recorded", "recorded_decisions_per_s")):
        v = a[key]
        say(f"  {name:<10} {statistics.median(v):>19,.0f} {min(v):>8,.0f}..{max(v):<8,.0f}")
    verdict = "met" if a["cost"] <= TARGET_COST else "MISSED"
    say(
        f"  cost 1 - rec/plain: {a['cost']:.1%} of medians, {a['cost_per_repeat_median']:.1%} "
        f"median per repeat (target <= {TARGET_COST:.0%}: {verdict}); {a['decisions']} decisions"
    )
    say(
        f"  per CPU-second: plain {statistics.median(a['plain_decisions_per_cpu_s']):,.0f}, "
        f"recorded {statistics.median(a['recorded_decisions_per_cpu_s']):,.0f}, "
        f"cost {a['cost_cpu']:.1%}"
    )

    if args.breakdown:
        f = breakdown(Path(a["file"]))
        f["measured_cost_us_per_decision"] = (
            1 / a["recorded_median"] - 1 / a["plain_median"]
        ) * 1e6
        f["plain_us_per_decision"] = 1e6 / a["plain_median"]
        out["breakdown"] = f
        say("(f) where the time goes, us per decision")
        for k in (
            "plain_us_per_decision",
            "measured_cost_us_per_decision",
            "columns_us_per_decision",
            "encode_6_topics_us_per_decision",
            "zstd_us_per_decision",
            "episode_message_us_per_decision",
            "before_per_message_protobuf_us_per_decision",
            "writer_columns_us_per_decision",
            "writer_protobuf_us_per_decision",
        ):
            say(f"  {k.replace('_us_per_decision', ''):<34} {f[k]:>7.1f}")

    files = [Path(a["file"])]
    if args.until_seeds:
        say(
            f"(c) navlearn train --world {args.world} --until {args.until}: seeds {args.until_seeds}"
        )
        c = until_runs(args.world, args.until_seeds, args.until, args.cpu, args.dir)
        out["until"] = c
        say(f"  {'seed':>4} {'wall s':>8} {'trials':>7} {'decisions':>10} {'greedy':>7}")
        for r in c["runs"]:
            say(
                f"  {r['seed']:>4} {r['wall_seconds']:>8.1f} {r['trials']:>7} "
                f"{r['decisions']:>10,} {r['greedy_success_rate']:>7.1%}"
            )
        say(
            f"  median {c['median_wall_seconds']:.1f} s, range {c['min_wall_seconds']:.1f}.."
            f"{c['max_wall_seconds']:.1f} s ({c['pinned']})"
        )
        files += [Path(r["file"]) for r in c["runs"]]

    say("(b) bytes per decision (zstd, default layout; compact: the same file repacked without")
    say("    message indexes, navlearn repack --compact)")
    from navlearn.record.repack import repack

    out["sizes"] = []
    for p in files:
        s = sizes(p)
        twin = p.with_name(p.stem + "_compact.mcap")
        repack(p, twin, message_indexes=False, force=True)
        s["compact"] = {k: v for k, v in sizes(twin).items() if k != "per_topic"}
        out["sizes"].append(s)
    say(
        f"  {'file':<28} {'decisions':>10} {'B/dec':>7} {'B/dec -att':>10} {'zstd x':>7}"
        f" {'compact B/dec':>13} {'-att':>7}"
    )
    for s in out["sizes"]:
        c = s["compact"]
        say(
            f"  {Path(s['file']).name:<28} {s['decisions']:>10,} {s['bytes_per_decision']:>7.1f} "
            f"{s['bytes_per_decision_without_attachments']:>10.1f} {s['compression_ratio']:>7.2f}"
            f" {c['bytes_per_decision']:>13.1f} {c['bytes_per_decision_without_attachments']:>7.1f}"
        )
    big = max(out["sizes"], key=lambda s: s["decisions"])
    say(
        f"  raw message bytes per decision ({Path(big['file']).name}; payload / with the "
        f"{MESSAGE_RECORD_OVERHEAD}-byte record header)"
    )
    for t, v in big["per_topic"].items():
        say(
            f"    {t:<16} {v['payload_bytes_per_decision']:>8.2f} {v['record_bytes_per_decision']:>8.2f}"
        )
    verdict = "met" if big["bytes_per_decision"] <= TARGET_BYTES else "MISSED"
    say(f"  target < {TARGET_BYTES} B/decision (largest file, attachments included): {verdict}")

    if args.durable_repeats > 0:
        say(
            f"(d) fsync per episode vs flush: {args.durable_trials} trials x "
            f"{args.durable_repeats} repeats"
        )
        d = durability(args.world, args.seed, args.durable_trials, args.durable_repeats, args.dir)
        out["durable"] = d
        say(
            f"  flush s {statistics.median(d['flush_seconds']):.2f}, fsync s "
            f"{statistics.median(d['fsync_seconds']):.2f}, ratio fsync/flush "
            f"{d['ratio_median']:.3f} (per repeat {', '.join(f'{x:.3f}' for x in d['ratio_per_repeat'])})"
        )
    if args.ablation:
        say(f"(e) layout ablation: {Path(big['file']).name} rewritten")
        e = ablation(Path(big["file"]), args.dir, big["decisions"], big["attachment_bytes"])
        out["ablation"] = e
        say(f"  {'layout':<66} {'B/dec':>7} {'B/dec -att':>10}")
        for r in e:
            say(
                f"  {r['layout']:<66} {r['bytes_per_decision']:>7.1f} "
                f"{r['bytes_per_decision_without_attachments']:>10.1f}"
            )
    if args.against is not None:
        say(
            f"(g) this code against {', '.join(args.against) or 'plain'} in one process: {args.trials} "
            f"trials x {args.repeats} repeats"
        )
        g = against(args.world, args.seed, args.trials, args.repeats, args.dir, args.against)
        out["against"] = g
        say(f"  {'recorder':<26} {'median us/decision':>19} {'cost':>7} {'per repeat':>11}")
        for name, r in g["runs"].items():
            say(
                f"  {name:<26} {r['median_us_per_decision']:>19.1f} {r['cost']:>7.1%} "
                f"{r['cost_per_repeat_median']:>11.1%}"
            )
    if args.json:
        print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
