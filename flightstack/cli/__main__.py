"""``python -m flightstack.cli``: the same as ``flightstack``."""

import sys

from flightstack.cli import main

sys.exit(main())
