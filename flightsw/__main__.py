"""``python -m flightsw``: the same as the ``flightsw`` console script."""
import sys

from flightsw.cli import main

sys.exit(main())
