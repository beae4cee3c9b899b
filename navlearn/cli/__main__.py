"""``python -m navlearn.cli``: the command line."""

import sys

from navlearn.cli.main import main

sys.exit(main())
