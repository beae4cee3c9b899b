"""``navlearn export`` and ``Recording.to_arrow()``: decisions and episodes as Parquet,
held to navlearn's reader column by column, and the one-line pandas and DuckDB queries of
the README held to ``inspect``'s success rate and ``states``' S_r."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import cli

from navlearn.record import messages as m
from navlearn.replay import export, tables
from navlearn.replay.reader import open_recording

pytestmark = pytest.mark.slow  # an integration module: the fast subset leaves it out

pd = pytest.importorskip("pandas")


@pytest.fixture(scope="module")
def exported(small_runs, tmp_path_factory) -> dict[str, Path]:
    """Each of the three recordings exported alone, with its episodes table."""
    d = tmp_path_factory.mktemp("export")
    out = {}
    for name, path in small_runs.items():
        dec, eps = d / f"{name}.parquet", d / f"{name}_episodes.parquet"
        r = cli("export", path, "-o", dec, "--episodes-table", eps, "--json")
        assert r.exit_code == 0, r.output
        assert json.loads(r.output)["decisions"] > 0
        out[name], out[name + "_episodes"] = dec, eps
    return out


@pytest.mark.parametrize("name", ["train", "app", "relearn"])
def test_columns_are_the_recordings_decisions(small_runs, exported, name):
    table = pq.read_table(exported[name])
    assert table.schema.remove_metadata() == tables.DECISION_SCHEMA
    eps = list(open_recording(small_runs[name]).episodes(sensors=True))
    n = sum(e.steps for e in eps)
    assert table.num_rows == n
    c = {k: table.column(k).to_numpy() for k in table.column_names if k not in ("mode", "outcome")}
    cat = lambda f: np.concatenate([getattr(e, f) for e in eps])  # noqa: E731
    np.testing.assert_array_equal(c["state"], cat("states"))
    np.testing.assert_array_equal(c["action"], cat("actions"))
    np.testing.assert_array_equal(c["next_state"], cat("next_states"))
    np.testing.assert_array_equal(c["reward"], cat("rewards"))
    np.testing.assert_array_equal(c["learned"], cat("learned"))
    np.testing.assert_array_equal(c["t"], cat("t"))
    pose, sonar, cam = cat("pose"), cat("sonar"), cat("camera")
    np.testing.assert_array_equal(np.stack([c["x"], c["y"], c["heading"]], 1), pose)
    # recorded at float32 precision, so float32 holds the sonar exactly
    np.testing.assert_array_equal(np.stack([c[f"sonar_{i}"] for i in range(12)], 1), sonar)
    np.testing.assert_array_equal(c["visible"], cam[:, 0] != 0)
    np.testing.assert_array_equal(np.stack([c["g_x"], c["g_h"]], 1), cam[:, 1:3])
    np.testing.assert_array_equal(c["side"], cam[:, 3])
    np.testing.assert_array_equal(
        c["episode"], np.repeat([e.index for e in eps], [e.steps for e in eps])
    )
    np.testing.assert_array_equal(c["step"], np.concatenate([np.arange(e.steps) for e in eps]))
    np.testing.assert_array_equal(
        c["seed"], np.repeat([e.seed for e in eps], [e.steps for e in eps])
    )
    modes = table.column("mode").to_pylist()
    assert modes == [m.MODES[x].removeprefix("MODE_") for x in cat("modes")]
    assert table.column("outcome").to_pylist() == [e.outcome for e in eps for _ in range(e.steps)]
    # terminated / truncated only on an episode's last decision, as the episode says
    last = np.cumsum([e.steps for e in eps]) - 1
    assert np.flatnonzero(c["terminated"]).tolist() == [
        i for i, e in zip(last, eps, strict=True) if e.terminated
    ]
    assert np.flatnonzero(c["truncated"]).tolist() == [
        i for i, e in zip(last, eps, strict=True) if e.truncated
    ]
    assert set(table.column("recording").to_pylist()) == {small_runs[name].name}


def test_episodes_table(small_runs, exported):
    table = pq.read_table(exported["relearn_episodes"])
    assert table.schema.remove_metadata() == tables.EPISODE_SCHEMA
    rec = open_recording(small_runs["relearn"])
    eps = list(rec.episodes())
    rows = table.to_pylist()
    assert [r["index"] for r in rows] == [e.index for e in eps]
    for r, e in zip(rows, eps, strict=True):
        assert (r["world"], r["seed"], r["outcome"], r["steps"]) == (
            e.world,
            e.seed,
            e.outcome,
            e.steps,
        )
        assert (r["start_x"], r["start_y"], r["start_heading"]) == e.start_pose
        assert r["phase"] == "relearning"
    assert rec.episodes_table().to_pylist() == rows


def test_metadata_carries_the_recordings_metadata_and_lineage(small_runs, exported):
    for name in ("train", "relearn"):
        meta = json.loads(pq.read_schema(exported[name]).metadata[b"navlearn"])
        (entry,) = meta["recordings"]
        rec = open_recording(small_runs[name])
        assert entry["metadata"] == rec.metadata
        assert entry["file"] == small_runs[name].name and entry["truncated"] is False
        assert entry["result"] == rec.result and entry["phase"] == rec.phase
    assert entry["metadata"]["lineage"], "a relearning run has a lineage"
    assert meta["schema_version"] == tables.SCHEMA_VERSION


# the README's and docs/recording.md's one-liners, verbatim
def pandas_success_rate(episodes_parquet: Path) -> float:
    return pd.read_parquet(episodes_parquet).outcome.eq("REACHED").mean()


def pandas_s_r(decisions_parquet: Path) -> set[int]:
    d = pd.read_parquet(decisions_parquet)
    return set(d[(d.outcome == "COLLIDED") & (d.step >= d.steps - 3)].state)


def duckdb_success_rate(episodes_parquet: Path) -> float:
    import duckdb

    sql = f"SELECT avg((outcome = 'REACHED')::INT) FROM '{episodes_parquet}'"
    return duckdb.sql(sql).fetchall()[0][0]


def duckdb_s_r(decisions_parquet: Path) -> set[int]:
    import duckdb

    sql = (
        f"SELECT DISTINCT state FROM '{decisions_parquet}' "
        "WHERE outcome = 'COLLIDED' AND step >= steps - 3"
    )
    return {r[0] for r in duckdb.sql(sql).fetchall()}


@pytest.mark.parametrize("name", ["train", "app", "relearn"])
def test_pandas_and_duckdb_give_inspects_success_rate_and_states_s_r(small_runs, exported, name):
    r = cli("inspect", small_runs[name], "--json")
    assert r.exit_code == 0, r.output
    rate = json.loads(r.output)["success_rate"]
    r = cli("states", small_runs[name], "--json")
    assert r.exit_code == 0, r.output
    s_r = {x["state"] for x in json.loads(r.output)["s_r"]}
    if name == "app":
        assert s_r, "the application run collides, so S_r is not empty"
    assert pandas_success_rate(exported[name + "_episodes"]) == rate
    assert pandas_s_r(exported[name]) == s_r
    pytest.importorskip("duckdb")
    assert duckdb_success_rate(exported[name + "_episodes"]) == rate
    assert duckdb_s_r(exported[name]) == s_r


def test_row_groups_hold_whole_episodes_and_several_recordings_go_in_one_file(small_runs, tmp_path):
    out = tmp_path / "all.parquet"
    paths = [small_runs[k] for k in ("train", "app", "relearn")]
    r = export.export_parquet(paths, out, rows=100)
    f = pq.ParquetFile(out)
    assert f.metadata.num_row_groups == r.row_groups > 3
    for g in range(f.metadata.num_row_groups):
        t = f.read_row_group(g, columns=["recording", "episode", "step", "steps"]).to_pandas()
        assert (
            t.groupby(["recording", "episode"], observed=True)
            .size()
            .eq(t.groupby(["recording", "episode"], observed=True).steps.first())
            .all()
        ), f"row group {g} splits an episode"
        assert len(t) < 100 + 300  # one episode over the row group's size at most
    table = pq.read_table(out)
    assert table.num_rows == sum(open_recording(p).scan()["decisions"] for p in paths)
    assert [e["file"] for e in json.loads(f.metadata.metadata[b"navlearn"])["recordings"]] == [
        p.name for p in paths
    ]
    assert (
        open_recording(paths[1]).to_arrow().num_rows
        == table.filter(
            pa.compute.equal(table.column("recording").cast(pa.string()), paths[1].name)
        ).num_rows
    )


def test_a_cut_off_recording_exports_its_complete_episodes_and_says_so(small_runs, tmp_path):
    from mcap.reader import make_reader

    data = small_runs["train"].read_bytes()
    with open(small_runs["train"], "rb") as f:  # cut half way through the episodes
        chunks = make_reader(f).get_summary().chunk_indexes
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: (chunks[0].chunk_start_offset + chunks[-1].chunk_start_offset) // 2])
    want = list(open_recording(cut).episodes())
    assert want, "the cut leaves some episodes"
    r = cli("export", cut, "-o", tmp_path / "cut.parquet")
    assert r.exit_code == 0, r.output
    assert "CUT OFF: exported the complete episodes" in r.output
    t = pq.read_table(tmp_path / "cut.parquet")
    assert t.num_rows == sum(e.steps for e in want)
    meta = json.loads(t.schema.metadata[b"navlearn"])
    assert meta["recordings"][0]["truncated"] is True


def test_bad_inputs_and_outputs_are_one_line_errors(small_runs, tmp_path):
    rec = tmp_path / "r.mcap"
    rec.write_bytes(small_runs["train"].read_bytes())
    before = rec.read_bytes()
    r = cli("export", rec, "-o", rec)
    assert r.exit_code == 1 and "is an input recording" in r.output
    r = cli("export", rec, "-o", tmp_path / "a.parquet", "--episodes-table", rec)
    assert r.exit_code == 1 and "is an input recording" in r.output
    assert rec.read_bytes() == before
    r = cli("export", rec, "-o", tmp_path / "a.parquet", "--episodes-table", tmp_path / "a.parquet")
    assert r.exit_code == 1 and "one file" in r.output
    (tmp_path / "b.parquet").write_bytes(b"keep")
    r = cli("export", rec, "-o", tmp_path / "b.parquet")
    assert r.exit_code == 1 and "exists (use --force" in r.output
    assert (tmp_path / "b.parquet").read_bytes() == b"keep"
    r = cli("export", tmp_path / "missing.mcap", "-o", tmp_path / "c.parquet")
    assert (
        r.exit_code == 1 and r.output.startswith("navlearn: error: ") and r.output.count("\n") == 1
    )
    assert not (tmp_path / "c.parquet").exists()
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    r = cli("export", rec, tmp_path / "junk.mcap", "-o", tmp_path / "d.parquet")
    assert r.exit_code == 1 and "not an MCAP file" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "d.parquet").exists()
    assert not list(tmp_path.glob(".*export*")), "no temporary file left"


def _same_batches(a: list, b: list) -> None:
    fields = [f for f in vars(a[0]) if f != "world"] if a else []
    ca = {f: np.concatenate([getattr(x, f) for x in a]) for f in fields}
    cb = {f: np.concatenate([getattr(x, f) for x in b]) for f in fields}
    for f in fields:
        if f == "episode_row":
            continue  # rows within a batch; the batches differ in size
        if f == "pose":
            np.testing.assert_allclose(ca[f], cb[f], rtol=0, atol=1e-12, err_msg=f)
        else:
            np.testing.assert_array_equal(ca[f], cb[f], err_msg=f)


@pytest.mark.parametrize("name", ["train", "app", "relearn"])
def test_the_indexed_reader_gives_what_the_episode_reader_gives(small_runs, name, tmp_path):
    from navlearn.replay.indexed import column_batches

    rec = open_recording(small_runs[name])
    fast = list(column_batches(rec, batch_bytes=20_000))  # several batches
    assert len(fast) > 1
    slow = list(tables.column_batches(open_recording(small_runs[name]), fast=False))
    _same_batches(fast, slow)
    # a file cut half way: the same complete episodes, and cut off
    from mcap.reader import make_reader

    data = small_runs[name].read_bytes()
    with open(small_runs[name], "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: (chunks[0].chunk_start_offset + chunks[-1].chunk_start_offset) // 2])
    rec = open_recording(cut)
    fast = list(column_batches(rec))
    assert rec.truncated and 0 < sum(len(c.index) for c in fast) < len(chunks) // 2
    _same_batches(fast, list(tables.column_batches(open_recording(cut), fast=False)))


def test_a_cut_at_a_decision_chunks_indexes_reads_as_cut(small_runs, tmp_path):
    # cut right after a decision chunk, before or inside its message indexes: the
    # indexed reader reads it as the cut it is (it once took the missing indexes for the
    # compact layout and refused the file), with the episode reader's complete episodes
    from mcap.reader import make_reader

    from navlearn.replay.indexed import column_batches

    data = small_runs["train"].read_bytes()
    with open(small_runs["train"], "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    decision = [c for c in chunks if c.message_start_time != c.message_end_time]
    c = decision[len(decision) // 2]
    end = c.chunk_start_offset + c.chunk_length  # where its message indexes begin
    assert data[end] == 0x07  # a message index record follows the chunk
    for at in (end, end + 5, end + c.message_index_length // 2):
        cut = tmp_path / f"cut_{at}.mcap"
        cut.write_bytes(data[:at])
        rec = open_recording(cut)
        fast = list(column_batches(rec))
        assert rec.truncated
        slow = list(tables.column_batches(open_recording(cut), fast=False))
        _same_batches(fast, slow)
        assert sum(len(b.index) for b in fast) > 0


def test_the_compact_layout_is_exported_through_the_episode_reader(small_runs, tmp_path):
    from navlearn.record.repack import repack
    from navlearn.replay.indexed import column_batches
    from navlearn.replay.wire import Unsupported

    compact = tmp_path / "compact.mcap"
    repack(small_runs["app"], compact, message_indexes=False)
    with pytest.raises(Unsupported, match="compact"):
        next(column_batches(open_recording(compact)))
    a = tables.to_arrow(open_recording(compact))
    b = tables.to_arrow(open_recording(small_runs["app"]))
    assert a.drop(["recording"]).equals(b.drop(["recording"]))
