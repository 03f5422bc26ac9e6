"""A clinic's session in the browser: one state for every part of the page, protected
trials (locked answers, keys 1-8, a fault mid-trial interrupted and re-queued), the
session's PDF report opened and read, every invalid field of a form at once, and the
subject display's stop."""

import contextlib
import re
from collections.abc import Iterator

import pypdfium2
import pytest
from playwright.sync_api import expect

from exo_core.study.blind import make_schedule
from tests.browser.support import (
    FAULT,
    SCREENSHOTS,
    Server,
    open_console,
    reset_until_idle,
    safety_chip,
    screenshot,
    start_walking,
    wait_for,
)
from tests.browser.test_blind import MARKER_PIXELS


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def server(request, tmp_path_factory) -> Iterator[Server]:
    """This module's server, on each store in turn: a clinic's trials, their
    interruption and the report live in it."""
    data_dir = tmp_path_factory.mktemp("server") / "data"
    with contextlib.ExitStack() as stack:
        url = None
        if request.param == "postgresql":
            cluster = request.getfixturevalue("postgres_cluster")
            url = stack.enter_context(cluster.new_database())
        started = Server(data_dir, database_url=url)
        yield started
        started.stop()


WORLDS = ["water", "moon"]
SEED = 11
TARGET_RING = """() => {
  const canvas = document.getElementById("view");
  const data = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
  let n = 0, x = 0;
  for (let i = 0; i < data.length; i += 4) {
    const [r, g, b] = [data[i], data[i + 1], data[i + 2]];
    if (Math.abs(r - 138) < 6 && Math.abs(g - 147) < 6 && Math.abs(b - 158) < 6) {
      n += 1; x += (i / 4) % canvas.width;
    }
  }
  return n ? x / n : null;
}"""


def test_a_fault_mid_trial_is_interrupted_re_queued_and_left_out_of_the_report(server, pages):
    server.make_idle()
    subject_id = server.api.post(
        "/api/subjects", json={"code": "C01", "body_mass_kg": 70.0, "height_m": 1.75}
    ).json()["id"]
    body = {"subject_id": subject_id, "environments": WORLDS, "seed": SEED}
    body |= {"reproducible": True, "trial_duration_s": 4.0}
    created = server.api.post("/api/blind-sessions", json=body)
    assert created.status_code == 201, created.text
    sid = created.json()["id"]
    truth = make_schedule(WORLDS, 1, SEED)
    page = open_console(pages(), server)
    with page.expect_popup() as popup:
        page.click("#subject-open")
    display = popup.value
    page.click("#tab-blind")
    expect(page.locator("#blind-title")).to_contain_text(f"Session #{sid}")
    # Standing, no trial can be felt: the button says so on hover.
    expect(page.locator("#blind-next")).to_be_disabled()
    expect(page.locator("#blind-next")).to_have_attribute("title", re.compile("must be walking"))
    start_walking(page, server)

    page.click("#blind-next")
    expect(page.locator("#blind-state")).to_contain_text("Trial 1 is on")
    # Locked while the world is presented: no answer can cut the trial short.
    expect(page.locator("#guess-lock")).to_contain_text("Answers are locked: answers unlock in")
    expect(page.locator("#guess-buttons button").first).to_be_disabled()
    page.keyboard.press("1")  # a key does nothing while locked
    assert server.get(f"/api/blind-sessions/{sid}")["trials"][0]["guess"] is None
    screenshot(page, "console-trial-answers-locked")

    injected = server.api.post("/api/sim/faults", json={"type": "loadcell_nan", "joint": "knee"})
    assert injected.status_code == 200, injected.text
    expect(safety_chip(page)).to_have_text(FAULT)
    expect(page.locator("#blind-state")).to_contain_text("Trial 1 was interrupted")
    expect(page.locator("#blind-state")).to_contain_text("not scored, its world comes again")
    for button in ("#blind-next", "#walk-start", "#walk-stop"):
        expect(page.locator(button)).to_be_disabled()
    expect(page.locator("#blind-next")).to_have_attribute("title", re.compile("fault"))
    expect(page.locator("#st-extra")).to_contain_text(
        "Fault: the knee interaction-torque sensor (load cell) gave no valid number"
    )
    expect(page.locator("#st-extra")).not_to_contain_text("s left")  # no countdown in a fault
    page.locator("#blind-trials-box summary").click()
    rows = page.locator("#blind-trials tbody tr")
    expect(rows).to_have_count(3)
    expect(rows.nth(0)).to_contain_text("interrupted")
    expect(rows.nth(2)).to_contain_text("again for #1")
    expect(display.locator("body")).to_have_attribute("data-state", "pause")
    screenshot(page, "console-fault-mid-trial")
    screenshot(display, "subject-display-fault")

    server.api.delete("/api/sim/faults")
    wait_for(lambda: None not in server.get("/api/state")["tau_int"], what="sane readings")
    reset_until_idle(page)
    start_walking(page, server)
    expect(display.locator("body")).to_have_attribute("data-state", "walking")
    order = []
    for _ in range(2):
        page.click("#blind-next")
        expect(page.locator("#blind-state")).to_contain_text("presentation over")
        n = next(
            t["n"]
            for t in server.get(f"/api/blind-sessions/{sid}")["trials"]
            if t["status"] == "awaiting_guess"
        )
        order.append(n)
        world = truth[0] if n == 2 else truth[n]  # trial 2 presents trial 0's world again
        # The keys answer once the console has unlocked the answers (its next poll).
        expect(page.locator("#guess-buttons button").first).to_be_enabled()
        page.locator("#blind-state").focus()
        page.keyboard.press(str(WORLDS.index(world) + 1))  # keys 1-8 answer
        expect(page.locator("#blind-progress-text")).to_contain_text(f"{len(order)} of 3 answered")
    assert order == [1, 2]

    expect(page.locator("#blind-results")).to_be_visible()
    # Table III over the two answered trials; the interrupted one is not among them.
    expect(page.locator("#results-summary")).to_contain_text("2 answered trials")
    expect(page.locator("#results-summary")).to_contain_text("accuracy 100 %")
    screenshot(page, "console-results-after-an-interruption")

    # The results CSV follows the scope shown: this subject's sessions pooled.
    page.select_option("#results-scope", "subject")
    with page.expect_download() as pooled:
        page.click("#results-csv")
    assert pooled.value.suggested_filename == "exoworlds-blind-results-subject-C01.csv"
    page.select_option("#results-scope", "session")
    with page.expect_download() as download:
        page.click("#report-pdf")
    pdf_path = SCREENSHOTS.parent / "session-report.pdf"
    download.value.save_as(pdf_path)
    document = pypdfium2.PdfDocument(str(pdf_path))
    first = document[0]
    text = first.get_textpage().get_text_range()
    assert "exoworlds session report" in text.lower()
    assert "Table III" in text
    assert "Water" in text and "Moon" in text
    image = first.render(scale=1.5).to_pil()
    png = SCREENSHOTS / "session-report-page1.png"
    image.save(png)
    grey = image.convert("L")
    assert grey.getextrema()[0] < 60 and grey.getextrema()[1] > 200  # text on paper
    document.close()
    server.api.post("/api/session/stop")


def test_every_invalid_field_of_a_form_is_flagged_at_once(server, pages):
    server.make_idle()
    for session in server.get("/api/blind-sessions"):  # no session left locks the settings
        if session["status"] in ("pending", "running"):
            server.api.post(f"/api/blind-sessions/{session['id']}/abort")
    server.api.post("/api/subjects", json={"code": "F01", "body_mass_kg": 60.0, "height_m": 1.6})
    page = open_console(pages(), server)
    page.fill("#set-speed", "2")
    page.fill("#set-bws", "0.5")
    page.click("#settings-apply")
    expect(page.locator("#set-speed-err")).to_contain_text("[0.3, 1.5] m/s")
    expect(page.locator("#set-bws-err")).to_contain_text("[0.85, 1]")
    expect(page.locator("#set-speed")).to_have_attribute("aria-invalid", "true")
    expect(page.locator("#set-bws")).to_have_attribute("aria-invalid", "true")
    screenshot(page, "console-settings-every-error")

    # A decimal comma is a number; a typed value waits for Apply, and says so.
    page.fill("#set-speed", "0,7")
    page.fill("#set-bws", "0,95")
    expect(page.locator("#settings-pending")).to_contain_text("Not applied yet: speed 0.7 m/s")
    page.click("#settings-apply")
    expect(page.locator("#settings-pending")).to_be_hidden()
    settings = server.get("/api/session")["settings"]
    assert (settings["walking_speed_m_s"], settings["body_weight_support"]) == (0.7, 0.95)

    page.click("#tab-blind")
    page.locator("#blind-new").evaluate("details => { details.open = true; }")
    page.fill("#b-repeats", "0")
    page.fill("#b-duration", "0,5")
    page.fill("#b-exposure", "0.2")
    page.click("#blind-form button[type=submit]")
    for field in ("#b-repeats-err", "#b-duration-err", "#b-exposure-err"):
        expect(page.locator(field)).not_to_be_empty()
    expect(page.locator("#b-duration-err")).to_contain_text("got 0.5")
    screenshot(page, "console-blind-form-every-error")

    # The worlds offered are chosen on the form: two of them, then a valid session.
    for box in page.locator("#b-worlds input").all():
        if box.get_attribute("value") not in ("water", "moon"):
            box.uncheck()
    page.fill("#b-repeats", "1")
    page.fill("#b-duration", "3")
    page.fill("#b-exposure", "")
    page.click("#blind-form button[type=submit]")
    expect(page.locator("#blind-title")).to_contain_text("pending")
    session = server.get("/api/blind-sessions")[0]
    assert session["worlds"] == ["water", "moon"] and len(session["trials"]) == 2
    expect(page.locator("#guess-buttons button")).to_have_count(2)
    server.api.post(f"/api/blind-sessions/{session['id']}/abort")
    server.api.put(
        "/api/session/settings", json={"walking_speed_m_s": 0.5556, "body_weight_support": 0.9}
    )


def test_the_subject_display_freezes_the_target_and_says_stop(server, pages):
    server.start_walking()
    display = pages()
    display.goto(f"{server.base}/subject#token=browser-test-token-0123456789")
    wait_for(
        lambda: (pixels := display.evaluate(MARKER_PIXELS))["green"] > 200 and pixels,
        what="the green target",
    )
    expect(display.locator("body")).to_have_attribute("data-state", "walking")
    assert server.api.post("/api/estop", json={"cause": "test"}).json()["applied"]
    expect(display.locator("body")).to_have_attribute("data-state", "stop")
    # The target stays where it was, drawn grey; the trail is gone.
    view = display.locator("#view")
    first = view.get_attribute("data-target")
    display.wait_for_timeout(1000)
    assert view.get_attribute("data-target") == first
    assert display.evaluate(TARGET_RING) is not None  # the grey ring is drawn
    assert display.evaluate(MARKER_PIXELS)["green"] == 0
    screenshot(display, "subject-display-stop")
    server.make_idle()
