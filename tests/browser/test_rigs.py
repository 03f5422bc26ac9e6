"""Several rigs on one database, in the browser: the console names the rig it drives and
lists another rig's blind sessions read-only (tagged with their rig, no control of theirs
live, never opened as the session it drives), while its own sessions keep their controls."""

import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import expect

from app.server.persistence import Store, default_url
from tests.browser.support import Server, open_console, screenshot

WORLDS = ["water", "honey"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("server") / "data"


@pytest.fixture(scope="module")
def server(data_dir) -> Iterator[Server]:
    """rig-a's server; no 3D viewer (nothing here looks at it)."""
    started = Server(data_dir, args=("--rig-id", "rig-a", "--no-viewer"))
    yield started
    started.stop()


def test_another_rigs_sessions_are_listed_read_only(server, data_dir, pages):
    assert server.get("/api/health")["rig_id"] == "rig-a"
    subject = {"code": "R01", "body_mass_kg": 70.0, "height_m": 1.75}
    subject_id = server.api.post("/api/subjects", json=subject).json()["id"]
    created = server.api.post(
        "/api/blind-sessions", json={"subject_id": subject_id, "environments": WORLDS}
    )
    assert created.status_code == 201, created.text
    own = created.json()["id"]
    # rig-b's session, written as rig-b's server would write it to the shared database
    # (newer than rig-a's, and running: its first trial is on).
    store = Store(default_url(data_dir), data_dir=data_dir, rig_id="rig-b")
    try:
        other = store.create_blind_session(subject_id, WORLDS, 1, 7, "at_end", 30.0).id
        store.start_trial(other)
    finally:
        store.close()
    listed = {s["id"]: s for s in server.get("/api/blind-sessions")}
    assert (listed[own]["rig_id"], listed[other]["rig_id"]) == ("rig-a", "rig-b")
    assert listed[other]["status"] == "running"
    assert listed[other]["trials"][0]["world"] is None  # the API hides it: nothing to show

    page = open_console(pages(), server)
    changes = []  # every request of the page that would change a session
    page.on(
        "request",
        lambda r: changes.append(r.url) if r.method == "POST" and "/api/blind" in r.url else None,
    )
    expect(page.locator("#st-rig-id")).to_have_text("rig-a")
    expect(page.locator("#st-rig-id-wrap .k")).to_have_text("Rig")
    # Who is on the rig stays its own item (the session put R01 on it).
    expect(page.locator("#st-rig")).to_have_text("R01, anthropometric estimate")
    page.click("#tab-blind")
    # The panel opens its own rig's open session, never rig-b's newer running one.
    expect(page.locator("#blind-title")).to_contain_text(f"Session #{own} · R01 · pending")
    expect(page.locator("#blind-rig-tag")).to_have_count(0)
    past = page.locator("#b-past")
    expect(past.locator(f'option[value="{own}"]')).to_have_text(
        re.compile(rf"^#{own} · R01 · pending · [^·]+$")
    )
    expect(past.locator(f'option[value="{other}"]')).to_have_text(
        re.compile(rf"^#{other} · R01 · running · .* · on rig-b \(read-only\)$")
    )
    expect(past.locator("optgroup")).to_have_count(2)

    # Opened from the list, rig-b's session is shown read-only: tagged, nothing live.
    page.click("#blind-new summary")  # folded while a session of this rig is open
    past.select_option(str(other))
    expect(page.locator("#blind-title")).to_contain_text(f"Session #{other} · R01 · running")
    expect(page.locator("#blind-rig-tag")).to_have_text("on rig-b")
    expect(page.locator("#blind-state")).to_contain_text(
        "Trial 1 is on at rig rig-b: the world is hidden. Shown read-only"
    )
    # None of its controls is shown; each is disabled all the same, saying why.
    only_theirs = re.compile(r"^Not now: session #\d+ runs on rig rig-b; only that rig's console")
    expect(page.locator("#guess-buttons button")).to_have_count(2)
    answers = page.locator("#guess-buttons button").all()
    for control in [page.locator("#blind-next"), page.locator("#blind-abort"), *answers]:
        expect(control).to_be_hidden()
        expect(control).to_be_disabled()
        expect(control).to_have_attribute("title", only_theirs)
    expect(page.locator("#blind-correct")).to_be_hidden()
    expect(page.locator("#guess-set")).to_have_attribute("disabled", "")
    expect(page.locator("#blind-session button:visible:enabled")).to_have_count(0)
    expect(page.locator("#blind-trials tbody tr").first.locator("td").nth(2)).to_have_text("hidden")
    page.keyboard.press("1")  # the answer keys do nothing either
    screenshot(page, "console-another-rigs-session-read-only")

    # rig-a's own session keeps its controls.
    past.select_option(str(own))
    expect(page.locator("#blind-title")).to_contain_text(f"Session #{own} · R01 · pending")
    expect(page.locator("#blind-rig-tag")).to_have_count(0)
    expect(page.locator("#blind-abort")).to_be_visible()
    expect(page.locator("#blind-abort")).to_be_enabled()
    expect(page.locator("#guess-set")).to_be_visible()
    expect(page.locator("#blind-next")).to_be_visible()
    expect(page.locator("#blind-next")).to_have_text("Run trial 1 of 2")
    expect(page.locator("#blind-next")).to_have_attribute("title", re.compile("must be walking"))
    expect(page.locator("#blind-state")).not_to_contain_text("read-only")
    assert changes == []
    after = server.get(f"/api/blind-sessions/{other}")
    assert after["status"] == "running" and after["trials"][0]["guess"] is None
