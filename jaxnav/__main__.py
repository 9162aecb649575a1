"""``python -m jaxnav``: the command line (:mod:`jaxnav.cli`)."""

import sys

from jaxnav.cli import main

sys.exit(main())
