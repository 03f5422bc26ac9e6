"""The closed loop: the subject feels the chosen world, and the loop is safe and repeatable."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exo_core.errors import ParameterError
from exo_core.model.environments import PRESET_ORDER, PRESETS, Environment
from exo_core.rig.rig import Rig, RigConfig, ideal_config
from exo_core.rig.safety import SafetyState, SafetyTransitionError
from exo_core.study import headless

RENDERABLE = [s for s in PRESET_ORDER if s != "peanut_butter"]
STRIDES = 12


@pytest.fixture(scope="module")
def reports():
    return {
        s: headless.evaluate(PRESETS[s], *headless.run(PRESETS[s], STRIDES)) for s in PRESET_ORDER
    }


@pytest.mark.parametrize("slug", RENDERABLE)
def test_world_is_rendered_and_felt(reports, slug):
    report = reports[slug]
    for joint in ("hip", "knee"):
        assert report["rendering_error"][joint] <= 0.05, report
        assert report["felt_error_nrms"][joint] <= 0.10, report
        assert report["felt_r"][joint] >= 0.98, report
    assert report["safety_events"] == []
    assert not report["render_limited"]


def test_peanut_butter_is_beyond_the_actuators_and_said_so(reports):
    # At 2 km/h passive strip drag in peanut butter needs about 370 Nm at the hip: the
    # controller renders it up to its soft limit and the report flags it; nothing faults.
    report = reports["peanut_butter"]
    assert report["render_limited"]
    assert report["felt_error_nrms"]["hip"] > 0.3
    assert all(e["kind"] == "limit" for e in report["safety_events"])
    assert max(report["peak_motor_torque_nm"].values()) <= 70.0 + 1e-9


@pytest.mark.parametrize("slug", ["earth", "honey", "jupiter"])
def test_ideal_loop_gives_eq2_exactly(slug):
    """Perfect sensing, no lag, exact estimates: Eq. 6 in Eq. 4 gives Eq. 2 (<= 1 %)."""
    report = headless.evaluate(PRESETS[slug], *headless.run(PRESETS[slug], 8, ideal_config()))
    for joint in ("hip", "knee"):
        assert report["felt_error_nrms"][joint] <= 0.01, report
        assert report["felt_r"][joint] >= 0.9999


def test_same_seed_same_trace_other_seed_other_noise():
    a, _ = headless.run(PRESETS["water"], 2, RigConfig(seed=7))
    b, _ = headless.run(PRESETS["water"], 2, RigConfig(seed=7))
    c, _ = headless.run(PRESETS["water"], 2, RigConfig(seed=8))
    for field in ("theta", "tau_int", "tau_muscle", "command"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert not np.array_equal(a.tau_int, c.tau_int)


def test_first_strides_in_a_new_world_show_larger_errors():
    trace, _ = headless.run(PRESETS["honey"], 10)
    error = np.hypot(*(trace.ankle_actual_m - trace.ankle_target_m).T)
    per_stride = [np.sqrt(np.mean(error[trace.stride == k] ** 2)) for k in range(10)]
    assert per_stride[1] > 2.0 * per_stride[9]


def _walking_rig(world="earth", **config) -> Rig:
    rig = Rig(RigConfig(world=world, **config))
    rig.start_walking()
    for _ in range(2500):
        rig.tick()
    return rig


def test_world_switch_mid_stride_never_steps_the_torque():
    # Two identical rigs (same seed); one switches to Jupiter mid-stride. What the switch
    # adds to the reference must grow smoothly, tick by tick, with no step.
    switched, base = _walking_rig(), _walking_rig()
    switched.set_world(PRESETS["jupiter"])
    added, commands = [], [switched.last_command]
    for _ in range(2000):
        switched.tick()
        base.tick()
        added.append(np.subtract(switched.controller.tau_ref, base.controller.tau_ref))
        commands.append(switched.last_command)
    added = np.array(added)
    jump = np.abs(added[-1]).max()
    assert jump > 5.0  # Jupiter is rendered by the end: an instant switch would step this
    assert np.abs(added[:10]).max() < 0.01  # nothing steps when the switch lands
    assert np.abs(np.diff(added, axis=0)).max() < 0.1 * jump  # Nm per tick, while blending
    cmd = np.array([(c.tau1, c.tau2) for c in commands])
    assert np.abs(np.diff(cmd, axis=0)).max() <= 4.0  # the 4000 Nm/s rate limit, never hit
    assert switched.controller.blend == 1.0
    assert not [e for e in switched.safety.events if e.kind != "transition"]


def test_estop_drops_the_command_next_tick_and_the_motors_within_the_ramp():
    rig = _walking_rig("jupiter")
    held = rig.last_command
    assert abs(held.tau1) > 5.0
    rig.estop()
    rig.tick()
    assert rig.safety.state is SafetyState.ESTOP
    ramp_ticks = round(rig.config.limits.ramp_time_s / rig.dt_s)
    first = rig.last_command
    assert abs(first.tau1) <= abs(held.tau1)  # no controller contribution: ramping down
    outputs = [first]
    for _ in range(ramp_ticks):
        rig.tick()
        outputs.append(rig.last_command)
    magnitudes = [abs(o.tau1) for o in outputs]
    assert all(b <= a + 1e-12 for a, b in itertools.pairwise(magnitudes))
    assert outputs[-1].tau1 == 0.0 and outputs[-1].tau2 == 0.0
    # The drives follow with their 30 Hz lag: a few time constants later they are at rest.
    for _ in range(40):
        rig.tick()
    truth = rig.robot.truth
    assert abs(truth.tau_motor1) < 0.05 and abs(truth.tau_motor2) < 0.05


@pytest.mark.parametrize(
    ("kind", "joint"),
    [
        ("loadcell_nan", "hip"),
        ("loadcell_nan", "knee"),
        ("encoder_frozen", "hip"),
        ("encoder_frozen", "knee"),
        ("actuator_stuck", "hip"),
        ("actuator_stuck", "knee"),
    ],
)
def test_broken_sensor_or_drive_faults_within_two_ticks(kind, joint):
    rig = _walking_rig("water")
    rig.inject_fault(kind, joint)
    ticks = 0
    while rig.safety.state is SafetyState.ACTIVE and ticks < 10:
        rig.tick()
        ticks += 1
    assert rig.safety.state is SafetyState.FAULT
    # The first tick reads the frame measured before the fault, so the fault is seen by
    # the second; a frozen counter is a fault once two frames in a row repeat it.
    assert ticks <= (3 if kind == "encoder_frozen" else 2)
    fault = next(e for e in rig.safety.events if e.kind == "fault")
    assert fault.cause
    if kind == "actuator_stuck":
        assert not rig.robot.active  # a stuck drive is powered off, it cannot ramp
        rig.tick()
        assert rig.robot.truth.tau_motor1 == 0.0 and rig.robot.truth.tau_motor2 == 0.0


def test_load_cell_bias_step_is_rendered_around_not_through():
    rig = _walking_rig("earth")
    rig.inject_fault("loadcell_bias", "hip", 5.0)
    for _ in range(500):
        rig.tick()
    # A 5 Nm offset is plausible to the supervisor, so it keeps running; what it costs is
    # a torque error the size of the bias, which the torque loop cannot see.
    assert rig.safety.state is SafetyState.ACTIVE
    assert abs(rig.robot.truth.tau_cuff1 - rig.controller.tau_ref[0]) < 8.0


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    g=st.floats(0.0, 50.0),
    rho=st.floats(0.0, 3000.0),
    log_mu=st.floats(-5.0, 5.0),
)
def test_any_custom_world_stays_within_the_limits(g, rho, log_mu):
    env = Environment("custom", "Custom", g, rho, 10.0**log_mu)
    rig = Rig(RigConfig())
    rig.set_world(env)
    rig.start_walking()
    limits = rig.config.limits
    prev = rig.last_command
    for _ in range(2500):
        rig.tick()
        cmd = rig.last_command
        assert abs(cmd.tau1) <= limits.hip_torque_max_nm + 1e-9
        assert abs(cmd.tau2) <= limits.knee_torque_max_nm + 1e-9
        assert abs(cmd.tau1 - prev.tau1) <= limits.hip_torque_rate_max_nm_s * 1e-3 + 1e-9
        assert abs(cmd.tau2 - prev.tau2) <= limits.knee_torque_rate_max_nm_s * 1e-3 + 1e-9
        assert math.isfinite(cmd.tau1) and math.isfinite(cmd.tau2)
        prev = cmd


def test_a_non_finite_world_faults_and_leaves_nothing_behind():
    """A world whose drag is NaN (no valid world is; a bug could make one) faults the rig,
    and once a real world is back the rig renders it: the NaN did not stay in a filter."""
    rig = Rig(RigConfig())
    rig.start_walking()
    for _ in range(1500):
        rig.tick()
    broken = Environment("broken", "Broken", 9.81, 1000.0, 1.0)
    object.__setattr__(broken, "drag_factor", math.nan)
    rig.set_world(broken)
    for _ in range(5):
        rig.tick()
    assert rig.safety.state is SafetyState.FAULT
    rig.set_world(PRESETS["earth"])
    for _ in range(2000):  # past the blend away from it, and the stop ramp
        rig.tick()
    rig.reset()
    for _ in range(10):  # idle, the supervisor still checks the controller's command
        rig.tick()
    assert rig.safety.state is SafetyState.IDLE
    rig.start_walking()
    for _ in range(1500):
        rig.tick()
    snap = rig.snapshot
    assert snap.safety_state == "ACTIVE"
    assert all(math.isfinite(t) for t in (*snap.tau_ref, *snap.tau_motor))


def test_reset_is_refused_while_a_simulated_fault_is_injected():
    rig = Rig(RigConfig())
    rig.start_walking()
    rig.inject_fault("actuator_stuck", "knee")
    for _ in range(1000):
        rig.tick()
    assert rig.safety.state is SafetyState.FAULT
    with pytest.raises(SafetyTransitionError, match=r"actuator_stuck.*clear them first"):
        rig.reset()
    rig.clear_faults()
    rig.reset()
    assert rig.safety.state is SafetyState.IDLE


def test_a_stuck_actuators_value_must_be_a_finite_sign():
    rig = Rig(RigConfig())
    with pytest.raises(ParameterError, match="finite"):
        rig.inject_fault("actuator_stuck", "hip", math.nan)


@pytest.mark.parametrize("speed", [1.0, 1.2, 1.5])
def test_the_subjects_learning_holds_over_a_long_walk_at_a_brisk_pace(speed):
    # With a narrower learning filter the learned torque grew stride by stride from
    # 0.8 m/s up, until the knee hyperextended 36 degrees after about 60 strides; and
    # from 1.2 m/s the knee's stop at the end of swing made the torque loop outrun the
    # supervisor's rate limit until the controller kept its own slew under it.
    rig = Rig(RigConfig(walking_speed_m_s=speed))
    rig.start_walking()
    straightest = -math.inf
    while rig.strides_completed < 120:
        rig.tick()
        if rig.strides_completed >= 100:
            straightest = max(straightest, rig.truth.theta2)
    assert straightest < 0.0  # still flexed at its straightest, as the gait is
    assert not [e for e in rig.safety.events if e.kind != "transition"]
