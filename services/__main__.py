"""``python -m services NAME ...``: how the launcher starts each service process."""

import sys

from services.cli import main

sys.exit(main())
