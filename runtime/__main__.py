"""``python -m a4d_edge.runtime run --config FILE.toml``: the runtime without the full CLI."""

import sys

from .cli import main

sys.exit(main())
