"""The walking session, its settings, the e-stop, the state and the telemetry socket."""

import math

import pytest
from starlette.websockets import WebSocketDisconnect

from tests.server.conftest import TOKEN, start_walking, wait_for

PAIRS = (
    "theta",
    "omega",
    "ankle_target_m",
    "ankle_actual_m",
    "tau_int",
    "tau_ref",
    "tau_motor",
    "tau_muscle",
    "gravity",
    "buoyancy",
    "drag",
)


@pytest.fixture
def database_url(fresh_database_url):
    """The app's database: these routes run on SQLite, then on PostgreSQL."""
    return fresh_database_url


def test_state_carries_the_snapshot(client):
    state = client.get("/api/state").json()
    for key in PAIRS:
        assert len(state[key]) == 2 and all(math.isfinite(v) for v in state[key]), key
    assert state["environment"] == "earth" and state["blinded"] is False
    assert state["safety_state"] == "idle"
    later = wait_for(lambda: (s := client.get("/api/state").json())["t_s"] > state["t_s"] and s)
    assert later["t_s"] > state["t_s"]


def test_walk_change_world_and_stop(client):
    start_walking(client)
    session = client.get("/api/session").json()
    assert session["walking"] and session["safety_state"] == "active"
    assert client.post("/api/session/start").status_code == 200  # repeating is harmless
    moon = client.put("/api/session/environment", json={"environment": "moon"}).json()
    assert moon["environment"]["slug"] == "moon" and moon["environment"]["g"] == 1.63
    # The blend takes >= 1 s; the rendered gravity follows the Moon's g once it is done.
    done = wait_for(
        lambda: (s := client.get("/api/state").json())["blend"] == 1.0 and s, timeout_s=5.0
    )
    assert done["environment"] == "moon"
    stopped = client.post("/api/session/stop").json()
    assert stopped["walking"] is False
    wait_for(lambda: client.get("/api/state").json()["safety_state"] == "idle")


@pytest.mark.parametrize(
    ("route", "body", "field"),
    [
        ("/api/session/settings", {"walking_speed_m_s": True}, "walking_speed_m_s"),
        ("/api/session/settings", {"body_weight_support": "0.5"}, "body_weight_support"),
        ("/api/subjects", {"code": "S9", "body_mass_kg": "70", "height_m": 1.7}, "body_mass_kg"),
    ],
)
def test_values_are_taken_as_typed(client, route, body, field):
    """``true`` is no speed and ``"70"`` no mass: nothing is quietly converted."""
    before = client.get("/api/session").json()["settings"]
    sent = client.request("PUT" if "settings" in route else "POST", route, json=body)
    assert sent.status_code == 422 and sent.json()["detail"].startswith(field), sent.text
    assert client.get("/api/session").json()["settings"] == before


def test_settings_are_checked_by_the_core(client):
    changed = client.put(
        "/api/session/settings", json={"walking_speed_m_s": 1.0, "body_weight_support": 0.85}
    )
    assert changed.status_code == 200
    assert changed.json()["settings"] == {"walking_speed_m_s": 1.0, "body_weight_support": 0.85}
    fast = client.put("/api/session/settings", json={"walking_speed_m_s": 3})
    assert fast.status_code == 422
    assert (
        fast.json()["detail"]
        == "walking_speed_m_s: must be a finite number in [0.3, 1.5] m/s, got 3"
    )
    heavy = client.put(
        "/api/session/settings", json={"body_weight_support": 2, "walking_speed_m_s": 0.8}
    )
    assert heavy.status_code == 422 and "body_weight_support" in heavy.json()["detail"]
    after = client.get("/api/session").json()["settings"]
    assert after == {"walking_speed_m_s": 1.0, "body_weight_support": 0.85}  # nothing applied
    little = client.put("/api/session/settings", json={"body_weight_support": 0.5})
    assert little.status_code == 422
    assert little.json()["detail"].startswith(
        "body_weight_support: must be a finite number in [0.85, 1]"
    )


def test_estop_latches_until_reset(client):
    start_walking(client)
    stopped = client.post("/api/estop", json={"cause": "subject asked to stop"})
    assert stopped.status_code == 200 and stopped.json()["state"] == "estop"
    assert stopped.json()["cause"] == "subject asked to stop"
    refused = client.post("/api/session/start")
    assert refused.status_code == 409 and "reset" in refused.json()["detail"]
    # The command ramps down over the supervisor's ramp time (the motor follows with its
    # lag); reset is refused until the ramp is over.
    wait_for(lambda: all(abs(t) < 1e-3 for t in client.get("/api/state").json()["tau_motor"]))
    wait_for(lambda: client.post("/api/estop/reset").status_code == 200, what="reset")
    assert client.get("/api/state").json()["safety_state"] == "idle"
    again = client.post("/api/estop/reset")
    assert again.status_code == 409 and "only FAULT or ESTOP" in again.json()["detail"]
    assert client.post("/api/estop").json()["cause"] == "operator"  # no body: the default
    assert client.post("/api/estop", json={"cause": "pressed twice"}).status_code == 200
    causes = [e["cause"] for e in client.get("/api/safety-events").json()]
    assert causes[0] == "again: pressed twice"  # a second press is logged, state unchanged
    assert client.get("/api/state").json()["safety_cause"] == "operator"


def test_after_a_fault_and_its_reset_the_subject_stands(client):
    start_walking(client)
    client.post("/api/sim/faults", json={"type": "loadcell_nan", "joint": "hip"})
    wait_for(lambda: client.get("/api/state").json()["safety_state"] == "fault")
    client.delete("/api/sim/faults")
    wait_for(lambda: client.post("/api/estop/reset").status_code == 200, what="reset")
    session = client.get("/api/session").json()
    assert session["safety_state"] == "idle" and session["walking"] is False


@pytest.mark.parametrize(
    "body",
    [
        b'{"cause": "' + b"x" * 201 + b'"}',
        b'{"reason": "x"}',
        b"not json",
        b'{"cause": 5}',
        rb'{"cause": "a\u0000b"}',
    ],
)
def test_a_bad_estop_body_still_stops(client, body):
    """The cause is optional decoration: no body is ever a reason not to stop."""
    start_walking(client)
    stopped = client.post("/api/estop", content=body, headers={"Content-Type": "application/json"})
    assert stopped.status_code == 200 and stopped.json()["state"] == "estop"
    assert "not readable" in stopped.json()["cause"]
    assert client.get("/api/state").json()["safety_state"] == "estop"


def test_telemetry_streams_snapshots_at_the_asked_rate(client):
    with client.websocket_connect(f"/api/telemetry?token={TOKEN}&rate_hz=100") as ws:
        frames = [ws.receive_json() for _ in range(20)]
    times = [frame["t_s"] for frame in frames]
    assert times == sorted(times) and times[-1] > times[0]
    assert set(frames[0]) >= {"theta", "tau_int", "gravity", "safety_state", "blinded"}
    # 19 intervals at 100 Hz on absolute deadlines: never faster than asked, so at least
    # 0.19 s of simulated time (the loop is wall-locked) less the first frame's lateness.
    # (A loaded machine may send them slower: skipping, not queueing, is the design.)
    assert times[-1] - times[0] > 0.1


def test_telemetry_refuses_a_rate_out_of_range(client):
    with (
        pytest.raises(WebSocketDisconnect) as refused,
        client.websocket_connect(f"/api/telemetry?token={TOKEN}&rate_hz=500") as ws,
    ):
        ws.receive_json()
    assert refused.value.code == 1008 and "rate_hz" in refused.value.reason


def test_health_reports_the_loop(client):
    assert client.get("/api/health", headers={"Authorization": ""}).json() == {"status": "ok"}
    health = client.get("/api/health").json()  # the figures need the token
    assert health["status"] == "ok" and health["loop"]["running"] is True
    assert health["loop"]["target_rate_hz"] == 1000.0
    loop = health["loop"]
    # Ticks are counted as they run; those dropped after a late wake-up (which this
    # machine's stalls may cause) are counted apart and never exceed the ones that ran.
    # (Read after 50 more ticks: a stall in the first few ms may drop as many as ran.)

    def after_50_more():
        later = client.get("/api/health").json()["loop"]
        return later if later["ticks"] >= loop["ticks"] + 50 else None

    later = wait_for(after_50_more)
    assert 0 <= later["dropped_ticks"] <= later["ticks"]
