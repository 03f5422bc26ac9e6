"""The 3D viewer: what its scene holds, that it is view-only, and that it keeps serving
two browsers while the control loop keeps control (its rates are measured by
``exoworlds bench server``, not asserted here)."""

import json
import math
import re
import time

import httpx
import pytest
from playwright.sync_api import expect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from app.viewer.scene import NODE_NAMES
from tests.browser.support import (
    SCREENSHOTS,
    TOKEN,
    ViserProbe,
    launch,
    listening_ports,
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
        assert label.startswith("\u2212G ") and math.isfinite(float(label.split()[1]))

    # The markers are where the telemetry puts the ankle (x forward, y up from the hip).
    # Read right after each other; the ankle moves < 3 cm in one 30 Hz frame, but a
    # busy machine can hold a redraw back, so a pair read one frame apart is read again.
    hip_z = nodes["/leg"]["position"][2]

    def marker_on_target() -> bool:
        state = server.get("/api/state")
        target = viewer_nodes(server)["/markers/target"]["position"]
        return (
            abs(target[0] - state["ankle_target_m"][0]) < 0.05
            and abs(target[2] - hip_z - state["ankle_target_m"][1]) < 0.05
        )

    wait_for(marker_on_target, what="the target marker where the state puts the ankle")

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
        probe = ViserProbe(f"ws://127.0.0.1:{server.port}/viewer/ws?token={TOKEN}")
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
    # browsers and a third client are served, the pose at least once a second, and the
    # loop keeps more than half its rate (at half, the rig stops: control is lost).
    knee = probe.updates.get("/leg/thigh_frame/knee_frame", [])
    assert figures["browsers"] >= 2 and len(knee) >= MEASURE_S, figures
    assert figures["viewer_redraw_hz"] > 0, figures
    assert figures["loop_rate_hz"] > 500.0, figures


def test_the_viewer_is_served_only_with_the_token_and_only_to_its_own_origin(server):
    page = httpx.get(f"{server.base}/viewer/")
    assert page.status_code == 401 and "token" in page.json()["detail"]
    page = httpx.get(f"{server.base}/viewer/", params={"token": TOKEN})
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")

    socket = f"ws://127.0.0.1:{server.port}/viewer/ws"
    for url, origin in [
        (socket, None),  # no token
        (f"{socket}?token=wrong-token-0123456789", None),
        (f"{socket}?token={TOKEN}", "http://attacker.example"),  # a page of another site
        (f"{socket}?token={TOKEN}", "null"),  # a sandboxed frame
    ]:
        with pytest.raises(InvalidStatus) as refused:
            ViserProbe(url, origin=origin)
        assert refused.value.response.status_code == 403, (url, origin)

    # The console's own origin, with the token: the scene arrives.
    probe = ViserProbe(f"{socket}?token={TOKEN}", origin=server.base)
    probe.receive_for(0.5)
    probe.close()


def test_viser_s_own_port_refuses_everyone_but_the_gate(server):
    ports = listening_ports(server.process.pid) - {server.port}
    assert len(ports) == 1, ports  # the API's port and viser's, nothing else
    probe = ViserProbe(f"ws://127.0.0.1:{ports.pop()}/")
    with pytest.raises(ConnectionClosed) as closed:
        probe.receive_for(2.0)
    assert closed.value.rcvd.code == 1008 and "/viewer/ws" in closed.value.rcvd.reason
    assert "refused a connection to viser's port" in server.output()


def test_a_share_request_opens_no_tunnel(server):
    """viser would answer a ShareUrlRequest by opening a public tunnel to the scene; the
    gate drops it (and viser's handler for it is gone), so no answer ever comes."""
    probe = ViserProbe(f"ws://127.0.0.1:{server.port}/viewer/ws?token={TOKEN}")
    probe.receive_for(0.5)
    for kind in ("ShareUrlRequest", "ShareUrlDisconnect", "GuiUpdateMessage"):
        probe.send({"type": kind})
    probe.receive_for(1.5)
    probe.close()
    log = wait_for(lambda: (text := server.output()).count("from a browser") >= 3 and text)
    for kind in ("ShareUrlRequest", "ShareUrlDisconnect", "GuiUpdateMessage"):
        assert f"viewer: dropped a {kind} from a browser" in log
    assert not probe.messages_of("ShareUrlUpdated")
