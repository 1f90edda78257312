"""``python -m services NAME ...``: how the launcher starts each service process.

A service process builds only its own argument parser and imports only its own modules (the
other services' libraries would only slow its start).
"""

import argparse
import importlib
import sys

from services import SERVICE_MODULES

if len(sys.argv) < 2 or sys.argv[1] not in SERVICE_MODULES:
    given = repr(sys.argv[1]) if len(sys.argv) > 1 else "none"
    sys.exit(
        f"python -m services: the first argument names the service ({', '.join(SERVICE_MODULES)})"
        f", got {given}; the user's commands are `comply COMMAND` (`comply --help`)"
    )
name = sys.argv[1]
module = importlib.import_module(SERVICE_MODULES[name])
parser = argparse.ArgumentParser(prog=f"python -m services {name}")
module.add_arguments(parser)
sys.exit(int(module.main(parser.parse_args(sys.argv[2:])) or 0))
