"""The loop's hooks and the extensions' settings: a rule added in one place is called in
the documented order, and a setting is checked by one rule wherever its value comes from."""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import replace
from pathlib import Path

import pytest
from conftest import cli, one_line_error

import navlearn.adapt.extensions as extensions_pkg
import navlearn.adapt.relearn as relearn_module
from navlearn.adapt.config import AdaptConfig, RelearnConfig
from navlearn.adapt.extension import Extension
from navlearn.adapt.relearn import RELEARN_CONFIG, relearn
from navlearn.adapt.runfile import RunFileError, read_run_file
from navlearn.replay.reader import open_recording
from navlearn.settings import Section, SettingError, all_sections

LEARN = replace(RELEARN_CONFIG, eval_trials=10)


class Spy(Extension):
    """A rule of a test's own: it records every hook call, names its metadata, sets
    epsilon to 0 and ends the relearning at its second evaluation."""

    def __init__(self) -> None:
        self.calls: list[str] = []
        self.evaluations = 0

    def prepare(self, loop):
        self.calls.append("prepare")
        loop.recorded["spy"] = "on"

    def start(self, loop):
        self.calls.append("start")
        assert loop.recorder is not None

    def epsilon(self, loop, trial):
        self.calls.append("epsilon")
        return 0.0

    def before_trial(self, loop, trial):
        self.calls.append("before_trial")

    def judge(self, loop, actions):
        self.calls.append("judge")
        return None

    def evaluated(self, loop, ev):
        self.calls.append("evaluated")
        self.evaluations += 1
        return self.evaluations == 2

    def budget_spent(self, loop, ran):
        self.calls.append("budget_spent")

    def summary(self, loop, keep_best):
        self.calls.append("summary")
        return {}

    def attachments(self, loop, keep_best):
        self.calls.append("attachments")
        return {}


def test_a_rule_of_ones_own_is_called_in_the_documented_order(small_runs, tmp_path, monkeypatch):
    spy = Spy()
    made = relearn_module.extensions
    monkeypatch.setattr(relearn_module, "extensions", lambda *a, **k: [*made(*a, **k), spy])
    out = tmp_path / "spy.mcap"
    s = relearn(small_runs["app"], out, RelearnConfig(trials=50, batch=10), learn=LEARN)
    assert s.trials == 20  # its second evaluation ended the relearning
    c = spy.calls
    assert c[:2] == ["prepare", "start"] and c[2] == "judge"  # P's own evaluation first
    trial = ["epsilon", "before_trial"]
    assert c[3:] == [*trial * 10, "judge", "evaluated", *trial * 10, "judge", "evaluated",
                     "budget_spent", "summary", "attachments"]  # fmt: skip
    rec = open_recording(out)
    assert rec.metadata["spy"] == "on"
    assert {e.index for e in rec.episodes() if any(e.modes == 3)} == set()  # epsilon 0: no EXPLORE


def test_every_extension_module_has_its_section_in_the_settings():
    """Each module of adapt/extensions has one section, and that section is a table of
    the settings (so the run file, the options and the checks know it)."""
    tables = {cls for _, cls in all_sections(AdaptConfig)}
    for info in pkgutil.iter_modules(extensions_pkg.__path__):
        module = importlib.import_module(f"{extensions_pkg.__name__}.{info.name}")
        sections = [
            v for v in vars(module).values()
            if isinstance(v, type) and issubclass(v, Section) and v.__module__ == module.__name__
        ]  # fmt: skip
        assert len(sections) == 1, (info.name, sections)
        assert sections[0] in tables, info.name
        assert (module.__doc__ or "").strip(), info.name


def test_a_setting_is_checked_by_one_rule_wherever_it_comes_from(tmp_path: Path):
    """Python, a run file and the command line refuse the same value with the same words."""
    from navlearn.adapt.extensions.confirm import Confirm

    with pytest.raises(SettingError) as python:
        Confirm(evaluations=0)
    f = tmp_path / "run.toml"
    f.write_text("[confirm]\nevaluations = 0\n")
    with pytest.raises(RunFileError) as file:
        read_run_file(f, "adapt")
    line = one_line_error(cli("adapt", "--confirm", "0", "-o", tmp_path / "x"))
    why = "an integer from 1 to 100, not 0"
    assert str(python.value) == f"confirm.evaluations: {why}"
    assert str(file.value) == f"{f}: confirm.evaluations: {why}"
    assert line.endswith(f"--confirm: {why} (see navlearn adapt --help)"), line


@pytest.mark.slow
def test_restart_learns_again_while_p1_falls_short_and_keeps_the_best(tmp_path: Path) -> None:
    """[restart]: a learning short of RS is followed by another, of its own seed, from
    the best P1 so far (its exploration anew), up to max; P1 is the best of them, and a
    resumed run makes none again."""
    from conftest import budgets, tweak

    from navlearn.adapt.sequence import adapt
    from navlearn.replay.reader import open_recording

    cfg = tweak(budgets(120, 40, 20, 40, 30), restart={"max": 2})
    out = tmp_path / "run"
    adapt(["E1", "E2"], out, config=cfg, seed=2)
    files = ["01_learn_E1.mcap", "01_learn_E1_restart1.mcap", "01_learn_E1_restart2.mcap"]
    rates = [open_recording(out / f).result["greedy_success_rate"] for f in files]
    assert all(r < 0.9 for r in rates)  # RS out of reach in 120 trials: every restart ran
    seeds = {open_recording(out / f).metadata["seed"] for f in files}
    assert len(seeds) == 3
    assert open_recording(out / files[1]).metadata["parent"] == files[0]
    best_of_two = files[0] if rates[0] >= rates[1] else files[1]
    assert open_recording(out / files[2]).metadata["parent"] == best_of_two
    p1 = open_recording(out / "eval_P1_E1.mcap").metadata["policy_file"]
    assert p1 == files[max(range(3), key=lambda i: (rates[i], -i))]
    stamp = {f: (out / f).stat().st_mtime_ns for f in files}
    adapt(["E1", "E2"], out, config=cfg, seed=2)
    assert {f: (out / f).stat().st_mtime_ns for f in files} == stamp
