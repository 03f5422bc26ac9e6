"""The supervisor's compiled stage: checks, shaping, the stop ramp, the limits' latching.

:func:`supervise` runs in every tick on the rig's state (:mod:`exo_core.rig.layout`). A
finding is a code, 4 * its key's index in :data:`FINDING_KEYS` + its kind, so findings
on one key share it (the log's "same fault still there" rule) and 0 is none; the stage
writes it, the value that failed and the limits that started acting into the state's
event slots, and :mod:`.events` turns them into sentences.
"""

import math

import numpy as np

from exo_core.rig import layout
from exo_core.rig.compiled import leaf, stage
from exo_core.rig.layout import K, S, fill
from exo_core.rig.safety.limits import SafetyLimits

LIMIT_REARM_S = 0.05
"""A joint's limits must all be inactive this long (s) before their next onset is logged
again, so a limit chattering on and off at the boundary logs once, not every other tick."""

TORQUE, ROM, VELOCITY, RATE = 1, 2, 4, 8  # the soft limits, as bits
JOINTS = ("hip", "knee")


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
        acted = TORQUE
    elif tau < -tau_max:
        tau = -tau_max
        acted = TORQUE
    if (theta > angle_max and tau > 0.0) or (theta < angle_min and tau < 0.0):
        tau = 0.0
        acted |= ROM
    if (omega > velocity_max and tau > 0.0) or (omega < -velocity_max and tau < 0.0):
        tau = 0.0
        acted |= VELOCITY
    step = tau - prev
    if step > step_max:
        tau = prev + step_max
        acted |= RATE
    elif step < -step_max:
        tau = prev - step_max
        acted |= RATE
    return tau, acted


_shape = leaf(_shape_active)

# What the supervisor checks, in the order it checks them: name, joint, unit.
FINDING_KEYS = (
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
    ("drive_timeout", None, "s"),
    ("drive_hip", "hip", ""),
    ("drive_knee", "knee", ""),
)
NONFINITE, IMPLAUSIBLE, STALLED = 1, 2, 3
ENC_KEY, LC_KEY, TIMEOUT_KEY, DRIVE_KEY = 8, 9, 12, 13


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
        K.DRIVE_TOL: math.inf if lim.actuator_tolerance_nm is None else lim.actuator_tolerance_nm,
        K.A_DRIVE: 1.0 - math.exp(-2.0 * math.pi * lim.actuator_bandwidth_hz * dt_s),
        # ceil so a ramp is never shorter than ramp_time_s; round first so 0.2/0.001 stays 200.
        K.RAMP_TICKS: max(
            1, round(ticks) if abs(ticks - round(ticks)) < 1e-9 else math.ceil(ticks)
        ),
        K.DAMPING: lim.damping_nm_s_rad if lim.stop_mode == "damping" else math.nan,
        K.REARM: max(1, round(LIMIT_REARM_S / dt_s)),
    }
    fill(k, values)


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
def _find_fault(s, k, u1, u2):
    """The first failed check on the frame in ``s`` and the command, as (code, the value
    that failed, what was expected of it); code 0: none."""
    values = (
        s[S.F_T], s[S.F_TH1], s[S.F_TH2], s[S.F_OM1], s[S.F_OM2], s[S.F_TI1], s[S.F_TI2],
        s[S.F_GRF], s[S.F_ENC_SEQ], s[S.F_LC_SEQ], u1, u2,
    )  # fmt: skip
    total = 0.0
    for v in values:
        total += v
    if total - total != 0.0:
        for key in range(len(values)):
            if values[key] - values[key] != 0.0:
                return 4 * key + NONFINITE, values[key], 0.0
        # Only finite values whose sum overflowed get here; the range checks judge them.
    bounds = (
        (k[K.PMIN1], k[K.PMAX1]), (k[K.PMIN2], k[K.PMAX2]), (-k[K.PVEL], k[K.PVEL]),
        (-k[K.PVEL], k[K.PVEL]), (-k[K.PTAU], k[K.PTAU]), (-k[K.PTAU], k[K.PTAU]),
        (k[K.PGRF_MIN], k[K.PGRF_MAX]),
    )  # fmt: skip
    for i in range(len(bounds)):
        lo, hi = bounds[i]
        if not lo <= values[i + 1] <= hi:
            return 4 * (i + 1) + IMPLAUSIBLE, values[i + 1], 0.0
    if s[S.ENC_STILL] >= k[K.STALE]:
        return 4 * ENC_KEY + STALLED, s[S.ENC_STILL], 0.0
    if s[S.LC_STILL] >= k[K.STALE]:
        return 4 * LC_KEY + STALLED, s[S.LC_STILL], 0.0
    # Control lost: the loop sent no command for longer than the drives' command timeout
    # and they cut their torque. A late tick alone is no fault (the drives hold the last
    # command meanwhile); only torque the supervisor was rendering can be lost, so IDLE
    # drives that timed out are simply off until the next activation re-arms them.
    if s[S.F_TIMED_OUT] != 0.0 and s[S.SAFETY] == layout.ACTIVE:
        return 4 * TIMEOUT_KEY + STALLED, s[S.F_T] - s[S.CMD_T], k[K.CMD_TIMEOUT]
    # A drive whose reported torque strays from what it was sent, frame after frame (or
    # reports no number at all: "not within" catches a NaN, "beyond" would not). An
    # infinite tolerance is a robot whose drives report nothing: no check.
    tol = k[K.DRIVE_TOL]
    for j in range(2):
        measured, expected = s[S.F_TM1 + j], s[S.PRED1 + j]
        if tol < math.inf and not abs(measured - expected) <= tol:
            # A drive that ignores its command cannot ramp down: only cutting its power can.
            s[S.POWER_OFF] = 1.0
            s[S.PRED1] = s[S.PRED2] = 0.0
            return 4 * (DRIVE_KEY + j) + STALLED, measured, expected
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
def supervise(s, k, u1, u2):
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
    if s[S.F_TIMED_OUT] != 0.0:  # drives that cut their torque produce none, as they report
        s[S.PRED1] = s[S.PRED2] = 0.0
    code, value, expected = _find_fault(s, k, u1, u2)
    s[S.CMD_T] = s[S.F_T]  # this tick sends a command, whatever it found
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
