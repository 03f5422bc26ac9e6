"""The subject page in Chromium against a real server: the record and its edit (a decimal
comma, the audit row it writes), every invalid field flagged at once, the sessions with
their reports, the pooled results, the recordings with their CSV, no calibrations."""

import re
from pathlib import Path

from playwright.sync_api import Page, expect

from exo_core.study.blind import make_schedule
from tests.browser.support import TOKEN, Server, screenshot, wait_for

WORLDS = ["water", "honey", "earth", "moon"]
SEED = 5


def _subject_with_a_history(server: Server) -> int:
    """A subject with a recording in honey and a finished session (3 of 4 named right),
    and a second session not yet run."""
    api = server.api
    subject = api.post(
        "/api/subjects",
        json={"code": "P-014", "body_mass_kg": 68.4, "height_m": 1.71, "notes": "right AFO"},
    ).json()["id"]
    server.put_on_rig(subject)  # before it walks into its sessions
    server.start_walking()
    assert api.put("/api/session/environment", json={"environment": "honey"}).status_code == 200
    started = api.post(
        "/api/recordings/start", json={"label": "baseline walk", "subject_id": subject}
    )
    assert started.status_code == 201, started.text
    t0 = server.get("/api/state")["t_s"]
    wait_for(lambda: server.get("/api/state")["t_s"] > t0 + 1.0, what="a second recorded")
    api.post("/api/recordings/stop")
    api.put("/api/session/environment", json={"environment": "earth"})
    body = {
        "subject_id": subject,
        "environments": WORLDS,
        "seed": SEED,
        "reproducible": True,
        "trial_duration_s": 1.5,
    }
    sid = api.post("/api/blind-sessions", json=body).json()["id"]
    for n, world in enumerate(make_schedule(WORLDS, 1, SEED)):
        assert api.post(f"/api/blind-sessions/{sid}/next").status_code == 200
        wait_for(
            lambda n=n: (
                server.get(f"/api/blind-sessions/{sid}")["trials"][n]["status"] == "awaiting_guess"
            ),
            what=f"trial {n} to end",
        )
        answer = world if n else "water" if world != "water" else "moon"
        guessed = api.post(
            f"/api/blind-sessions/{sid}/trials/{n}/guess", json={"environment": answer}
        )
        assert guessed.status_code == 200, guessed.text
    api.post("/api/blind-sessions", json={"subject_id": subject, "environments": WORLDS})
    server.make_idle()
    return subject


def _open(page: Page, server: Server, subject: int) -> Page:
    """The page as the console links it: /subjects/{id} with the token in the fragment
    (the static file with ?id= while the app does not route /subjects/{id} yet)."""
    routed = server.api.get(f"/subjects/{subject}")
    served = routed.status_code == 200 and "text/html" in routed.headers["content-type"]
    path = f"/subjects/{subject}" if served else f"/subject-page.html?id={subject}"
    page.goto(f"{server.base}{path}#token={TOKEN}")
    expect(page.locator("#main")).to_be_visible()
    assert "token" not in page.url  # moved to the tab's storage, off the address bar
    return page


def test_edit_a_subject_and_see_its_history(server, pages):
    subject = _subject_with_a_history(server)
    page = _open(pages(), server, subject)
    expect(page.locator("#facts-h")).to_have_text("Subject P-014")
    expect(page.locator("#f-mass")).to_have_text("68.4 kg")
    expect(page.locator("#calibrations")).to_have_text("No calibrations recorded yet.")
    sessions = page.locator("#sessions-table tbody tr")
    expect(sessions).to_have_count(2)
    expect(sessions.nth(1)).to_contain_text("complete")
    expect(sessions.nth(1)).to_contain_text("reproducible, not blind")
    expect(sessions.nth(1).locator("td").nth(5)).to_have_text("3 of 4")
    expect(sessions.nth(0)).to_contain_text("when it ends")
    expect(page.locator("#results-summary")).to_contain_text("accuracy 75 %")
    expect(page.locator("#results-table tbody tr")).to_have_count(4)
    expect(page.locator("#confusion tbody td.diag")).to_have_count(4)
    recording = page.locator("#recordings-table tbody tr")
    expect(recording).to_have_count(1)
    expect(recording).to_contain_text("Honey · 100")

    # Edit with a decimal comma; the audit trail shows the change and its reason.
    page.click("#edit-open")
    expect(page.locator("#leg-note")).to_contain_text("makes a calibration stale")
    for label in ("Body mass (kg)", "Height (m)"):
        expect(page.get_by_label(label)).to_be_visible()
    page.fill("#e-mass", "72,5")
    page.fill("#e-reason", "re-weighed before session 2")
    page.click("#edit-save")
    expect(page.locator("#f-mass")).to_have_text("72.5 kg")
    first = page.locator("#changes-table tbody tr").first
    expect(first).to_contain_text("Body mass")
    expect(first).to_contain_text("68.4 kg → 72.5 kg")
    expect(first).to_contain_text("re-weighed before session 2")
    assert server.get(f"/api/subjects/{subject}")["body_mass_kg"] == 72.5
    page.locator(".message button").click()  # the "Saved" notice, out of the picture
    path = screenshot(page, "subject-page")
    assert path.stat().st_size > 20_000

    # Two invalid fields: both flagged at once, nothing stored.
    page.click("#edit-open")
    page.fill("#e-mass", "300")
    page.fill("#e-height", "2,9")
    page.fill("#e-reason", "typo")
    page.click("#edit-save")
    expect(page.locator("#e-mass-err")).to_contain_text("[20, 250] kg")
    expect(page.locator("#e-height-err")).to_contain_text("[1, 2.3] m")
    expect(page.locator("#e-mass")).to_have_attribute("aria-invalid", "true")
    expect(page.locator("#e-height")).to_have_attribute("aria-invalid", "true")
    expect(page.locator("#e-code")).not_to_have_attribute("aria-invalid", "true")
    screenshot(page, "subject-page-errors")
    assert len(server.get(f"/api/subjects/{subject}/changes")) == 1
    page.click("#edit-cancel")

    # The recording's CSV and the finished session's report download with the token.
    with page.expect_download() as csv_download:
        recording.locator("button").click()
    text = Path(csv_download.value.path()).read_bytes().decode("utf-8")
    assert text.startswith("# exoworlds_recording: ") and "# subject: P-014\r\n" in text
    assert "# world: honey\r\n" in text
    with page.expect_download() as pdf_download:
        sessions.nth(1).locator("button").click()
    assert pdf_download.value.suggested_filename.endswith(".pdf")
    assert Path(pdf_download.value.path()).read_bytes()[:5] == b"%PDF-"


def test_an_unknown_subject_and_the_e_stop(server, pages):
    page = pages()
    page.goto(f"{server.base}/subject-page.html?id=999#token={TOKEN}")
    expect(page.locator("#missing")).to_contain_text("No subject has id 999")
    expect(page.locator("#main")).to_be_hidden()

    subject = server.api.post(
        "/api/subjects", json={"code": "P-015", "body_mass_kg": 80, "height_m": 1.8}
    ).json()["id"]
    page = _open(pages(), server, subject)
    expect(page.locator("#sessions-table tbody")).to_contain_text("No blind sessions yet.")
    expect(page.locator("#results-summary")).to_contain_text("No finished blind session yet")
    server.start_walking()
    page.keyboard.press("Escape")  # anywhere on the page, as in the console
    wait_for(lambda: server.safety_state() == "estop", what="the e-stop")
    expect(page.locator(".message")).to_contain_text(re.compile("E-stop engaged"))
    server.make_idle()
