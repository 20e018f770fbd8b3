"""``python -m stdloc``: the ``stdloc`` command."""

import sys

from stdloc.cli import main

sys.exit(main())
