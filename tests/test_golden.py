"""The golden check's digests (tools/golden.py): blind to wall-clock fields and random ids,
not to anything else. Tiny recordings made with navlearn's Python API, noise off."""

from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path

import pytest
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from navlearn.learn.learner import LearnConfig
from navlearn.learn.runs import record_application, record_training
from navlearn.sim.noise import OFF

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
import golden  # noqa: E402

CFG = LearnConfig(eval_every=20, eval_trials=10, noise=OFF)


def train(path: Path, seed: int = 0, trials: int = 20) -> Path:
    record_training("E1", path, seed=seed, trials=trials, config=CFG)
    return path


@pytest.fixture(scope="module")
def recs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The same training made twice (a moment apart), and with another seed / budget."""
    d = tmp_path_factory.mktemp("golden")
    a = train(d / "a.mcap")
    time.sleep(0.05)
    return {
        "a": a,
        "b": train(d / "b.mcap"),
        "seed1": train(d / "seed1.mcap", seed=1),
        "trials21": train(d / "trials21.mcap", trials=21),
    }


def metadata(path: Path) -> dict[str, dict[str, str]]:
    with open(path, "rb") as f:
        return {
            r.name: dict(r.metadata)
            for r in StreamReader(f).records
            if type(r).__name__ == "Metadata"
        }


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_same_run_twice_has_the_same_digest_though_its_wall_clock_differs(recs):
    a, b = recs["a"], recs["b"]
    wa, wb = (metadata(p)["navlearn.result"]["wall_time"] for p in (a, b))
    assert wa != wb, "the two recordings should differ in wall_time"
    assert sha256(a) != sha256(b)
    assert golden.mcap_digest(a) == golden.mcap_digest(b)


def test_another_seed_or_budget_has_another_digest(recs):
    d = golden.mcap_digest(recs["a"])
    assert golden.mcap_digest(recs["seed1"]) != d
    assert golden.mcap_digest(recs["trials21"]) != d


def copy_with_mcap_writer(src: Path, dst: Path, flip: tuple[str, int] | None = None) -> Path:
    """``src`` rewritten record by record with the mcap Writer; with ``flip=(topic, n)``
    the last byte of the n-th message on that topic is inverted."""
    seen = 0
    with open(src, "rb") as f, open(dst, "wb") as out:
        w = Writer(out)
        sid: dict[int, int] = {}
        cid: dict[int, int] = {}
        topic: dict[int, str] = {}
        for r in StreamReader(f).records:
            kind = type(r).__name__
            if kind == "Header":
                w.start(profile=r.profile, library=r.library)
            elif kind == "Schema" and r.id not in sid:
                sid[r.id] = w.register_schema(r.name, r.encoding, r.data)
            elif kind == "Channel" and r.id not in cid:
                cid[r.id] = w.register_channel(r.topic, r.message_encoding, sid[r.schema_id])
                topic[r.id] = r.topic
            elif kind == "Message":
                data = bytes(r.data)
                if flip and topic[r.channel_id] == flip[0]:
                    if seen == flip[1]:
                        data = data[:-1] + bytes([data[-1] ^ 0xFF])
                    seen += 1
                w.add_message(cid[r.channel_id], r.log_time, data, r.publish_time, r.sequence)
            elif kind == "Attachment":
                w.add_attachment(r.log_time, r.create_time, r.name, r.media_type, r.data)
            elif kind == "Metadata":
                w.add_metadata(r.name, dict(r.metadata))
        w.finish()
    assert flip is None or seen > flip[1], f"no message {flip[1]} on {flip[0]}"
    return dst


def test_one_message_byte_changes_the_digest(recs, tmp_path):
    src = recs["a"]
    same = copy_with_mcap_writer(src, tmp_path / "same.mcap")
    again = copy_with_mcap_writer(src, tmp_path / "again.mcap")
    flipped = copy_with_mcap_writer(src, tmp_path / "flipped.mcap", flip=("/reward", 3))
    assert golden.mcap_digest(same) == golden.mcap_digest(again)
    assert golden.mcap_digest(flipped) != golden.mcap_digest(same)


def test_parent_hashes_are_checked_not_compared(recs, tmp_path, monkeypatch):
    """An application's parent_sha256 / lineage hashes differ with the parent's wall_time:
    the digest holds whether they match the parent file instead."""
    apps = []
    for name in ("a", "b"):  # the same relative paths (recordings hold them), as golden.py
        (tmp_path / name).mkdir()
        monkeypatch.chdir(tmp_path / name)
        Path("train.mcap").write_bytes(recs[name].read_bytes())
        record_application("E2", "train.mcap", "app.mcap", seed=0, trials=5, config=CFG)
        apps.append(tmp_path / name / "app.mcap")
    metas = [metadata(p)["navlearn"] for p in apps]
    assert metas[0]["parent_sha256"] != metas[1]["parent_sha256"]
    assert golden.mcap_digest(apps[0]) == golden.mcap_digest(apps[1])
    (rec,) = (
        r for n, r in golden.mcap_records(apps[0]) if n == "Metadata" and r["name"] == "navlearn"
    )
    assert rec["metadata"]["parent_sha256"] == "ok"
    assert [e["sha256"] for e in json.loads(rec["metadata"]["lineage"])] == ["ok"]
    # a parent that is not the one hashed
    (tmp_path / "a" / "train.mcap").write_bytes(recs["seed1"].read_bytes())
    assert golden.mcap_digest(apps[0]) != golden.mcap_digest(apps[1])


def test_an_rrd_saved_twice_has_the_same_digest(recs, tmp_path):
    from navlearn.view import viewer

    rrds = [tmp_path / "1.rrd", tmp_path / "2.rrd"]
    for p in rrds:
        viewer.view([recs["a"]], save=p, spawn=False)
    assert sha256(rrds[0]) != sha256(rrds[1])  # store ids, row ids, log_time, UUIDs
    assert golden.rrd_digest(rrds[0]) == golden.rrd_digest(rrds[1])
    rows = golden.rrd_rows(rrds[0])
    assert rows["recording:navlearn"]["/world/robot"]
    assert not any(golden.UUID.search(e) for e in rows["blueprint:navlearn"])
    viewer.view([recs["seed1"]], save=tmp_path / "3.rrd", spawn=False)
    assert golden.rrd_digest(tmp_path / "3.rrd") != golden.rrd_digest(rrds[0])


def test_wall_clock_keys_are_stripped_recursively():
    value = {
        "wall_time": 1.5,
        "seconds": 0.1,
        "created_at": "2024-01-01",
        "host": "box",
        "time_limit": 60.0,
        "success_rate": 0.5,
        "curve": [{"trials": 10, "elapsed": 3.0, "success_rate": 0.1}],
        "result": '{"wall_time": 2.0, "episodes": 3}',
        "plain": '{"episodes": 3}',
        "not_json": "[oops",
    }
    assert golden.strip_wall_clock(value) == {
        "time_limit": 60.0,
        "success_rate": 0.5,
        "curve": [{"trials": 10, "success_rate": 0.1}],
        "result": '{"episodes":3}',
        "plain": '{"episodes": 3}',  # nothing removed: kept byte for byte
        "not_json": "[oops",
    }
    assert golden.json_digest({"a": 1, "wall_time": 2}) == golden.json_digest({"a": 1})
    assert golden.json_digest({"a": 1}) != golden.json_digest({"a": 2})


def test_compare_lists_every_mismatch():
    got = {"x": "1" * 64, "y": "2" * 64, "new": "3" * 64}
    want = {"x": "1" * 64, "y": "9" * 64, "gone": "4" * 64}
    lines = golden.compare(got, want)
    assert [line.split(":")[0] for line in lines] == ["missing", "new", "differs"]
    assert golden.compare(want, want) == []
