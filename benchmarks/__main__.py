"""`python -m benchmarks`: run every benchmarks/bench_*.py (see benchmarks/runner.py)."""

import sys

from benchmarks.runner import main

sys.exit(main())
