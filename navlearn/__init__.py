"""navlearn: Minato & Asada's environmental-change adaptation for mobile robot navigation.

The names a user needs are here (``__all__``), each loaded from its module on first use,
so that ``import navlearn`` imports none of the simulator, recorder or viewer::

    import navlearn
    world = navlearn.load_world("E1")
    summary = navlearn.record_training(world, "p1.mcap", trials=2000)
    table = navlearn.adapt_sequence(["E1", "E2"], "runs/seq", config=navlearn.preset("paper"))

The Gymnasium environment ``navlearn/Navigation-v0`` (:data:`ENV_ID`) is registered as
soon as Gymnasium is imported, before or after navlearn. Importing navlearn does nothing
else (the command line's signal handling is the command line's: ``navlearn.cli``).
"""

from __future__ import annotations

import importlib as _importlib
import importlib.util as _importlib_util
import sys as _sys
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

ENV_ID = "navlearn/Navigation-v0"

# name -> the module it lives in. The whole algorithm, navlearn.adapt.sequence.adapt, is
# ``adapt_sequence`` here: ``navlearn.adapt`` is its package, which ``import
# navlearn.adapt.X`` needs to find
_HOMES: dict[str, str] = {
    "adapt_sequence": "navlearn.adapt.sequence:adapt",
    "preset": "navlearn.adapt.runfile",
    "read_run_file": "navlearn.adapt.runfile",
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
}

__all__ = [
    "ENV_ID",
    "AdaptConfig",
    "LearnConfig",
    "NoiseSpec",
    "RelearnConfig",
    "World",
    "__version__",
    "adapt_sequence",
    "evaluate",
    "load_world",
    "open_recording",
    "preset",
    "read_run_file",
    "record_application",
    "record_training",
    "relearn",
    "table_from_recordings",
]  # ENV_ID, __version__ and the names of _HOMES (a test holds them equal)

if TYPE_CHECKING:  # what the lazy names are, for type checkers and editors
    from navlearn.adapt.config import AdaptConfig, RelearnConfig
    from navlearn.adapt.relearn import relearn
    from navlearn.adapt.runfile import preset, read_run_file
    from navlearn.adapt.sequence import adapt as adapt_sequence
    from navlearn.adapt.sequence import table_from_recordings
    from navlearn.learn.learner import LearnConfig, evaluate
    from navlearn.learn.runs import record_application, record_training
    from navlearn.replay.reader import open_recording
    from navlearn.sim.noise import NoiseSpec
    from navlearn.sim.world import World, load_world


def __getattr__(name: str) -> Any:
    """A public name, imported from its module the first time it is asked for (PEP 562)."""
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'navlearn' has no attribute {name!r}")
    module, _, attr = home.partition(":")
    value = getattr(_importlib.import_module(module), attr or name)
    globals()[name] = value  # asked for once
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})


def _register_env() -> None:
    # lazy: called once Gymnasium is imported (by whoever imports it), never importing it
    from gymnasium.envs.registration import register, registry

    if ENV_ID not in registry:
        register(id=ENV_ID, entry_point="navlearn.sim.env:NavigationEnv")


class _RegisterWithGymnasium:
    """An import finder that lets Gymnasium's own import run, then registers the
    environment; it removes itself at its first use (so only Gymnasium's import is
    touched, once)."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> Any:
        if name != "gymnasium":
            return None
        if self in _sys.meta_path:
            _sys.meta_path.remove(self)
        spec = _importlib_util.find_spec(name)
        loader = spec.loader if spec is not None else None
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        exec_module = loader.exec_module

        def exec_then_register(module: Any) -> None:
            exec_module(module)
            _register_env()

        loader.exec_module = exec_then_register  # type: ignore[method-assign]
        return spec


if "gymnasium.envs.registration" in _sys.modules:
    _register_env()
elif not any(isinstance(f, _RegisterWithGymnasium) for f in _sys.meta_path):
    _sys.meta_path.insert(0, _RegisterWithGymnasium())
