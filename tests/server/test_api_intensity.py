"""World intensity over REST: a_max, 422 above it, settings that lower it, blind sessions."""

import time

import pytest

from exo_core.model.environments import PRESETS
from exo_core.rig.feasibility import predict
from exo_core.rig.rig import RigConfig
from tests.server.conftest import make_subject, start_walking, wait_for

PB_A_MAX = predict(PRESETS["peanut_butter"], RigConfig()).a_max
# The figure the README's closed-loop table gives (peanut butter at 0.56 m/s and 90 %
# support, the paper's mean subject), at which the simulated rig reached no limit.
PB_A_MAX_DOCUMENTED = 0.108


@pytest.fixture
def database_url(fresh_database_url):
    """The app's database: these routes run on SQLite, then on PostgreSQL."""
    return fresh_database_url


def _limit_events(client) -> list[str]:
    events = client.get("/api/safety-events").json()
    return [f"{e['t_s']:.3f} s {e['joint']}: {e['cause']}" for e in events if e["kind"] == "limit"]


def test_feasibility_gives_a_max_and_the_peaks_at_full_and_at_a_max(client):
    body = client.get(
        "/api/environments/peanut_butter/feasibility",
        params={"speed_m_s": 0.5556, "support": 0.9},
    ).json()
    assert 0.05 < body["a_max"] < 0.2 and body["feasible"] and body["binding"] != "none"
    # At 1 peanut butter needs several times the limits; at a_max it sits 10 % under one.
    assert body["motor_peak_full"]["hip"] > 4 * body["motor_limit"]["hip"]
    assert body["motor_peak_at_max"]["hip"] <= 0.9 * body["motor_limit"]["hip"] + 1e-9
    assert body["rendered_peak_at_max"]["hip"] <= 0.9 * body["render_limit"]["hip"] + 1e-9
    faster = client.get(
        "/api/environments/peanut_butter/feasibility", params={"speed_m_s": 1.5}
    ).json()
    assert faster["a_max"] < body["a_max"] / 2  # drag grows with the square of speed
    water = client.get("/api/environments/water/feasibility").json()
    assert water["a_max"] == 1.0 and water["binding"] == "none"


@pytest.mark.parametrize(
    ("params", "field"),
    [({"speed_m_s": 3}, "speed_m_s"), ({"support": 0.5}, "support"), ({"support": "x"}, "support")],
)
def test_feasibility_refuses_settings_the_rig_would(client, params, field):
    response = client.get("/api/environments/honey/feasibility", params=params)
    assert response.status_code == 422 and field in response.json()["detail"]


def test_an_intensity_above_a_max_is_refused_with_the_number(client):
    response = client.put(
        "/api/session/environment", json={"environment": "peanut_butter", "intensity": 0.5}
    )
    assert response.status_code == 422
    detail = response.json()["detail"]
    assert detail.startswith("intensity: 0.5 is above a_max = ")
    assert f"{int(PB_A_MAX * 1000) / 1000:.3f}" in detail
    assert client.get("/api/session").json()["environment"]["slug"] == "earth"  # unchanged
    for bad in (1.5, -0.1, "full", True, "5%"):
        reply = client.put(
            "/api/session/environment", json={"environment": "water", "intensity": bad}
        )
        assert reply.status_code == 422, bad
        # One plain line, not pydantic's union of type names.
        assert reply.json()["detail"] == (
            f'intensity: must be a number from 0 to 1 or "auto", got {bad!r}'
        ), bad
    shouted = client.put(
        "/api/session/environment", json={"environment": "water", "intensity": "AUTO"}
    )
    assert shouted.status_code == 200 and shouted.json()["intensity"]["requested"] == "auto"


def test_auto_renders_peanut_butter_within_the_actuators(client):
    predicted = PB_A_MAX
    assert predicted == pytest.approx(PB_A_MAX_DOCUMENTED, abs=5e-4)
    start_walking(client)
    session = client.put("/api/session/environment", json={"environment": "peanut_butter"}).json()
    assert session["intensity"] == {"value": PB_A_MAX, "requested": "auto", "a_max": PB_A_MAX}
    wait_for(lambda: client.get("/api/state").json()["intensity"] == PB_A_MAX)
    deadline = time.monotonic() + 6.0  # the blend, then several strides
    while time.monotonic() < deadline:
        assert client.get("/api/session").json()["render_limited"] is False
        time.sleep(0.25)
    assert _limit_events(client) == []
    chosen = client.put(
        "/api/session/environment", json={"environment": "honey", "intensity": 0.4}
    ).json()
    assert chosen["intensity"]["value"] == 0.4 and chosen["intensity"]["requested"] == 0.4


def test_a_faster_speed_lowers_a_fixed_intensity_first_with_a_notice(client):
    start_walking(client)
    # 0.99: at 2 km/h the paper's mean subject renders 99.2 % of honey.
    set_honey = client.put(
        "/api/session/environment", json={"environment": "honey", "intensity": 0.99}
    )
    assert set_honey.status_code == 200, set_honey.text
    expected = predict(PRESETS["honey"], RigConfig(), 1.0, 0.9).a_max
    started = time.monotonic()
    reply = client.put("/api/session/settings", json={"walking_speed_m_s": 1.0})
    assert reply.status_code == 200, reply.text
    body = reply.json()
    assert time.monotonic() - started >= 1.5  # the blend down ran before the speed changed
    assert body["intensity"]["value"] == pytest.approx(expected)
    assert body["intensity"]["requested"] == pytest.approx(expected)
    assert "lowered from 99.0 %" in body["notice"] and "1.00 m/s" in body["notice"]
    time.sleep(3.0)
    assert _limit_events(client) == []
    # Back to a slow walk: a fixed intensity stays where it was put.
    slow = client.put("/api/session/settings", json={"walking_speed_m_s": 2.0 / 3.6}).json()
    assert slow["intensity"]["value"] == pytest.approx(expected) and slow["notice"] is None


def test_auto_follows_a_max_as_the_speed_changes(client):
    client.put("/api/session/environment", json={"environment": "peanut_butter"})
    body = client.put("/api/session/settings", json={"walking_speed_m_s": 1.0}).json()
    expected = predict(PRESETS["peanut_butter"], RigConfig(), 1.0, 0.9).a_max
    assert body["intensity"] == {"value": expected, "requested": "auto", "a_max": expected}
    assert "intensity auto, now" in body["notice"]


def _pb_a_max(client) -> float:
    """Peanut butter's a_max on the rig as it is now (its subject's leg)."""
    return client.get("/api/environments/peanut_butter/feasibility").json()["a_max"]


def _blind(client, subject_id=None, **fields):
    body = {
        "subject_id": make_subject(client) if subject_id is None else subject_id,
        "environments": ["water", "peanut_butter"],
        "seed": 3,
        "reproducible": True,
        "trial_duration_s": 1.0,
        **fields,
    }
    return client.post("/api/blind-sessions", json=body)


def test_a_blind_session_fixes_every_worlds_intensity_at_creation(client):
    created = _blind(client, intensities={"water": 0.5})
    assert created.status_code == 201, created.text
    session = created.json()
    subject = session["subject_id"]
    assert session["intensities"] == {"water": 0.5, "peanut_butter": _pb_a_max(client)}
    assert session["walking_speed_m_s"] == pytest.approx(0.5556, abs=1e-4)
    assert session["body_weight_support"] == pytest.approx(0.9)
    refused = _blind(client, subject, intensities={"peanut_butter": 0.9})
    assert refused.status_code == 422
    assert refused.json()["detail"].startswith("intensities.peanut_butter: 0.9 is above a_max")
    stray = _blind(client, subject, intensities={"moon": 0.5})
    assert stray.status_code == 422 and "not offered" in stray.json()["detail"]
    junk = _blind(client, subject, intensities={"water": "lots"})
    assert junk.json()["detail"] == (
        """intensities: 'water': must be a number from 0 to 1 or "auto", got 'lots'"""
    )


def test_a_blinded_trial_leaks_no_intensity_and_locks_the_settings(client):
    subject = make_subject(client)  # on the rig before it walks into the session
    start_walking(client)
    session = _blind(client, subject, intensities={"water": 0.5}).json()
    sid = session["id"]
    trial = client.post(f"/api/blind-sessions/{sid}/next")
    assert trial.status_code == 200 and trial.json()["intensity"] is None
    state = client.get("/api/state").json()
    assert state["intensity"] is None and state["environment"] is None
    view = client.get("/api/session").json()
    assert view["intensity"] is None and view["environment"] is None
    hidden = client.get(f"/api/blind-sessions/{sid}").json()
    assert hidden["intensities"] is None and hidden["trials"][0]["intensity"] is None
    assert client.get("/api/environments/water/feasibility").status_code == 409
    for change in ({"walking_speed_m_s": 1.0}, {"body_weight_support": 1.0}):
        locked = client.put("/api/session/settings", json=change)
        assert (
            locked.status_code == 409
            and "fixed at its speed and support" in (locked.json()["detail"])
        )
    for n in range(2):
        if n:
            assert client.post(f"/api/blind-sessions/{sid}/next").status_code == 200
        wait_for(
            lambda n=n: (
                client.get(f"/api/blind-sessions/{sid}").json()["trials"][n]["status"]
                == "awaiting_guess"
            )
        )
        guessed = client.post(
            f"/api/blind-sessions/{sid}/trials/{n}/guess", json={"environment": "water"}
        )
        assert guessed.status_code == 200
    done = client.get(f"/api/blind-sessions/{sid}").json()
    assert done["status"] == "complete"
    by_world = {t["world"]: t["intensity"] for t in done["trials"]}
    assert by_world == {"water": 0.5, "peanut_butter": _pb_a_max(client)}
    results = client.get(f"/api/blind-sessions/{sid}/results").json()
    assert results["intensities"] == {"water": [0.5], "peanut_butter": [_pb_a_max(client)]}
    # Unlocked with the session's end.
    assert client.put("/api/session/settings", json={"walking_speed_m_s": 1.0}).status_code == 200


def test_a_session_runs_only_at_the_settings_its_intensities_were_fixed_for(client):
    subject = make_subject(client)
    start_walking(client)
    session = _blind(client, subject).json()
    client.put("/api/session/settings", json={"walking_speed_m_s": 1.0})
    refused = client.post(f"/api/blind-sessions/{session['id']}/next")
    assert (
        refused.status_code == 409 and "set the speed and support back" in refused.json()["detail"]
    )
    # Set back as the console shows it, to two decimals, it is the session's speed again.
    client.put("/api/session/settings", json={"walking_speed_m_s": 0.56})
    assert client.post(f"/api/blind-sessions/{session['id']}/next").status_code == 200
