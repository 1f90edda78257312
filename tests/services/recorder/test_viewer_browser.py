"""The recorder's web viewer in headless Chromium: a real run's recording, shown in its blueprint.

Records a lockstep episode as ``comply eval --detector bigru --record`` runs it (sim,
controller, predictor with the shipped models, supervisor and recorder, each
its own process; a collision on a flat table), checks that the Fig. 7 entities hold data,
serves the .rrd as ``comply view --web`` does (compacted; Rerun's web viewer and gRPC server on
127.0.0.1), opens the page in Debian's Chromium through Playwright (software WebGL) and checks
that the viewer loaded the recording: the page is Rerun's viewer, it streams from our gRPC
server, and the screen shows the controller-mode state track in the blueprint's colours for
"normal" and for "adaptive" (the detected collision). With ``COMPLY_UPDATE_SCREENSHOT=1`` the
last screenshot replaces ``docs/img/viewer.png`` (the README's picture); otherwise it stays in the
test's temporary folder.

Needs ``pip install -e '.[browser]'`` and ``apt-get install chromium``; skips without them.
Marked ``browser`` (``-m "not browser"`` leaves it out): it records a 6-s episode and waits up to
180 s for the viewer to finish drawing.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from comply.launcher.detection import Detection, check_models
from comply.launcher.episode import episode_services
from comply.launcher.launcher import LaunchPlan, run
from services.recorder.mapping import MODE_COLORS
from services.recorder.readback import read_tracks
from tests.support.paths import REPO

pytestmark = [pytest.mark.processes, pytest.mark.browser]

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
LOAD_TIMEOUT_S = 180.0  # the viewer renders in software (SwiftShader): slow, slower when busy
SHOT_TIMEOUT_MS = 120_000  # one screenshot took over 45 s at load 30 on 2 cores
POLL_S = 8.0  # between screenshots; two equal ones in a row: the viewer has drawn everything
VIEWPORT = {"width": 1600, "height": 1000}  # the docs' picture: seven panels and the 3-D view

# deploy/scenarios/flat_collision.toml, shortened: the window is full (20 × 33 ms) long before
# the box appears, and 3 s are left to detect it, go compliant and start to recover.
# The defaults of docs/scenarios.md: lockstep, seed 0, flat table, a 10-cm circle every 4 s at
# 10 N, a 4-cm box placed 0.3 s ahead of the tool.
SCENARIO = """
name = "viewer"
duration_s = 6.0
[[disturbances]]
kind = "collision"
at_s = 2.5
duration_s = 1.5
"""
# The supervisor's lockstep fail-safe (no score for 5 s of wall time) tripped before the box in
# 2 of 4 runs on this 2-core machine at load 30: a starved predictor, and a picture of the
# fail-safe instead of the detection. The picture is of the detection, so the test waits longer.
SUPERVISOR = "[supervisor]\nlockstep_score_deadline_s = 60.0\n"
DETECTION = Detection(detector="bigru", models_dir=str(REPO / "models"))  # the shipped set
FIG7 = (
    "/predictor/force/measured",
    "/predictor/force/mean",
    "/predictor/force/upper_3sigma",
    "/predictor/force/lower_3sigma",
    "/predictor/score/relative",
    "/supervisor/abnormal_score",
    "/supervisor/threshold",
)
"""The Fig. 7 series beyond the controller's own: what a run without a predictor leaves empty
(and one score series per served model, :func:`_model_series`)."""


def _model_series() -> tuple[str, ...]:
    """The score entity of each model DETECTION serves (the repository's newest versions)."""
    from common.forcemodel.repository import resolve
    from services.recorder.mapping import entity_part

    out = []
    for name in DETECTION.models.split(","):
        d = resolve(Path(DETECTION.models_dir), name)
        out.append(f"/predictor/score/{entity_part(f'{d.parent.name}@{d.name}')}")
    return tuple(out)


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


def _record_detecting_episode(tmp: Path) -> Path:
    """Run the episode with detection and the recorder, as ``comply eval``; its .rrd."""
    check_models(DETECTION)
    scenario = tmp / "viewer.toml"
    scenario.write_text(SCENARIO)
    runs = tmp / "runs"
    services = episode_services(str(scenario), "adaptive", DETECTION)
    sim = services["sim"]
    sim[sim.index("--await") + 1] += ",recorder"  # the recorder sees the first tick
    services["recorder"] = ["--scenario", str(scenario), "--out", str(runs)]
    supervisor = tmp / "supervisor.toml"
    supervisor.write_text(SUPERVISOR)
    services["supervisor"] += ["--config", str(supervisor)]
    plan = LaunchPlan(
        services=services,
        start_timeout_s=180.0,  # five processes import torch & co.: slow on a loaded machine
    )
    code, launcher = run(plan, out=io.StringIO())
    assert code == 0, "\n".join(launcher.lines_of("sim") + launcher.lines_of("predictor"))
    rrd = runs / "viewer" / "recording.rrd"
    assert rrd.is_file(), "\n".join(launcher.lines_of("recorder"))
    return rrd


def _check_fig7_data(rrd: Path) -> None:
    """The recording holds the predictor's scores, the decisions and the collision's mode change."""
    messages = json.loads((rrd.parent / "recording.json").read_text())["messages"]
    assert messages.get("score", 0) >= 100, messages  # every 11 ticks from the first window on
    assert messages["status"] >= messages["score"]  # a decision on every score
    tracks = read_tracks(rrd)
    for entity in FIG7 + _model_series():  # a row per score (predictor), per decision
        per = "score" if entity.startswith("/predictor/") else "status"
        assert len(tracks[entity]) == messages[per], entity
    mean = tracks["/predictor/force/mean"].values
    assert np.all(tracks["/predictor/force/upper_3sigma"].values > mean)
    assert np.all(tracks["/predictor/force/lower_3sigma"].values < mean)
    events = tracks["/episode/events#text"]
    onsets = [t for t, e in zip(events.t_s, events.values, strict=True) if "onset" in e]
    log = tracks["/supervisor/log#text"].values
    # No onset: the tool never reached the box, e.g. a fail-safe (no score for 5 s of wall
    # time: a starved predictor on an overloaded machine) made the robot compliant before it.
    assert onsets, f"the collision never acted; supervisor: {log}"
    onset_s = onsets[0]
    abnormal, threshold = tracks["/supervisor/abnormal_score"], tracks["/supervisor/threshold"]
    below = (abnormal.values < threshold.values) & (abnormal.t_s >= onset_s)
    assert below.any(), f"not detected; supervisor: {log}"  # the models saw the collision
    requested = tracks["/supervisor/mode#state"]
    assert "adaptive" in [
        m for m, t in zip(requested.values, requested.t_s, strict=True) if t >= onset_s
    ]
    modes = tracks["/control/mode#state"].values
    assert modes[0] == "normal" and "adaptive" in modes, modes  # and the controller complied
    assert len(tracks["/control/mode_marker"]) == len(modes)


def test_web_viewer_shows_the_blueprint_of_a_real_run(tmp_path):
    exe = _chromium()
    from playwright.sync_api import sync_playwright

    from services.recorder.viewer import optimize_rrd, serve_web, stop_server

    t0 = time.monotonic()
    rrd = _record_detecting_episode(tmp_path)  # before the browser runs
    print(f"episode recorded in {time.monotonic() - t0:.0f} s")
    _check_fig7_data(rrd)
    served = optimize_rrd(rrd, tmp_path / "served.rrd")  # what `comply view --web` does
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
    if os.environ.get("COMPLY_UPDATE_SCREENSHOT") == "1":
        shutil.copyfile(shot, SCREENSHOT)


def _check_viewer(browser, url: str, grpc_port: str, shot: Path, logs: list[str]) -> None:
    """Open the viewer; wait until the mode lanes are on screen and the screen has stopped
    changing (the whole recording streamed and drawn); leave that screenshot at shot."""
    page = browser.new_page(viewport=VIEWPORT)
    page.on("console", lambda m: logs.append(m.text))
    page.goto(url)
    assert page.title() == "Rerun Viewer"
    assert page.locator("canvas").count() >= 1
    deadline = time.monotonic() + LOAD_TIMEOUT_S
    lanes: dict[str, int] = {}
    previous, settled = b"", False
    while time.monotonic() < deadline:
        time.sleep(POLL_S)
        page.screenshot(path=str(shot), timeout=SHOT_TIMEOUT_MS)
        lanes = {m: _lane_pixels(shot, MODE_COLORS[m]) for m in ("normal", "adaptive")}
        current = shot.read_bytes()
        settled, previous = current == previous, current
        if lanes["normal"] > 2000 and lanes["adaptive"] > 200 and settled:
            break
    page.close()
    streaming = [line for line in logs if "Streaming messages from gRPC endpoint" in line]
    assert any(f"port: {grpc_port}" in line for line in streaming), logs[-20:]
    # Pixels of the lanes' colours: the recording's styles reached the screen, and the
    # collision's detection (adaptive) with them.
    assert lanes["normal"] > 2000, f"the mode track did not appear ({lanes})"
    assert lanes["adaptive"] > 200, f"no adaptive lane on screen ({lanes})"
    assert settled, f"the viewer was still drawing after {LOAD_TIMEOUT_S:.0f} s"
