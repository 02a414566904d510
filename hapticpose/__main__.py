"""``python -m hapticpose``."""

import sys

from hapticpose.cli import main

sys.exit(main())
