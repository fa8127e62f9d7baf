"""``python -m reflectdepth.cli`` runs the CLI (as ``python -m reflectdepth`` does)."""

import sys

from reflectdepth.cli import main

sys.exit(main())
