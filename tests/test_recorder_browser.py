"""The recorder's web viewer in headless Chromium: a real run's recording, shown in its blueprint.

Records a short lockstep episode with the recorder as its own process, serves the .rrd as
``comply view --web`` does (compacted; Rerun's web viewer and gRPC server on 127.0.0.1), opens the
page in Debian's Chromium through Playwright (software WebGL) and checks that the viewer
loaded the recording: the page is Rerun's viewer, it streams from our gRPC server, and the
screen shows the controller-mode state track in the blueprint's colour for "normal". The last
screenshot is saved to ``docs/img/viewer.png``.

Needs ``pip install -e '.[browser]'`` and ``apt-get install chromium``; skips without them.
Marked ``browser`` (``-m "not browser"`` leaves it out): it records a 2-s episode and waits up to
75 s for the viewer; on this 2-core machine, busy with other sessions' jobs, it took 4–6 min.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from services.recorder.mapping import MODE_COLORS

pytestmark = [pytest.mark.processes, pytest.mark.browser]

REPO = Path(__file__).resolve().parent.parent
CHROMIUM = os.environ.get("COMPLY_CHROMIUM", "/usr/bin/chromium")
SCREENSHOT = REPO / "docs" / "img" / "viewer.png"
CHROMIUM_ARGS = [
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
]
LOAD_TIMEOUT_S = 75.0  # the viewer renders in software (SwiftShader)


LANE_ALPHA = 0.785  # the state timeline draws a lane's colour at this opacity over white


def _lane_pixels(png: Path, rgb: tuple[int, int, int], tol: int = 8) -> int:
    """Pixels of a screenshot showing a state lane of colour ``rgb`` (within ``tol``).

    The colour is the recorder's (``StateConfiguration``), not the viewer's palette, so these
    pixels show that the recording's styles reached the screen.
    """
    from PIL import Image

    a = np.asarray(Image.open(png).convert("RGB"), dtype=np.int16)
    shown = LANE_ALPHA * np.array(rgb) + (1 - LANE_ALPHA) * 255.0
    return int(np.all(np.abs(a - shown) <= tol, axis=-1).sum())


def _chromium() -> str:
    """The Chromium executable, or skip the test saying what is missing."""
    pytest.importorskip(
        "playwright.sync_api", reason="playwright is not installed (pip install -e '.[browser]')"
    )
    if Path(CHROMIUM).is_file():
        return CHROMIUM
    found = shutil.which("chromium")
    if found is None:
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium)")
    return found


def test_web_viewer_shows_the_blueprint_of_a_real_run(tmp_path):
    exe = _chromium()
    from playwright.sync_api import sync_playwright
    from test_recorder import record_episode

    from services.recorder.viewer import optimize_rrd, serve_web, stop_server

    recorded = record_episode(tmp_path, duration_s=2.0, at_s=1.2)  # before the browser runs
    served = optimize_rrd(recorded.rrd, tmp_path / "served.rrd")  # what `comply view --web` does
    server, url = serve_web(served)
    grpc_port = url.rsplit("%3A", 1)[1].split("%2F", 1)[0]
    logs: list[str] = []
    shot = tmp_path / "viewer.png"
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
            _check_viewer(browser, url, grpc_port, shot, logs)
            browser.close()
    finally:
        stop_server(server)
    SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(shot, SCREENSHOT)


def _check_viewer(browser, url: str, grpc_port: str, shot: Path, logs: list[str]) -> None:
    """Open the viewer; wait until the mode track is on screen; leave a screenshot at shot."""
    page = browser.new_page(viewport={"width": 1440, "height": 810})
    page.on("console", lambda m: logs.append(m.text))
    page.goto(url)
    assert page.title() == "Rerun Viewer"
    assert page.locator("canvas").count() >= 1
    deadline = time.monotonic() + LOAD_TIMEOUT_S
    normal = 0
    while time.monotonic() < deadline:
        time.sleep(8.0)
        page.screenshot(path=str(shot), timeout=45_000)
        normal = _lane_pixels(shot, MODE_COLORS["normal"])
        if normal > 2000:
            break
    streaming = [line for line in logs if "Streaming messages from gRPC endpoint" in line]
    assert any(f"port: {grpc_port}" in line for line in streaming), logs[-20:]
    assert normal > 2000, f"the mode track did not appear ({normal} pixels of its colour)"
    time.sleep(3.0)  # let the other views settle before the picture for the docs
    page.screenshot(path=str(shot), timeout=45_000)
    page.close()
