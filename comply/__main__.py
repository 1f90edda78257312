"""``python -m comply ...``: the ``comply`` command."""

import sys

from comply.cli import main

sys.exit(main())
