"""Injected faults: the supervisor's answer, the torque ramp, the log, and a server that
keeps serving. Each fault is recorded at 1 kHz so the ramp is checked tick by tick."""

import csv
import io
import itertools
import re

import pytest

from exo_core.rig.rig import RigConfig
from tests.server.conftest import start_walking, wait_for

LIMITS = RigConfig().limits
# The actuator follows the command with a lag, so its torque steps no more than the
# command, which the supervisor rate-limits.
STEP_MAX_NM = (LIMITS.hip_torque_rate_max_nm_s * 1e-3, LIMITS.knee_torque_rate_max_nm_s * 1e-3)
TICK_S = 1e-3


@pytest.fixture
def database_url(fresh_database_url):
    """The app's database: these routes run on SQLite, then on PostgreSQL."""
    return fresh_database_url


def _recorded(client, recording_id):
    text = client.get(f"/api/recordings/{recording_id}.csv").text
    # The download's first lines ("# key: value") say how the recording began.
    return list(csv.DictReader(line for line in io.StringIO(text) if not line.startswith("#")))


def _inject(client, body):
    response = client.post("/api/sim/faults", json=body)
    assert response.status_code == 200, response.text
    return response.json()["injected_at_t_s"]


@pytest.mark.parametrize(
    ("fault", "ticks", "ramped"),
    [
        ({"type": "loadcell_nan", "joint": "knee"}, 2, True),
        ({"type": "encoder_frozen", "joint": "hip"}, 2, True),
        # The robot coasts through the first second of a 1.5 s stall (sim time goes on,
        # then the clock is rebased); the first controller tick after it is 1.5 s late,
        # past the test watchdog. Past their command timeout the drives disabled their
        # torque on their own (test_a_stalled_loop_cannot_hold_torque).
        ({"type": "loop_stall", "joint": "hip", "value": 1500.0}, 2, False),
        # A stuck drive shows a tick after its command, and the answer is to power the
        # drives off: their torque drops at once instead of following the ramp.
        ({"type": "actuator_stuck", "joint": "knee"}, 3, False),
    ],
    ids=lambda value: value["type"] if isinstance(value, dict) else None,
)
def test_fault_latches_within_two_ticks_and_ramps_down(client, fault, ticks, ramped):
    start_walking(client)
    wait_for(lambda: max(map(abs, client.get("/api/state").json()["tau_motor"])) > 1.0)
    recording = client.post(
        "/api/recordings/start", json={"label": "fault", "sample_rate_hz": 1000}
    )
    dropped_before = client.get("/api/health").json()["loop"]["dropped_ticks"]
    t_injected = _inject(client, fault)
    faulted = wait_for(
        lambda: (s := client.get("/api/state").json())["safety_state"] == "fault" and s
    )
    # Ticks the robot coasted through (a stall of the machine) ran no supervisor, but
    # the simulated clock went on through them.
    coasted = client.get("/api/health").json()["loop"]["dropped_ticks"] - dropped_before
    assert faulted["safety_cause"]
    # Ramp over (reset accepted only after it), then the log and the recording are read.
    wait_for(lambda: all(abs(t) < 1e-3 for t in client.get("/api/state").json()["tau_motor"]))
    client.post("/api/recordings/stop")

    events = client.get("/api/safety-events").json()
    entering = [e for e in events if e["to_state"] == "fault" and e["from_state"] != "fault"]
    assert entering, events
    assert entering[0]["t_s"] - t_injected <= (ticks + coasted) * TICK_S + 1e-9
    injected = [e for e in events if e["cause"].startswith("injected by the operator")]
    assert injected[0]["cause"].startswith(f"injected by the operator: {fault['type']}")
    health = client.get("/api/health").json()
    assert health["safety"]["state"] == "fault" and health["safety"]["last_event"]

    rows = _recorded(client, recording.json()["id"])
    after = [r for r in rows if float(r["t_s"]) >= t_injected]
    assert after[-1]["safety_state"] == "fault"
    for joint, step_max in zip(("hip", "knee"), STEP_MAX_NM, strict=True):
        torque = [float(r[f"tau_motor_{joint}_nm"]) for r in after]
        steps = [abs(b - a) for a, b in itertools.pairwise(torque)]
        assert not ramped or max(steps) <= step_max + 1e-9, joint
        assert abs(torque[-1]) < 1e-3

    # Repaired, its readings sane again, and reset, the rig walks again: the server never
    # stopped serving.
    assert client.delete("/api/sim/faults").status_code == 200
    wait_for(lambda: None not in client.get("/api/state").json()["tau_int"])
    # 409 until the supervisor's stop ramp is over, then accepted.
    wait_for(lambda: client.post("/api/estop/reset").status_code == 200, what="reset")
    start_walking(client)


def test_a_stalled_loop_cannot_hold_torque(client, settings):
    """The drives' command timeout (50 ms, the product's): the first ticks of a 1.5 s
    stall hold the last command, then the drives cut the torque themselves, and the
    first tick after the stall latches the loss of control."""
    start_walking(client)
    wait_for(lambda: max(map(abs, client.get("/api/state").json()["tau_motor"])) > 1.0)
    recording = client.post(
        "/api/recordings/start", json={"label": "stall", "sample_rate_hz": 1000}
    )
    t_injected = _inject(client, {"type": "loop_stall", "joint": "hip", "value": 1500.0})
    wait_for(lambda: client.get("/api/state").json()["safety_state"] == "fault")
    estop = client.post("/api/estop").json()
    assert estop["applied"] and estop["applied_after_ticks"] <= 2
    client.post("/api/recordings/stop")
    rows = _recorded(client, recording.json()["id"])
    held = [r for r in rows if t_injected < float(r["t_s"]) <= t_injected + 1.0]
    assert len(held) >= 990  # the coasted ticks are published too
    timeout_s = settings.drive_timeout_ms / 1e3
    assert timeout_s == 0.05
    for row in held:
        torque = max(abs(float(row["tau_motor_hip_nm"])), abs(float(row["tau_motor_knee_nm"])))
        if float(row["t_s"]) > t_injected + timeout_s + 2 * TICK_S:
            assert torque == 0.0, row
    first = held[:10]  # the drives still hold their last command
    assert max(abs(float(r[f"tau_motor_{j}_nm"])) for r in first for j in ("hip", "knee")) > 0.1
    faults = [e for e in client.get("/api/safety-events").json() if e["kind"] == "fault"]
    # The robot's clock coasts through the first second of a stall (README, "The rig
    # process"): that is the time without a command it saw.
    assert re.fullmatch(
        r"no torque command for 1\d{3} ms: drives disabled by their timeout \(50 ms\)",
        faults[0]["cause"],
    )
    health = client.get("/api/health").json()
    assert health["loop"]["dropped_ticks"] >= 1490
    assert health["loop"]["worst_tick_late_ms"] >= 1490
    assert health["timing"]["protective_stops"] >= 1


def test_a_load_cell_bias_the_supervisor_cannot_see_is_still_logged(client):
    kind = "loadcell_bias"
    start_walking(client)
    t_injected = _inject(client, {"type": kind, "joint": "knee"})
    wait_for(lambda: client.get("/api/state").json()["t_s"] > t_injected + 0.1)
    events = client.get("/api/safety-events").json()
    assert any(e["cause"].startswith(f"injected by the operator: {kind}") for e in events)
    state = client.get("/api/state").json()
    # A plausible bias is indistinguishable from a real load; the rig walks on, in limits.
    assert state["safety_state"] == "active"
    assert abs(state["tau_motor"][1]) <= LIMITS.knee_torque_max_nm + 1e-9
    assert client.delete("/api/sim/faults").status_code == 200


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"type": "gremlins", "joint": "hip"}, "type"),
        ({"type": "loadcell_nan", "joint": "ankle"}, "joint"),
        ({"type": "loop_stall", "joint": "hip"}, "value"),
        ({"type": "loop_stall", "joint": "hip", "value": 5000}, "value"),
        ({"type": "loadcell_bias", "joint": "hip", "value": 1000}, "value"),
    ],
)
def test_bad_faults_are_422_naming_the_field(client, body, field):
    response = client.post("/api/sim/faults", json=body)
    assert response.status_code == 422
    assert response.json()["detail"].startswith(field)
    assert client.get("/api/state").json()["safety_state"] == "idle"
