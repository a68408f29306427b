"""``python -m formation_env``: the ``formation-env`` command line."""

import sys

from .cli import main

sys.exit(main())
