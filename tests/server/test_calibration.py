"""Calibration through the server: refused when it must be, ended by the e-stop with
nothing kept, and a stored calibration used whenever its subject is on the rig, across a
restart. (The full minute-long routine through the console is tests/browser/
test_calibration.py's.)"""

from fastapi.testclient import TestClient

from app.server.main import create_app
from exo_core.calibration import calibrate
from exo_core.calibration.identify import leg_values
from exo_core.model.population import simulated_subject
from exo_core.rig.rig import Rig, RigConfig
from tests.server.conftest import AUTH, make_subject, start_walking
from tests.support import wait_for


def _status(client) -> dict:
    return client.get("/api/calibration").json()


def test_a_calibration_is_refused_while_walking_or_blinded_and_for_no_subject(client):
    assert client.post("/api/subjects/999/calibration").status_code == 404
    assert client.post("/api/calibration/abort").status_code == 409
    assert _status(client)["state"] == "idle"
    subject = make_subject(client)
    start_walking(client)
    walking = client.post(f"/api/subjects/{subject}/calibration")
    assert walking.status_code == 409 and "walking" in walking.json()["detail"]
    other = make_subject(client, "S02", on_rig=False)
    assert client.put("/api/rig/subject", json={"subject_id": other}).status_code == 409
    # The one on the rig is already there: putting it there again changes nothing.
    assert client.put("/api/rig/subject", json={"subject_id": subject}).status_code == 200
    client.post("/api/session/stop")
    wait_for(lambda: not client.get("/api/state").json()["walking"], what="standing")
    session = client.post(
        "/api/blind-sessions",
        json={"subject_id": subject, "environments": ["water", "moon"], "trial_duration_s": 1.0},
    )
    assert session.status_code == 201, session.text
    client.post("/api/session/start")
    client.post(f"/api/blind-sessions/{session.json()['id']}/next")
    blinded = client.post(f"/api/subjects/{subject}/calibration")
    assert blinded.status_code == 409 and "blind session" in blinded.json()["detail"]
    client.post(f"/api/blind-sessions/{session.json()['id']}/abort")
    client.post("/api/session/stop")
    wait_for(lambda: not client.get("/api/state").json()["walking"], what="standing")
    pending = client.post(
        "/api/blind-sessions",
        json={"subject_id": subject, "environments": ["water", "moon"], "trial_duration_s": 1.0},
    )
    assert pending.status_code == 201
    # A pending session records the calibration in force: none may start meanwhile.
    waiting = client.post(f"/api/subjects/{subject}/calibration")
    assert waiting.status_code == 409 and "pending" in waiting.json()["detail"]
    assert _status(client)["state"] == "idle"


def test_an_estop_mid_calibration_stops_it_and_stores_nothing(client):
    subject = make_subject(client)
    started = client.post(f"/api/subjects/{subject}/calibration")
    assert started.status_code == 202, started.text
    assert started.json()["state"] == "running"
    on_rig = client.get("/api/rig/subject").json()
    assert on_rig["subject_id"] == subject and on_rig["calibration_id"] is None
    wait_for(lambda: _status(client)["progress"] > 0.03, what="the routine under way")
    # While it runs, nothing else moves the leg.
    assert client.post("/api/session/start").status_code == 409
    world = client.put("/api/session/environment", json={"environment": "moon"})
    assert world.status_code == 409 and "calibrated" in world.json()["detail"]
    assert client.get("/api/session").json()["calibrating"] is True
    assert client.post("/api/estop", json={"cause": "test"}).json()["applied"]
    wait_for(lambda: _status(client)["state"] == "aborted", what="the routine aborted")
    assert _status(client)["reason"].startswith("e-stop")
    assert client.get(f"/api/subjects/{subject}/calibrations").json() == []
    assert client.get(f"/api/subjects/{subject}/history").json()["calibrations"] == []
    assert client.get("/api/session").json()["calibrating"] is False
    wait_for(
        lambda: max(map(abs, client.get("/api/state").json()["tau_motor"])) < 1e-3,
        what="the torque at zero",
    )


def test_a_stored_calibration_survives_a_restart_and_is_applied_to_the_next_session(settings):
    with TestClient(create_app(settings), headers=AUTH) as client:
        subject_id = make_subject(client)
        subject = client.get(f"/api/subjects/{subject_id}").json()
        runtime = client.app.state.runtime
        # The routine, run headless on the same simulated person the server puts on its rig.
        person = simulated_subject(subject_id, subject["body_mass_kg"], subject["height_m"])
        found = calibrate(Rig(RigConfig(leg=person.leg)))
        stored = runtime.store.add_calibration(
            subject_id,
            body_mass_kg=subject["body_mass_kg"],
            height_m=subject["height_m"],
            residual_nm=found.residual_nm,
            duration_s=found.duration_s,
            result=found.to_dict(),
            estimate=leg_values(found.leg),
            friction=found.friction.to_dict(),
            replaced=leg_values(person.anthropometric_estimate()),
        )
    with TestClient(create_app(settings), headers=AUTH) as client:
        runtime = client.app.state.runtime
        assert client.get("/api/rig/subject").json()["subject_id"] is None  # a fresh rig
        listed = client.get(f"/api/subjects/{subject_id}/calibrations").json()
        assert [c["id"] for c in listed] == [stored.id]
        assert {row["parameter"] for row in listed[0]["table"]} >= {"x1", "x2", "r1", "r2"}
        created = client.post(
            "/api/blind-sessions",
            json={
                "subject_id": subject_id,
                "environments": ["water", "moon"],
                "trial_duration_s": 1,
            },
        )
        assert created.status_code == 201, created.text
        assert created.json()["calibration_id"] == stored.id
        on_rig = client.get("/api/session").json()["subject_on_rig"]
        assert on_rig["subject_id"] == subject_id and on_rig["calibration_id"] == stored.id
        # The controller renders with the calibrated leg, not the table's.
        assert runtime.rig_config.estimate == found.leg
        assert runtime.rig_config.controller.coulomb_hip_nm == found.friction.coulomb_nm[0]
        start_walking(client)
        session_id = created.json()["id"]
        trial = client.post(f"/api/blind-sessions/{session_id}/next")
        assert trial.status_code == 200, trial.text
        trials = client.get(f"/api/blind-sessions/{session_id}").json()["trials"]
        assert trials[0]["calibration_id"] == stored.id
        client.post(f"/api/blind-sessions/{session_id}/abort")
        client.post("/api/session/stop")
        wait_for(lambda: not client.get("/api/state").json()["walking"], what="standing")
        # An edit of the subject's mass makes the calibration stale: the table's estimate
        # comes back, and the console is told why.
        patched = client.patch(
            f"/api/subjects/{subject_id}", json={"body_mass_kg": 80.0, "reason": "weighed again"}
        )
        assert patched.status_code == 200
        client.put("/api/rig/subject", json={"subject_id": None})
        again = client.put("/api/rig/subject", json={"subject_id": subject_id}).json()
        assert again["calibration_id"] is None and "calibrate again" in again["stale"]
