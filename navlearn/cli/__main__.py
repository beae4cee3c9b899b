"""``python -m navlearn.cli``: the command line."""

import sys

from navlearn.cli.app import main

sys.exit(main())
