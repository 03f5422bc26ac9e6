"""Degraded loop timing in the console's status bar: an amber warning with its figures
and what to do, beside a state it never changes (the rig keeps walking), gone when the
episode ends; the bar and GET /api/health say the same at both moments."""

from playwright.sync_api import expect

from tests.browser.support import (
    WALKING,
    open_console,
    safety_chip,
    screenshot,
    wait_for,
)

STALL_MS = 12.0  # over the 10 ms that make an episode at once; far under the drives' timeout


def figures(timing: dict) -> str:
    """The bar's figures for /api/health's ``timing``, as app/static/state.js words them."""

    def short(x: float) -> str:
        return f"{x:.2f}" if x < 1 else f"{x:.1f}" if x < 10 else f"{x:.0f}"

    late = 100 * timing["late_share"]
    return f"worst stall {short(timing['worst_stall_ms'])} ms · {short(late)} % late"


def test_a_loop_stall_shows_degraded_timing_beside_the_walking_state(server, pages):
    server.start_walking()
    page = open_console(pages(), server)
    expect(safety_chip(page)).to_have_text(WALKING)
    warning = page.locator("#st-timing-wrap")

    def timing() -> dict:
        return server.get("/api/health")["timing"]

    # This machine's own load may degrade the timing (5 % of ticks late): start clean.
    wait_for(lambda: not timing()["degraded"], 60.0, "good timing before the stall")
    expect(warning).to_be_hidden()

    response = server.api.post(
        "/api/sim/faults", json={"type": "loop_stall", "joint": "hip", "value": STALL_MS}
    )
    assert response.status_code == 200, response.text
    expect(warning).to_be_visible()
    expect(page.locator("#st-timing-k")).to_have_text("Timing degraded")
    # The bar and the health route agree: the figures, the hint (and the stall is there).
    wait_for(
        lambda: page.locator("#st-timing").text_content() == figures(timing()),
        what="the bar's figures to be the health route's",
    )
    now = timing()
    # The stall delays the next tick by its length less the tick it was due in.
    assert now["degraded"] and now["worst_stall_ms"] > 10.0, now
    assert now["hint"] == "close other programs; on the rig's PC use a real-time kernel"
    expect(page.locator("#st-timing-hint")).to_have_text(now["hint"])
    # A warning, not a stop: the state is what it was, and the rig walks on.
    expect(safety_chip(page)).to_have_text(WALKING)
    expect(page.locator("#rig-banner")).to_be_hidden()
    assert server.get("/api/session")["walking"] and server.safety_state() == "active"
    screenshot(page, "console-timing-degraded")

    # The episode ends once its 10 s window is clean (a stall of this machine's own in the
    # meantime prolongs it, as it should); the warning goes with it.
    wait_for(lambda: not timing()["degraded"], 90.0, "the episode to end")
    expect(warning).to_be_hidden()
    wait_for(lambda: warning.is_hidden() and not timing()["degraded"], what="both clear")
    expect(safety_chip(page)).to_have_text(WALKING)
    server.api.post("/api/session/stop")
