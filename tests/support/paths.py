"""The checkout's folders, for tests wherever they lie below ``tests/``."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
"""The checkout."""
MODELS = REPO / "models"
SCENARIOS = REPO / "deploy" / "scenarios"
GOLDEN = REPO / "tests" / "golden"
