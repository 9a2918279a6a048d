"""``python -m sitl``: the same as ``slot-sitl``."""

import sys

from sitl.cli import main

sys.exit(main())
