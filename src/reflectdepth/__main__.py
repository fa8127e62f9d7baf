"""``python -m reflectdepth`` runs the CLI."""

import sys

from reflectdepth.cli import main

sys.exit(main())
