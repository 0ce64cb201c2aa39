"""``python -m benchmarks.cli``: the same as ``throttle-bench``."""

from benchmarks.cli import main

raise SystemExit(main())
