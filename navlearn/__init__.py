"""navlearn: Minato & Asada's environmental-change adaptation for mobile robot navigation.

Importing the package registers the Gymnasium environment ``navlearn/Navigation-v0``.
"""

import os as _os
import signal as _signal
import sys as _sys


def _quiet_stop(signum: int, _frame: object) -> None:
    """Ctrl-C or SIGTERM while the ``navlearn`` command is still importing: stop in one
    line (``navlearn.cli.app.Main`` puts the usual handling back once it runs)."""
    _sys.stderr.write("\nnavlearn: stopped\n")
    _os._exit(128 + signum)


if _os.path.basename(getattr(_sys.modules.get("__main__"), "__file__", "") or "") == "navlearn":
    _signal.signal(_signal.SIGINT, _quiet_stop)
    _signal.signal(_signal.SIGTERM, _quiet_stop)

from gymnasium.envs.registration import register, registry  # noqa: E402

__version__ = "0.1.0"

ENV_ID = "navlearn/Navigation-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="navlearn.sim.env:NavigationEnv")
