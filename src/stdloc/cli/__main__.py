"""``python -m stdloc.cli``: the ``stdloc`` command."""

import sys

from stdloc.cli import main

sys.exit(main())
