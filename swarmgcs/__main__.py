"""``python -m swarmgcs`` is the ``swarmgcs`` command."""

import sys

from swarmgcs.cli import main

sys.exit(main())
