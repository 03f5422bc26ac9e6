"""Subjects: edits with their audit trail, every invalid field at once, the history
(sessions, pooled results, recordings, no calibrations), unknown ids, old databases."""

import sqlite3
from datetime import timedelta

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from app.server.api.subjects import page_router
from app.server.persistence import NotFoundError, RecordingSetup, Store, default_url
from exo_core.errors import ParameterError, ParameterErrors
from exo_core.study.blind import make_schedule
from tests.server.conftest import make_subject, start_walking, wait_for
from tests.server.schema_support import before_migrations

SEED = 11
WORLDS = ["water", "moon"]


@pytest.fixture
def database_url(fresh_database_url):
    """The app's database: these routes run on SQLite, then on PostgreSQL."""
    return fresh_database_url


def _fields(response) -> dict[str, str]:
    assert response.status_code == 422, response.text
    return {error["field"]: error["message"] for error in response.json()["errors"]}


def _finish_session(client, subject_id: int, right: int) -> int:
    """A reproducible two-trial session, answered: the first ``right`` answers correct.
    The subject is put on the rig first (standing) if another is there."""
    if client.get("/api/rig/subject").json()["subject_id"] != subject_id:
        client.post("/api/session/stop")
        wait_for(lambda: not client.get("/api/state").json()["walking"], what="standing")
        assert client.put("/api/rig/subject", json={"subject_id": subject_id}).status_code == 200
        start_walking(client)
    body = {
        "subject_id": subject_id,
        "environments": WORLDS,
        "seed": SEED,
        "reproducible": True,
        "trial_duration_s": 1.5,
    }
    sid = client.post("/api/blind-sessions", json=body).json()["id"]
    for n, world in enumerate(make_schedule(WORLDS, 1, SEED)):
        assert client.post(f"/api/blind-sessions/{sid}/next").status_code == 200
        wait_for(
            lambda n=n: (
                client.get(f"/api/blind-sessions/{sid}").json()["trials"][n]["status"]
                == "awaiting_guess"
            ),
            what=f"trial {n} to end",
        )
        other = next(w for w in WORLDS if w != world)
        guess = world if n < right else other
        reply = client.post(
            f"/api/blind-sessions/{sid}/trials/{n}/guess", json={"environment": guess}
        )
        assert reply.status_code == 200, reply.text
    return sid


# --- edits -------------------------------------------------------------------------


def test_an_edit_writes_one_audit_row_per_changed_field(client):
    sid = make_subject(client)
    before = client.get(f"/api/subjects/{sid}").json()
    edit = {"body_mass_kg": 72.5, "height_m": 1.746, "notes": "  left AFO  ", "reason": "weighed"}
    reply = client.patch(f"/api/subjects/{sid}", json=edit)
    assert reply.status_code == 200, reply.text
    after = reply.json()
    assert (after["body_mass_kg"], after["height_m"], after["notes"]) == (72.5, 1.746, "left AFO")
    assert after["created_at"] == before["created_at"] and after["code"] == "S01"
    assert client.get(f"/api/subjects/{sid}").json() == after

    changes = client.get(f"/api/subjects/{sid}/changes").json()
    # The height was sent unchanged: no row for it.
    assert [(c["field"], c["old_value"], c["new_value"]) for c in changes] == [
        ("notes", "", "left AFO"),
        ("body_mass_kg", "70.2", "72.5"),
    ]
    assert {c["reason"] for c in changes} == {"weighed"}
    assert all(c["changed_at"].endswith(("Z", "+00:00")) for c in changes)

    client.patch(f"/api/subjects/{sid}", json={"code": "P-07", "reason": "study code"})
    newest = client.get(f"/api/subjects/{sid}/changes").json()[0]
    assert (newest["field"], newest["old_value"], newest["new_value"]) == ("code", "S01", "P-07")
    assert newest["id"] > changes[0]["id"]
    # The same values again change nothing and add no row.
    same = client.patch(f"/api/subjects/{sid}", json={"code": "P-07", "reason": "again"})
    assert same.status_code == 200
    assert len(client.get(f"/api/subjects/{sid}/changes").json()) == 3


def test_every_invalid_field_is_reported_at_once(client):
    sid = make_subject(client)
    bad = {"code": "has space", "body_mass_kg": 300, "height_m": "tall", "notes": "n" * 2001}
    fields = _fields(client.patch(f"/api/subjects/{sid}", json={**bad, "reason": " "}))
    assert set(fields) == {"code", "body_mass_kg", "height_m", "notes", "reason"}
    assert "[20, 250] kg" in fields["body_mass_kg"] and "got 300" in fields["body_mass_kg"]
    assert "[1, 2.3] m" in fields["height_m"] and "'tall'" in fields["height_m"]
    assert "1 to 32 characters" in fields["code"]
    assert "1 to 500 characters" in fields["reason"]
    detail = client.patch(f"/api/subjects/{sid}", json={**bad, "reason": "x"}).json()["detail"]
    assert detail.count(": ") >= 4 and "body_mass_kg: must be" in detail
    assert client.get(f"/api/subjects/{sid}/changes").json() == []
    assert client.get(f"/api/subjects/{sid}").json()["body_mass_kg"] == 70.2

    assert set(_fields(client.patch(f"/api/subjects/{sid}", json={"notes": "x"}))) == {"reason"}
    assert (
        "at least one"
        in _fields(client.patch(f"/api/subjects/{sid}", json={"reason": "x"}))["fields"]
    )
    # Creating a subject reports every wrong field at once too.
    created = client.post("/api/subjects", json={"code": "S 2", "body_mass_kg": 5, "height_m": 9})
    assert set(_fields(created)) == {"code", "body_mass_kg", "height_m"}


def test_a_code_taken_by_another_subject_is_a_conflict(client):
    first = make_subject(client, "S01")
    make_subject(client, "S02")
    reply = client.patch(f"/api/subjects/{first}", json={"code": "S02", "reason": "typo"})
    assert reply.status_code == 409 and "'S02' is already taken" in reply.json()["detail"]
    assert client.get(f"/api/subjects/{first}/changes").json() == []


def test_unknown_subjects_are_not_found(client):
    edit = {"notes": "x", "reason": "x"}
    for method, path in (
        ("PATCH", "/api/subjects/99"),
        ("GET", "/api/subjects/99/changes"),
        ("GET", "/api/subjects/99/history"),
        ("GET", "/api/recordings?subject_id=99"),
    ):
        reply = client.request(method, path, json=edit if method == "PATCH" else None)
        assert reply.status_code == 404, (path, reply.text)
        assert "no subject has id 99" in reply.json()["detail"]
    # In a body, an unknown subject is a wrong field, as in a blind session's.
    started = client.post("/api/recordings/start", json={"label": "x", "subject_id": 99})
    assert _fields(started) == {"subject_id": "no subject has id 99"}
    assert client.get("/api/recordings").json() == []


# --- history -----------------------------------------------------------------------


def test_the_history_has_sessions_pooled_results_and_recordings(client):
    sid = make_subject(client, "S01")
    other = make_subject(client, "S02", on_rig=False)
    start_walking(client)
    mine = client.post("/api/recordings/start", json={"label": "baseline", "subject_id": sid})
    assert mine.status_code == 201 and mine.json()["subject_code"] == "S01"
    client.post("/api/recordings/stop")
    client.post("/api/recordings/start", json={"label": "someone else", "subject_id": other})
    client.post("/api/recordings/stop")
    client.post("/api/recordings/start", json={"label": "nobody"})
    client.post("/api/recordings/stop")
    first = _finish_session(client, sid, right=2)
    second = _finish_session(client, sid, right=1)
    pending = client.post("/api/blind-sessions", json={"subject_id": sid}).json()["id"]
    _finish_session(client, other, right=0)
    client.patch(f"/api/subjects/{sid}", json={"body_mass_kg": 71, "reason": "weighed"})

    history = client.get(f"/api/subjects/{sid}/history").json()
    assert history["subject"]["code"] == "S01" and history["subject"]["body_mass_kg"] == 71
    assert [c["field"] for c in history["changes"]] == ["body_mass_kg"]
    sessions = {s["id"]: s for s in history["sessions"]}
    assert [s["id"] for s in history["sessions"]] == [pending, second, first]  # newest first
    done = sessions[first]
    assert done["status"] == "complete" and done["worlds"] == WORLDS
    assert (done["n_trials"], done["n_presented"], done["n_answered"]) == (2, 2, 2)
    assert done["n_correct"] == 2 and sessions[second]["n_correct"] == 1
    assert done["report_url"] == f"/api/blind-sessions/{first}/report.pdf"
    waiting = sessions[pending]
    assert waiting["status"] == "pending" and waiting["n_presented"] == 0
    assert waiting["n_correct"] is None and waiting["report_url"] is None

    pooled = history["results"]
    assert pooled == client.get(f"/api/blind-results?subject_id={sid}").json()
    assert pooled["session_ids"] == [first, second] and pooled["n_trials"] == 4
    assert sum(pooled["confusion"]["matrix"][i][i] for i in range(len(pooled["labels"]))) == 3

    assert [r["label"] for r in history["recordings"]] == ["baseline"]
    recording = history["recordings"][0]
    assert recording["subject_id"] == sid and recording["world"] == "earth"
    assert recording["walking_speed_m_s"] > 0 and recording["world_hidden"] is False
    listed = client.get(f"/api/recordings?subject_id={sid}").json()
    assert [r["id"] for r in listed] == [recording["id"]]
    assert history["calibrations"] == []


def test_the_subject_page_is_served_without_the_token():
    """The page holds no data (its script asks the API with the token), and a browser's
    navigation to it cannot send a Bearer header."""
    app = FastAPI()
    app.include_router(page_router)
    with TestClient(app) as plain:
        page = plain.get("/subjects/3")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert '<script type="module" src="/subject-page.js">' in page.text
        assert plain.get("/subjects/abc").status_code == 422


# --- the store ---------------------------------------------------------------------


@pytest.fixture
def store(fresh_database_url, tmp_path):
    opened = Store(fresh_database_url, data_dir=tmp_path / "data")
    opened.upgrade()
    yield opened
    opened.close()


def test_update_subject_checks_every_field_and_writes_nothing_on_error(store):
    subject = store.add_subject("S01", 70.0, 1.75)
    with pytest.raises(ParameterErrors) as caught:
        store.update_subject(subject.id, body_mass_kg=19.0, height_m=True, code="", reason="")
    assert [e.field for e in caught.value.errors] == ["code", "body_mass_kg", "height_m", "reason"]
    with pytest.raises(ParameterError, match=r"^height_m: "):
        store.update_subject(subject.id, height_m=2.5, reason="measured")
    with pytest.raises(NotFoundError):
        store.update_subject(subject.id + 1, notes="x", reason="x")
    assert store.list_subject_changes(subject.id) == []
    assert store.get_subject(subject.id) == subject

    changed = store.update_subject(subject.id, height_m=1.8, notes="x", reason="measured")
    assert changed.height_m == 1.8 and store.get_subject(subject.id) == changed
    rows = store.list_subject_changes(subject.id)
    assert [(r.field, r.old_value, r.new_value) for r in rows] == [
        ("notes", "", "x"),
        ("height_m", "1.75", "1.8"),
    ]
    assert rows[0].changed_at.utcoffset() == timedelta(0)


def test_an_old_database_gains_the_recordings_setup_columns(tmp_path):
    data_dir = tmp_path / "data"
    store = Store(data_dir=data_dir)
    store.upgrade()
    old = store.start_recording("before setups", 250.0)
    store.close()
    before_migrations(default_url(data_dir))
    with sqlite3.connect(data_dir / "exoworlds.db") as db:  # back to the earlier layout
        db.executescript(
            "CREATE TABLE old (id INTEGER PRIMARY KEY, label VARCHAR(100) NOT NULL, "
            "sample_rate_hz FLOAT NOT NULL, started_at DATETIME NOT NULL, stopped_at DATETIME, "
            "n_samples INTEGER, lost_samples INTEGER NOT NULL DEFAULT 0);"
            "INSERT INTO old SELECT id, label, sample_rate_hz, started_at, stopped_at, "
            "n_samples, lost_samples FROM recordings;"
            "DROP TABLE recordings; ALTER TABLE old RENAME TO recordings;"
            "DROP TABLE subject_changes;"
        )
    reopened = Store(data_dir=data_dir)
    reopened.upgrade()
    subject = reopened.add_subject("S01", 70.0, 1.75)
    assert reopened.recording_setup(old.id).software_version is None  # unknown
    assert reopened.get_recording(old.id) == old
    reopened.update_subject(subject.id, notes="x", reason="x")
    assert len(reopened.list_subject_changes(subject.id)) == 1
    new, _ = reopened.start_recording_with_setup(
        "after", 250.0, RecordingSetup(subject_id=subject.id, world="water", intensity=0.5)
    )
    [(listed, setup)] = reopened.list_recordings_with_setups(subject.id)
    assert listed == new and (setup.subject_code, setup.world, setup.intensity) == (
        "S01",
        "water",
        0.5,
    )
    reopened.upgrade()  # a second start adds nothing twice
    reopened.close()
