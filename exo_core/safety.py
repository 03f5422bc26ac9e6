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

``filter`` runs in every tick the rig does not run compiled (every tick in which it acts),
so it is plain float math on attributes cached in ``__init__``; strings and events are
only built on the rare paths (faults, limit onsets). :mod:`exo_core.tick_kernel` mirrors
its checks and shaping for the nominal ticks and hands back any tick in which it acts.
Time never comes from a clock here: events carry the frame's ``t_s`` or the caller's ``t_s``,
so a recorded run replays exactly.
"""

import math
from collections import deque
from dataclasses import dataclass
from enum import Enum
from typing import Literal

from exo_core.errors import ParameterError
from exo_core.robot import ZERO_COMMAND, CommandFrame, SensorFrame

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


def _nonfinite(x: float) -> bool:
    """True for NaN and +-inf; exact for ints of any size (no float conversion)."""
    return x - x != 0


_FRAME_FIELDS = (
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


class SafetySupervisor:
    """State machine and per-tick torque filter between the controller and the robot.

    Parameters
    ----------
    limits : SafetyLimits
        What to enforce.
    dt_s : float
        Tick period (s); the rate limit per tick is ``torque_rate_max * dt_s`` and the stop
        ramp lasts ``ceil(ramp_time_s / dt_s)`` ticks. Starts IDLE with zero output.
    """

    def __init__(self, limits: SafetyLimits, dt_s: float = 0.001):
        _require("dt_s", dt_s, 0.0, 1.0, "s")
        self._limits = limits
        self._dt_s = dt_s
        self._state = SafetyState.IDLE
        self._cause: str | None = None
        self._stop_faults: set[str] = set()  # kinds of fault recorded in this stop
        # Cached as plain floats: attribute lookups on one object are the cheapest path.
        self._tmax1, self._tmax2 = limits.hip_torque_max_nm, limits.knee_torque_max_nm
        self._step1 = limits.hip_torque_rate_max_nm_s * dt_s
        self._step2 = limits.knee_torque_rate_max_nm_s * dt_s
        self._vmax1, self._vmax2 = limits.hip_velocity_max_rad_s, limits.knee_velocity_max_rad_s
        self._amin1, self._amax1 = limits.hip_angle_min_rad, limits.hip_angle_max_rad
        self._amin2, self._amax2 = limits.knee_angle_min_rad, limits.knee_angle_max_rad
        self._pmin1 = limits.hip_angle_plausible_min_rad
        self._pmax1 = limits.hip_angle_plausible_max_rad
        self._pmin2 = limits.knee_angle_plausible_min_rad
        self._pmax2 = limits.knee_angle_plausible_max_rad
        self._pvel = limits.velocity_plausible_max_rad_s
        self._ptau = limits.loadcell_torque_plausible_max_nm
        self._pgrf_min, self._pgrf_max = limits.grf_plausible_min_n, limits.grf_plausible_max_n
        self._stale = limits.sensor_stale_frames
        self._overrun_s = limits.tick_overrun_max_s
        self._damping = limits.damping_nm_s_rad if limits.stop_mode == "damping" else None
        ticks = limits.ramp_time_s / dt_s
        # ceil so a ramp is never shorter than ramp_time_s; round first so 0.2/0.001 stays 200.
        self._ramp_ticks = max(
            1, round(ticks) if abs(ticks - round(ticks)) < 1e-9 else math.ceil(ticks)
        )
        self._ramp_left = 0
        self._ramp_from1 = self._ramp_from2 = 0.0
        self._out1 = self._out2 = 0.0
        self._last_output = ZERO_COMMAND
        self._enc_prev: int | None = None
        self._lc_prev: int | None = None
        self._enc_still = self._lc_still = 0
        self._t_s = 0.0
        self._fault_key_prev: str | None = None
        self._rearm_ticks = max(1, round(LIMIT_REARM_S / dt_s))
        self._latched = [0, 0]
        self._quiet = [0, 0]
        self._history: deque[SafetyEvent] = deque(maxlen=EVENT_HISTORY_MAX)
        self._drive_tol = limits.actuator_tolerance_nm
        self._drive_gain = 1.0 - math.exp(-2.0 * math.pi * limits.actuator_bandwidth_hz * dt_s)
        self._drive_pred1 = self._drive_pred2 = 0.0
        self.power_off_requested = False
        self._pending: deque[SafetyEvent] = deque()
        self._dropped = 0

    @property
    def limits(self) -> SafetyLimits:
        """The limits this supervisor enforces."""
        return self._limits

    @property
    def state(self) -> SafetyState:
        """Current state."""
        return self._state

    @property
    def last_output(self) -> CommandFrame:
        """The command returned by the latest ``filter`` call (Nm)."""
        return self._last_output

    @property
    def cause(self) -> str | None:
        """Why the supervisor is in FAULT or ESTOP (the first cause); None otherwise."""
        return self._cause

    @property
    def ramping(self) -> bool:
        """True while a stop ramp is still bringing the output to zero (reset is refused)."""
        return self._ramp_left > 0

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
        if self._state is not SafetyState.IDLE:
            hint = (
                f" (cause: {self._cause}); reset the e-stop or fault first"
                if self._state in (SafetyState.FAULT, SafetyState.ESTOP)
                else ""
            )
            raise SafetyTransitionError(f"activate refused: state is {self._state.name}{hint}")
        self._transition(t_s, "transition", SafetyState.ACTIVE, "activate", None)

    def deactivate(self, t_s: float) -> None:
        """ACTIVE -> IDLE: the output ramps to zero over ``ramp_time_s``."""
        if self._state is not SafetyState.ACTIVE:
            raise SafetyTransitionError(
                f"deactivate refused: state is {self._state.name}, not ACTIVE"
            )
        self._transition(t_s, "transition", SafetyState.IDLE, "deactivate", None)

    def estop(self, t_s: float, cause: str = "operator") -> None:
        """Any state -> ESTOP (latched); the next ``filter`` call already ignores the command.

        Pressing it again while in ESTOP changes nothing and keeps the first cause; the
        press is still logged (ESTOP -> ESTOP), since the safety log is the audit of what
        the operator did.
        """
        if self._state is SafetyState.ESTOP:
            state = SafetyState.ESTOP
            self._record(SafetyEvent(t_s, "transition", state, state, None, f"again: {cause}"))
            return
        self._cause = cause
        if self._state is not SafetyState.FAULT:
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
        if self._state not in (SafetyState.FAULT, SafetyState.ESTOP):
            raise SafetyTransitionError(
                f"reset refused: state is {self._state.name}; only FAULT or ESTOP are reset"
            )
        if self._ramp_left > 0:
            raise SafetyTransitionError(
                f"reset refused: output still ramping down, {self._ramp_left} ticks "
                f"({self._ramp_left * self._dt_s:.3f} s) left"
            )
        self._cause = None
        self.power_off_requested = False
        self._transition(t_s, "transition", SafetyState.IDLE, "reset", None)

    def filter(
        self, frame: SensorFrame, cmd: CommandFrame, *, tick_late_s: float = 0.0
    ) -> CommandFrame:
        """Return the torque command (Nm) that may go to the robot this tick.

        Parameters
        ----------
        frame : SensorFrame
            This tick's measurements; checked for non-finite and implausible values and
            frozen sample counters.
        cmd : CommandFrame
            The controller's request (Nm); used only in ACTIVE.
        tick_late_s : float
            How late this tick started against its deadline (s); above
            ``tick_overrun_max_s`` it is a FAULT.
        """
        t = frame.t_s
        th1, th2, om1, om2 = frame.theta1, frame.theta2, frame.omega1, frame.omega2
        ti1, ti2, grf = frame.tau_int1, frame.tau_int2, frame.grf_n
        enc, lc = frame.encoder_seq, frame.loadcell_seq
        tau1, tau2 = cmd.tau1, cmd.tau2
        # Counted on every tick, faulty or not, so a frozen sensor is never forgiven.
        if enc == self._enc_prev:
            self._enc_still += 1
        else:
            self._enc_prev, self._enc_still = enc, 0
        if lc == self._lc_prev:
            self._lc_still += 1
        else:
            self._lc_prev, self._lc_still = lc, 0
        # One sum carries any NaN or inf; only then is the slower field-by-field search paid.
        total = (
            t
            + th1
            + th2
            + om1
            + om2
            + ti1
            + ti2
            + grf
            + (enc - enc)
            + (lc - lc)
            + tau1
            + tau2
            + tick_late_s
        )
        found = self._find_nonfinite(frame, cmd, tick_late_s) if total - total != 0 else None
        if found is None and not (
            self._pmin1 <= th1 <= self._pmax1
            and self._pmin2 <= th2 <= self._pmax2
            and -self._pvel <= om1 <= self._pvel
            and -self._pvel <= om2 <= self._pvel
            and -self._ptau <= ti1 <= self._ptau
            and -self._ptau <= ti2 <= self._ptau
            and self._pgrf_min <= grf <= self._pgrf_max
            and self._enc_still < self._stale
            and self._lc_still < self._stale
            and tick_late_s <= self._overrun_s
        ):
            found = self._find_check_fault(frame, tick_late_s)
        if found is None and self._drive_tol is not None:
            found = self._check_drives(frame)
        if found is None:
            frame_ok = True
            self._t_s = t
            self._fault_key_prev = None
        else:
            frame_ok = False
            self._detected_fault(t, *found)

        if self._state is SafetyState.ACTIVE:
            out1, acted1 = _shape_active(
                tau1,
                self._out1,
                th1,
                om1,
                self._tmax1,
                self._amin1,
                self._amax1,
                self._vmax1,
                self._step1,
            )
            out2, acted2 = _shape_active(
                tau2,
                self._out2,
                th2,
                om2,
                self._tmax2,
                self._amin2,
                self._amax2,
                self._vmax2,
                self._step2,
            )
            latched = self._latched
            if acted1 or latched[0]:
                self._track_limits(0, acted1, t, th1, om1)
            if acted2 or latched[1]:
                self._track_limits(1, acted2, t, th2, om2)
        else:
            out1, out2 = self._stopped_output(om1, om2, frame_ok)
        # Frames are immutable, so a held output (zero after a stop, a saturated clamp) can
        # reuse the previous one instead of allocating on every tick.
        if out1 != self._out1 or out2 != self._out2:
            self._out1, self._out2 = out1, out2
            self._last_output = CommandFrame(out1, out2)
        if not self.power_off_requested:
            # What healthy drives will report next frame, from what leaves here now.
            k = self._drive_gain
            self._drive_pred1 += k * (out1 - self._drive_pred1)
            self._drive_pred2 += k * (out2 - self._drive_pred2)
        return self._last_output

    def coast(self) -> None:
        """A tick the loop missed (see ``Rig.coast``): the drives held the last output, so
        the torque they will report moves on toward it as if it had been sent again.
        Without this a drive lagging its command would read as one that does not follow
        it after every stall."""
        if not self.power_off_requested:
            k = self._drive_gain
            self._drive_pred1 += k * (self._out1 - self._drive_pred1)
            self._drive_pred2 += k * (self._out2 - self._drive_pred2)

    def _check_drives(self, frame: SensorFrame) -> tuple[str, str, str | None] | None:
        """A drive whose reported torque strays from its command, frame after frame."""
        err1 = frame.tau_motor1 - self._drive_pred1
        err2 = frame.tau_motor2 - self._drive_pred2
        tol = self._drive_tol
        if abs(err1) <= tol and abs(err2) <= tol:
            return None
        j, measured, expected = (
            (0, frame.tau_motor1, self._drive_pred1)
            if abs(err1) > tol
            else (1, frame.tau_motor2, self._drive_pred2)
        )
        # A drive that ignores its command cannot ramp down: only cutting its power can.
        self.power_off_requested = True
        self._drive_pred1 = self._drive_pred2 = 0.0
        joint = _JOINTS[j]
        return (
            f"drive_{joint}",
            f"{joint} drive does not follow its command: reports {measured:.1f} Nm, "
            f"expected {expected:.1f} Nm; drives powered off",
            joint,
        )

    def _stopped_output(self, om1: float, om2: float, frame_ok: bool) -> tuple[float, float]:
        """Output (Nm) outside ACTIVE: the linear stop ramp, then zero or rate-limited damping."""
        if self._ramp_left > 0:
            self._ramp_left -= 1
            # Scaling the start value by an exact tick fraction makes the ramp linear and
            # land exactly on zero, instead of accumulating rounding from repeated steps.
            k = self._ramp_left / self._ramp_ticks
            return self._ramp_from1 * k, self._ramp_from2 * k
        damping = self._damping
        if damping is None:
            return 0.0, 0.0
        # Damping on a velocity that failed the checks would act on garbage: aim for zero.
        want1 = -damping * om1 if frame_ok else 0.0
        want2 = -damping * om2 if frame_ok else 0.0
        prev1, prev2 = self._out1, self._out2
        tmax1, tmax2, step1, step2 = self._tmax1, self._tmax2, self._step1, self._step2
        want1 = min(tmax1, max(-tmax1, want1, prev1 - step1), prev1 + step1)
        want2 = min(tmax2, max(-tmax2, want2, prev2 - step2), prev2 + step2)
        return want1, want2

    def _find_nonfinite(
        self, frame: SensorFrame, cmd: CommandFrame, tick_late_s: float
    ) -> tuple[str, str, str | None] | None:
        """Name the first non-finite input as (key, cause, joint); None if all are finite."""
        for name, joint in _FRAME_FIELDS:
            if _nonfinite(getattr(frame, name)):
                return name, f"non-finite {name}", joint
        if _nonfinite(cmd.tau1):
            return "tau1", "non-finite tau1 (command)", "hip"
        if _nonfinite(cmd.tau2):
            return "tau2", "non-finite tau2 (command)", "knee"
        if _nonfinite(tick_late_s):
            return "tick_late_s", "non-finite tick_late_s", None
        # Only finite values whose sum overflowed get here; the range checks judge them.
        return None

    def _find_check_fault(
        self, frame: SensorFrame, tick_late_s: float
    ) -> tuple[str, str, str | None] | None:
        """Name the first failed plausibility, freshness or timing check as (key, cause, joint)."""
        bounds = (
            ("theta1", "hip", self._pmin1, self._pmax1, "rad"),
            ("theta2", "knee", self._pmin2, self._pmax2, "rad"),
            ("omega1", "hip", -self._pvel, self._pvel, "rad/s"),
            ("omega2", "knee", -self._pvel, self._pvel, "rad/s"),
            ("tau_int1", "hip", -self._ptau, self._ptau, "Nm"),
            ("tau_int2", "knee", -self._ptau, self._ptau, "Nm"),
            ("grf_n", None, self._pgrf_min, self._pgrf_max, "N"),
        )
        for name, joint, lo, hi, unit in bounds:
            value = getattr(frame, name)
            if not lo <= value <= hi:
                return (
                    name,
                    f"implausible {name} = {value:g} {unit} (plausible {lo:g}..{hi:g} {unit})",
                    joint,
                )
        if self._enc_still >= self._stale:
            return (
                "encoder_seq",
                f"frozen encoder_seq: not advanced for {self._enc_still} frames",
                None,
            )
        if self._lc_still >= self._stale:
            return (
                "loadcell_seq",
                f"frozen loadcell_seq: not advanced for {self._lc_still} frames",
                None,
            )
        if tick_late_s > self._overrun_s:
            return (
                "tick_late_s",
                f"tick overrun: {tick_late_s * 1e3:.1f} ms late "
                f"(limit {self._overrun_s * 1e3:.1f} ms)",
                None,
            )
        return None

    def _detected_fault(self, t_s: float, key: str, cause: str, joint: str | None) -> None:
        """Handle a fault found in ``filter``; a persisting one is logged once, not per tick.

        The event takes the frame's time (s), or the last good frame's if ``t_s`` is broken.
        """
        t = self._t_s if _nonfinite(t_s) else t_s
        if self._state in (SafetyState.IDLE, SafetyState.ACTIVE) or key != self._fault_key_prev:
            self._fault(t, cause, joint)
        self._fault_key_prev = key

    def _fault(self, t_s: float, cause: str, joint: str | None, *, always: bool = False) -> None:
        """Enter FAULT from IDLE or ACTIVE. In FAULT or ESTOP a fault the supervisor finds
        is recorded the first time its kind (the cause up to its first ":") shows in that
        stop, so a cause that persists (an overrun every tick) does not flood the log;
        ``always`` records every one (faults reported from outside, the operator's)."""
        kind = cause.split(":", 1)[0]
        if self._state in (SafetyState.IDLE, SafetyState.ACTIVE):
            self._cause = cause
            self._stop_faults = {kind}
            self._transition(t_s, "fault", SafetyState.FAULT, cause, joint)
        elif always or kind not in self._stop_faults:
            self._stop_faults.add(kind)
            self._record(SafetyEvent(t_s, "fault", self._state, self._state, joint, cause))

    def _transition(
        self,
        t_s: float,
        kind: Literal["transition", "fault"],
        to: SafetyState,
        cause: str,
        joint: str | None,
    ) -> None:
        """Change state, start the stop ramp when leaving ACTIVE, and record the event."""
        frm = self._state
        self._state = to
        if frm is SafetyState.ACTIVE:
            # Leaving ACTIVE starts the stop ramp from the last output; between stop states
            # the ramp simply continues, so a second stop never makes the ramp longer.
            self._ramp_from1, self._ramp_from2 = self._out1, self._out2
            nonzero = self._out1 != 0.0 or self._out2 != 0.0
            self._ramp_left = self._ramp_ticks if nonzero else 0
            self._latched = [0, 0]
            self._quiet = [0, 0]
        self._record(SafetyEvent(t_s, kind, frm, to, joint, cause))

    def _track_limits(self, j: int, acted: int, t_s: float, theta: float, omega: float) -> None:
        """Log limits that start acting on joint ``j``; re-arm after LIMIT_REARM_S quiet."""
        new = acted & ~self._latched[j]
        if new:
            joint = _JOINTS[j]
            n = j + 1
            lim = self._limits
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
                (
                    _RATE,
                    f"torque rate limit {getattr(lim, f'{joint}_torque_rate_max_nm_s'):g} Nm/s",
                ),
            )
            for bit, cause in described:
                if new & bit:
                    self._record(SafetyEvent(t_s, "limit", self._state, self._state, joint, cause))
        if acted:
            self._latched[j] |= acted
            self._quiet[j] = 0
        else:
            self._quiet[j] += 1
            if self._quiet[j] >= self._rearm_ticks:
                self._latched[j] = 0

    def _record(self, event: SafetyEvent) -> None:
        """Append to the bounded history and to the pending queue ``drain_events`` empties."""
        self._history.append(event)
        if len(self._pending) >= PENDING_EVENTS_MAX:
            self._pending.popleft()
            self._dropped += 1
        self._pending.append(event)
