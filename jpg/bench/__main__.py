"""``python -m jpg.bench``: see :mod:`jpg.bench.cli`."""

import sys

from jpg.bench.cli import main

sys.exit(main())
