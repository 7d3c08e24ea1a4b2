"""``python -m flightstack``: the same command line as the ``flightstack`` console script."""

import sys

from flightstack.cli import main

sys.exit(main())
