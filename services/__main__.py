"""``python -m services NAME ...``: how the launcher starts each service process.

A service process builds only its own argument parser and imports only its own modules: the
full ``comply`` parser imports every service (torch, rerun, MuJoCo), which took close to a
minute on a loaded 2-core machine and ran into the launcher's start-up timeout.
"""

import argparse
import sys

from services.cli import SERVICE_MODULES, _service, main

if len(sys.argv) > 1 and sys.argv[1] in SERVICE_MODULES:
    name = sys.argv[1]
    module = _service(name)
    parser = argparse.ArgumentParser(prog=f"python -m services {name}")
    module.add_arguments(parser)
    sys.exit(int(module.main(parser.parse_args(sys.argv[2:])) or 0))
sys.exit(main())
