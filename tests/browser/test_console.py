"""The therapist's console in Chromium: sign-in, status bar, worlds, e-stop, forms, faults,
subjects and recordings, against a real server."""

import os
import re
import signal

from playwright.sync_api import expect

from app.viewer.looks import look_for
from exo_core.model.environments import PRESETS
from tests.browser.support import (
    ESTOP,
    FAULT,
    TOKEN,
    dismiss_software_webgl_notice,
    open_console,
    open_viewer,
    reset_until_idle,
    safety_chip,
    screenshot,
    start_walking,
    viewer_nodes,
    wait_for,
)


def test_sign_in_with_the_token_then_kept_for_the_tab(server, pages):
    page = pages()
    page.goto(f"{server.base}/")
    expect(page.locator("#login")).to_be_visible()
    page.fill("#login-token", "not-the-token-0123456789")
    page.click("#login-form button[type=submit]")
    expect(page.locator("#login-err")).to_contain_text("missing or wrong token")
    expect(page.locator("#main")).to_be_hidden()
    screenshot(page, "console-sign-in")

    page.fill("#login-token", TOKEN)
    page.press("#login-token", "Enter")
    expect(page.locator("#main")).to_be_visible()
    expect(page.locator("#st-rate")).to_have_text(re.compile(r"^\d+ Hz$"))
    assert page.evaluate("sessionStorage.getItem('exoworlds.token')") == TOKEN
    page.reload()
    expect(page.locator("#main")).to_be_visible()
    expect(page.locator("#login")).to_be_hidden()

    # The URL that `serve` prints signs in too, and the token leaves the address bar.
    printed = pages()
    open_console(printed, server)
    assert "token" not in printed.url


def test_switching_worlds_updates_the_status_and_the_viewer(server, pages):
    server.make_idle()
    page = open_console(pages(), server)
    viewer = open_viewer(pages(), server)
    for slug in ("water", "olive_oil", "moon"):
        env = PRESETS[slug]
        look = look_for(env, blinded=False)
        page.click(f'.world-card[data-slug="{slug}"]')
        expect(page.locator("#st-world")).to_have_text(f"{env.name} · 100 %")
        expect(page.locator(f'.world-card[data-slug="{slug}"]')).to_have_attribute(
            "aria-pressed", "true"
        )

        def viewer_follows(env=env, look=look):
            nodes = viewer_nodes(server)
            fluid, ground = nodes["/world/fluid"], nodes["/world/ground"]
            if nodes["/world/label"]["text"] != env.name or ground["color"] != list(look.ground):
                return False
            if look.fluid is None:
                return not fluid["visible"]
            return fluid["visible"] and fluid["color"] == list(look.fluid)

        wait_for(viewer_follows, what=f"the viewer to draw {env.name}")
        expect(viewer.get_by_text(f"World: {env.name}")).to_be_visible(timeout=20000)
        if slug == "olive_oil":
            screenshot(viewer, "viewer-olive-oil")
    fluids = {look_for(PRESETS[slug], blinded=False).fluid for slug in ("water", "olive_oil")}
    assert len(fluids) == 2  # the two fluids really are drawn in different colours
    viewer.close()

    # The console as a therapist sees it, the viewer embedded.
    embedded = open_console(pages(viewer=True), server)
    dismiss_software_webgl_notice(embedded)
    expect(embedded.frame_locator("#viewer").get_by_text("World: Moon")).to_be_visible()
    screenshot(embedded, "console-with-viewer")


def test_an_intensity_set_from_the_console_shows_in_the_status_bar_and_the_viewer(server, pages):
    server.make_idle()
    page = open_console(pages(), server)
    start_walking(page, server)
    # Peanut butter's a_max for the paper's mean subject at 2 km/h is the README's
    # 0.108 (its table of worlds): shown as 11 %, its maximum rounded down as 10 %.
    shown = "11 %"
    card = page.locator('.world-card[data-slug="peanut_butter"]')
    expect(card.locator(".a-max")).to_have_text("max 10 % at 0.56 m/s")
    expect(page.locator('.world-card[data-slug="water"] .a-max')).to_have_text(
        "max 100 % at 0.56 m/s"
    )
    # A world beyond the actuators comes in at as much as they render, never clipped.
    card.click()
    expect(page.locator("#st-world")).to_have_text(f"Peanut butter · {shown}")
    expect(page.locator("#intensity")).to_have_value("auto")
    # Asking for more than a_max is refused beside the field, with the number.
    page.fill("#intensity", "0.9")
    page.click("#intensity-form button[type=submit]")
    expect(page.locator("#intensity-err")).to_contain_text("use at most 0.108")
    expect(page.locator("#intensity")).to_have_attribute("aria-invalid", "true")
    expect(page.locator("#st-world")).to_have_text(f"Peanut butter · {shown}")

    page.click('.world-card[data-slug="honey"]')
    # At 2 km/h the paper's mean subject renders 99.2 % of honey (auto).
    expect(page.locator("#st-world")).to_have_text("Honey · 99 %")
    page.fill("#intensity", "0.8")
    page.press("#intensity", "Enter")
    expect(page.locator("#st-world")).to_have_text("Honey · 80 %")
    expect(page.locator("#intensity-hint")).to_contain_text("Honey at 80 %")
    wait_for(
        lambda: viewer_nodes(server)["/world/label"]["text"] == "Honey at 80 %",
        what="the viewer to label the world at its intensity",
    )
    screenshot(page, "console-intensity")
    # A faster walk would take honey at 0.8 past its a_max there: lowered, with a notice.
    page.fill("#set-speed", "1.0")
    page.click("#settings-form button[type=submit]")
    # At 1 m/s honey's a_max is 0.517 (the server's feasibility says so; the console
    # shows the server's figure, not its own).
    honey = server.get("/api/environments/honey/feasibility?speed_m_s=1.0")
    assert round(honey["a_max"], 3) == 0.517, honey
    expect(page.locator(".message.warn")).to_contain_text("intensity lowered from 80.0 %")
    expect(page.locator("#st-world")).to_have_text("Honey · 52 %")
    for _ in range(6):  # the status bar never says the world was capped
        expect(page.locator("#st-extra")).not_to_contain_text("Beyond the actuators")
        page.wait_for_timeout(500)
    assert not [e for e in server.api.get("/api/safety-events").json() if e["kind"] == "limit"]
    server.api.put("/api/session/settings", json={"walking_speed_m_s": 2 / 3.6})
    server.api.post("/api/session/stop")


def test_estop_by_button_and_by_escape_then_reset(server, pages):
    server.make_idle()
    page = open_console(pages(), server)
    start_walking(page, server)
    page.click("#estop")
    expect(safety_chip(page)).to_have_text(ESTOP)
    expect(page.locator("#st-extra")).to_contain_text(
        "E-stop: the e-stop was pressed (console e-stop button). When the subject is safe, "
        "press Reset"
    )
    # While stopped, what cannot act is disabled and says why on hover.
    expect(page.locator("#walk-start")).to_be_disabled()
    expect(page.locator("#walk-start")).to_have_attribute(
        "title", re.compile("^Not now: the e-stop is engaged: when the subject is safe")
    )
    expect(page.locator("#walk-stop")).to_be_disabled()
    expect(page.locator("#reset")).to_have_class(re.compile("attention"))
    screenshot(page, "console-estop")
    reset_until_idle(page)

    start_walking(page, server)
    page.focus("#set-speed")  # Escape works while typing, too
    page.keyboard.press("Escape")
    expect(safety_chip(page)).to_have_text(ESTOP)
    causes = [event["cause"] for event in server.get("/api/safety-events")]
    assert "operator: Escape key" in causes
    reset_until_idle(page)

    # An open drop-down list swallows the key press; its release alone still stops.
    start_walking(page, server)
    page.evaluate("document.dispatchEvent(new KeyboardEvent('keyup', {key: 'Escape'}))")
    expect(safety_chip(page)).to_have_text(ESTOP)
    reset_until_idle(page)


def test_a_dead_rig_process_is_announced_and_reset_brings_a_fresh_one(server, pages):
    server.make_idle()
    page = open_console(pages(), server)
    start_walking(page, server)
    os.kill(server.get("/api/health")["rig"]["pid"], signal.SIGKILL)
    banner = page.locator("#rig-banner")
    expect(banner).to_be_visible()
    expect(banner).to_contain_text("The rig process has stopped (killed by SIGKILL)")
    expect(page.locator("#st-rate")).to_have_text("stopped")
    expect(safety_chip(page)).to_have_text("Rig stopped")
    screenshot(page, "console-rig-stopped")
    expect(page.locator("#walk-start")).to_be_disabled()  # no rig to walk with
    expect(page.locator("#walk-start")).to_have_attribute("title", re.compile("Reset to start"))
    reset_until_idle(page)
    expect(banner).to_be_hidden()
    expect(page.locator("#st-rate")).to_have_text(re.compile(r"^\d+ Hz$"))
    assert server.get("/api/health")["rig"]["restarts"] == 1
    start_walking(page, server)


def test_custom_world_form_shows_the_apis_validation_messages(server, pages):
    server.make_idle()
    page = open_console(pages(), server)
    form = page.locator("#world-form")
    form.locator("#w-name").fill("Syrup")
    form.locator("#w-g").fill("80")
    form.locator("#w-rho").fill("1400")
    form.locator("#w-mu").fill("thick")
    form.locator("button[type=submit]").click()
    # Both wrong fields at once: a text for the viscosity, a gravity out of range.
    expect(page.locator("#w-mu-err")).to_contain_text("must be a finite number")
    expect(page.locator("#w-mu")).to_have_attribute("aria-invalid", "true")
    expect(page.locator("#w-g")).to_have_attribute("aria-invalid", "true")

    form.locator("#w-mu").fill("2")
    form.locator("button[type=submit]").click()
    refused = server.api.post(
        "/api/environments", json={"name": "Syrup", "g": 80, "rho": 1400, "mu": 2}
    )
    assert refused.status_code == 422
    expect(page.locator("#w-g-err")).to_have_text(refused.json()["detail"].split(": ", 1)[1])
    expect(page.locator("#w-g")).to_have_attribute("aria-invalid", "true")
    expect(page.locator("#w-mu")).not_to_have_attribute("aria-invalid", "true")
    screenshot(page, "console-custom-world-error")

    form.locator("#w-g").fill("12")
    form.locator("button[type=submit]").click()
    card = page.locator('.world-card[data-slug="syrup"]')
    expect(card).to_contain_text("12.00 m/s²")
    expect(page.locator("#w-g-err")).to_be_empty()
    page.get_by_role("button", name="Delete Syrup").click()
    expect(card).to_have_count(0)


def test_injected_fault_shows_in_the_safety_panel_and_the_status_bar(server, pages):
    server.make_idle()
    page = open_console(pages(), server)
    start_walking(page, server)
    injected = server.api.post("/api/sim/faults", json={"type": "encoder_frozen", "joint": "knee"})
    assert injected.status_code == 200, injected.text
    expect(safety_chip(page)).to_have_text(FAULT)
    # The latest cause in plain words, with what to do next.
    expect(page.locator("#st-extra")).to_contain_text(
        re.compile(
            r"Fault: (the joint encoders stopped sending new readings \(frozen\)"
            r"|a simulated fault \(encoder frozen\) injected from the console)\. Check the subject"
        )
    )
    expect(page.locator("#safety-badge")).to_be_visible()

    page.click("#tab-safety")
    expect(page.locator("#safety-state")).to_have_text("fault")
    rows = page.locator("#events-table tbody tr")
    injected_row = rows.filter(has_text="injected by the operator: encoder_frozen")
    expect(injected_row.first).to_contain_text("knee")
    expect(rows.filter(has_text="active → fault").first).to_be_visible()
    screenshot(page, "console-safety-fault")

    page.get_by_text("Simulator: inject a fault").click()
    page.click("#fault-clear")
    expect(page.locator(".message").first).to_contain_text("Simulated faults repaired")
    reset_until_idle(page)
    expect(page.locator("#safety-badge")).to_be_hidden()


def test_subjects_and_recordings(server, pages):
    server.make_idle()
    page = open_console(pages(), server)
    page.click("#tab-subjects")
    page.fill("#s-code", "S01")
    page.fill("#s-mass", "400")
    page.fill("#s-height", "1.75")
    page.click("#subject-form button[type=submit]")
    expect(page.locator("#s-mass-err")).to_contain_text("must be a finite number in [20, 250] kg")
    page.fill("#s-mass", "71.5")
    page.click("#subject-form button[type=submit]")
    expect(page.locator("#subjects-table tbody")).to_contain_text("S01")
    expect(page.locator("#subjects-table tbody")).to_contain_text("71.5")

    page.click("#tab-recordings")
    page.fill("#r-label", "walk in earth")
    page.click("#rec-start")
    expect(page.locator("#rec-state")).to_have_text(re.compile(r"Recording #\d+ is running"))
    expect(page.locator("#st-extra")).to_contain_text("Recording #")
    running = page.locator("#rec-table tbody tr", has_text="walk in earth")
    # Nothing to download until it is stopped.
    expect(running.get_by_role("button", name=re.compile("Download"))).to_be_disabled()
    page.click("#rec-stop")
    expect(page.locator("#rec-state")).to_have_text("Not recording.")
    row = page.locator("#rec-table tbody tr", has_text="walk in earth")
    samples = row.locator("td").nth(6)
    expect(samples).to_have_text(re.compile(r"^\d+$"))  # a count, no longer "running"
    assert int(samples.text_content()) > 10
    with page.expect_download() as download:
        row.get_by_role("button", name=re.compile("Download")).click()
    lines = download.value.path().read_text().splitlines()
    columns = next(line for line in lines if line.startswith("t_s,")).split(",")
    assert {"theta_hip_rad", "tau_int_knee_nm", "ankle_target_x_m"} <= set(columns)
    assert len(lines) > 10  # samples, not just the header
    screenshot(page, "console-recordings")
