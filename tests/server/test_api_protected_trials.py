"""Protected trials over REST: a presentation the subject stops feeling is interrupted,
queued again and left out of scoring; every invalid field of a request in one 422."""

import pytest

from exo_core.study.blind import make_schedule
from tests.server.conftest import answer, make_subject, presented, start_walking, wait_for

WORLDS = ["water", "moon"]


@pytest.fixture
def database_url(fresh_database_url):
    """The app's database: these routes run on SQLite, then on PostgreSQL."""
    return fresh_database_url


def _session(client, subject, **fields):
    body = {"subject_id": subject, "environments": WORLDS, "seed": 7, "reproducible": True}
    body |= {"trial_duration_s": 3.0, **fields}
    response = client.post("/api/blind-sessions", json=body)
    assert response.status_code == 201, response.text
    return response.json()


def _trials(client, sid):
    return client.get(f"/api/blind-sessions/{sid}").json()["trials"]


@pytest.mark.parametrize("stop", ["fault", "estop"])
def test_a_stop_mid_trial_interrupts_it_and_queues_its_world_again(client, stop):
    subject = make_subject(client)
    start_walking(client)
    sid = _session(client, subject)["id"]
    truth = make_schedule(WORLDS, 1, 7)
    assert client.post(f"/api/blind-sessions/{sid}/next").status_code == 200
    if stop == "fault":
        injected = client.post("/api/sim/faults", json={"type": "loadcell_nan", "joint": "knee"})
        assert injected.status_code == 200, injected.text
    else:
        assert client.post("/api/estop", json={"cause": "test"}).json()["applied"]

    wait_for(lambda: _trials(client, sid)[0]["status"] == "interrupted", what="interrupted")
    trials = _trials(client, sid)
    assert trials[0]["exposure_s"] is not None and trials[0]["exposure_s"] < 3.0
    assert trials[0]["world"] is None and trials[0]["events"] is None  # still hidden
    assert [t["status"] for t in trials] == ["interrupted", "pending", "pending"]
    assert trials[2]["requeued_from"] == 0
    # The answer of an interrupted trial is refused, and no next trial runs in a stop.
    refused = client.post(f"/api/blind-sessions/{sid}/trials/0/guess", json={"environment": "moon"})
    assert refused.status_code == 409 and "interrupted" in refused.json()["detail"]
    blocked = client.post(f"/api/blind-sessions/{sid}/next")
    assert blocked.status_code == 409 and "walking subject" in blocked.json()["detail"]

    client.delete("/api/sim/faults")
    wait_for(lambda: None not in client.get("/api/state").json()["tau_int"])
    wait_for(lambda: client.post("/api/estop/reset").status_code == 200, what="reset")
    start_walking(client)
    order = []
    for _ in range(2):
        trial = wait_for(
            lambda: (
                (r := client.post(f"/api/blind-sessions/{sid}/next")).status_code == 200
                and r.json()
            ),
            what="the next trial to start once the blend back is over",
        )
        order.append(trial["n"])
        presented(client, sid, trial["n"])
        answer(client, sid, trial["n"], truth[0] if trial["n"] == 2 else truth[1])
    assert order == [1, 2]

    done = client.get(f"/api/blind-sessions/{sid}").json()
    assert done["status"] == "complete"
    assert done["trials"][2]["world"] == done["trials"][0]["world"] == truth[0]
    events = done["trials"][0]["events"]
    assert events[-1].startswith("interrupted: the " + ("rig is in a fault" if stop == "fault"
                                                      else "e-stop is engaged"))  # fmt: skip
    results = client.get(f"/api/blind-sessions/{sid}/results").json()
    assert (results["n_trials"], results["n_unanswered"], results["accuracy"]) == (2, 0, 1.0)
    assert done["dose"]["walking_time_s"] > 0 and done["dose"]["strides"] >= 1


def test_every_invalid_field_comes_in_one_422(client):
    reply = client.put(
        "/api/session/settings", json={"walking_speed_m_s": 2, "body_weight_support": 0.5}
    )
    assert reply.status_code == 422
    fields = {error["field"] for error in reply.json()["errors"]}
    assert fields == {"walking_speed_m_s", "body_weight_support"}
    assert "walking_speed_m_s" in reply.json()["detail"]
    assert "body_weight_support" in reply.json()["detail"]

    world = client.post("/api/environments", json={"name": "Slime", "g": -1, "rho": 1e9, "mu": 0})
    assert world.status_code == 422
    assert {e["field"] for e in world.json()["errors"]} == {"g", "rho", "mu"}

    subject = make_subject(client)
    blind = client.post(
        "/api/blind-sessions",
        json={"subject_id": subject, "repeats": 0, "trial_duration_s": 0.5, "reveal": "at_end",
              "min_exposure_s": 0.2},
    )  # fmt: skip
    assert blind.status_code == 422
    assert {e["field"] for e in blind.json()["errors"]} == {
        "repeats",
        "trial_duration_s",
        "min_exposure_s",
    }
