"""The ``navlearn`` command line: parse the options, build a config, call one library
function, print.

``__main__`` is the console script (``navlearn.cli.__main__:run``: it makes a signal during
the imports a one-line stop, then runs ``app``'s group); ``app`` holds the group, how every
command ends and the option types; ``options`` the options several commands share; ``progress``
the progress bars. The commands live in modules by job, each imported only when one of
its commands runs: ``simulate`` (train, run, demo), ``recordings`` (inspect, rebuild,
states, repack, export), ``view`` (view, plot), ``adapt`` (relearn, adapt, table),
``experiments`` (experiment ...) and ``worlds``. They may import the library; the library
never imports them.
"""

import os as _os
import signal as _signal
import sys as _sys


def quiet_stop(signum: int, _frame: object) -> None:
    """Ctrl-C or SIGTERM while the command is still importing: stop in one line, with the
    signal's exit code (``navlearn.cli.app.Main`` puts the usual handling back once it
    runs)."""
    _sys.stderr.write("\nnavlearn: stopped\n")
    _os._exit(128 + signum)


def stop_quietly_while_importing() -> None:
    """The first thing the ``navlearn`` command does: a signal before its handling is in
    place ends it in one line, not a traceback out of some import."""
    _signal.signal(_signal.SIGINT, quiet_stop)
    _signal.signal(_signal.SIGTERM, quiet_stop)
