"""Calibrating a subject in Chromium against a real server: the whole routine once from
the subject's page (its progress rising step by step, the table of identified against
anthropometric values, the stored fit marked in use, the console naming the subject as
calibrated), an abort that stores nothing (the console saying "Calibrating" meanwhile),
and the Calibrate button refused, with its reason, while the subject walks or the e-stop
is engaged."""

import math
import re
import time

import pytest
from playwright.sync_api import Page, expect

from tests.browser.support import TOKEN, Server, open_console, screenshot

ROUTINE_TIMEOUT_MS = 100_000  # the routine's 58 s of robot time, on a loaded machine
NUMBER_3 = re.compile(r"^-?\d+\.\d{3}$")  # a mass moment, kg m to 3 decimals
NUMBER_2 = re.compile(r"^\d+\.\d{2}$")  # friction, to 2 decimals


@pytest.fixture(autouse=True)
def _no_subject_after(server: Server):
    """The shared server's rig back to the paper's mean subject for the next tests."""
    yield
    server.put_on_rig(None)


def _register(server: Server, code: str) -> int:
    response = server.api.post(
        "/api/subjects", json={"code": code, "body_mass_kg": 72, "height_m": 1.78}
    )
    assert response.status_code == 201, response.text
    return response.json()["id"]


def _open(page: Page, server: Server, subject: int) -> Page:
    """The subject's page as the console links it (the token in the fragment)."""
    page.goto(f"{server.base}/subjects/{subject}#token={TOKEN}")
    expect(page.locator("#main")).to_be_visible()
    expect(page.locator("#rig-now")).not_to_have_text("On the rig: –")  # the rig was read
    return page


def _percent(page: Page) -> int:
    text = page.locator("#cal-percent").inner_text()
    match = re.fullmatch(r"(\d+)\s%", text)
    assert match, f"the progress reads {text!r}"
    return int(match.group(1))


def _cells(row) -> list[str]:
    """A table row's cells, with the no-break spaces that keep numbers with their units
    read as spaces."""
    return [cell.replace("\xa0", " ").strip() for cell in row.locator("td").all_inner_texts()]


def test_calibrate_a_subject_from_its_page(server, pages):
    subject = _register(server, "C-01")
    server.make_idle()
    page = _open(pages(), server, subject)
    expect(page.locator("#calibrations")).to_have_text("No calibrations recorded yet.")
    expect(page.locator("#cal-explain")).to_contain_text("foot off the ground")
    expect(page.locator("#cal-explain")).to_contain_text("about a minute")
    start = page.locator("#cal-start")
    expect(start).to_be_enabled()
    expect(page.locator("#cal-why")).to_be_hidden()

    start.click()
    expect(page.locator("#cal-run")).to_be_visible()
    expect(start).to_be_disabled()
    percents: list[int] = []
    steps: list[str] = []
    times: list[str] = []
    deadline = time.monotonic() + ROUTINE_TIMEOUT_MS / 1000
    while page.locator("#cal-outcome").is_hidden() and time.monotonic() < deadline:
        if page.locator("#cal-run").is_visible():
            percents.append(_percent(page))
            steps.append(page.locator("#cal-step").inner_text())
            times.append(page.locator("#cal-time").inner_text())
        page.wait_for_timeout(700)
    outcome = page.locator("#cal-outcome")
    expect(outcome).to_contain_text("in use from now on", timeout=5_000)

    # The bar rose as the routine went on, never back, and said what it did.
    assert percents == sorted(percents), percents
    assert percents[-1] - percents[0] >= 50, percents
    assert len(set(percents)) >= 10, percents
    assert len(set(steps)) >= 3, steps
    assert any(re.fullmatch(r"holding posture \d+ of 16", step) for step in steps), steps
    assert any(re.fullmatch(r"\d+ s of 5\d s", t) for t in times), times

    # The table: identified against anthropometric, in SI units, as the server stored it.
    stored = server.get(f"/api/subjects/{subject}/calibrations")
    assert len(stored) == 1
    calibration = stored[0]
    table = {row["parameter"]: row for row in calibration["table"]}
    expect(outcome).to_contain_text(f"Calibration #{calibration['id']} stored")
    for name in ("x1", "x2"):
        row = outcome.locator(f'tr[data-parameter="{name}"]')
        expect(row).to_have_count(1)
        description, unit, anthropometric, identified, ci, change = _cells(row)
        assert unit == "kg m"
        assert description == table[name]["description"]
        assert NUMBER_3.match(anthropometric) and NUMBER_3.match(identified), _cells(row)
        assert identified == f"{table[name]['identified']:.3f}"
        assert anthropometric == f"{table[name]['anthropometric']:.3f}"
        assert re.fullmatch(r"± \d+\.\d{3}", ci), ci
        a, v = table[name]["anthropometric"], table[name]["identified"]
        expected = (100 * (v - a)) / abs(a)
        sign = "\u2212" if expected < 0 else "+"
        assert change == f"{sign}{abs(expected):.1f} %", change
    # Girths in millimetres, friction to two decimals (no anthropometric value).
    girth = _cells(outcome.locator('tr[data-parameter="r1"]'))
    assert girth[1] == "mm" and 30 < float(girth[3]) < 200, girth
    friction = _cells(outcome.locator('tr[data-parameter="coulomb_hip"]'))
    assert friction[1] == "Nm" and NUMBER_2.match(friction[3]) and friction[2] == "–", friction
    hip = calibration["residual_nm"]["hip"]
    expect(outcome).to_contain_text(f"hip {hip:.3f} Nm")

    # Stored, newest first, in use; its table opens on a click.
    item = page.locator("#cal-list details")
    expect(item).to_have_count(1)
    expect(item.locator(".sp-use")).to_have_text("in use")
    expect(item.locator("summary")).to_contain_text(f"#{calibration['id']}")
    expect(item.locator('tr[data-parameter="x1"]')).to_be_hidden()
    item.locator("summary").click()
    expect(item.locator('tr[data-parameter="x1"]')).to_be_visible()
    expect(page.locator("#calibrations")).not_to_have_text("No calibrations recorded yet.")
    expect(page.locator("#rig-now")).to_contain_text("C-01 (this subject), calibrated")
    expect(start).to_be_enabled()
    rig = server.get("/api/rig/subject")
    assert rig["subject_id"] == subject and rig["calibration_id"] == calibration["id"]
    assert rig["stale"] is None
    path = screenshot(page, "calibration-done")
    assert path.stat().st_size > 20_000

    # The console's status bar names the subject on the rig as calibrated.
    console = open_console(pages(), server)
    expect(console.locator("#st-rig")).to_have_text(re.compile(r"^C-01, calibrated \d\d:\d\d$"))


def test_abort_a_calibration(server, pages):
    subject = _register(server, "C-02")
    server.make_idle()
    console = open_console(pages(), server)
    page = _open(pages(), server, subject)
    page.click("#cal-start")
    expect(page.locator("#cal-run")).to_be_visible()
    expect(page.locator("#cal-percent")).not_to_have_text(re.compile(r"^0\s%$"))
    assert _percent(page) > 0

    # Meanwhile the console says so, and will not walk.
    expect(console.locator("#st-rig")).to_have_text("Calibrating C-02")
    expect(console.locator("#walk-start")).to_be_disabled()
    expect(console.locator("#walk-start")).to_have_attribute(
        "title", re.compile(r"^Not now: C-02 is being calibrated")
    )

    page.click("#cal-abort")
    outcome = page.locator("#cal-outcome")
    expect(outcome).to_contain_text("Calibration aborted: aborted by the operator.")
    expect(outcome).to_contain_text("Nothing was stored.")
    expect(page.locator("#cal-run")).to_be_hidden()
    assert server.get("/api/calibration")["state"] == "aborted"
    assert server.get(f"/api/subjects/{subject}/calibrations") == []
    expect(page.locator("#calibrations")).to_have_text("No calibrations recorded yet.")
    expect(page.locator("#cal-list details")).to_have_count(0)
    expect(page.locator("#cal-start")).to_be_enabled()
    expect(console.locator("#st-rig")).to_have_text("C-02, anthropometric estimate")
    expect(console.locator("#walk-start")).to_be_enabled()
    # The worlds' cards follow the leg now on the rig (the console was opened before).
    a_max = server.get("/api/environments/peanut_butter/feasibility")["a_max"]
    card = console.locator('.world-card[data-slug="peanut_butter"] .a-max')
    percent = 100 * a_max  # shown rounded down, to a tenth below 10 %
    shown = f"{math.floor(10 * percent) / 10:.1f}" if percent < 10 else f"{math.floor(percent)}"
    expect(card).to_have_text(re.compile(rf"^max {re.escape(shown)}\s%\sat 0\.56\sm/s$"))


def test_calibrate_is_refused_while_walking_or_stopped(server, pages):
    subject = _register(server, "C-03")
    server.make_idle()
    page = _open(pages(), server, subject)
    start, why = page.locator("#cal-start"), page.locator("#cal-why")
    expect(start).to_be_enabled()
    walking = "the subject is walking: stop walking first (on the console)"

    server.start_walking()
    expect(start).to_be_disabled()
    expect(start).to_have_attribute("title", f"Not now: {walking}")
    expect(why).to_be_visible()
    expect(why).to_have_text(f"Not now: {walking}.")
    expect(page.locator("#rig-put")).to_be_disabled()
    assert server.api.post(f"/api/subjects/{subject}/calibration").status_code == 409

    server.api.post("/api/estop", json={"cause": "operator: calibration test"})
    expect(start).to_have_attribute("title", re.compile("^Not now: the e-stop is engaged"))
    expect(why).to_contain_text("reset it on the console first")

    server.make_idle()
    expect(start).to_be_enabled()
    expect(why).to_be_hidden()
    assert server.get(f"/api/subjects/{subject}/calibrations") == []
