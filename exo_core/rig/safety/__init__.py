"""Safety supervisor: the last stage of every control tick before the motors.

Nothing reaches the robot without passing :func:`checks.supervise` (every tick of
:mod:`exo_core.rig.tick` calls it), so every guarantee about the torque on a person's
leg is made here, in one place:

- the output never exceeds the per-joint torque limits,
- it never changes by more than ``torque_rate_max * dt`` between ticks, in any state and
  through every transition (a torque step into a leg is itself a hazard),
- torque that pushes a joint further past its range-of-motion or velocity soft limit is
  removed (at the rate limit, for the reason above),
- non-finite or implausible readings, frozen sensors and lost control (drives that cut
  their torque for want of a command, a loop below half its rate: :mod:`.timing`) latch
  a FAULT, while a late tick is only counted; an e-stop latches ESTOP; both stop the
  controller's contribution on the very next call and only an explicit
  :meth:`SafetySupervisor.reset` leaves them.

States (CORC-style, with a stop reachable from any state)::

    IDLE --activate--> ACTIVE --deactivate--> IDLE
    any --fault--> FAULT (unless ESTOP)    any --estop--> ESTOP
    FAULT | ESTOP --reset (output finished ramping)--> IDLE

Joint index 1 is the hip, 2 the knee; torques are positive towards positive joint angles.
Angle conventions live in :mod:`exo_core.model.kinematics`.

The parts: :mod:`.limits` (what is enforced, validated), :mod:`.checks` (the compiled
stage: checks, shaping, stop ramp, latching, over the rig's state; it notes what it
found in the state's event slots), :mod:`.events` (states, events, their sentences and
the log), :mod:`.supervisor` (the view of that state: the operator's transitions, and
the log written from the event slots after each tick). Time never comes from a clock
here: events carry the frame's ``t_s`` or the caller's ``t_s``, so a recorded run
replays exactly.
"""

from exo_core.rig.safety.checks import LIMIT_REARM_S, predict_drives, supervise, transition
from exo_core.rig.safety.events import (
    EVENT_HISTORY_MAX,
    PENDING_EVENTS_MAX,
    SafetyEvent,
    SafetyState,
    SafetyTransitionError,
)
from exo_core.rig.safety.limits import (
    HIP_ACTUATOR_SATURATION_NM,
    KNEE_ACTUATOR_SATURATION_NM,
    SafetyLimits,
)
from exo_core.rig.safety.supervisor import SafetySupervisor

__all__ = [
    "EVENT_HISTORY_MAX",
    "HIP_ACTUATOR_SATURATION_NM",
    "KNEE_ACTUATOR_SATURATION_NM",
    "LIMIT_REARM_S",
    "PENDING_EVENTS_MAX",
    "SafetyEvent",
    "SafetyLimits",
    "SafetyState",
    "SafetySupervisor",
    "SafetyTransitionError",
    "predict_drives",
    "supervise",
    "transition",
]
