"""A whole blind session through the console, with the viewer and the subject display
open: the world is hidden everywhere while trials run, and the results are shown."""

import re

from playwright.sync_api import Page, expect

from app.viewer.looks import NEUTRAL
from exo_core.model.environments import PRESETS
from exo_core.study.blind import DEFAULT_WORLDS, make_schedule
from tests.browser.support import (
    TOKEN,
    open_console,
    open_viewer,
    screenshot,
    start_walking,
    viewer_nodes,
    wait_for,
)

SEED = 11
WORLD_WORDS = [word for env in PRESETS.values() for word in (env.slug, env.name)]
# Counts the subject display's pixels of each marker colour (subject.js's GREEN, RED).
MARKER_PIXELS = """() => {
  const canvas = document.getElementById("view");
  const data = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
  let green = 0, red = 0, redX = 0, redY = 0;
  for (let i = 0; i < data.length; i += 4) {
    const [r, g, b] = [data[i], data[i + 1], data[i + 2]];
    if (r > 220 && g < 90 && b < 90) {
      red += 1;
      redX += (i / 4) % canvas.width;
      redY += Math.floor(i / 4 / canvas.width);
    } else if (g > 190 && r < 80 && b > 80 && b < 140) {
      green += 1;
    }
  }
  return { green, red, redX: red ? redX / red : null, redY: red ? redY / red : null };
}"""


def answers_for(truth: list[str]) -> list[str]:
    """Right on even trials, the next world along on odd ones: 4 of 8 correct."""
    return [
        world if n % 2 == 0 else DEFAULT_WORLDS[(DEFAULT_WORLDS.index(world) + 1) % 8]
        for n, world in enumerate(truth)
    ]


def assert_hidden_everywhere(page: Page, viewer: Page, subject: Page, server) -> None:
    expect(page.locator("#st-world")).to_have_text("hidden")
    page.click("#tab-worlds")
    expect(page.locator("#worlds-locked")).to_be_visible()
    expect(page.locator(".world-card").first).to_be_disabled()
    expect(page.locator('.world-card[data-slug="honey"] dd').first).to_have_text("hidden")
    screenshot(page, "console-blind-worlds-locked")
    page.click("#tab-blind")
    nodes = viewer_nodes(server)
    assert nodes["/world/label"]["text"] == "hidden"
    assert not nodes["/world/fluid"]["visible"]
    assert not nodes["/bars/parts"]["visible"]  # gravity, buoyancy and drag are withheld
    assert not nodes["/bars/hip/gravity_label"]["visible"]
    assert nodes["/bars/hip/gravity_label"]["text"] == "\u2212G"  # no value left behind
    assert nodes["/world/fluid"]["color"] == list(NEUTRAL.ground)
    assert nodes["/world/ground"]["color"] == list(NEUTRAL.ground)
    assert nodes["/bars/totals"]["visible"]
    expect(viewer.get_by_text("World: hidden (blinded trial)")).to_be_visible(timeout=20000)
    shown = subject.evaluate("document.documentElement.outerHTML").casefold()
    assert not [word for word in WORLD_WORDS if word.casefold() in shown]


def test_blind_session_end_to_end(server, pages):
    server.make_idle()
    page = open_console(pages(), server)
    viewer = open_viewer(pages(), server)
    with page.expect_popup() as popup:
        page.click("#subject-open")  # the console hands its token to the display
    subject = popup.value
    expect(subject.locator("#note")).to_have_text("")  # connected to the telemetry
    assert "token" not in subject.url

    page.click("#tab-subjects")
    page.fill("#s-code", "S07")
    page.fill("#s-mass", "68")
    page.fill("#s-height", "1.71")
    page.click("#subject-form button[type=submit]")
    expect(page.locator("#subjects-table tbody")).to_contain_text("S07")
    subject_id = next(s["id"] for s in server.get("/api/subjects") if s["code"] == "S07")

    page.click("#tab-blind")
    page.select_option("#b-subject", str(subject_id))
    page.fill("#b-duration", "1")
    expect(page.locator("#b-seed")).to_be_disabled()  # drawn by the server unless...
    page.check("#b-reproducible")  # ...the session is reproducible: the test knows the order
    page.fill("#b-seed", str(SEED))
    page.click("#blind-form button[type=submit]")
    expect(page.locator("#blind-title")).to_contain_text("S07 · pending · reproducible, not blind")
    expect(page.locator("#blind-progress-text")).to_have_text("0 of 8 answered")
    expect(page.locator("#guess-buttons button")).to_have_count(8)
    start_walking(page, server)

    truth = make_schedule(DEFAULT_WORLDS, 1, SEED)
    answers = answers_for(truth)
    for n, answer in enumerate(answers):
        page.click("#blind-next")
        expect(page.locator("#blind-state")).to_contain_text(f"Trial {n + 1}")
        expect(page.locator("#guess-set")).to_be_enabled()
        expect(page.locator("#st-world")).to_have_text("hidden")
        assert viewer_nodes(server)["/world/label"]["text"] == "hidden"
        if n == 0:
            assert_hidden_everywhere(page, viewer, subject, server)
            screenshot(page, "console-blind-trial")
            screenshot(viewer, "viewer-blind-trial")
            screenshot(subject, "subject-blind-trial")
            # Left alone, the 1 s presentation ends and the trial awaits its answer.
            expect(page.locator("#blind-state")).to_contain_text("presentation over")
            viewer.close()  # from here on the viewer is checked through its scene alone
        page.click(f'#guess-buttons button[data-slug="{answer}"]')
        expect(page.locator("#blind-progress-text")).to_have_text(f"{n + 1} of 8 answered")

    expect(page.locator("#blind-results")).to_be_visible()
    expect(page.locator("#blind-title")).to_contain_text("complete")
    expect(page.locator("#results-summary")).to_contain_text("accuracy 50 % (4 of 8")
    expect(page.locator("#results-summary")).to_contain_text("Not blind: session #")
    results = server.get(
        f"/api/blind-sessions/{server.get('/api/blind-sessions')[0]['id']}/results"
    )
    labels = results["labels"]
    rows = page.locator("#results-table tbody tr")
    expect(rows).to_have_count(8)
    for i, slug in enumerate(labels):
        rate = results["success_rate"][slug]
        expect(rows.nth(i)).to_contain_text(f"{PRESETS[slug].name}{100 * rate:.0f} %")
    cells = page.locator("#confusion tbody tr")
    expect(cells).to_have_count(8)
    for world, answer in zip(truth, answers, strict=True):
        cell = cells.nth(labels.index(world)).locator("td").nth(labels.index(answer))
        expect(cell).to_have_text("1")
        expect(cell).to_have_attribute("style", re.compile(r"--heat: 1\.000"))
    screenshot(page, "console-blind-results")

    # The session is over: the world shows again, in the console and the viewer.
    expect(page.locator("#st-world")).not_to_have_text("hidden")
    wait_for(lambda: viewer_nodes(server)["/world/label"]["text"] != "hidden", what="reveal")
    page.select_option("#results-scope", "all")
    expect(page.locator("#results-summary")).to_contain_text("1 session, 8 answered trials")


def test_subject_display_draws_both_markers_from_telemetry(server, pages):
    server.start_walking()
    subject = pages()
    subject.goto(f"{server.base}/subject#token={TOKEN}")
    assert "token" not in subject.url
    first = wait_for(
        lambda: (
            (pixels := subject.evaluate(MARKER_PIXELS))["green"] > 200
            and pixels["red"] > 100
            and pixels
        ),
        what="the green target and the red ankle on the canvas",
    )
    # Drawn from the telemetry: as the subject walks, the red ankle moves.
    wait_for(
        lambda: abs(subject.evaluate(MARKER_PIXELS)["redX"] - first["redX"]) > 10,
        what="the red ankle to move",
    )
    expect(subject.locator("#note")).to_have_text("")
    screenshot(subject, "subject-display")
    server.api.post("/api/session/stop")


def test_an_operator_blind_session_hides_torques_and_angles_but_not_the_subject_s_ankle(
    server, pages
):
    subject_id = server.api.post(
        "/api/subjects", json={"code": "S08", "body_mass_kg": 64.0, "height_m": 1.69}
    ).json()["id"]
    page = open_console(pages(), server)
    page.click("#tab-blind")
    page.select_option("#b-subject", str(subject_id))
    page.fill("#b-duration", "30")
    page.check("#b-operator-blind")
    page.click("#blind-form button[type=submit]")
    expect(page.locator("#blind-title")).to_contain_text("S08 · pending · operator blind")
    start_walking(page, server)
    expect(page.locator("#viewer-toggle")).to_be_enabled()
    page.click("#blind-next")
    expect(page.locator("#st-world")).to_have_text("hidden · operator blind")
    # The 3D view and the worlds' panel are gone for the whole session.
    expect(page.locator("#viewer-toggle")).to_be_disabled()
    expect(page.locator("#viewer")).to_be_hidden()
    expect(page.locator("#viewer-note")).to_contain_text("Operator blind")
    expect(page.locator("#world-cards")).to_be_hidden()

    # The viewer: no torque bars, the status says why; the API: angles and torques null.
    wait_for(
        lambda: (
            not any(viewer_nodes(server)[n]["visible"] for n in ("/bars/parts", "/bars/totals"))
        ),
        what="the viewer to hide every torque bar",
    )
    state = server.get("/api/state")
    assert state["operator_blind"] and state["tau_ref"] == state["theta"] == [None, None]
    subject = pages()
    subject.goto(f"{server.base}/subject#token={TOKEN}")
    wait_for(
        lambda: (pixels := subject.evaluate(MARKER_PIXELS))["green"] > 200 and pixels["red"] > 100,
        what="the subject display's markers, still drawn",
    )
    screenshot(page, "console-operator-blind")

    page.once("dialog", lambda dialog: dialog.accept())
    page.click("#blind-abort")
    expect(page.locator("#st-world")).not_to_have_text(re.compile("hidden"))
    expect(page.locator("#viewer-toggle")).to_be_enabled()
    wait_for(lambda: not page.locator("#world-cards").evaluate("node => node.hidden"))
    server.api.post("/api/session/stop")
