"""Robot description files for tests: the shipped Panda's with some keys changed."""

from __future__ import annotations

from pathlib import Path

from tests.support.paths import REPO

PANDA_FILE = (REPO / "deploy" / "robots" / "panda.toml").read_text(encoding="utf-8")


def franka_like(folder: Path, name: str = "franka.toml") -> Path:
    """The Panda as a torque-controlled Franka with a raw F/T sensor presents it: the arm adds
    gravity to the command itself (``gravity = "bridge"``), the wrench holds the tool's weight
    (``[ft] compensated = false``). Written to ``folder / name``."""
    text = PANDA_FILE.replace('gravity = "controller"', 'gravity = "bridge"')
    text = text.replace("compensated = true", "compensated = false")
    assert text.count('"bridge"') == 1 and "compensated = false" in text
    path = folder / name
    path.write_text(text, encoding="utf-8")
    return path
