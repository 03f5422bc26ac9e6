"""The supervisor's states and events, the sentences a finding of the compiled checks
is logged with, and the log itself."""

from collections import deque
from dataclasses import dataclass
from enum import Enum
from typing import Literal

from exo_core.rig.safety import checks
from exo_core.rig.safety.limits import SafetyLimits

EVENT_HISTORY_MAX = 1000
"""Events kept in :attr:`SafetySupervisor.events` for inspection."""
PENDING_EVENTS_MAX = 100_000
"""Undrained events kept for :meth:`SafetySupervisor.drain_events`; beyond it the oldest are
dropped and counted, so a caller that never drains cannot exhaust memory."""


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
    from_state/to_state show whether it changed the state), "limit" (a limit started
    acting on a joint) or "timing" (the loop's timing degraded or recovered, or a stall
    measured: never a change of state, see :mod:`.timing`). joint: "hip", "knee" or None
    when not joint-specific.
    cause: a sentence a person can act on.
    """

    t_s: float
    kind: Literal["transition", "fault", "limit", "timing"]
    from_state: SafetyState
    to_state: SafetyState
    joint: Literal["hip", "knee"] | None
    cause: str


def describe_finding(
    limits: SafetyLimits, code: int, value: float, expected: float
) -> tuple[str, str | None]:
    """A finding's sentence and joint, from its code (see :mod:`.checks`), the value
    that failed and, for a drive, the torque expected of it."""
    key, kind = divmod(code, 4)
    name, joint, unit = checks.FINDING_KEYS[key]
    if kind == checks.NONFINITE:
        return f"non-finite {name}{' (command)' if name in ('tau1', 'tau2') else ''}", joint
    if kind == checks.IMPLAUSIBLE:
        lo, hi = _plausible(limits, name)
        return f"implausible {name} = {value:g} {unit} (plausible {lo:g}..{hi:g} {unit})", joint
    if key in (checks.ENC_KEY, checks.LC_KEY):
        return f"frozen {name}: not advanced for {int(value)} frames", None
    if key == checks.TIMEOUT_KEY:
        return (
            f"no torque command for {value * 1e3:.0f} ms: drives disabled by their timeout "
            f"({expected * 1e3:.0f} ms)",
            None,
        )
    return (
        f"{joint} drive does not follow its command: reports {value:.1f} Nm, "
        f"expected {expected:.1f} Nm; drives powered off",
        joint,
    )


def _plausible(limits: SafetyLimits, name: str) -> tuple[float, float]:
    lim = limits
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


def limit_causes(limits: SafetyLimits, j: int, new: int, theta: float, omega: float) -> list[str]:
    """The sentences of the limits (``new``: checks' bits) that started acting on joint
    ``j`` at angle ``theta`` and velocity ``omega``."""
    joint, n, lim = checks.JOINTS[j], j + 1, limits
    described = (
        (checks.TORQUE, f"torque limit {getattr(lim, f'{joint}_torque_max_nm'):g} Nm"),
        (
            checks.ROM,
            f"range of motion: theta{n} = {theta:.3f} rad outside soft limits "
            f"{getattr(lim, f'{joint}_angle_min_rad'):g}.."
            f"{getattr(lim, f'{joint}_angle_max_rad'):g} rad",
        ),
        (
            checks.VELOCITY,
            f"velocity limit: omega{n} = {omega:.3f} rad/s beyond "
            f"{getattr(lim, f'{joint}_velocity_max_rad_s'):g} rad/s",
        ),
        (
            checks.RATE,
            f"torque rate limit {getattr(lim, f'{joint}_torque_rate_max_nm_s'):g} Nm/s",
        ),
    )
    return [cause for bit, cause in described if new & bit]


class SafetyLog:
    """The latest events (at most EVENT_HISTORY_MAX) and the ones not drained yet (at most
    PENDING_EVENTS_MAX: beyond it the oldest are dropped and counted, so a caller that
    never drains cannot exhaust memory)."""

    def __init__(self) -> None:
        self._history: deque[SafetyEvent] = deque(maxlen=EVENT_HISTORY_MAX)
        self._pending: deque[SafetyEvent] = deque()
        self.dropped = 0

    @property
    def events(self) -> tuple[SafetyEvent, ...]:
        return tuple(self._history)

    def record(self, event: SafetyEvent) -> None:
        self._history.append(event)
        if len(self._pending) >= PENDING_EVENTS_MAX:
            self._pending.popleft()
            self.dropped += 1
        self._pending.append(event)

    def drain(self) -> list[SafetyEvent]:
        drained = list(self._pending)
        self._pending.clear()
        return drained
