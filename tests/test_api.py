"""The public API: ``navlearn``'s names, loaded lazily, and an import that does nothing
but make the environment known to Gymnasium."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys

import pytest

import navlearn

HOMES = {
    "open_recording": "navlearn.replay.reader",
    "load_world": "navlearn.sim.world",
    "World": "navlearn.sim.world",
    "record_training": "navlearn.learn.runs",
    "record_application": "navlearn.learn.runs",
    "evaluate": "navlearn.learn.learner",
    "LearnConfig": "navlearn.learn.learner",
    "NoiseSpec": "navlearn.sim.noise",
    "relearn": "navlearn.adapt.relearn",
    "RelearnConfig": "navlearn.adapt.config",
    "AdaptConfig": "navlearn.adapt.config",
    "table_from_recordings": "navlearn.adapt.sequence",
    "adapt_sequence": "navlearn.adapt.sequence:adapt",
    "preset": "navlearn.adapt.runfile",
    "read_run_file": "navlearn.adapt.runfile",
}


def test_all_is_the_lazy_names_and_the_two_constants():
    assert sorted(navlearn.__all__) == sorted(["ENV_ID", "__version__", *HOMES])
    assert len(set(navlearn.__all__)) == len(navlearn.__all__)


@pytest.mark.parametrize("name", sorted(HOMES))
def test_every_public_name_is_the_object_at_its_home(name):
    module, _, attr = HOMES[name].partition(":")
    assert getattr(navlearn, name) is getattr(importlib.import_module(module), attr or name)


def test_every_name_in_all_resolves_and_is_listed_by_dir():
    for name in navlearn.__all__:
        assert getattr(navlearn, name) is not None
    assert set(navlearn.__all__) <= set(dir(navlearn))


def test_navlearn_adapt_stays_the_package():
    import navlearn.adapt.sequence as sequence

    assert navlearn.adapt.sequence is sequence and navlearn.AdaptConfig is sequence.AdaptConfig


def test_an_unknown_attribute_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        _ = navlearn.no_such_name  # type: ignore[attr-defined]
    assert not hasattr(navlearn, "relearning")


def _fresh(code: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    return json.loads(out.stdout)


def test_import_navlearn_is_light_and_leaves_the_signal_handlers_alone():
    got = _fresh(
        "import json, signal, sys\n"
        "before = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))\n"
        "import navlearn\n"
        "after = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))\n"
        "heavy = ['pymunk', 'rerun', 'mcap', 'click', 'gymnasium', 'numpy']\n"
        "print(json.dumps({'loaded': [m for m in heavy if m in sys.modules],\n"
        "                  'same': before == after}))\n"
    )
    assert got == {"loaded": [], "same": True}


@pytest.mark.parametrize("order", ["navlearn first", "gymnasium first"])
def test_the_environment_is_registered_whichever_is_imported_first(order):
    first, second = (
        ("navlearn", "gymnasium") if order == "navlearn first" else ("gymnasium", "navlearn")
    )
    got = _fresh(
        f"import json, {first}, {second}\n"
        "print(json.dumps([navlearn.ENV_ID in gymnasium.registry,\n"
        "    gymnasium.registry[navlearn.ENV_ID].entry_point]))\n"
    )
    assert got == [True, "navlearn.sim.env:NavigationEnv"]


def test_the_console_script_is_the_one_that_stops_quietly():
    import tomllib
    from pathlib import Path

    from navlearn.cli import __main__ as entry

    pyproject = tomllib.loads(
        (Path(navlearn.__file__).parent.parent / "pyproject.toml").read_text(encoding="utf-8")
    )
    assert pyproject["project"]["scripts"]["navlearn"] == "navlearn.cli.__main__:run"
    assert callable(entry.run)
