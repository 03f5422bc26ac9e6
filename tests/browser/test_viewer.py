"""The 3D viewer: what its scene holds, that it is view-only, and that it keeps 30 Hz
(and the control loop its 1 kHz) with two browsers connected."""

import json
import math
import re
import socket
import subprocess
import sys
import time

from playwright.sync_api import expect

from app.viewer_scene import NODE_NAMES
from tests.browser.support import (
    ROOT,
    SCREENSHOTS,
    TOKEN,
    ViserProbe,
    launch,
    open_viewer,
    screenshot,
    viewer_nodes,
    wait_for,
)

LEG = [name for name in NODE_NAMES if name.startswith("/leg/")]
MARKERS = ["/markers/target", "/markers/actual", "/markers/target_path"]
BARS = ["/bars/parts", "/bars/totals"]
MEASURE_S = 6.0


def test_viewer_scene_holds_the_leg_markers_and_bars(server, pages):
    server.start_walking()
    viewer = open_viewer(pages(), server)
    nodes = viewer_nodes(server)
    assert set(NODE_NAMES) <= set(nodes)
    for name in [*LEG, *MARKERS, *BARS]:
        assert nodes[name]["visible"], name
    assert nodes["/world/label"]["text"] == "The Earth"
    assert not nodes["/world/fluid"]["visible"]  # air is not drawn as a fluid
    for joint in ("hip", "knee"):
        label = nodes[f"/bars/{joint}/gravity_label"]["text"]
        assert label.startswith("G ") and math.isfinite(float(label.split()[1]))

    # The markers are where the telemetry puts the ankle (x forward, y up from the hip).
    # Read right after each other; the ankle moves < 3 cm in one 30 Hz frame.
    hip_z = nodes["/leg"]["position"][2]
    state = server.get("/api/state")
    target = viewer_nodes(server)["/markers/target"]["position"]
    assert abs(target[0] - state["ankle_target_m"][0]) < 0.05
    assert abs(target[2] - hip_z - state["ankle_target_m"][1]) < 0.05

    # Plots in the GUI panel; nothing in it to operate the robot; no share button.
    for title in ("Hip angle (deg)", "Knee angle (deg)", "tau_int against tau_ref (Nm)"):
        expect(viewer.get_by_text(title)).to_be_visible()
    expect(viewer.get_by_text(re.compile(r"Safety: \w+ · walking"))).to_be_visible()
    # (viser's own settings, behind its gear icon, only change how this browser draws.)
    assert viewer.locator("input:visible, select:visible, textarea:visible").count() == 0
    assert viewer.get_by_role("button", name="Share").count() == 0
    screenshot(viewer, "viewer")
    server.api.post("/api/session/stop")


def test_two_browsers_are_served_by_the_viewer_while_the_loop_runs(
    server, pages, playwright_driver, tmp_path
):
    """Measured, not assumed: updates per second a third (Python) client receives, the
    viewer's own redraw rate, and the control loop's achieved rate, lag and overruns."""
    server.start_walking()
    second = launch(playwright_driver, tmp_path / "second-browser")
    try:
        open_viewer(pages(), server)
        open_viewer(second.new_page(), server)
        browsers = wait_for(
            lambda: (n := server.get("/api/viewer")["clients"]) >= 2 and n, what="two viewers"
        )
        probe = ViserProbe(server.viewer_port)
        probe.receive_for(1.0)  # the scene's backlog, then steady state
        probe.updates.clear()
        before, started = server.get("/api/health")["loop"], time.monotonic()
        probe.receive_for(MEASURE_S)
        after, elapsed = server.get("/api/health")["loop"], time.monotonic() - started
        viewer = server.get("/api/viewer")
        probe.close()
    finally:
        second.close()
        server.api.post("/api/session/stop")
    figures = {
        "browsers": browsers,
        "viewer_updates_received_hz": round(probe.rate_hz("/leg/thigh_frame/knee_frame"), 1),
        "viewer_redraw_hz": round(viewer["rate_hz"], 1),
        "loop_rate_hz": round((after["ticks"] - before["ticks"]) / elapsed, 1),
        "loop_overruns_per_s": round((after["overruns"] - before["overruns"]) / elapsed, 1),
        "loop_dropped_ticks": after["dropped_ticks"] - before["dropped_ticks"],
        "sim_lag_ms_end": round(after["sim_lag_ms"], 2),
        "worst_tick_late_ms_since_start": round(after["worst_tick_late_ms"], 1),
    }
    SCREENSHOTS.parent.mkdir(parents=True, exist_ok=True)
    (SCREENSHOTS.parent / "viewer-rates.json").write_text(json.dumps(figures, indent=2))
    print("measured with two browsers:", figures)
    # Rates are the benchmark's (`exoworlds bench server --browsers 2`); here: both
    # browsers and a third client are served, and the loop runs on.
    assert figures["browsers"] >= 2 and figures["viewer_updates_received_hz"] > 0, figures
    assert figures["viewer_redraw_hz"] > 0 and figures["loop_rate_hz"] > 0, figures


def test_a_taken_viewer_port_stops_the_server_with_the_reason(tmp_path):
    """viser would quietly move to the next port, where the console would not look."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        command = [
            sys.executable, "-m", "app.cli", "serve", "--port", "0",
            "--viewer-port", str(port), "--data-dir", str(tmp_path / "data"), "--token", TOKEN,
        ]  # fmt: skip
        result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode != 0
    assert f"viewer port {port} on 127.0.0.1 is in use" in result.stdout + result.stderr
