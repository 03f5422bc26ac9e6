"""Nothing identifies the blinded world: every GET route, 2 s of telemetry, the log.

Trial 0 presents honey (answered, but with ``reveal: at_end`` still secret) and trial 1
water, running and then awaiting its guess while everything is read. A leak is:

- a number equal to one of their parameters (g, rho, mu, Re, C_D), exactly as a JSON
  float or, inside text, also rounded to 3 or 4 significant digits ("998", "1.18").
  JSON integers are exempt: every physical quantity the API serves is a float, its
  integers are ids and counts (honey's mu is 5, and so is the number of a trial);
- their slug or name anywhere except inside a list of choices, i.e. a list (or a
  mapping's keys) that names every offered world alike, which says nothing about which
  one is on.

A control at the end lifts the blinding and finds the world again, so the check can fail.
"""

import csv
import io
import logging
import math
import re
import time

import pytest
from starlette.websockets import WebSocketDisconnect

from exo_core.model.environments import PRESETS
from exo_core.study.blind import DEFAULT_WORLDS, make_schedule
from tests.server.conftest import (
    ON_BOTH_STORES,
    TOKEN,
    answer,
    make_subject,
    start_walking,
    wait_for,
)

SEED = 15
SECRETS = [PRESETS["honey"], PRESETS["water"]]
NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
# A wall-clock timestamp says when, not which world; its digits ("05" past the hour
# equals honey's 5 Pa s) would otherwise be read as numbers.
TIMESTAMP = re.compile(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?(Z|[+-]\d\d:\d\d)?")


def _parameters() -> list[float]:
    return [v for env in SECRETS for v in (env.g_m_s2, env.rho_kg_m3, env.mu_pa_s, env.re, env.cd)]


def _words() -> list[str]:
    return [w.lower() for env in SECRETS for w in (env.slug, env.name, env.slug.replace("_", " "))]


def _same_number(x: float, value: float, rounded: bool) -> bool:
    if math.isclose(x, value, rel_tol=1e-9):
        return True
    return rounded and any(float(f"{value:.{d}g}") == x for d in (3, 4))


def _choices(container) -> bool:
    names = {str(k).lower() for k in container} if isinstance(container, dict) else set()
    stack = [container]
    while stack:
        item = stack.pop()
        if isinstance(item, dict):
            stack += list(item.values())
        elif isinstance(item, list):
            stack += item
        elif isinstance(item, str):
            names.add(item.lower())
    return set(DEFAULT_WORLDS) <= names


def leaks(document, where: str) -> list[str]:
    """Every leak in a JSON document (see the module docstring), as readable strings."""
    found = []
    parameters, words = _parameters(), _words()

    def text_leaks(text: str, path: str, in_choices: bool) -> None:
        lowered = text.lower()
        if not in_choices and any(w in lowered for w in words):
            found.append(f"{where}{path}: names the world: {text!r}")
        for token in NUMBER.findall(TIMESTAMP.sub(" ", text)):
            if any(_same_number(float(token), v, rounded=True) for v in parameters):
                found.append(f"{where}{path}: parameter in text: {text!r}")

    def walk(node, path: str, in_choices: bool) -> None:
        if isinstance(node, bool | int) or node is None:
            return
        if isinstance(node, float):
            if any(_same_number(float(node), v, rounded=False) for v in parameters):
                found.append(f"{where}{path}: parameter value {node!r}")
        elif isinstance(node, str):
            text_leaks(node, path, in_choices)
        elif isinstance(node, dict):
            keys_are_choices = in_choices or _choices(node)
            for key, value in node.items():
                text_leaks(str(key), f"{path}.{key}(key)", keys_are_choices)
                walk(value, f"{path}.{key}", in_choices)
        elif isinstance(node, list):
            listed = in_choices or _choices(node)
            for i, value in enumerate(node):
                walk(value, f"{path}[{i}]", listed)

    walk(document, "", False)
    return found


def _get_routes(client, ids: dict[str, int]) -> list[str]:
    paths = []
    for path, item in client.app.openapi()["paths"].items():
        if "get" not in item:
            continue
        if "{slug}" in path:
            paths += [path.replace("{slug}", slug) for slug in PRESETS]
            continue
        for name, value in ids.items():
            path = path.replace(f"{{{name}}}", str(value))
        paths.append(path)
    return [*paths, "/api/blind-results?subject_id=1", "/api/safety-events?limit=10000"]


def _read_everything(client, ids) -> list[str]:
    found = []
    for path in _get_routes(client, ids):
        response = client.get(path)
        assert response.status_code in (200, 409), (path, response.text)
        if path.endswith((".csv", ".html", ".pdf")):
            # Recordings name the world, a running session's report and files its
            # trials': each waits for the end. The pooled results are of finished
            # sessions only, the same numbers as /api/blind-results, read below.
            assert response.status_code == 409 or path.startswith("/api/blind-results"), path
            continue
        document = response.json()
        if path.startswith("/api/environments/"):
            # The client named this world itself; only its parameters could leak.
            requested = path.split("/")[3]  # /api/environments/{slug}[/feasibility]
            document = {k: v for k, v in document.items() if k not in ("slug", "name")}
            assert requested in PRESETS
        found += leaks(document, f"GET {path}")
    return found


@ON_BOTH_STORES
def test_a_blinded_trial_leaks_nothing(client, caplog):
    caplog.set_level(logging.INFO, logger="exoworlds")
    assert make_schedule(DEFAULT_WORLDS, 1, SEED)[:2] == ["honey", "water"]
    subject = make_subject(client)
    recording = client.post("/api/recordings/start", json={"label": "before"}).json()
    client.post("/api/recordings/stop")
    start_walking(client)
    body = {"subject_id": subject, "seed": SEED, "reproducible": True, "trial_duration_s": 1.5}
    sid = client.post("/api/blind-sessions", json=body).json()["id"]
    client.post(f"/api/blind-sessions/{sid}/next")
    answer(client, sid, 0, "moon")
    client.post("/api/sim/faults", json={"type": "loadcell_bias", "joint": "hip", "value": 2})
    caplog.clear()
    trial = client.post(f"/api/blind-sessions/{sid}/next")
    assert trial.status_code == 200 and trial.json()["n"] == 1
    ids = {"subject_id": subject, "session_id": sid, "recording_id": recording["id"], "n": 1}

    found = _read_everything(client, ids)
    frames = []
    url = f"/api/telemetry?token={TOKEN}&rate_hz=100"

    def presented() -> bool:
        trial = client.get(f"/api/blind-sessions/{sid}").json()["trials"][1]
        return trial["status"] == "awaiting_guess"

    # 150 frames at least, and on until the presentation has ended (read as they come).
    with client.websocket_connect(url) as ws:
        deadline = time.monotonic() + 30.0
        while len(frames) < 150 or len(frames) % 10 or not presented():
            assert time.monotonic() < deadline, f"the presentation did not end: {len(frames)}"
            frames.append(ws.receive_json())
    for i, frame in enumerate(frames):
        found += leaks(frame, f"telemetry frame {i}")
    found += _read_everything(client, ids)
    lines = [record.getMessage() for record in caplog.records]
    for line in lines:
        found += leaks(line, "log line")

    assert not found, "\n".join(found[:20])
    assert frames[-1]["blinded"] is True and frames[-1]["gravity"] is None
    # Only peanut butter reaches the soft limit at the default speed: the flag would name it.
    assert all(frame["render_limited"] is None for frame in frames)
    assert client.get("/api/session").json()["render_limited"] is None
    assert any("[blinded]" in line for line in lines)  # the trial start line was scrubbed

    # Control: once the session ends, the same checks find the world.
    client.post(f"/api/blind-sessions/{sid}/abort")
    wait_for(lambda: client.get("/api/state").json()["blinded"] is False)
    revealed = leaks(client.get("/api/state").json(), "GET /api/state")
    assert any("names the world" in leak for leak in revealed)
    assert any("parameter" in leak for leak in leaks(client.get("/api/environments").json(), ""))


def _rows(download: str) -> list[dict[str, str]]:
    """A download's samples: after its "# key: value" lines, the columns and rows."""
    return list(csv.DictReader(line for line in io.StringIO(download) if not line.startswith("#")))


@ON_BOTH_STORES
def test_a_recording_through_a_blinded_trial_keeps_the_world_out_of_its_files(client, settings):
    """While a trial is blinded the recording's file holds no world values (they are
    sealed in a side file no route serves); the download after the reveal has them."""
    subject = make_subject(client)
    start_walking(client)
    client.put("/api/session/environment", json={"environment": "earth"})
    recording = client.post(
        "/api/recordings/start", json={"label": "through a trial", "sample_rate_hz": 250}
    ).json()
    csv_path = settings.data_dir / "recordings" / f"{recording['id']}.csv"
    wait_for(lambda: len(csv_path.read_text().splitlines()) > 10, what="rows before the trial")
    body = {"subject_id": subject, "seed": SEED, "reproducible": True, "trial_duration_s": 1.5}
    sid = client.post("/api/blind-sessions", json=body).json()["id"]
    client.post(f"/api/blind-sessions/{sid}/next")  # honey, hidden
    sealed_path = settings.data_dir / "recordings" / f"{recording['id']}.sealed.csv"

    def sealed_rows(text: str) -> list[dict]:
        return [r for r in csv.DictReader(io.StringIO(text)) if r["sealed"] == "1"]

    # What a `tail` on the server shows during the trial, once 150 sealed rows are in.
    on_disk = wait_for(
        lambda: len(sealed_rows(text := csv_path.read_text())) >= 150 and text,
        what="150 sealed rows on disk",
    )
    assert client.get(f"/api/recordings/{recording['id']}.csv").status_code == 409
    assert "honey" not in on_disk
    sealed = sealed_rows(on_disk)
    for row in sealed:
        assert row["environment"] == row["gravity_hip_nm"] == row["drag_knee_nm"] == ""
        assert row["render_limited"] == row["blend"] == row["intensity"] == ""
        assert row["tau_motor_hip_nm"] != ""  # what the subject feels is still recorded
    assert "honey" in sealed_path.read_text()
    assert sealed_path.stat().st_mode & 0o777 == csv_path.stat().st_mode & 0o777 == 0o600

    client.post(f"/api/blind-sessions/{sid}/abort")  # the reveal
    wait_for(lambda: client.get("/api/state").json()["blinded"] is False)
    client.post("/api/recordings/stop")
    downloaded = client.get(f"/api/recordings/{recording['id']}.csv")
    assert downloaded.status_code == 200
    merged = _rows(downloaded.text)
    assert "# world: earth\r\n" in downloaded.text  # as it began, before the trial
    assert len(merged) == len(list(csv.DictReader(csv_path.open())))
    for row in merged:
        if row["sealed"] == "1":
            assert row["environment"] in ("earth", "honey") and row["gravity_hip_nm"] != ""
    assert any(r["sealed"] == "1" and r["environment"] == "honey" for r in merged)
    assert merged[0]["sealed"] == "0" and merged[0]["environment"] == "earth"


@ON_BOTH_STORES
def test_an_operator_blind_session_withholds_every_torque_and_angle_until_it_ends(client, settings):
    subject = make_subject(client)
    start_walking(client)
    body = {
        "subject_id": subject,
        "operator_blind": True,
        "reveal": "after_each",
        "trial_duration_s": 1.0,
    }
    session = client.post("/api/blind-sessions", json=body).json()
    assert session["operator_blind"] is True
    sid = session["id"]
    recording = client.post(
        "/api/recordings/start", json={"label": "operator blind", "sample_rate_hz": 250}
    ).json()
    client.post(f"/api/blind-sessions/{sid}/next")
    wait_for(
        lambda: (
            client.get(f"/api/blind-sessions/{sid}").json()["trials"][0]["status"]
            == "awaiting_guess"
        )
    )
    guessed = client.post(f"/api/blind-sessions/{sid}/trials/0/guess", json={"environment": "moon"})
    assert guessed.json()["world"] is not None  # after_each: the world is revealed...

    withheld = ("theta", "omega", "tau_int", "tau_ref", "tau_motor", "tau_muscle")
    positions = ("ankle_target_m", "ankle_actual_m")
    state = client.get("/api/state").json()  # ...but between trials the operator is blind
    assert state["operator_blind"] is True and state["grf_n"] is None
    for key in (*withheld, *positions):
        assert state[key] == [None, None], key
    with client.websocket_connect(f"/api/telemetry?token={TOKEN}&rate_hz=100") as ws:
        frame = ws.receive_json()
    assert all(frame[key] == [None, None] for key in (*withheld, *positions))
    url = f"/api/telemetry?token={TOKEN}&rate_hz=100&view=subject"
    with client.websocket_connect(url) as ws:  # the subject's display still has its ankle
        subject_frame = ws.receive_json()
    assert all(math.isfinite(v) for key in positions for v in subject_frame[key])
    assert not set(withheld) & set(subject_frame) and "environment" not in subject_frame
    with (
        pytest.raises(WebSocketDisconnect) as refused,
        client.websocket_connect(url.replace("view=subject", "view=all")) as ws,
    ):
        ws.receive_json()
    assert refused.value.code == 1008 and "view: must be one of operator, subject" in (
        refused.value.reason
    )
    path = settings.data_dir / "recordings" / f"{recording['id']}.csv"

    def fully_sealed() -> list[dict]:
        return [row for row in csv.DictReader(path.open()) if row["sealed"] == "2"]

    sealed = wait_for(lambda: len(rows := fully_sealed()) >= 100 and rows, what="100 rows")
    assert all(row["tau_motor_hip_nm"] == row["theta_knee_rad"] == "" for row in sealed)

    client.post(f"/api/blind-sessions/{sid}/abort")
    wait_for(lambda: client.get("/api/state").json()["operator_blind"] is False)
    assert all(v is not None for v in client.get("/api/state").json()["tau_ref"])
    client.post("/api/recordings/stop")
    merged = _rows(client.get(f"/api/recordings/{recording['id']}.csv").text)
    assert all(row["tau_motor_hip_nm"] != "" for row in merged)
