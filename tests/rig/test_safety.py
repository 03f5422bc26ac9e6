"""Tests for exo_core.rig.safety: the supervisor every motor command passes through."""

import dataclasses
import itertools
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exo_core.errors import ParameterError
from exo_core.rig.robot import ZERO_COMMAND as ZERO
from exo_core.rig.robot import CommandFrame, SensorFrame
from exo_core.rig.safety import (
    EVENT_HISTORY_MAX,
    SafetyLimits,
    SafetyState,
    SafetySupervisor,
    SafetyTransitionError,
)

DT = 0.001
STEP = 1500.0 * DT  # default torque rate limit per tick, Nm
RAMP_TICKS = 200  # default ramp_time_s / DT
# Consecutive outputs are compared against the rate step with room for float rounding only.
EPS = 1e-9

FRAME_FIELDS = (
    ("t_s", None),
    ("theta1", "hip"),
    ("theta2", "knee"),
    ("omega1", "hip"),
    ("omega2", "knee"),
    ("tau_int1", "hip"),
    ("tau_int2", "knee"),
    ("grf_n", None),
    ("encoder_seq", None),
    ("loadcell_seq", None),
)


class Rig:
    """A supervisor fed with healthy frames whose sample counters advance every tick."""

    def __init__(self, limits: SafetyLimits | None = None, drive_timeout_s: float | None = None):
        self.sup = SafetySupervisor(limits or TEST_LIMITS, dt_s=DT, drive_timeout_s=drive_timeout_s)
        self.k = 0

    @property
    def t(self) -> float:
        return self.k * DT

    def frame(self, **overrides) -> SensorFrame:
        self.k += 1
        values = {
            "t_s": self.k * DT,
            "theta1": 0.2,
            "theta2": -0.4,
            "omega1": 0.0,
            "omega2": 0.0,
            "tau_int1": 0.0,
            "tau_int2": 0.0,
            "grf_n": 300.0,
            "encoder_seq": self.k,
            "loadcell_seq": self.k,
        }
        values.update(overrides)
        return SensorFrame(**values)

    def tick(self, tau1=0.0, tau2=0.0, **overrides) -> CommandFrame:
        return self.sup.filter(self.frame(**overrides), CommandFrame(tau1, tau2))

    def run(self, n: int, tau1=0.0, tau2=0.0, **overrides) -> list[CommandFrame]:
        return [self.tick(tau1, tau2, **overrides) for _ in range(n)]

    def active_at(self, tau1: float, tau2: float) -> "Rig":
        """Activate and hold a command until the output has settled on it."""
        self.sup.activate(self.t)
        self.run(60, tau1, tau2)
        assert self.sup.last_output == CommandFrame(pytest.approx(tau1), pytest.approx(tau2))
        return self


def faults(sup: SafetySupervisor) -> list:
    return [e for e in sup.events if e.kind == "fault"]


# The numbers below were worked out for these limits (the defaults may move with tuning).
TEST_LIMITS = SafetyLimits(
    hip_torque_rate_max_nm_s=1500.0,
    knee_torque_rate_max_nm_s=1500.0,
    hip_angle_min_rad=-0.6,
    knee_angle_max_rad=0.05,
    actuator_tolerance_nm=None,  # these frames carry no drive torques; tested on its own
)


# --- configuration -----------------------------------------------------------------------


def test_defaults_are_the_specified_limits():
    lim = SafetyLimits()
    assert (lim.hip_torque_max_nm, lim.knee_torque_max_nm) == (70.0, 50.0)
    assert (lim.hip_torque_rate_max_nm_s, lim.knee_torque_rate_max_nm_s) == (4000.0, 4000.0)
    assert (lim.hip_velocity_max_rad_s, lim.knee_velocity_max_rad_s) == (5.0, 8.0)
    assert (lim.hip_angle_min_rad, lim.hip_angle_max_rad) == (-0.7, 1.2)
    assert (lim.knee_angle_min_rad, lim.knee_angle_max_rad) == (-1.9, 0.15)
    assert (lim.hip_angle_plausible_min_rad, lim.hip_angle_plausible_max_rad) == (-1.2, 1.9)
    assert (lim.knee_angle_plausible_min_rad, lim.knee_angle_plausible_max_rad) == (-2.6, 0.5)
    assert lim.velocity_plausible_max_rad_s == 25.0
    assert lim.loadcell_torque_plausible_max_nm == 200.0
    assert (lim.grf_plausible_min_n, lim.grf_plausible_max_n) == (-50.0, 5000.0)
    assert lim.sensor_stale_frames == 2
    assert lim.ramp_time_s == 0.2
    assert lim.stop_mode == "zero"
    assert lim.damping_nm_s_rad == 2.0


@pytest.mark.parametrize(
    ("overrides", "field", "fragment"),
    [
        ({"hip_torque_max_nm": 85.0}, "hip_torque_max_nm", "(0, 80]"),
        ({"knee_torque_max_nm": 0.0}, "knee_torque_max_nm", "(0, 60]"),
        ({"knee_torque_max_nm": math.nan}, "knee_torque_max_nm", "nan"),
        ({"hip_torque_rate_max_nm_s": -1.0}, "hip_torque_rate_max_nm_s", "> 0 Nm/s"),
        ({"hip_velocity_max_rad_s": 30.0}, "hip_velocity_max_rad_s", "(0, 25)"),
        ({"hip_angle_max_rad": 2.0}, "hip_angle_max_rad", "(-0.7, 1.9)"),
        ({"knee_angle_min_rad": -3.0}, "knee_angle_min_rad", "(-2.6, 0.5)"),
        ({"hip_angle_min_rad": 1.3}, "hip_angle_max_rad", "(1.3, 1.9)"),
        ({"grf_plausible_max_n": -100.0}, "grf_plausible_max_n", "> -50 N"),
        ({"sensor_stale_frames": 0}, "sensor_stale_frames", ">= 1"),
        ({"sensor_stale_frames": True}, "sensor_stale_frames", ">= 1"),
        ({"sensor_stale_frames": 1.5}, "sensor_stale_frames", ">= 1"),
        ({"ramp_time_s": 0.01}, "ramp_time_s", ">= 0.0175 s"),
        ({"stop_mode": "brake"}, "stop_mode", "'zero' or 'damping'"),
        ({"damping_nm_s_rad": -1.0}, "damping_nm_s_rad", ">= 0 Nm s/rad"),
    ],
)
def test_bad_limits_name_the_field_and_range(overrides, field, fragment):
    with pytest.raises(ParameterError) as info:
        SafetyLimits(**overrides)
    assert info.value.field == field
    assert fragment in str(info.value)


@pytest.mark.parametrize("dt_s", [0.0, -0.001, math.inf, 2.0])
def test_bad_tick_period_is_rejected(dt_s):
    with pytest.raises(ParameterError) as info:
        SafetySupervisor(TEST_LIMITS, dt_s=dt_s)
    assert info.value.field == "dt_s"


# --- ACTIVE shaping ------------------------------------------------------------------------


def test_activation_rises_at_the_rate_limit_and_settles_on_the_torque_limits():
    rig = Rig()
    rig.sup.activate(0.0)
    outs = rig.run(60, 1e300, -1e300)
    assert outs[0] == CommandFrame(pytest.approx(STEP), pytest.approx(-STEP))
    assert outs[1] == CommandFrame(pytest.approx(2 * STEP), pytest.approx(-2 * STEP))
    assert outs[45].tau1 == pytest.approx(46 * STEP)  # 69 Nm, one step short of 70
    assert outs[46].tau1 == 70.0
    assert outs[33].tau2 == -50.0
    assert outs[-1] == CommandFrame(70.0, -50.0)


def test_sign_flip_of_a_huge_command_is_rate_limited():
    rig = Rig().active_at(70.0, -50.0)
    outs = rig.run(100, -1e308, 1e308)
    assert outs[0] == CommandFrame(pytest.approx(70.0 - STEP), pytest.approx(-50.0 + STEP))
    assert outs[-1] == CommandFrame(-70.0, 50.0)


@pytest.mark.parametrize(
    ("joint", "angle", "push", "pull"),
    [
        ("hip", 1.3, 20.0, -20.0),
        ("hip", -0.7, -20.0, 20.0),
        ("knee", 0.1, 20.0, -20.0),
        ("knee", -2.0, -20.0, 20.0),
    ],
)
def test_rom_removes_torque_pushing_further_out_and_keeps_torque_pulling_back(
    joint, angle, push, pull
):
    rig = Rig()
    rig.sup.activate(0.0)
    idx = 1 if joint == "hip" else 2
    where = {f"theta{idx}": angle}
    cmd = {"tau1": 0.0, "tau2": 0.0}
    cmd[f"tau{idx}"] = push
    pushed = rig.run(30, **cmd, **where)
    assert all(getattr(o, f"tau{idx}") == 0.0 for o in pushed)
    cmd[f"tau{idx}"] = pull
    pulled = rig.run(30, **cmd, **where)
    assert getattr(pulled[-1], f"tau{idx}") == pytest.approx(pull)
    limit_events = [e for e in rig.sup.events if e.kind == "limit" and e.cause.startswith("range")]
    assert [e.joint for e in limit_events] == [joint]
    assert limit_events[0].t_s == pytest.approx(1 * DT)


def test_rom_is_not_applied_inside_the_soft_limits():
    rig = Rig()
    rig.sup.activate(0.0)
    outs = rig.run(30, 20.0, 20.0, theta1=1.19, theta2=0.04)
    assert outs[-1] == CommandFrame(pytest.approx(20.0), pytest.approx(20.0))


def test_crossing_the_rom_removes_the_torque_at_the_rate_limit():
    rig = Rig().active_at(20.0, 0.0)
    outs = rig.run(20, 20.0, 0.0, theta1=1.25)
    assert outs[0].tau1 == pytest.approx(20.0 - STEP)
    assert outs[12].tau1 == pytest.approx(20.0 - 13 * STEP)
    assert outs[13].tau1 == 0.0
    assert outs[-1].tau1 == 0.0


@pytest.mark.parametrize(
    ("joint", "omega", "push", "pull"),
    [
        ("hip", 6.0, 10.0, -10.0),
        ("hip", -6.0, -10.0, 10.0),
        ("knee", 9.0, 10.0, -10.0),
        ("knee", -9.0, -10.0, 10.0),
    ],
)
def test_velocity_limit_removes_torque_along_the_motion_and_keeps_braking_torque(
    joint, omega, push, pull
):
    rig = Rig()
    rig.sup.activate(0.0)
    idx = 1 if joint == "hip" else 2
    where = {f"omega{idx}": omega}
    cmd = {"tau1": 0.0, "tau2": 0.0}
    cmd[f"tau{idx}"] = push
    pushed = rig.run(30, **cmd, **where)
    assert all(getattr(o, f"tau{idx}") == 0.0 for o in pushed)
    cmd[f"tau{idx}"] = pull
    pulled = rig.run(30, **cmd, **where)
    assert getattr(pulled[-1], f"tau{idx}") == pytest.approx(pull)
    limit_events = [e for e in rig.sup.events if e.kind == "limit" and "velocity" in e.cause]
    assert [e.joint for e in limit_events] == [joint]


def test_velocity_limit_is_not_applied_below_the_soft_limit():
    rig = Rig()
    rig.sup.activate(0.0)
    outs = rig.run(30, 10.0, 10.0, omega1=4.9, omega2=7.9)
    assert outs[-1] == CommandFrame(pytest.approx(10.0), pytest.approx(10.0))


# --- stops -----------------------------------------------------------------------------


def test_estop_cuts_the_controller_and_ramps_linearly_to_zero():
    rig = Rig().active_at(30.0, -20.0)
    rig.sup.estop(rig.t)
    assert rig.sup.state is SafetyState.ESTOP
    assert rig.sup.cause == "operator"
    wild = [(1e6 * (-1) ** i, -1e6 * (-1) ** i) for i in range(RAMP_TICKS + 10)]
    outs = [rig.tick(a, b) for a, b in wild]
    for i, out in enumerate(outs[:RAMP_TICKS]):
        left = (RAMP_TICKS - 1 - i) / RAMP_TICKS
        assert out == CommandFrame(pytest.approx(30.0 * left), pytest.approx(-20.0 * left))
    assert outs[0].tau1 == pytest.approx(29.85)  # already no controller contribution
    mags = [abs(o.tau1) for o in outs]
    assert all(b < a for a, b in itertools.pairwise(mags[:RAMP_TICKS]))
    assert all(o == CommandFrame(0.0, 0.0) for o in outs[RAMP_TICKS - 1 :])
    assert rig.sup.state is SafetyState.ESTOP


def test_reset_is_refused_while_ramping_and_accepted_after():
    rig = Rig().active_at(30.0, -20.0)
    rig.sup.estop(rig.t)
    rig.run(100)
    assert rig.sup.ramping
    with pytest.raises(SafetyTransitionError, match="ramping down, 100 ticks"):
        rig.sup.reset(rig.t)
    with pytest.raises(SafetyTransitionError, match="reset"):
        rig.sup.activate(rig.t)
    assert rig.sup.state is SafetyState.ESTOP
    rig.run(100)
    assert not rig.sup.ramping
    rig.sup.reset(rig.t)
    assert rig.sup.state is SafetyState.IDLE
    assert rig.sup.cause is None
    rig.sup.activate(rig.t)
    assert rig.sup.state is SafetyState.ACTIVE
    assert rig.tick(30.0, 0.0).tau1 == pytest.approx(STEP)


@pytest.mark.parametrize("start", ["idle", "active", "fault"])
def test_estop_is_reachable_from_any_state(start):
    rig = Rig()
    if start == "active":
        rig.sup.activate(0.0)
    if start == "fault":
        rig.sup.fault(0.0, "test fault")
    rig.sup.estop(0.5, cause="therapist button")
    assert rig.sup.state is SafetyState.ESTOP
    assert rig.sup.cause == "therapist button"
    last = rig.sup.events[-1]
    assert (last.kind, last.t_s, last.to_state, last.cause) == (
        "transition",
        0.5,
        SafetyState.ESTOP,
        "therapist button",
    )
    rig.sup.estop(0.6, cause="second press")
    assert rig.sup.cause == "therapist button"  # the first cause stays
    again = rig.sup.events[-1]  # but the press is in the log
    assert (again.t_s, again.from_state, again.to_state, again.cause) == (
        0.6,
        SafetyState.ESTOP,
        SafetyState.ESTOP,
        "again: second press",
    )


def test_external_fault_latches_and_activate_is_refused():
    rig = Rig().active_at(10.0, 10.0)
    rig.sup.fault(0.25, "runtime: control loop stalled", joint="knee")
    assert rig.sup.state is SafetyState.FAULT
    ev = rig.sup.events[-1]
    assert (ev.t_s, ev.kind, ev.from_state, ev.to_state, ev.joint, ev.cause) == (
        0.25,
        "fault",
        SafetyState.ACTIVE,
        SafetyState.FAULT,
        "knee",
        "runtime: control loop stalled",
    )
    with pytest.raises(SafetyTransitionError) as info:
        rig.sup.activate(0.3)
    assert isinstance(info.value, RuntimeError)
    assert "control loop stalled" in str(info.value)
    assert rig.sup.state is SafetyState.FAULT
    with pytest.raises(ParameterError):
        rig.sup.fault(0.3, "bad joint", joint="ankle")


def test_fault_during_estop_is_logged_but_keeps_estop():
    rig = Rig()
    rig.sup.estop(0.1)
    rig.sup.fault(0.2, "late fault", joint="hip")
    assert rig.sup.state is SafetyState.ESTOP
    assert rig.sup.cause == "operator"
    assert faults(rig.sup)[-1].to_state is SafetyState.ESTOP


def test_transitions_refused_from_the_wrong_state():
    sup = SafetySupervisor(TEST_LIMITS)
    with pytest.raises(SafetyTransitionError):
        sup.deactivate(0.0)
    with pytest.raises(SafetyTransitionError):
        sup.reset(0.0)
    sup.activate(0.0)
    with pytest.raises(SafetyTransitionError):
        sup.activate(0.0)
    with pytest.raises(SafetyTransitionError):
        sup.reset(0.0)


def test_deactivate_ramps_down_and_allows_reactivation():
    rig = Rig().active_at(30.0, -20.0)
    rig.sup.deactivate(rig.t)
    assert rig.sup.state is SafetyState.IDLE
    outs = rig.run(RAMP_TICKS, 50.0, 50.0)
    assert outs[0].tau1 == pytest.approx(30.0 * 199 / 200)
    assert outs[-1] == CommandFrame(0.0, 0.0)
    rig.sup.activate(rig.t)
    assert rig.tick(10.0, 0.0).tau1 == pytest.approx(STEP)


# --- detected faults -------------------------------------------------------------------


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(("field", "joint"), FRAME_FIELDS)
def test_non_finite_frame_field_faults_on_that_tick(field, joint, bad):
    rig = Rig().active_at(10.0, -10.0)
    t_before = rig.t
    out = rig.tick(10.0, -10.0, **{field: bad})
    assert rig.sup.state is SafetyState.FAULT
    assert rig.sup.cause == f"non-finite {field}"
    assert out == CommandFrame(pytest.approx(10.0 * 199 / 200), pytest.approx(-10.0 * 199 / 200))
    ev = rig.sup.events[-1]
    assert (ev.kind, ev.from_state, ev.to_state, ev.joint) == (
        "fault",
        SafetyState.ACTIVE,
        SafetyState.FAULT,
        joint,
    )
    # A broken clock cannot stamp its own fault: the last good frame's time is used.
    assert ev.t_s == pytest.approx(t_before if field == "t_s" else rig.t)


@pytest.mark.parametrize(("field", "joint"), [("tau1", "hip"), ("tau2", "knee")])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_command_faults_on_that_tick(field, joint, bad):
    rig = Rig().active_at(10.0, -10.0)
    cmd = {"tau1": 10.0, "tau2": -10.0, field: bad}
    out = rig.tick(**cmd)
    assert rig.sup.state is SafetyState.FAULT
    assert rig.sup.cause == f"non-finite {field} (command)"
    assert faults(rig.sup)[-1].joint == joint
    assert math.isfinite(out.tau1) and math.isfinite(out.tau2)


def test_nan_in_idle_faults_and_blocks_activation():
    rig = Rig()
    rig.tick(omega2=math.nan)
    assert rig.sup.state is SafetyState.FAULT
    with pytest.raises(SafetyTransitionError):
        rig.sup.activate(rig.t)


def test_persisting_fault_is_logged_once_and_a_new_cause_again():
    rig = Rig()
    rig.sup.activate(0.0)
    rig.run(50, omega1=math.nan)
    assert [e.cause for e in faults(rig.sup)] == ["non-finite omega1"]
    rig.run(50, theta2=math.nan)
    assert [e.cause for e in faults(rig.sup)] == ["non-finite omega1", "non-finite theta2"]
    assert rig.sup.cause == "non-finite omega1"


@pytest.mark.parametrize("field", ["encoder_seq", "loadcell_seq"])
def test_frozen_counter_faults_on_the_second_frame_without_advance(field):
    rig = Rig()
    rig.sup.activate(0.0)
    rig.run(5)
    rig.tick(**{field: 777})
    rig.tick(**{field: 777})  # first frame without advance: tolerated
    assert rig.sup.state is SafetyState.ACTIVE
    rig.tick(**{field: 777})
    assert rig.sup.state is SafetyState.FAULT
    assert rig.sup.cause == f"frozen {field}: not advanced for 2 frames"
    assert faults(rig.sup)[-1].t_s == pytest.approx(rig.t)


def test_stale_tolerance_is_configurable():
    rig = Rig(dataclasses.replace(TEST_LIMITS, sensor_stale_frames=3))
    rig.sup.activate(0.0)
    rig.run(3, encoder_seq=5)
    assert rig.sup.state is SafetyState.ACTIVE
    rig.tick(encoder_seq=5)
    assert rig.sup.state is SafetyState.FAULT


@pytest.mark.parametrize(
    ("field", "bad", "ok", "joint"),
    [
        ("theta1", 1.95, 1.85, "hip"),
        ("theta1", -1.25, -1.15, "hip"),
        ("theta2", 0.55, 0.45, "knee"),
        ("theta2", -2.65, -2.55, "knee"),
        ("omega1", 25.5, 24.5, "hip"),
        ("omega2", -26.0, -24.0, "knee"),
        ("tau_int1", 201.0, 199.0, "hip"),
        ("tau_int2", -201.0, -199.0, "knee"),
        ("grf_n", -51.0, -49.0, None),
        ("grf_n", 5001.0, 4999.0, None),
        ("theta1", 1e308, 1.0, "hip"),
    ],
)
def test_implausible_reading_faults_and_a_plausible_one_does_not(field, bad, ok, joint):
    rig = Rig()
    rig.sup.activate(0.0)
    rig.tick(**{field: ok})
    assert rig.sup.state is SafetyState.ACTIVE
    rig.tick(**{field: bad})
    assert rig.sup.state is SafetyState.FAULT
    assert rig.sup.cause.startswith(f"implausible {field} = {bad:g}")
    ev = faults(rig.sup)[-1]
    assert (ev.joint, ev.t_s) == (joint, pytest.approx(rig.t))


def test_a_late_frame_is_no_fault_but_drives_that_timed_out_while_active_are():
    """Control is lost only when the drives cut their torque for want of a command; the
    cause gives the time without a command (the frames' clock) and the drives' timeout."""
    rig = Rig(drive_timeout_s=0.05)
    rig.sup.activate(0.0)
    rig.tick()
    rig.k += 11  # the next frame 12 ms after the last: a late loop, the drives held on
    rig.tick()
    assert rig.sup.state is SafetyState.ACTIVE
    rig.k += 62
    rig.tick(drives_timed_out=True)
    assert rig.sup.state is SafetyState.FAULT
    assert rig.sup.cause == "no torque command for 63 ms: drives disabled by their timeout (50 ms)"
    assert faults(rig.sup)[-1].joint is None


def test_drives_that_timed_out_while_idle_are_off_not_a_fault():
    """Standing, the supervisor renders nothing: drives that timed out are simply off
    until the next activation re-arms them, and a reset is never undone by them."""
    rig = Rig()
    rig.run(5, drives_timed_out=True)
    assert rig.sup.state is SafetyState.IDLE
    assert faults(rig.sup) == []


def test_a_fault_that_persists_is_logged_once_per_stop_and_each_new_kind_once():
    rig = Rig()
    rig.sup.activate(0.0)
    for _ in range(50):  # a broken insole: the same implausible reading every tick
        rig.tick(grf_n=-100.0)
    assert [e.cause for e in faults(rig.sup)] == [
        "implausible grf_n = -100 N (plausible -50..5000 N)"
    ]
    rig.tick(grf_n=-100.0, tau_int1=math.nan)  # another kind: logged, once
    rig.tick(grf_n=-100.0, tau_int1=math.nan)
    kinds = [e.cause.split(":")[0] for e in faults(rig.sup)]
    assert len(kinds) == 2 and kinds[0].startswith("implausible grf_n") and kinds[1] != kinds[0]
    rig.sup.fault(rig.t, "injected by the operator: x")  # from outside: always logged
    rig.sup.fault(rig.t, "injected by the operator: x")
    assert len(faults(rig.sup)) == 4
    assert rig.sup.cause.startswith("implausible grf_n")  # the first stays


def test_through_a_stall_the_drives_expected_torque_follows_the_output_they_hold():
    """A drive lags its command (first order, 30 Hz); in a stall it converges on the
    output it holds, and so does what the supervisor expects of it (``coast``): after
    the stall a healthy drive is no fault, however far it had lagged."""
    limits = SafetyLimits()
    sup = SafetySupervisor(limits, dt_s=DT)
    gain = 1.0 - math.exp(-2.0 * math.pi * limits.actuator_bandwidth_hz * DT)
    drive = {"k": 0, "motor": 0.0}

    def frame() -> SensorFrame:
        drive["k"] += 1
        k = drive["k"]
        return SensorFrame(
            t_s=k * DT, theta1=0.2, theta2=-0.4, omega1=0.0, omega2=0.0,
            tau_int1=0.0, tau_int2=0.0, grf_n=300.0, encoder_seq=k, loadcell_seq=k,
            tau_motor1=drive["motor"], tau_motor2=0.0,
        )  # fmt: skip

    def step(output: float) -> None:
        drive["motor"] += gain * (output - drive["motor"])

    sup.activate(0.0)
    for _ in range(10):  # the output ramps at the rate limit; the drive lags far behind
        step(sup.filter(frame(), CommandFrame(80.0, 0.0)).tau1)
    held = sup.last_output.tau1
    assert held - drive["motor"] > limits.actuator_tolerance_nm  # lagging by more than it
    for _ in range(200):  # 0.2 s without a controller tick
        drive["k"] += 1
        step(held)
        sup.coast()
    sup.filter(frame(), CommandFrame(held, 0.0))
    assert sup.state is SafetyState.ACTIVE, sup.cause


# --- damping stop mode -----------------------------------------------------------------


def test_damping_mode_ramps_first_then_opposes_velocity():
    rig = Rig(
        dataclasses.replace(TEST_LIMITS, stop_mode="damping", damping_nm_s_rad=2.0)
    ).active_at(30.0, -20.0)
    rig.sup.estop(rig.t)
    ramp = rig.run(RAMP_TICKS, omega1=2.0, omega2=-3.0)
    assert ramp[0].tau1 == pytest.approx(30.0 * 199 / 200)
    assert ramp[-1] == CommandFrame(0.0, 0.0)
    after = rig.run(10, omega1=2.0, omega2=-3.0)
    assert after[0] == CommandFrame(pytest.approx(-STEP), pytest.approx(STEP))
    assert after[-1] == CommandFrame(pytest.approx(-4.0), pytest.approx(6.0))
    flipped = rig.run(20, omega1=-1.0, omega2=1.0)
    assert flipped[-1] == CommandFrame(pytest.approx(2.0), pytest.approx(-2.0))


def test_damping_is_clamped_to_the_torque_limits_and_stops_on_bad_velocity():
    rig = Rig(dataclasses.replace(TEST_LIMITS, stop_mode="damping", damping_nm_s_rad=10.0))
    outs = rig.run(100, omega1=20.0, omega2=-20.0)
    assert outs[-1] == CommandFrame(-70.0, 50.0)
    outs = rig.run(100, omega1=math.nan)
    assert rig.sup.state is SafetyState.FAULT
    assert outs[0] == CommandFrame(pytest.approx(-70.0 + STEP), pytest.approx(50.0 - STEP))
    assert outs[-1] == CommandFrame(0.0, 0.0)


# --- events ------------------------------------------------------------------------------


def test_limit_events_are_logged_on_onset_not_every_tick():
    rig = Rig()
    rig.sup.activate(0.0)
    rig.run(200, 1e3, 0.0)
    # Chattering across the clamp must not log again while it keeps recurring.
    for i in range(100):
        rig.tick(71.0 if i % 2 else 69.0, 0.0)

    def torque_limit_events():
        return [e for e in rig.sup.events if e.kind == "limit" and e.cause == "torque limit 70 Nm"]

    assert len(torque_limit_events()) == 1
    assert torque_limit_events()[0].joint == "hip"
    rig.run(150, 0.0, 0.0)  # ramp down, then stay clear of every limit long enough to re-arm
    rig.run(100, 1e3, 0.0)
    assert len(torque_limit_events()) == 2


def test_drain_returns_new_events_once_and_history_is_bounded():
    rig = Rig()
    rig.sup.activate(0.0)
    first = rig.sup.drain_events()
    assert [(e.kind, e.cause) for e in first] == [("transition", "activate")]
    assert rig.sup.drain_events() == []
    for i in range(1500):
        rig.sup.fault(i * DT, f"f{i}")
    drained = rig.sup.drain_events()
    assert len(drained) == 1500
    assert drained[0].to_state is SafetyState.FAULT and drained[0].from_state is SafetyState.ACTIVE
    assert drained[-1].cause == "f1499"
    assert len(rig.sup.events) == EVENT_HISTORY_MAX
    assert rig.sup.events[-1].cause == "f1499"
    assert rig.sup.dropped_event_count == 0


def test_same_inputs_give_the_same_outputs_and_events():
    def run() -> tuple[list[CommandFrame], tuple]:
        rig = Rig()
        rig.sup.activate(0.0)
        outs = [rig.tick(60.0 * math.sin(i / 7), -40.0, theta1=1.0 + i / 400) for i in range(300)]
        rig.sup.estop(rig.t)
        outs += rig.run(250, 10.0, 10.0)
        return outs, rig.sup.events

    assert run() == run()


# --- properties --------------------------------------------------------------------------

command = st.one_of(
    st.floats(-200.0, 200.0),
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0]),
)
sensor = st.fixed_dictionaries(
    {
        "theta1": st.floats(-1.2, 1.9),
        "theta2": st.floats(-2.6, 0.5),
        "omega1": st.floats(-25.0, 25.0),
        "omega2": st.floats(-25.0, 25.0),
    }
)
step = st.tuples(
    st.sampled_from(["none"] * 6 + ["activate", "deactivate", "estop", "reset", "fault"]),
    command,
    command,
    sensor,
    st.integers(1, 80),
)


def assert_within_limits(prev: CommandFrame, out: CommandFrame, lim: SafetyLimits) -> None:
    assert abs(out.tau1) <= lim.hip_torque_max_nm
    assert abs(out.tau2) <= lim.knee_torque_max_nm
    assert abs(out.tau1 - prev.tau1) <= lim.hip_torque_rate_max_nm_s * DT + EPS
    assert abs(out.tau2 - prev.tau2) <= lim.knee_torque_rate_max_nm_s * DT + EPS


@settings(max_examples=150, deadline=None, derandomize=True)
@given(steps=st.lists(step, min_size=1, max_size=25), mode=st.sampled_from(["zero", "damping"]))
def test_output_never_exceeds_limits_or_rate_in_any_state(steps, mode):
    lim = dataclasses.replace(TEST_LIMITS, stop_mode=mode)
    rig = Rig(lim)
    prev = rig.sup.last_output
    for action, tau1, tau2, where, repeat in steps:
        try:
            if action == "fault":
                rig.sup.fault(rig.t, "property test")
            elif action != "none":
                getattr(rig.sup, action)(rig.t)
        except SafetyTransitionError:
            pass
        for _ in range(repeat):
            stopped = rig.sup.state is not SafetyState.ACTIVE
            out = rig.tick(tau1, tau2, **where)
            assert_within_limits(prev, out, lim)
            if stopped and mode == "zero":
                assert abs(out.tau1) <= abs(prev.tau1) and abs(out.tau2) <= abs(prev.tau2)
            prev = out


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    cmds=st.lists(st.tuples(command, command), min_size=8, max_size=8),
    where=sensor,
)
def test_limits_hold_through_active_estop_reset_idle_active(cmds, where):
    lim = TEST_LIMITS
    rig = Rig(lim)
    prev = rig.sup.last_output
    finite = [(a, b) for a, b in cmds if math.isfinite(a) and math.isfinite(b)] or [(0.0, 0.0)]
    phases = ["activate", "estop", "reset", None, "activate"]
    for phase in phases:
        if phase is not None:
            getattr(rig.sup, phase)(rig.t)
        for tau1, tau2 in finite * (RAMP_TICKS // len(finite) + 1):
            out = rig.tick(tau1, tau2, **where)
            assert_within_limits(prev, out, lim)
            prev = out
    assert rig.sup.state is SafetyState.ACTIVE
    assert [e.cause for e in rig.sup.events if e.kind == "transition"] == [
        "activate",
        "operator",
        "reset",
        "activate",
    ]


def test_drive_that_ignores_its_command_faults_and_asks_for_power_off():
    limits = dataclasses.replace(TEST_LIMITS, actuator_tolerance_nm=12.0)
    sup = SafetySupervisor(limits, dt_s=DT)
    sup.activate(0.0)
    gain = 1.0 - math.exp(-2.0 * math.pi * limits.actuator_bandwidth_hz * DT)
    drive = 0.0
    base = {
        "theta1": 0.2,
        "theta2": -0.4,
        "omega1": 0.0,
        "omega2": 0.0,
        "tau_int1": 0.0,
        "tau_int2": 0.0,
        "grf_n": 0.0,
    }
    out = CommandFrame(0.0, 0.0)
    for k in range(1, 200):  # a healthy first-order drive: never a fault
        frame = SensorFrame(
            t_s=k * DT, encoder_seq=k, loadcell_seq=k, tau_motor1=drive, tau_motor2=0.0, **base
        )
        out = sup.filter(frame, CommandFrame(20.0, 0.0))
        drive += gain * (out.tau1 - drive)
    assert sup.state is SafetyState.ACTIVE and out.tau1 == 20.0
    stuck = SensorFrame(
        t_s=0.2, encoder_seq=200, loadcell_seq=200, tau_motor1=80.0, tau_motor2=0.0, **base
    )
    sup.filter(stuck, CommandFrame(20.0, 0.0))
    assert sup.state is SafetyState.FAULT
    assert sup.power_off_requested
    assert "hip drive does not follow its command" in sup.cause


@pytest.mark.parametrize(("joint", "slot"), [("hip", "tau_motor1"), ("knee", "tau_motor2")])
def test_a_drive_that_reports_no_number_faults_and_asks_for_power_off(joint, slot):
    limits = dataclasses.replace(TEST_LIMITS, actuator_tolerance_nm=12.0)
    sup = SafetySupervisor(limits, dt_s=DT)
    sup.activate(0.0)
    healthy = {"tau_motor1": 0.0, "tau_motor2": 0.0}
    frame = {"theta1": 0.2, "theta2": -0.4, "omega1": 0.0, "omega2": 0.0}
    frame |= {"tau_int1": 0.0, "tau_int2": 0.0, "grf_n": 0.0}
    for k in range(1, 5):
        sup.filter(SensorFrame(t_s=k * DT, encoder_seq=k, loadcell_seq=k, **frame, **healthy), ZERO)
    broken = healthy | {slot: math.nan}
    sup.filter(SensorFrame(t_s=5 * DT, encoder_seq=5, loadcell_seq=5, **frame, **broken), ZERO)
    assert sup.state is SafetyState.FAULT and sup.power_off_requested
    assert f"{joint} drive does not follow its command: reports nan Nm" in sup.cause


def test_without_drive_torques_to_check_a_nan_there_is_not_read():
    """actuator_tolerance_nm=None: the robot's drives report nothing, so nothing is checked."""
    sup = SafetySupervisor(dataclasses.replace(TEST_LIMITS, actuator_tolerance_nm=None), dt_s=DT)
    sup.activate(0.0)
    frame = {"theta1": 0.2, "theta2": -0.4, "omega1": 0.0, "omega2": 0.0, "tau_int1": 0.0}
    frame |= {"tau_int2": 0.0, "grf_n": 0.0, "tau_motor1": math.nan, "tau_motor2": math.nan}
    for k in range(1, 5):
        sup.filter(SensorFrame(t_s=k * DT, encoder_seq=k, loadcell_seq=k, **frame), ZERO)
    assert sup.state is SafetyState.ACTIVE
