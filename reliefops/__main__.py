"""``python -m reliefops``: the same command line as the ``reliefops`` script."""

import sys

from reliefops.app.cli import main

sys.exit(main())
