"""A run folder read back: forged values refused in one line naming the file and the
field, damaged or foreign evaluations said below Table 2, worlds that would share a
column refused."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from conftest import cli, forged, one_line_error

from navlearn.adapt.sequence import _distinct_names, table_from_recordings

TINY = (
    "--worlds E1,E2 --seed 3 --noise off --learn-trials 40 --apply-trials 30 --min-apply 10 "
    "--relearn-trials 40 --eval-trials 10 --reference rs -q --preset paper-strict"
).split()

pytestmark = pytest.mark.slow  # an integration module: the fast subset leaves it out


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("folder") / "run"
    r = cli("adapt", *TINY, "-o", out)
    assert r.exit_code == 0, r.output
    return out


@pytest.mark.parametrize(
    ("name", "record", "key", "value", "why"),
    [
        ("01_learn_E1.mcap", "navlearn.result", "greedy_success_rate", 2.5,
         "greedy_success_rate must be a rate from 0 to 1, got 2.5"),
        ("01_learn_E1.mcap", "navlearn.result", "greedy_success_rate", -1,
         "greedy_success_rate must be a rate from 0 to 1, got -1"),
        ("eval_P1_E1.mcap", "navlearn", "policy_label", "PX",
         "policy_label must be a label navlearn writes (P1, P2, ..., N1, ..., M_<world>), got 'PX'"),
        ("eval_P1_E1.mcap", "navlearn", "policy_label", "P99999999999999999999",
         "policy_label must be a label navlearn writes"),
        ("eval_P1_E1.mcap", "navlearn", "policy_label", "P\x1b[31m",
         "policy_label must be a label navlearn writes"),
    ],
)  # fmt: skip
def test_a_forged_value_in_a_run_folder_is_one_line(run, tmp_path, name, record, key, value, why):
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    forged(run / name, copy / name, record, key, value)
    before = (copy / name).read_bytes()
    for args in (["adapt", *TINY, "-o", copy], ["table", copy]):
        line = one_line_error(cli(*args))
        assert name in line and why in line, line
        assert "internal error" not in line
    assert (copy / name).read_bytes() == before  # refused, not made again over


def test_a_damaged_or_foreign_evaluation_is_said_below_the_table(run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    data = (copy / "eval_P2_E2.mcap").read_bytes()
    (copy / "eval_P2_E2.mcap").write_bytes(data[: len(data) // 3])  # cut off
    (copy / "eval_P1_E2.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)  # not a recording
    t = table_from_recordings(copy)
    assert t["success"][1][1] is None and t["success"][0][1] is None
    notes = "\n".join(t["notes"])
    assert "eval_P2_E2.mcap: cut off" in notes and "eval_P1_E2.mcap: not read" in notes
    r = cli("table", copy)
    assert r.exit_code == 0 and "- eval_P2_E2.mcap: cut off" in r.output
    assert json.loads(cli("table", copy, "--json").output)["notes"] == t["notes"]
    assert "notes" not in table_from_recordings(run)  # nothing to say of a whole folder


def test_two_worlds_that_would_share_their_recordings_are_refused(tmp_path, monkeypatch):
    import navlearn

    monkeypatch.chdir(tmp_path)
    (tmp_path / "other").mkdir()
    e2 = Path(navlearn.__file__).parent / "worlds" / "E2.toml"
    (tmp_path / "other" / "E2.toml").write_text(e2.read_text())
    _distinct_names(["E1", "E2", "other/E2.toml", "E1"])  # one world met again: one column
    (tmp_path / "other" / "E2.toml").write_text(e2.read_text().replace("y = 3.0", "y = 3.1", 1))
    line = one_line_error(cli("adapt", "--worlds", "E1,E2,other/E2.toml", "-o", tmp_path / "x"))
    assert "are different worlds whose recordings would both be named 'E2'" in line
    assert not (tmp_path / "x").exists()


def test_a_policy_carried_over_keeps_its_s_r_with_the_first_label(run, tmp_path):
    """Where a world is not relearned, P_i+1 is P_i's file evaluated again: |S_r| stays in
    P_i's row (the later label shows '-'), as Table 2 has always read."""
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    for world in ("E1", "E2"):
        forged(run / f"eval_P2_{world}.mcap", copy / f"eval_P3_{world}.mcap",
               "navlearn", "policy_label", "P3")  # fmt: skip
    t = table_from_recordings(copy)
    assert t["policies"] == ["P1", "P2", "P3"]
    assert t["s_r"][1] is not None and t["s_r"][2] is None
    assert t["success"][2] == t["success"][1]


@pytest.mark.parametrize("noise", [[1, 2], {"wheel": -1}, {"sonar": "x"}])
def test_a_forged_noise_is_refused_alike_by_every_reader(run, tmp_path, noise):
    """One check of a recording's values for every command (inspect refused these while
    export, repack and plot took them)."""
    bad = forged(run / "01_learn_E1.mcap", tmp_path / "bad.mcap", "navlearn", "noise", noise)
    lines = []
    for args in (["inspect", bad], ["export", bad, "-o", tmp_path / "o.parquet"],
                 ["repack", bad, "-o", tmp_path / "o.mcap"],
                 ["plot", "curve", bad, "-o", tmp_path / "o.png"],
                 ["view", bad, "--save", tmp_path / "o.rrd"],
                 ["rebuild", bad, "-o", tmp_path / "q.npy"]):  # fmt: skip
        line = one_line_error(cli(*args))
        assert f"{bad}: metadata: noise" in line, line
        lines.append(line.split(": error: ", 1)[1].split(f"{bad}: ", 1)[-1])
    assert len(set(lines)) == 1, lines  # the same words from every command
    assert not list(tmp_path.glob("o.*")) and not list(tmp_path.glob("q*"))
