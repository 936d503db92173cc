"""`python -m contactjax ...`: the console script without an installed entry point."""

import sys

from contactjax.cli import main

sys.exit(main())
