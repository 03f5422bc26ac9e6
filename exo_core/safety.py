"""Safety supervisor: the last stage of every control tick before the motors.

The tick is ``frame = robot.read(); cmd = controller.update(...);
cmd = supervisor.filter(frame, cmd, tick_late_s=...); robot.write(cmd)``. Nothing reaches
the robot without passing :meth:`SafetySupervisor.filter`, so every guarantee about the
torque on a person's leg is made here, in one place:

- the output never exceeds the per-joint torque limits,
- it never changes by more than ``torque_rate_max * dt`` between ticks, in any state and
  through every transition (a torque step into a leg is itself a hazard),
- torque that pushes a joint further past its range-of-motion or velocity soft limit is
  removed (at the rate limit, for the reason above),
- non-finite or implausible readings, frozen sensors and late ticks latch a FAULT; an
  e-stop latches ESTOP; both stop the controller's contribution on the very next call
  and only an explicit :meth:`SafetySupervisor.reset` leaves them.

States (CORC-style, with a stop reachable from any state)::

    IDLE --activate--> ACTIVE --deactivate--> IDLE
    any --fault--> FAULT (unless ESTOP)    any --estop--> ESTOP
    FAULT | ESTOP --reset (output finished ramping)--> IDLE

Joint index 1 is the hip, 2 the knee; torques are positive towards positive joint angles.
Angle conventions live in :mod:`exo_core.kinematics`.

The checks, the shaping, the stop ramp and the limits' latching are one compiled stage,
:func:`supervise`, over the rig's state (:mod:`exo_core.layout`), run in every tick;
it writes what it found into the state's event slots. :class:`SafetySupervisor` is the
view of that state: the operator's transitions, and the log, whose sentences it writes
from those slots after the tick (strings are built only on the rare paths: faults and
limit onsets). Time never comes from a clock here: events carry the frame's ``t_s`` or
the caller's ``t_s``, so a recorded run replays exactly.
"""

import math
from collections import deque
from dataclasses import dataclass
from enum import Enum
from typing import Literal

import numpy as np

from exo_core import layout
from exo_core.compiled import leaf, stage
from exo_core.errors import ParameterError
from exo_core.layout import CONSTANTS_SIZE, SCALARS, K, S
from exo_core.robot import CommandFrame, SensorFrame

HIP_ACTUATOR_SATURATION_NM = 80.0
"""Hip actuator peak torque (Nm); the hip limit must stay at or below it so a clamp is real."""
KNEE_ACTUATOR_SATURATION_NM = 60.0
"""Knee actuator peak torque (Nm); the knee limit must stay at or below it."""

EVENT_HISTORY_MAX = 1000
"""Events kept in :attr:`SafetySupervisor.events` for inspection."""
PENDING_EVENTS_MAX = 100_000
"""Undrained events kept for :meth:`SafetySupervisor.drain_events`; beyond it the oldest are
dropped and counted, so a caller that never drains cannot exhaust memory."""
LIMIT_REARM_S = 0.05
"""A joint's limits must all be inactive this long (s) before their next onset is logged
again, so a limit chattering on and off at the boundary logs once, not every other tick."""

_TORQUE, _ROM, _VELOCITY, _RATE = 1, 2, 4, 8
_JOINTS = ("hip", "knee")


class SafetyState(Enum):
    """Supervisor state; only ACTIVE passes controller torque."""

    IDLE = "idle"
    ACTIVE = "active"
    FAULT = "fault"
    ESTOP = "estop"


class SafetyTransitionError(RuntimeError):
    """A requested state change is not allowed now; the message says why and what to do."""


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """One entry of the safety log.

    t_s: time of the event (s; the frame's clock for events found in ``filter``).
    kind: "transition" (activate, deactivate, estop, reset), "fault" (detected or external;
    from_state/to_state show whether it changed the state) or "limit" (a limit started
    acting on a joint). joint: "hip", "knee" or None when not joint-specific.
    cause: a sentence a person can act on.
    """

    t_s: float
    kind: Literal["transition", "fault", "limit"]
    from_state: SafetyState
    to_state: SafetyState
    joint: Literal["hip", "knee"] | None
    cause: str


def _require(
    field: str,
    value: object,
    lo: float,
    hi: float,
    unit: str,
    *,
    lo_closed: bool = False,
    hi_closed: bool = False,
) -> None:
    """Raise ParameterError unless ``value`` is a finite real number inside the interval."""
    ok = (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and (lo <= value if lo_closed else lo < value)
        and (value <= hi if hi_closed else value < hi)
    )
    if not ok:
        interval = f"{'[' if lo_closed else '('}{lo:g}, {hi:g}{']' if hi_closed else ')'}"
        raise ParameterError(field, f"must be a finite number in {interval} {unit}, got {value!r}")


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """Limits the supervisor enforces, per joint where the joints differ.

    Torque (Nm), torque rate (Nm/s), velocity (rad/s), angles (rad, convention of
    :mod:`exo_core.kinematics`), load-cell torque (Nm), ground reaction force (N), times (s),
    damping (Nm s/rad). Soft limits shape the torque; plausibility bounds, well outside them,
    mark a reading no healthy sensor can produce, which is a FAULT.

    sensor_stale_frames: FAULT once ``encoder_seq`` or ``loadcell_seq`` has not advanced for
    this many consecutive frames. ramp_time_s: time over which a stop brings the output
    linearly to zero; it must be long enough that the ramp never outruns the rate limit.
    stop_mode: after the ramp, "zero" holds 0 Nm, "damping" applies ``-damping * omega``.
    actuator_tolerance_nm: FAULT (with the drives powered off) when a drive's reported
    torque strays this far from what a first-order drive of ``actuator_bandwidth_hz``
    would produce from the supervisor's own output: a drive stuck at saturation, say.
    None turns the check off (for a robot whose drives report no torque).
    """

    hip_torque_max_nm: float = 70.0
    knee_torque_max_nm: float = 50.0
    hip_torque_rate_max_nm_s: float = 4000.0
    knee_torque_rate_max_nm_s: float = 4000.0
    hip_velocity_max_rad_s: float = 5.0
    knee_velocity_max_rad_s: float = 8.0
    hip_angle_min_rad: float = -0.7
    hip_angle_max_rad: float = 1.2
    knee_angle_min_rad: float = -1.9
    knee_angle_max_rad: float = 0.15
    hip_angle_plausible_min_rad: float = -1.2
    hip_angle_plausible_max_rad: float = 1.9
    knee_angle_plausible_min_rad: float = -2.6
    knee_angle_plausible_max_rad: float = 0.5
    velocity_plausible_max_rad_s: float = 25.0
    loadcell_torque_plausible_max_nm: float = 200.0
    grf_plausible_min_n: float = -50.0
    grf_plausible_max_n: float = 5000.0
    sensor_stale_frames: int = 2
    tick_overrun_max_s: float = 0.005
    ramp_time_s: float = 0.2
    stop_mode: Literal["zero", "damping"] = "zero"
    damping_nm_s_rad: float = 2.0
    actuator_tolerance_nm: float | None = 12.0
    actuator_bandwidth_hz: float = 30.0

    def __post_init__(self) -> None:
        inf = math.inf
        _require(
            "hip_torque_max_nm",
            self.hip_torque_max_nm,
            0.0,
            HIP_ACTUATOR_SATURATION_NM,
            "Nm",
            hi_closed=True,
        )
        _require(
            "knee_torque_max_nm",
            self.knee_torque_max_nm,
            0.0,
            KNEE_ACTUATOR_SATURATION_NM,
            "Nm",
            hi_closed=True,
        )
        _require("hip_torque_rate_max_nm_s", self.hip_torque_rate_max_nm_s, 0.0, inf, "Nm/s")
        _require("knee_torque_rate_max_nm_s", self.knee_torque_rate_max_nm_s, 0.0, inf, "Nm/s")
        _require(
            "velocity_plausible_max_rad_s", self.velocity_plausible_max_rad_s, 0.0, inf, "rad/s"
        )
        for joint in _JOINTS:
            _require(
                f"{joint}_velocity_max_rad_s",
                getattr(self, f"{joint}_velocity_max_rad_s"),
                0.0,
                self.velocity_plausible_max_rad_s,
                "rad/s (below the plausible bound)",
            )
            # Plausible bounds first, so the soft limits are checked against validated values.
            p_lo = getattr(self, f"{joint}_angle_plausible_min_rad")
            _require(f"{joint}_angle_plausible_min_rad", p_lo, -inf, inf, "rad")
            p_hi = getattr(self, f"{joint}_angle_plausible_max_rad")
            _require(f"{joint}_angle_plausible_max_rad", p_hi, p_lo, inf, "rad")
            lo = getattr(self, f"{joint}_angle_min_rad")
            _require(f"{joint}_angle_min_rad", lo, p_lo, p_hi, "rad (inside the plausible bounds)")
            _require(
                f"{joint}_angle_max_rad",
                getattr(self, f"{joint}_angle_max_rad"),
                lo,
                p_hi,
                "rad (above the minimum, below the plausible bound)",
            )
        _require(
            "loadcell_torque_plausible_max_nm",
            self.loadcell_torque_plausible_max_nm,
            0.0,
            inf,
            "Nm",
        )
        _require("grf_plausible_min_n", self.grf_plausible_min_n, -inf, inf, "N")
        _require(
            "grf_plausible_max_n", self.grf_plausible_max_n, self.grf_plausible_min_n, inf, "N"
        )
        if (
            not isinstance(self.sensor_stale_frames, int)
            or isinstance(self.sensor_stale_frames, bool)
            or self.sensor_stale_frames < 1
        ):
            raise ParameterError(
                "sensor_stale_frames", f"must be an integer >= 1, got {self.sensor_stale_frames!r}"
            )
        _require("tick_overrun_max_s", self.tick_overrun_max_s, 0.0, inf, "s")
        # The ramp must never step faster than the rate limit allows from a full-torque start.
        ramp_min_s = max(
            self.hip_torque_max_nm / self.hip_torque_rate_max_nm_s,
            self.knee_torque_max_nm / self.knee_torque_rate_max_nm_s,
        )
        _require(
            "ramp_time_s",
            self.ramp_time_s,
            ramp_min_s,
            inf,
            "s (at least torque_max / torque_rate_max)",
            lo_closed=True,
        )
        if self.stop_mode not in ("zero", "damping"):
            raise ParameterError(
                "stop_mode", f"must be 'zero' or 'damping', got {self.stop_mode!r}"
            )
        _require("damping_nm_s_rad", self.damping_nm_s_rad, 0.0, inf, "Nm s/rad", lo_closed=True)
        if self.actuator_tolerance_nm is not None:
            _require("actuator_tolerance_nm", self.actuator_tolerance_nm, 0.0, inf, "Nm")
        _require("actuator_bandwidth_hz", self.actuator_bandwidth_hz, 0.0, inf, "Hz")


def _shape_active(
    tau: float,
    prev: float,
    theta: float,
    omega: float,
    tau_max: float,
    angle_min: float,
    angle_max: float,
    velocity_max: float,
    step_max: float,
) -> tuple[float, int]:
    """Shape one joint's commanded torque (Nm) in ACTIVE; return it and the limits that acted.

    Order matters: the clamp and the soft-limit removals pick a target inside the limits,
    then the rate limit moves from the previous output (itself inside the limits) towards
    it, so the result lies between two in-limit values and never steps more than step_max.
    """
    acted = 0
    if tau > tau_max:
        tau = tau_max
        acted = _TORQUE
    elif tau < -tau_max:
        tau = -tau_max
        acted = _TORQUE
    if (theta > angle_max and tau > 0.0) or (theta < angle_min and tau < 0.0):
        tau = 0.0
        acted |= _ROM
    if (omega > velocity_max and tau > 0.0) or (omega < -velocity_max and tau < 0.0):
        tau = 0.0
        acted |= _VELOCITY
    step = tau - prev
    if step > step_max:
        tau = prev + step_max
        acted |= _RATE
    elif step < -step_max:
        tau = prev - step_max
        acted |= _RATE
    return tau, acted


_shape = leaf(_shape_active)

# What the supervisor checks, in the order it checks them; a finding's code is
# 4 * its key's index + its kind, so findings on one key share a key (the log's "same
# fault still there" rule) and code 0 is none.
_KEYS = (
    ("t_s", None, ""),
    ("theta1", "hip", "rad"),
    ("theta2", "knee", "rad"),
    ("omega1", "hip", "rad/s"),
    ("omega2", "knee", "rad/s"),
    ("tau_int1", "hip", "Nm"),
    ("tau_int2", "knee", "Nm"),
    ("grf_n", None, "N"),
    ("encoder_seq", None, ""),
    ("loadcell_seq", None, ""),
    ("tau1", "hip", ""),
    ("tau2", "knee", ""),
    ("tick_late_s", None, ""),
    ("drive_hip", "hip", ""),
    ("drive_knee", "knee", ""),
)
_NONFINITE, _IMPLAUSIBLE, _STALLED = 1, 2, 3
_ENC_KEY, _LC_KEY, _LATE_KEY, _DRIVE_KEY = 8, 9, 12, 13


def safety_constants(k: np.ndarray, limits: SafetyLimits, dt_s: float) -> None:
    """Fill the supervisor's constants in ``k``: its limits, per tick where they are rates."""
    lim = limits
    ticks = lim.ramp_time_s / dt_s
    values = {
        K.TMAX1: lim.hip_torque_max_nm,
        K.TMAX2: lim.knee_torque_max_nm,
        K.STEP1: lim.hip_torque_rate_max_nm_s * dt_s,
        K.STEP2: lim.knee_torque_rate_max_nm_s * dt_s,
        K.VMAX1: lim.hip_velocity_max_rad_s,
        K.VMAX2: lim.knee_velocity_max_rad_s,
        K.AMIN1: lim.hip_angle_min_rad,
        K.AMAX1: lim.hip_angle_max_rad,
        K.AMIN2: lim.knee_angle_min_rad,
        K.AMAX2: lim.knee_angle_max_rad,
        K.PMIN1: lim.hip_angle_plausible_min_rad,
        K.PMAX1: lim.hip_angle_plausible_max_rad,
        K.PMIN2: lim.knee_angle_plausible_min_rad,
        K.PMAX2: lim.knee_angle_plausible_max_rad,
        K.PVEL: lim.velocity_plausible_max_rad_s,
        K.PTAU: lim.loadcell_torque_plausible_max_nm,
        K.PGRF_MIN: lim.grf_plausible_min_n,
        K.PGRF_MAX: lim.grf_plausible_max_n,
        K.STALE: lim.sensor_stale_frames,
        K.OVERRUN: lim.tick_overrun_max_s,
        K.DRIVE_TOL: math.inf if lim.actuator_tolerance_nm is None else lim.actuator_tolerance_nm,
        K.A_DRIVE: 1.0 - math.exp(-2.0 * math.pi * lim.actuator_bandwidth_hz * dt_s),
        # ceil so a ramp is never shorter than ramp_time_s; round first so 0.2/0.001 stays 200.
        K.RAMP_TICKS: max(
            1, round(ticks) if abs(ticks - round(ticks)) < 1e-9 else math.ceil(ticks)
        ),
        K.DAMPING: lim.damping_nm_s_rad if lim.stop_mode == "damping" else math.nan,
        K.REARM: max(1, round(LIMIT_REARM_S / dt_s)),
    }
    for index, value in values.items():
        k[index] = value


@stage
def transition(s, k, to):
    """Change state; leaving ACTIVE starts the stop ramp from the last output. Between stop
    states the ramp simply continues, so a second stop never makes the ramp longer."""
    frm = s[S.SAFETY]
    s[S.SAFETY] = to
    if frm == layout.ACTIVE:
        s[S.RAMP_FROM1], s[S.RAMP_FROM2] = s[S.OUT1], s[S.OUT2]
        nonzero = s[S.OUT1] != 0.0 or s[S.OUT2] != 0.0
        s[S.RAMP_LEFT] = k[K.RAMP_TICKS] if nonzero else 0.0
        s[S.LATCHED1] = s[S.LATCHED2] = s[S.QUIET1] = s[S.QUIET2] = 0.0


@stage
def _find_fault(s, k, u1, u2, tick_late_s):
    """The first failed check on the frame in ``s``, the command and the tick's lateness,
    as (code, the value that failed, what was expected of it); code 0: none."""
    values = (
        s[S.F_T], s[S.F_TH1], s[S.F_TH2], s[S.F_OM1], s[S.F_OM2], s[S.F_TI1], s[S.F_TI2],
        s[S.F_GRF], s[S.F_ENC_SEQ], s[S.F_LC_SEQ], u1, u2, tick_late_s,
    )  # fmt: skip
    total = 0.0
    for v in values:
        total += v
    if total - total != 0.0:
        for key in range(len(values)):
            if values[key] - values[key] != 0.0:
                return 4 * key + _NONFINITE, values[key], 0.0
        # Only finite values whose sum overflowed get here; the range checks judge them.
    bounds = (
        (k[K.PMIN1], k[K.PMAX1]), (k[K.PMIN2], k[K.PMAX2]), (-k[K.PVEL], k[K.PVEL]),
        (-k[K.PVEL], k[K.PVEL]), (-k[K.PTAU], k[K.PTAU]), (-k[K.PTAU], k[K.PTAU]),
        (k[K.PGRF_MIN], k[K.PGRF_MAX]),
    )  # fmt: skip
    for i in range(len(bounds)):
        lo, hi = bounds[i]
        if not lo <= values[i + 1] <= hi:
            return 4 * (i + 1) + _IMPLAUSIBLE, values[i + 1], 0.0
    if s[S.ENC_STILL] >= k[K.STALE]:
        return 4 * _ENC_KEY + _STALLED, s[S.ENC_STILL], 0.0
    if s[S.LC_STILL] >= k[K.STALE]:
        return 4 * _LC_KEY + _STALLED, s[S.LC_STILL], 0.0
    if tick_late_s > k[K.OVERRUN]:
        return 4 * _LATE_KEY + _STALLED, tick_late_s, 0.0
    # A drive whose reported torque strays from what it was sent, frame after frame.
    tol = k[K.DRIVE_TOL]
    for j in range(2):
        measured, expected = s[S.F_TM1 + j], s[S.PRED1 + j]
        if abs(measured - expected) > tol:
            # A drive that ignores its command cannot ramp down: only cutting its power can.
            s[S.POWER_OFF] = 1.0
            s[S.PRED1] = s[S.PRED2] = 0.0
            return 4 * (_DRIVE_KEY + j) + _STALLED, measured, expected
    return 0, 0.0, 0.0


@stage
def _track_limits(s, k, j, acted):
    """Note limits that start acting on joint ``j``; re-arm after LIMIT_REARM_S quiet."""
    latched = int(s[S.LATCHED1 + j])
    new = acted & ~latched
    if new:
        s[S.EVENT] = 1.0
        s[S.EV_LIMIT1 + j] = new
        s[S.EV_T] = s[S.F_T]
        s[S.EV_TH1 + j], s[S.EV_OM1 + j] = s[S.F_TH1 + j], s[S.F_OM1 + j]
    if acted:
        s[S.LATCHED1 + j] = latched | acted
        s[S.QUIET1 + j] = 0.0
    else:
        s[S.QUIET1 + j] += 1.0
        if s[S.QUIET1 + j] >= k[K.REARM]:
            s[S.LATCHED1 + j] = 0.0


@stage
def _stopped_output(s, k, frame_ok):
    """Output (Nm) outside ACTIVE: the linear stop ramp, then zero or rate-limited damping."""
    if s[S.RAMP_LEFT] > 0.0:
        s[S.RAMP_LEFT] -= 1.0
        # Scaling the start value by an exact tick fraction makes the ramp linear and land
        # exactly on zero, instead of accumulating rounding from repeated steps.
        fraction = s[S.RAMP_LEFT] / k[K.RAMP_TICKS]
        return s[S.RAMP_FROM1] * fraction, s[S.RAMP_FROM2] * fraction
    damping = k[K.DAMPING]
    if math.isnan(damping):  # stop_mode "zero"
        return 0.0, 0.0
    # Damping on a velocity that failed the checks would act on garbage: aim for zero.
    want1 = -damping * s[S.F_OM1] if frame_ok else 0.0
    want2 = -damping * s[S.F_OM2] if frame_ok else 0.0
    prev1, prev2 = s[S.OUT1], s[S.OUT2]
    tmax1, tmax2, step1, step2 = k[K.TMAX1], k[K.TMAX2], k[K.STEP1], k[K.STEP2]
    want1 = min(tmax1, max(-tmax1, want1, prev1 - step1), prev1 + step1)
    want2 = min(tmax2, max(-tmax2, want2, prev2 - step2), prev2 + step2)
    return want1, want2


@stage
def supervise(s, k, u1, u2, tick_late_s):
    """The torque (Nm) that may go to the robot this tick, for the command ``u`` and the
    sensor frame in ``s``; faults latch FAULT here, limit onsets are noted for the log."""
    s[S.EVENT] = s[S.EV_CHECK] = s[S.EV_LIMIT1] = s[S.EV_LIMIT2] = 0.0
    # Counted on every tick, faulty or not, so a frozen sensor is never forgiven.
    if s[S.F_ENC_SEQ] == s[S.ENC_PREV]:
        s[S.ENC_STILL] += 1.0
    else:
        s[S.ENC_PREV], s[S.ENC_STILL] = s[S.F_ENC_SEQ], 0.0
    if s[S.F_LC_SEQ] == s[S.LC_PREV]:
        s[S.LC_STILL] += 1.0
    else:
        s[S.LC_PREV], s[S.LC_STILL] = s[S.F_LC_SEQ], 0.0
    code, value, expected = _find_fault(s, k, u1, u2, tick_late_s)
    frame_ok = code == 0
    if frame_ok:
        s[S.SAFETY_T] = s[S.F_T]
        s[S.FAULT_KEY_PREV] = -1.0
    else:
        # The event takes the frame's time, or the last good frame's if that is broken.
        t = s[S.F_T] if math.isfinite(s[S.F_T]) else s[S.SAFETY_T]
        key = code // 4
        frm = s[S.SAFETY]
        stopping = frm == layout.IDLE or frm == layout.ACTIVE
        # A fault that persists is noted once, not every tick.
        if stopping or key != s[S.FAULT_KEY_PREV]:
            s[S.EVENT] = 1.0
            s[S.EV_CHECK], s[S.EV_FROM], s[S.EV_T] = code, frm, t
            s[S.EV_VALUE], s[S.EV_EXPECTED] = value, expected
        if stopping:
            transition(s, k, layout.FAULT)
        s[S.FAULT_KEY_PREV] = key
    if s[S.SAFETY] == layout.ACTIVE:
        out1, acted1 = _shape(
            u1, s[S.OUT1], s[S.F_TH1], s[S.F_OM1], k[K.TMAX1], k[K.AMIN1], k[K.AMAX1],
            k[K.VMAX1], k[K.STEP1],
        )  # fmt: skip
        out2, acted2 = _shape(
            u2, s[S.OUT2], s[S.F_TH2], s[S.F_OM2], k[K.TMAX2], k[K.AMIN2], k[K.AMAX2],
            k[K.VMAX2], k[K.STEP2],
        )  # fmt: skip
        if acted1 or s[S.LATCHED1] != 0.0:
            _track_limits(s, k, 0, acted1)
        if acted2 or s[S.LATCHED2] != 0.0:
            _track_limits(s, k, 1, acted2)
    else:
        out1, out2 = _stopped_output(s, k, frame_ok)
    # An equal output keeps the one held (a -0.0 stays -0.0), as a held frame would.
    if out1 != s[S.OUT1] or out2 != s[S.OUT2]:
        s[S.OUT1], s[S.OUT2] = out1, out2
    if s[S.POWER_OFF] == 0.0:
        predict_drives(s, k)


@stage
def predict_drives(s, k):
    """What healthy drives will report next frame, from what the supervisor let through
    (also on a tick the loop missed: the drives held the last output)."""
    gain = k[K.A_DRIVE]
    s[S.PRED1] += gain * (s[S.OUT1] - s[S.PRED1])
    s[S.PRED2] += gain * (s[S.OUT2] - s[S.PRED2])


_FRAME_FIELDS = (
    *("t_s", "theta1", "theta2", "omega1", "omega2", "tau_int1", "tau_int2", "grf_n"),
    *("encoder_seq", "loadcell_seq", "tau_motor1", "tau_motor2"),
)  # the frame slots' order
_STATES = tuple(SafetyState)  # by their code in the state (layout.IDLE ...)


class SafetySupervisor:
    """State machine and per-tick torque filter between the controller and the robot: the
    supervisor's part of a rig's state, seen as an object, with the log.

    Parameters
    ----------
    limits : SafetyLimits
        What to enforce.
    dt_s : float
        Tick period (s); the rate limit per tick is ``torque_rate_max * dt_s`` and the stop
        ramp lasts ``ceil(ramp_time_s / dt_s)`` ticks. Starts IDLE with zero output.
    state, constants : the rig's arrays to live in; by default its own.
    """

    def __init__(
        self,
        limits: SafetyLimits,
        dt_s: float = 0.001,
        state: np.ndarray | None = None,
        constants: np.ndarray | None = None,
    ):
        _require("dt_s", dt_s, 0.0, 1.0, "s")
        self._limits = limits
        self._dt_s = dt_s
        self._s = np.zeros(SCALARS) if state is None else state
        self._k = np.zeros(CONSTANTS_SIZE) if constants is None else constants
        s = self._s
        self._k[K.DT] = dt_s
        safety_constants(self._k, limits, dt_s)
        s[S.SAFETY] = layout.IDLE
        s[S.ENC_PREV] = s[S.LC_PREV] = math.nan  # no frame seen yet
        s[S.FAULT_KEY_PREV] = -1.0
        self._cause: str | None = None
        self._stop_faults: set[str] = set()  # kinds of fault recorded in this stop
        self._history: deque[SafetyEvent] = deque(maxlen=EVENT_HISTORY_MAX)
        self._pending: deque[SafetyEvent] = deque()
        self._dropped = 0

    @property
    def limits(self) -> SafetyLimits:
        """The limits this supervisor enforces."""
        return self._limits

    @property
    def state(self) -> SafetyState:
        """Current state."""
        return _STATES[int(self._s[S.SAFETY])]

    @property
    def last_output(self) -> CommandFrame:
        """The command the latest tick let through (Nm)."""
        return CommandFrame(float(self._s[S.OUT1]), float(self._s[S.OUT2]))

    @property
    def cause(self) -> str | None:
        """Why the supervisor is in FAULT or ESTOP (the first cause); None otherwise."""
        return self._cause

    @property
    def ramping(self) -> bool:
        """True while a stop ramp is still bringing the output to zero (reset is refused)."""
        return self._s[S.RAMP_LEFT] > 0

    @property
    def power_off_requested(self) -> bool:
        """Whether a drive that does not follow its command had the drives powered off."""
        return bool(self._s[S.POWER_OFF])

    @property
    def events(self) -> tuple[SafetyEvent, ...]:
        """The latest events, oldest first, at most ``EVENT_HISTORY_MAX``."""
        return tuple(self._history)

    @property
    def dropped_event_count(self) -> int:
        """Events lost because ``drain_events`` was not called for ``PENDING_EVENTS_MAX``."""
        return self._dropped

    def drain_events(self) -> list[SafetyEvent]:
        """Return the events recorded since the previous drain, oldest first, and forget them."""
        drained = list(self._pending)
        self._pending.clear()
        return drained

    def activate(self, t_s: float) -> None:
        """IDLE -> ACTIVE: controller torque passes again, rate-limited from the current output.

        Raises SafetyTransitionError in any other state; FAULT and ESTOP need ``reset`` first.
        """
        state = self.state
        if state is not SafetyState.IDLE:
            hint = (
                f" (cause: {self._cause}); reset the e-stop or fault first"
                if state in (SafetyState.FAULT, SafetyState.ESTOP)
                else ""
            )
            raise SafetyTransitionError(f"activate refused: state is {state.name}{hint}")
        self._transition(t_s, "transition", SafetyState.ACTIVE, "activate", None)

    def deactivate(self, t_s: float) -> None:
        """ACTIVE -> IDLE: the output ramps to zero over ``ramp_time_s``."""
        if self.state is not SafetyState.ACTIVE:
            raise SafetyTransitionError(
                f"deactivate refused: state is {self.state.name}, not ACTIVE"
            )
        self._transition(t_s, "transition", SafetyState.IDLE, "deactivate", None)

    def estop(self, t_s: float, cause: str = "operator") -> None:
        """Any state -> ESTOP (latched); the next tick already ignores the command.

        Pressing it again while in ESTOP changes nothing and keeps the first cause; the
        press is still logged (ESTOP -> ESTOP), since the safety log is the audit of what
        the operator did.
        """
        if self.state is SafetyState.ESTOP:
            state = SafetyState.ESTOP
            self._record(SafetyEvent(t_s, "transition", state, state, None, f"again: {cause}"))
            return
        self._cause = cause
        if self.state is not SafetyState.FAULT:
            self._stop_faults = set()
        self._transition(t_s, "transition", SafetyState.ESTOP, cause, None)

    def fault(self, t_s: float, cause: str, joint: Literal["hip", "knee"] | None = None) -> None:
        """Report an external fault (e.g. from the runtime): -> FAULT unless already ESTOP.

        Always recorded; in FAULT or ESTOP the state and the first cause stay as they are.
        """
        if joint not in (None, "hip", "knee"):
            raise ParameterError("joint", f"must be 'hip', 'knee' or None, got {joint!r}")
        self._fault(t_s, cause, joint, always=True)

    def reset(self, t_s: float) -> None:
        """FAULT | ESTOP -> IDLE once the output has finished ramping; clears the cause.

        Raises SafetyTransitionError in other states, or while the stop ramp is running.
        """
        state = self.state
        if state not in (SafetyState.FAULT, SafetyState.ESTOP):
            raise SafetyTransitionError(
                f"reset refused: state is {state.name}; only FAULT or ESTOP are reset"
            )
        left = int(self._s[S.RAMP_LEFT])
        if left > 0:
            raise SafetyTransitionError(
                f"reset refused: output still ramping down, {left} ticks "
                f"({left * self._dt_s:.3f} s) left"
            )
        self._cause = None
        self._s[S.POWER_OFF] = 0.0
        self._transition(t_s, "transition", SafetyState.IDLE, "reset", None)

    def filter(
        self, frame: SensorFrame, cmd: CommandFrame, *, tick_late_s: float = 0.0
    ) -> CommandFrame:
        """Return the torque command (Nm) that may go to the robot for ``frame`` and the
        controller's request ``cmd`` (used only in ACTIVE); what the rig's tick does, for
        a supervisor on its own.

        ``tick_late_s`` is how late this tick started against its deadline (s); above
        ``tick_overrun_max_s`` it is a FAULT.
        """
        s = self._s
        for slot, name in zip(range(S.F_T, S.F_TM2 + 1), _FRAME_FIELDS, strict=True):
            s[slot] = _as_float(getattr(frame, name))
        supervise(s, self._k, _as_float(cmd.tau1), _as_float(cmd.tau2), _as_float(tick_late_s))
        self.take_events()
        return self.last_output

    def coast(self) -> None:
        """A tick the loop missed (see ``Rig.coast``): the drives held the last output, so
        the torque they will report moves on toward it as if it had been sent again.
        Without this a drive lagging its command would read as one that does not follow
        it after every stall."""
        if not self.power_off_requested:
            predict_drives(self._s, self._k)

    def take_events(self) -> None:
        """Log what the latest tick found (the state's event slots), if anything."""
        s = self._s
        if not s[S.EVENT]:
            return
        s[S.EVENT] = 0.0
        code = int(s[S.EV_CHECK])
        if code:
            cause, joint = self._describe(code, float(s[S.EV_VALUE]), float(s[S.EV_EXPECTED]))
            self._found(float(s[S.EV_T]), _STATES[int(s[S.EV_FROM])], cause, joint)
        t = float(s[S.EV_T])
        for j in range(2):
            new = int(s[S.EV_LIMIT1 + j])
            if new:
                theta, omega = float(s[S.EV_TH1 + j]), float(s[S.EV_OM1 + j])
                for cause in self._limit_causes(j, new, theta, omega):
                    state = self.state
                    self._record(SafetyEvent(t, "limit", state, state, _JOINTS[j], cause))

    def _describe(self, code: int, value: float, expected: float) -> tuple[str, str | None]:
        """A finding's sentence and joint, from its code and the value that failed."""
        key, kind = divmod(code, 4)
        name, joint, unit = _KEYS[key]
        if kind == _NONFINITE:
            return f"non-finite {name}{' (command)' if name in ('tau1', 'tau2') else ''}", joint
        if kind == _IMPLAUSIBLE:
            lo, hi = self._plausible(name)
            return (
                f"implausible {name} = {value:g} {unit} (plausible {lo:g}..{hi:g} {unit})",
                joint,
            )
        if key in (_ENC_KEY, _LC_KEY):
            return f"frozen {name}: not advanced for {int(value)} frames", None
        if key == _LATE_KEY:
            limit = self._limits.tick_overrun_max_s
            return (
                f"tick overrun: {value * 1e3:.1f} ms late (limit {limit * 1e3:.1f} ms)",
                None,
            )
        return (
            f"{joint} drive does not follow its command: reports {value:.1f} Nm, "
            f"expected {expected:.1f} Nm; drives powered off",
            joint,
        )

    def _plausible(self, name: str) -> tuple[float, float]:
        lim = self._limits
        if name.startswith("theta"):
            joint = "hip" if name == "theta1" else "knee"
            return (
                getattr(lim, f"{joint}_angle_plausible_min_rad"),
                getattr(lim, f"{joint}_angle_plausible_max_rad"),
            )
        if name.startswith("omega"):
            return -lim.velocity_plausible_max_rad_s, lim.velocity_plausible_max_rad_s
        if name.startswith("tau_int"):
            return -lim.loadcell_torque_plausible_max_nm, lim.loadcell_torque_plausible_max_nm
        return lim.grf_plausible_min_n, lim.grf_plausible_max_n

    def _limit_causes(self, j: int, new: int, theta: float, omega: float) -> list[str]:
        joint, n, lim = _JOINTS[j], j + 1, self._limits
        described = (
            (_TORQUE, f"torque limit {getattr(lim, f'{joint}_torque_max_nm'):g} Nm"),
            (
                _ROM,
                f"range of motion: theta{n} = {theta:.3f} rad outside soft limits "
                f"{getattr(lim, f'{joint}_angle_min_rad'):g}.."
                f"{getattr(lim, f'{joint}_angle_max_rad'):g} rad",
            ),
            (
                _VELOCITY,
                f"velocity limit: omega{n} = {omega:.3f} rad/s beyond "
                f"{getattr(lim, f'{joint}_velocity_max_rad_s'):g} rad/s",
            ),
            (_RATE, f"torque rate limit {getattr(lim, f'{joint}_torque_rate_max_nm_s'):g} Nm/s"),
        )
        return [cause for bit, cause in described if new & bit]

    def _found(self, t_s: float, frm: SafetyState, cause: str, joint: str | None) -> None:
        """Log a fault the tick found (and, from IDLE or ACTIVE, its move to FAULT)."""
        kind = cause.split(":", 1)[0]
        if frm in (SafetyState.IDLE, SafetyState.ACTIVE):
            self._cause = cause
            self._stop_faults = {kind}
            self._record(SafetyEvent(t_s, "fault", frm, SafetyState.FAULT, joint, cause))
        elif kind not in self._stop_faults:
            self._stop_faults.add(kind)
            self._record(SafetyEvent(t_s, "fault", frm, frm, joint, cause))

    def _fault(self, t_s: float, cause: str, joint: str | None, *, always: bool = False) -> None:
        """Enter FAULT from IDLE or ACTIVE. In FAULT or ESTOP a fault is recorded the first
        time its kind (the cause up to its first ":") shows in that stop, so a cause that
        persists does not flood the log; ``always`` records every one (faults reported
        from outside, the operator's)."""
        kind = cause.split(":", 1)[0]
        state = self.state
        if state in (SafetyState.IDLE, SafetyState.ACTIVE):
            self._cause = cause
            self._stop_faults = {kind}
            self._transition(t_s, "fault", SafetyState.FAULT, cause, joint)
        elif always or kind not in self._stop_faults:
            self._stop_faults.add(kind)
            self._record(SafetyEvent(t_s, "fault", state, state, joint, cause))

    def _transition(
        self,
        t_s: float,
        kind: Literal["transition", "fault"],
        to: SafetyState,
        cause: str,
        joint: str | None,
    ) -> None:
        """Change state (the stop ramp starts when leaving ACTIVE) and record the event."""
        frm = self.state
        transition(self._s, self._k, float(_STATES.index(to)))
        self._record(SafetyEvent(t_s, kind, frm, to, joint, cause))

    def _record(self, event: SafetyEvent) -> None:
        """Append to the bounded history and to the pending queue ``drain_events`` empties."""
        self._history.append(event)
        if len(self._pending) >= PENDING_EVENTS_MAX:
            self._pending.popleft()
            self._dropped += 1
        self._pending.append(event)


def _as_float(x) -> float:
    """A reading as the state holds it; an integer too large for a float is infinite."""
    try:
        return float(x)
    except OverflowError:
        return math.inf if x > 0 else -math.inf
