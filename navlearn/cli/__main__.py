"""The ``navlearn`` command (the console script, and ``python -m navlearn.cli``)."""

import sys

from navlearn.cli import stop_quietly_while_importing


def run() -> None:
    """Make a Ctrl-C or SIGTERM during the imports a one-line stop, then import the
    command line (lazily: click and the library load after the handlers are in place)
    and run it."""
    stop_quietly_while_importing()
    from navlearn.cli.app import main

    sys.exit(main())


if __name__ == "__main__":
    run()
