"""Where the checkout keeps what the commands use by default."""

from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
"""The checkout: ``deploy/``, ``models/`` and ``runs/`` lie in it."""
DEMO_SCENARIO = REPO / "deploy" / "scenarios" / "demo.toml"
"""The scenario of ``comply demo`` and the default of ``comply up``."""
MODELS_DIR = REPO / "models"
"""The shipped model repository (``models/README.md``)."""
RUNS_DIR = REPO / "runs"
"""Where ``comply demo`` writes its evaluation and recording."""
