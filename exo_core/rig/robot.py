"""The robot interface the controller talks to; a hardware driver would implement it too.

Frames are small frozen dataclasses of floats: they cross the 1 kHz tick, so they stay
cheap to build and safe to share with the threads that publish snapshots.
Index 1 is the hip, index 2 the knee; angle conventions are in :mod:`exo_core.model.kinematics`.
"""

from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True, slots=True)
class SensorFrame:
    """What the robot measures at one instant.

    t_s: robot clock (s). theta1/theta2: encoder angles (rad). omega1/omega2: joint
    velocities from filtered differentiation (rad/s). tau_int1/tau_int2: cuff load-cell
    interaction torques, positive when the robot pushes the leg towards positive angles
    (Nm). grf_n: insole vertical ground reaction force (N, >= 0, zero in swing).
    encoder_seq/loadcell_seq: sample counters the devices advance with every fresh
    sample, so a dead or frozen sensor shows as a counter that stops (a frozen value
    alone cannot be told from a leg held still).
    tau_motor1/tau_motor2: the torque the drives report producing (from motor current,
    Nm), so a drive that does not follow its command can be caught.
    drives_timed_out: the drives report that they disabled their torque because no
    command came within their command timeout (a CiA 402 drive's status word shows it).
    """

    t_s: float
    theta1: float
    theta2: float
    omega1: float
    omega2: float
    tau_int1: float
    tau_int2: float
    grf_n: float
    encoder_seq: int
    loadcell_seq: int
    tau_motor1: float = 0.0
    tau_motor2: float = 0.0
    drives_timed_out: bool = False


@dataclass(frozen=True, slots=True)
class CommandFrame:
    """Motor torque commands (Nm), positive towards positive joint angles."""

    tau1: float
    tau2: float


ZERO_COMMAND = CommandFrame(0.0, 0.0)


class RobotInterface(Protocol):
    """ros2_control-style hardware boundary: activate, then read and write every tick."""

    def activate(self) -> None: ...

    def deactivate(self) -> None: ...

    def read(self) -> SensorFrame: ...

    def write(self, command: CommandFrame) -> None: ...
