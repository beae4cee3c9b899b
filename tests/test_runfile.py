"""Run files and presets (``--config``, ``--print-config``, ``--set``, ``--preset``): a run
folder's run.toml runs the same run again, byte for byte; a bad file is one line naming
the file, the key and what is allowed."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import pytest
from conftest import cli, one_line_error

from navlearn.adapt.runfile import RUN_FILE, preset, preset_names, read_run_file, resolve
from navlearn.replay.reader import open_recording

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import golden  # noqa: E402  (tools/golden.py: digests blind to wall-clock fields)

TINY = (
    "--worlds E1,E2 --seed 3 --noise off --learn-trials 40 --apply-trials 30 --min-apply 10 "
    "--relearn-trials 40 --eval-trials 10 --reference rs -q"
).split()

pytestmark = pytest.mark.slow  # an integration module: the fast subset leaves it out


def test_a_run_folder_s_run_file_runs_the_same_run_again(tmp_path: Path, monkeypatch) -> None:
    """adapt with options writes run.toml; adapt --config that file, in another folder,
    makes every file again to the byte (wall-clock fields aside), the run record of each
    recording too. Both run as ``-o run`` from their own folder: results hold paths."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path / "a")
    assert cli("adapt", *TINY, "-o", "run").exit_code == 0
    (tmp_path / "b" / "mine.toml").write_text((tmp_path / "a" / "run" / RUN_FILE).read_text())
    monkeypatch.chdir(tmp_path / "b")
    r = cli("adapt", "--config", "mine.toml", "-o", "run", "-q")
    assert r.exit_code == 0, r.output
    first, again = tmp_path / "a" / "run", tmp_path / "b" / "run"
    a, b = golden.digest_folder(first), golden.digest_folder(again)
    assert len(a) > 8 and a == b
    text = (first / RUN_FILE).read_text()
    for path in first.glob("*.mcap"):  # every recording carries the run file
        assert open_recording(path).run == {"kind": "adapt", "toml": text}, path.name
    tables = tomllib.loads(text)
    assert tables["run"]["worlds"] == ["E1", "E2"] and tables["relearn"]["trials"] == 40
    assert tables["monitor"]["reference"] == "rs" and "confirm" in tables  # paper's


def test_print_config_changed_in_one_value_is_that_run(tmp_path: Path) -> None:
    """The newcomer's path: print the resolved file, change one value, run it."""
    text = cli("adapt", *TINY, "--print-config").output
    run = tmp_path / "run.toml"
    run.write_text(text.replace("beta = 0.5", "beta = 0.3"))
    rf = read_run_file(run, "adapt")
    assert rf.config.relearn.beta == 0.3
    assert rf.config == resolve("adapt", overrides={"relearn.beta": 0.3, **_tiny()}).config
    assert rf.run.seed == 3 and rf.run.noise == "off"


def _tiny() -> dict:
    return {
        "learn.trials": 40, "monitor.apply_trials": 30, "monitor.min_apply": 10,
        "relearn.trials": 40, "evaluation.trials": 10, "monitor.reference": "rs",
    }  # fmt: skip


def test_a_file_over_a_preset_gives_only_what_it_changes(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text('preset = "oracle"\n[judges]\ndrop = 0.1\n[run]\nseed = 4\n')
    rf = read_run_file(f, "adapt")
    assert rf.config.judges.drop == 0.1 and rf.run.seed == 4
    assert rf.config.relearn == preset("oracle").relearn


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("[relearn]\nbta = 0.3\n", "relearn.bta: unknown setting; [relearn] takes beta, k,"),
        ('[relearn]\nbeta = "x"\n', 'relearn.beta: a number from 0 to 1, not "x"'),
        ("[relearn]\nbeta = 1.5\n", "relearn.beta: a number from 0 to 1, not 1.5"),
        ("[relearn]\ntrials = 2.5\n", "relearn.trials: an integer from 1 to 1e+07, not 2.5"),
        ("[relearn]\nuse_s_u = 1\n", "relearn.use_s_u: true or false, not 1"),
        ('[relearn]\ns_r_from = ["reached"]\n', "relearn.s_r_from: one of collided, timeout"),
        ("[relearn]\ns_r_from = []\n", "relearn.s_r_from: at least one of collided"),
        ("[judgs]\ndrop = 0.1\n", "[judgs]: unknown table (did you mean [judges]?)"),
        ("relearn = 3\n", "relearn: a table ([relearn]), not a value"),
        ('kind = "relearn"\n', "a relearn run file; navlearn adapt takes an adapt run file"),
        ('kind = "other"\n', "kind: one of adapt, relearn, table2, not 'other'"),
        ('preset = "best"\n', "'best': no such preset"),
        ("[consolidate]\n", "consolidate: needs [values_everywhere]"),
        ("[run]\nseed = -1\n", "run.seed: an integer from 0 to"),
        ("[run]\nworlds = []\n", "run.worlds: at least one of"),
        ("[relearn\n", "syntax"),
    ],
)
def test_a_bad_run_file_is_one_line_naming_the_file_and_key(tmp_path: Path, text, why) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    line = one_line_error(cli("adapt", "--config", f, "-o", tmp_path / "out"))
    assert str(f) in line and why in line, line
    assert not (tmp_path / "out").exists()


def test_resuming_with_other_settings_is_refused(tmp_path: Path) -> None:
    """A finished folder resumed with another setting names the setting that differs and
    how to start anew; nothing in the folder changes."""
    out = tmp_path / "run"
    assert cli("adapt", *TINY, "-o", out).exit_code == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    for other, what in ((["--seed", "4"], "run.seed"), (["--beta", "0.3"], "relearn.beta"),
                        (["--preset", "paper-strict"], "[restart]")):  # fmt: skip
        line = one_line_error(cli("adapt", *TINY, *other, "-o", out))
        assert f"({what} differs" in line and "--config" in line and "another -o" in line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert cli("adapt", *TINY, "-o", out).exit_code == 0  # the same settings resume


def test_set_and_section_switches() -> None:
    rf = resolve("adapt")
    assert rf.config.relearn.values_everywhere is not None  # paper: the default
    r = cli("adapt", "--set", "values_everywhere=off", "--set", "relearn.s_r_from=timeout,collided",
            "--print-config")  # fmt: skip
    tables = tomllib.loads(r.output)
    assert "values_everywhere" not in tables
    assert tables["relearn"]["s_r_from"] == ["TIMEOUT", "COLLIDED"]
    assert "did you mean relearn.beta?" in one_line_error(cli("adapt", "--set", "relearn.bta=1"))
    assert "on or off" in one_line_error(cli("adapt", "--set", "confirm=maybe"))
    line = one_line_error(cli("adapt", "--set", "relearn.beta=2", "-o", "x"))
    assert "--set relearn.beta: a number from 0 to 1, not 2" in line


def test_presets_list_what_they_are_and_need() -> None:
    r = cli("presets")
    assert r.exit_code == 0
    names = preset_names()
    assert names[:2] == ["paper", "paper-strict"] and "oracle" in names
    assert "paper (the default)" in r.output
    oracle = r.output.split("oracle:", 1)[1].splitlines()
    assert "simulators of the worlds the robot has left" in oracle[1]
    for name in names:  # every preset is a valid run file of its own
        assert cli("adapt", "--preset", name, "--print-config").exit_code == 0


def test_relearn_takes_a_relearn_run_file(tmp_path: Path) -> None:
    f = tmp_path / "adapt.toml"
    f.write_text(cli("adapt", "--print-config").output)
    line = one_line_error(cli("relearn", "x.mcap", "--config", f))
    assert "an adapt run file; navlearn relearn takes a relearn run file" in line
    text = cli("relearn", "--preset", "paper-strict", "--relearn-trials", "9", "--print-config")
    tables = tomllib.loads(text.output)
    assert tables["kind"] == "relearn" and tables["relearn"]["trials"] == 9
    assert "learn" not in tables and "monitor" not in tables


@pytest.mark.parametrize("command", [["adapt"], ["relearn"], ["experiment", "table2"]])
def test_a_method_command_shows_at_most_twelve_options(command) -> None:
    import click

    from navlearn.cli.app import main

    ctx = click.Context(main, info_name="navlearn")
    cmd = main.get_command(ctx, command[0])
    if len(command) > 1:
        cmd = cmd.get_command(ctx, command[1])
    shown = [p for p in cmd.params if isinstance(p, click.Option) and not p.hidden]
    assert 5 <= len(shown) + 1 <= 12, [p.name for p in shown]  # + 1: --help
    text = cli(*command, "--help").output
    assert all(max(p.opts, key=len) in text for p in shown)


def test_an_interrupted_adapt_says_how_to_resume(tmp_path: Path, monkeypatch) -> None:
    """SIGTERM during adapt (the flag set after the first trials): exit 143 with the
    resume line, the finished recordings kept; the same command then finishes the run."""
    from contextlib import contextmanager

    import navlearn.cli.adapt as adapt_cli
    from navlearn.learn.runs import StopFlag

    class SoonTerminated(StopFlag):
        """A SIGTERM after the first fifty looks at the flag."""

        looks = 0

        def __call__(self) -> bool:
            self.looks += 1
            if self.looks > 50:
                self.requested, self.signal = True, 15
            return self.requested

    @contextmanager
    def terminated_soon():
        yield SoonTerminated()

    out = tmp_path / "run"
    monkeypatch.setattr(adapt_cli, "graceful_stop", terminated_soon)
    r = cli("adapt", *TINY, "-o", out)
    assert r.exit_code == 143, r.output
    assert r.stderr.strip().splitlines()[-1] == (
        f"navlearn: stopped; run the same command again to resume {out}"
    )
    assert (out / RUN_FILE).exists() and not (out / "table2.json").exists()
    monkeypatch.undo()
    assert cli("adapt", *TINY, "-o", out).exit_code == 0
    assert (out / "table2.json").exists()


def test_a_rule_the_user_did_not_give_is_named_with_its_origin() -> None:
    line = one_line_error(cli("adapt", "--preset", "oracle", "--no-values-everywhere", "-o", "x"))
    assert "consolidate: needs [values_everywhere]" in line
    assert "([consolidate] is the preset oracle's: --no-consolidate turns it off)" in line
    line = one_line_error(cli("adapt", "--preset", "paper-strict", "--consolidate", "-o", "x"))
    assert "is the preset" not in line  # the user gave it
