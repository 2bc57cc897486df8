"""``python -m platoon``: the same command line as ``platoon``."""

import sys

from platoon.cli import main

sys.exit(main())
