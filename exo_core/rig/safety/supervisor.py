"""The safety supervisor as an object: the view of its part of the rig's state.

The compiled stage (:mod:`.checks`) does the per-tick work; this class is what the rig
and the operator's actions use: the state machine's transitions (through the stage's
own :func:`~.checks.transition`), the log written from the tick's event slots, and
``filter`` for a supervisor used on its own.
"""

import dataclasses
import math
from typing import Literal

import numpy as np

from exo_core.errors import ParameterError, check_number
from exo_core.rig import layout
from exo_core.rig.layout import SCALARS, K, S, Slot, new_constants
from exo_core.rig.robot import CommandFrame, SensorFrame
from exo_core.rig.safety.checks import (
    JOINTS,
    predict_drives,
    safety_constants,
    supervise,
    transition,
)
from exo_core.rig.safety.events import (
    SafetyEvent,
    SafetyLog,
    SafetyState,
    SafetyTransitionError,
    describe_finding,
    limit_causes,
)
from exo_core.rig.safety.limits import SafetyLimits

_FRAME_FIELDS = tuple(f.name for f in dataclasses.fields(SensorFrame))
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
    drive_timeout_s : float, optional
        The drives' command timeout, which a frame's ``drives_timed_out`` reports passed
        (for the log's sentence); a rig's simulated robot sets it in the constants.
    """

    def __init__(
        self,
        limits: SafetyLimits,
        dt_s: float = 0.001,
        state: np.ndarray | None = None,
        constants: np.ndarray | None = None,
        drive_timeout_s: float | None = None,
    ):
        check_number("dt_s", dt_s, 0.0, 1.0, "s", open_low=True, open_high=True)
        self._limits = limits
        self._dt_s = dt_s
        self._s = np.zeros(SCALARS) if state is None else state
        self._k = new_constants(dt_s) if constants is None else constants
        s = self._s
        safety_constants(self._k, limits, dt_s)
        if drive_timeout_s is not None:
            check_number("drive_timeout_s", drive_timeout_s, 0.0, 1.0, "s", open_low=True)
            self._k[K.CMD_TIMEOUT] = drive_timeout_s
        s[S.SAFETY] = layout.IDLE
        s[S.ENC_PREV] = s[S.LC_PREV] = math.nan  # no frame seen yet
        s[S.CMD_T] = math.nan  # no command sent yet
        s[S.FAULT_KEY_PREV] = -1.0
        self._cause: str | None = None
        self._stop_faults: set[str] = set()  # kinds of fault recorded in this stop
        self._log = SafetyLog()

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
        return bool(self._s[S.RAMP_LEFT] > 0)

    power_off_requested = Slot(
        S.POWER_OFF, bool, doc="Whether a drive that does not follow its command had them cut."
    )

    @property
    def events(self) -> tuple[SafetyEvent, ...]:
        """The latest events, oldest first, at most ``EVENT_HISTORY_MAX``."""
        return self._log.events

    @property
    def dropped_event_count(self) -> int:
        """Events lost because ``drain_events`` was not called for ``PENDING_EVENTS_MAX``."""
        return self._log.dropped

    def drain_events(self) -> list[SafetyEvent]:
        """Return the events recorded since the previous drain, oldest first, and forget them."""
        return self._log.drain()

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
            self._log.record(SafetyEvent(t_s, "transition", state, state, None, f"again: {cause}"))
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

    def filter(self, frame: SensorFrame, cmd: CommandFrame) -> CommandFrame:
        """Return the torque command (Nm) that may go to the robot for ``frame`` and the
        controller's request ``cmd`` (used only in ACTIVE); what the rig's tick does, for
        a supervisor on its own. A frame whose drives report they timed out while ACTIVE
        is a FAULT: control was lost.
        """
        s = self._s
        # The frame slots are SensorFrame's fields, in its order.
        for slot, name in zip(range(S.F_T, S.F_TIMED_OUT + 1), _FRAME_FIELDS, strict=True):
            s[slot] = _as_float(getattr(frame, name))
        supervise(s, self._k, _as_float(cmd.tau1), _as_float(cmd.tau2))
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
            cause, joint = describe_finding(
                self._limits, code, float(s[S.EV_VALUE]), float(s[S.EV_EXPECTED])
            )
            self._found(float(s[S.EV_T]), _STATES[int(s[S.EV_FROM])], cause, joint)
        t = float(s[S.EV_T])
        for j in range(2):
            new = int(s[S.EV_LIMIT1 + j])
            if new:
                theta, omega = float(s[S.EV_TH1 + j]), float(s[S.EV_OM1 + j])
                for cause in limit_causes(self._limits, j, new, theta, omega):
                    state = self.state
                    self._log.record(SafetyEvent(t, "limit", state, state, JOINTS[j], cause))

    def _found(self, t_s: float, frm: SafetyState, cause: str, joint: str | None) -> None:
        """Log a fault the tick found (and, from IDLE or ACTIVE, its move to FAULT)."""
        kind = cause.split(":", 1)[0]
        if frm in (SafetyState.IDLE, SafetyState.ACTIVE):
            self._cause = cause
            self._stop_faults = {kind}
            self._log.record(SafetyEvent(t_s, "fault", frm, SafetyState.FAULT, joint, cause))
        elif kind not in self._stop_faults:
            self._stop_faults.add(kind)
            self._log.record(SafetyEvent(t_s, "fault", frm, frm, joint, cause))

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
            self._log.record(SafetyEvent(t_s, "fault", state, state, joint, cause))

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
        self._log.record(SafetyEvent(t_s, kind, frm, to, joint, cause))


def _as_float(x) -> float:
    """A reading as the state holds it; an integer too large for a float is infinite."""
    try:
        return float(x)
    except OverflowError:
        return math.inf if x > 0 else -math.inf
