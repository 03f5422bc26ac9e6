"""What the console costs the machine the rig may share: nothing from a tab out of view (no
status polls, no 3D view, no telemetry), nothing from a hidden 3D view, the 3D view drawn
no faster than its scene changes, and nothing sent to it for a leg at rest.

A tab out of view must be one Chromium really hides; Playwright keeps every page it drives
shown (tests/browser/cdp.py says why), so those tests drive Chromium over the DevTools
protocol itself. Nothing here bounds how fast anything happens: each waits for what it
expects, and a quiet stretch is checked for silence, which a busy machine cannot fake.
"""

import math
import time
from urllib.parse import quote

from playwright.sync_api import expect

from app.viewer.gate import DRAW_RATE_HZ
from app.viewer.scene import ANGLE_STEP_RAD, POSITION_STEP_M
from tests.browser.cdp import Chromium, Tab
from tests.browser.support import TOKEN, ViserProbe, open_console, wait_for

# A stretch in which a live console would poll six times and its 3D view get about 90
# scene frames, and a live subject display about 90 telemetry frames.
QUIET_S = 3.0
# Messages that change the 3D scene (and so make viser's client draw); the plots' are
# GUI messages, which it applies without drawing the scene.
SCENE_UPDATES = ("SetOrientationMessage", "SetPositionMessage", "SceneNodeUpdateMessage")
THIGH, KNEE, ACTUAL = "/leg/thigh_frame", "/leg/thigh_frame/knee_frame", "/markers/actual"


def put_behind(browser: Chromium, tab: Tab) -> Tab:
    """Open a blank tab in front of ``tab``, as an operator switching tabs; ``tab`` must
    then be hidden."""
    front = browser.new_tab("about:blank")
    front.bring_to_front()
    wait_for(lambda: tab.visibility() == "hidden", what="the tab out of view")
    return front


def requests(tab: Tab, path: str) -> int:
    return tab.counts()[0].get(path, 0)


def frames(tab: Tab, path: str) -> int:
    return tab.counts()[1].get(path, 0)


def test_a_console_out_of_view_polls_nothing_and_unloads_its_3d_view(server, tmp_path):
    server.start_walking()
    with Chromium(tmp_path / "chromium") as browser:
        console = browser.new_tab(f"{server.base}/?token={TOKEN}")
        # In view: the status is polled and the 3D view (shown, as the console starts)
        # receives its scene.
        wait_for(lambda: requests(console, "/api/health") >= 2, 60.0, "the console's polls")
        wait_for(lambda: frames(console, "/viewer/ws") > 0, 120.0, "the 3D view's scene")

        put_behind(browser, console)
        wait_for(lambda: console.open_sockets("/viewer/ws") == 0, what="the 3D view unloaded")
        wait_for(lambda: server.get("/api/viewer")["clients"] == 0, what="no viewer client left")
        before = console.counts()
        time.sleep(QUIET_S)
        assert console.counts() == before, "a console out of view asked or received something"
        assert console.evaluate("document.getElementById('viewer').hasAttribute('src')") is False

        # Back in view it polls at once and loads the 3D view again, as it was left.
        console.bring_to_front()
        wait_for(lambda: console.visibility() == "visible", what="the console in view")
        polled = before[0].get("/api/health", 0)
        wait_for(lambda: requests(console, "/api/health") > polled, 30.0, "the polls again")
        wait_for(lambda: console.open_sockets("/viewer/ws") == 1, 60.0, "the 3D view again")
        streamed = before[1].get("/viewer/ws", 0)
        wait_for(lambda: frames(console, "/viewer/ws") > streamed, 120.0, "its scene again")
        assert console.evaluate("document.getElementById('st-safety').textContent") == "Walking"
        assert not console.errors, console.errors
    server.api.post("/api/session/stop")


def test_the_subject_display_out_of_view_takes_no_telemetry(server, tmp_path):
    server.start_walking()
    with Chromium(tmp_path / "chromium") as browser:
        display = browser.new_tab(f"{server.base}/subject#token={TOKEN}")
        wait_for(lambda: frames(display, "/api/telemetry") > 10, 60.0, "telemetry frames")

        put_behind(browser, display)
        wait_for(lambda: display.open_sockets("/api/telemetry") == 0, what="the socket closed")
        before = display.counts()
        time.sleep(QUIET_S)
        assert display.counts() == before, "a display out of view asked or received something"

        # Shown again it connects at once, and the target it draws moves on.
        display.bring_to_front()
        wait_for(lambda: display.visibility() == "visible", what="the display in view")
        got = before[1].get("/api/telemetry", 0)
        wait_for(lambda: frames(display, "/api/telemetry") > got + 10, 30.0, "telemetry again")
        target = "document.getElementById('view').dataset.target"
        first = display.evaluate(target)
        wait_for(lambda: display.evaluate(target) != first, what="the target moving again")
        assert not display.errors, display.errors
    server.api.post("/api/session/stop")


def test_a_hidden_3d_view_is_unloaded(server, pages):
    server.start_walking()
    page = open_console(pages(viewer=True), server)
    frame = page.locator("#viewer")
    wait_for(lambda: server.get("/api/viewer")["clients"] >= 1, 120.0, "the 3D view connected")
    # A dispatched click: a real one waits for two animation frames, which the console's
    # renderer, drawing the 3D view in software WebGL, gives a few times a second.
    page.locator("#viewer-toggle").dispatch_event("click")
    expect(frame).to_be_hidden()
    expect(page.locator("#viewer-note")).to_have_text("The 3D view is hidden.")
    assert frame.get_attribute("src") is None
    wait_for(lambda: server.get("/api/viewer")["clients"] == 0, what="the viewer's socket closed")
    # It stays unloaded while the console polls on, and comes back when shown.
    ticks = server.get("/api/health")["loop"]["ticks"]
    wait_for(lambda: server.get("/api/health")["loop"]["ticks"] > ticks + 2000, what="2 s more")
    assert frame.get_attribute("src") is None and server.get("/api/viewer")["clients"] == 0
    page.locator("#viewer-toggle").dispatch_event("click")
    expect(frame).to_be_visible()
    wait_for(lambda: server.get("/api/viewer")["clients"] >= 1, 120.0, "the 3D view again")
    server.api.post("/api/session/stop")


def test_the_3d_view_draws_no_faster_than_its_scene_changes(server, browser):
    """viser's client draws on demand, but every update keeps it drawing at the display's
    rate for a while; its page is served with animation frames held to the scene's rate.

    Counted on viser's page with no scene (its socket leads nowhere), so that the frames
    come as fast as the display's and not as fast as software WebGL manages a scene. Not
    from ``pages``: that page's failed connection is logged as an error, on purpose."""
    page = browser.new_page()
    try:
        nowhere = quote("ws://127.0.0.1:9/", safe="")
        page.goto(f"{server.base}/viewer/?token={TOKEN}&websocket={nowhere}")
        gaps = page.evaluate(
            """() => new Promise((done) => {
              const times = [];
              const tick = (now) => {
                times.push(now);
                if (times.length < 40) requestAnimationFrame(tick);
                else done(times.slice(1).map((t, i) => t - times[i]));
              };
              requestAnimationFrame(tick);
            })"""
        )
    finally:
        page.close()
    # Held to the rate, no two frames come closer than its period (less the few ms the
    # cap allows for the display's jitter); the display alone gives ~16.7 ms.
    assert min(gaps) >= 1000 / DRAW_RATE_HZ - 5, sorted(gaps)[:5]


class ScenePoses(ViserProbe):
    """A viser client that keeps each pose it is sent: the hip's and the knee's angle
    (from their frames' quaternions) and the markers' positions."""

    def __init__(self, url: str):
        super().__init__(url)
        self.sent: dict[str, list[tuple[float, ...]]] = {}

    def take(self, message: dict, sent: float) -> None:
        if message["type"] == "SetOrientationMessage":
            w, _, y, _ = message["wxyz"]  # a turn about y (app/viewer/scene.py)
            self.sent.setdefault(message["name"], []).append((-2 * math.atan2(y, w),))
        elif message["type"] == "SetPositionMessage":
            self.sent.setdefault(message["name"], []).append(tuple(message["position"]))

    def clear(self) -> None:
        self.sent.clear()
        self.kinds.clear()


def test_the_3d_view_is_sent_only_changes_that_show(server):
    """A pose is sent only when it moved visibly: a leg settling after a walk, its
    sensors' noise and its last slow drift included, sends nothing that would not show,
    and at rest nothing at all, so viser's clients draw nothing. Walking, it is sent."""
    server.start_walking()
    poses = ScenePoses(f"ws://127.0.0.1:{server.port}/viewer/ws?token={TOKEN}")
    try:
        poses.receive_for(1.0)  # the scene as it stands, then the walk
        poses.clear()
        poses.receive_for(1.0)
        assert len(poses.sent.get(THIGH, [])) > 5, poses.kinds  # the walking leg is sent
        server.api.post("/api/session/stop")
        poses.clear()
        poses.receive_for(4.0)  # the leg comes to rest
        steps = {THIGH: ANGLE_STEP_RAD, KNEE: ANGLE_STEP_RAD, ACTUAL: POSITION_STEP_M}
        for name, step in steps.items():
            sent = poses.sent.get(name, [])
            moves = [
                max(abs(a - b) for a, b in zip(later, earlier, strict=True))
                for later, earlier in zip(sent[1:], sent[:-1], strict=True)
            ]
            assert all(move >= step * 0.999 for move in moves), (name, sorted(moves)[:5])

        def still() -> bool:
            poses.clear()
            poses.receive_for(2.0)
            return not any(poses.kinds.get(kind) for kind in SCENE_UPDATES)

        wait_for(still, 60.0, "2 s in which the leg at rest was sent nothing")
    finally:
        poses.close()
        server.api.post("/api/session/stop")
