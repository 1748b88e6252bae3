"""``python -m coordinator.cli``: the ``swarm`` command line."""

import sys

from coordinator.cli import main

sys.exit(main())
