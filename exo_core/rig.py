"""The rig: simulated robot, controller and safety supervisor, ticked together at 1 kHz.

One tick is ros2_control's read / update / write split with the safety layer in between
(architecture §3)::

    frame = robot.read()
    cmd = controller.update(t, dt, frame)
    cmd = safety.filter(frame, cmd, tick_late_s=...)
    robot.write(cmd)
    robot.step(dt)

Nothing reaches the robot except through ``safety.filter``. Each tick publishes an
immutable :class:`Snapshot` that other threads may read while the next tick runs.
"""

import dataclasses
import math
from dataclasses import dataclass, field
from typing import NamedTuple

from exo_core import kinematics
from exo_core.body import PAPER_SUBJECT, LegModel
from exo_core.controller import ControllerParameters, WorldController
from exo_core.environments import PRESETS, Environment
from exo_core.errors import ParameterError
from exo_core.gait import SPEED_MAX_M_S, SPEED_MIN_M_S, normal_gait
from exo_core.plant import FAULT_KINDS, ExoParameters, SimulatedRobot
from exo_core.robot import ZERO_COMMAND
from exo_core.safety import SafetyLimits, SafetyState, SafetySupervisor, SafetyTransitionError
from exo_core.subject import SubjectParameters

__all__ = ["FAULT_KINDS", "Rig", "RigConfig", "Snapshot"]

# Below 70 % support the ground reaction's joint torques at the (fixed) hip's leg exceed
# what the actuators can cancel within their render limit, and the simulated leg is
# pushed past its range (measured: 0.6 faults within seconds in Earth, Jupiter and honey;
# 0.7 walks on). A rig on this robot refuses less support.
BODY_WEIGHT_SUPPORT_RANGE = (0.7, 1.0)


@dataclass(frozen=True)
class RigConfig:
    """Everything that defines a simulated session; the defaults are the console's.

    ``parameter_mismatch`` is the controller's identification error: its estimates of
    the leg's and the frame's mass moments and inertias are off by this fraction, with
    alternating signs so that no error cancels another.
    """

    seed: int = 0
    dt_s: float = 0.001
    leg: LegModel = PAPER_SUBJECT
    world: str = "earth"
    walking_speed_m_s: float = 2.0 / 3.6
    body_weight_support: float = 0.9
    parameter_mismatch: float = 0.03
    exo: ExoParameters = field(default_factory=ExoParameters)
    subject: SubjectParameters = field(default_factory=SubjectParameters)
    controller: ControllerParameters = field(default_factory=ControllerParameters)
    limits: SafetyLimits = field(default_factory=SafetyLimits)

    def __post_init__(self) -> None:
        if not 0.0 <= self.parameter_mismatch <= 0.5:
            raise ParameterError("parameter_mismatch", "must be in [0, 0.5]")
        if self.world not in PRESETS:
            raise ParameterError("world", f"unknown preset {self.world!r}")
        _check_support(self.body_weight_support)


def _check_support(fraction: float) -> None:
    low, high = BODY_WEIGHT_SUPPORT_RANGE
    if not (isinstance(fraction, int | float) and low <= fraction <= high):
        raise ParameterError(
            "body_weight_support",
            f"must be in [{low:g}, {high:g}], got {fraction!r}: with less support the "
            "ground reaction's torques exceed what the actuators can cancel",
        )


class Snapshot(NamedTuple):
    """One tick's state for the console. Angles rad, torques Nm, positions m, time s.

    Pairs are (hip, knee); positions (x forward, y up) relative to the hip.
    ``gravity``, ``buoyancy`` and ``drag`` are the world's parts as rendered (G*, B*, D*).
    Immutable like the frames; a named tuple because one is built every tick, and that
    costs a quarter of a frozen dataclass's construction.
    """

    t_s: float
    walking: bool
    environment: str
    blend: float
    gait_phase: float
    theta: tuple[float, float]
    omega: tuple[float, float]
    ankle_target_m: tuple[float, float]
    ankle_actual_m: tuple[float, float]
    tau_int: tuple[float, float]
    tau_ref: tuple[float, float]
    tau_motor: tuple[float, float]
    tau_muscle: tuple[float, float]
    gravity: tuple[float, float]
    buoyancy: tuple[float, float]
    drag: tuple[float, float]
    grf_n: float
    render_limited: bool
    safety_state: str
    safety_cause: str | None

    def to_dict(self) -> dict:
        return self._asdict()


def ideal_config(**overrides) -> RigConfig:
    """Perfect sensing, no lag, exact estimates and an ideal transmission.

    What is left between the subject's muscle torque and Eq. 2 is then the controller's
    algebra (Eqs. 5-6) and one tick of sensing delay, so the check ticks at 2 kHz.
    """
    exo = ExoParameters(
        transparent=True,
        loadcell_noise_nm=0.0,
        loadcell_bias_hip_nm=0.0,
        loadcell_bias_knee_nm=0.0,
        insole_noise_n=0.0,
        encoder_counts_per_rev=2**48,
        actuator_bandwidth_hz=1e9,
        velocity_filter_hz=1e9,
    )
    controller = ControllerParameters(
        torque_kp=0.0,
        torque_kd_s=0.0,
        actuator_bandwidth_hz=1e9,
        grf_filter_hz=1e9,
        coulomb_hip_nm=0.0,
        coulomb_knee_nm=0.0,
        viscous_hip_nm_s_rad=0.0,
        viscous_knee_nm_s_rad=0.0,
        cuff_stiffness_hip_nm_rad=math.inf,
        cuff_stiffness_knee_nm_rad=math.inf,
    )
    return dataclasses.replace(
        RigConfig(exo=exo, controller=controller, parameter_mismatch=0.0, dt_s=0.0005),
        **overrides,
    )


def _mismatched(leg: LegModel, fraction: float) -> LegModel:
    up, down = 1.0 + fraction, 1.0 - fraction
    return dataclasses.replace(
        leg,
        name=f"{leg.name} (estimate)",
        x1=leg.x1 * up,
        x2=leg.x2 * down,
        j1=leg.j1 * up,
        j2=leg.j2 * down,
        r1=leg.r1 * up,
        r2=leg.r2 * down,
    )


class Rig:
    """A simulated exoskeleton session under control; see the module docstring."""

    def __init__(self, config: RigConfig = RigConfig()):
        self.config = config
        self.dt_s = config.dt_s
        gait = normal_gait(config.walking_speed_m_s, 1.746)
        self.robot = SimulatedRobot(
            config.leg,
            gait,
            config.exo,
            config.subject,
            config.seed,
            config.dt_s,
            config.body_weight_support,
        )
        estimate = _mismatched(config.leg, config.parameter_mismatch)
        true_links = self.robot.links
        links_estimate = dataclasses.replace(
            true_links,
            x1=true_links.x1 * (1 - config.parameter_mismatch),
            x2=true_links.x2 * (1 + config.parameter_mismatch),
        )
        self.estimated_leg = estimate
        self.controller = WorldController(
            estimate, links_estimate, config.controller, world=PRESETS[config.world]
        )
        self.safety = SafetySupervisor(config.limits, config.dt_s)
        self.last_command = ZERO_COMMAND
        self.snapshot = self._snapshot()

    # -- operator actions ----------------------------------------------------------

    @property
    def t_s(self) -> float:
        return self.robot.t_s

    @property
    def world(self) -> Environment:
        return self.controller.world

    @property
    def walking(self) -> bool:
        return self.robot.subject.walking

    def start_walking(self) -> None:
        """Enable the drives and the rendering; the subject starts to walk."""
        self.safety.activate(self.t_s)  # refuses from FAULT or ESTOP
        self.robot.activate()
        self.controller.engage(self.t_s)
        self.robot.subject.walking = True

    def stop_walking(self) -> None:
        """The subject stops; the torque ramps to zero and the drives stay powered."""
        self.robot.subject.walking = False
        if self.safety.state is SafetyState.ACTIVE:
            self.safety.deactivate(self.t_s)

    def set_world(self, env: Environment) -> None:
        self.controller.set_world(env, self.t_s)

    def estop(self, cause: str = "operator") -> None:
        self.safety.estop(self.t_s, cause)
        self.robot.subject.walking = False

    def reset(self) -> None:
        """Leave FAULT or ESTOP (see SafetySupervisor.reset); refused while a simulated
        fault is still injected, since the drives would be re-armed onto it."""
        if self.robot.faults:
            kinds = ", ".join(sorted({kind for kind, _ in self.robot.faults}))
            raise SafetyTransitionError(
                f"reset refused: simulated faults still injected ({kinds}); clear them first"
            )
        self.safety.reset(self.t_s)

    def set_walking_speed(self, speed_m_s: float) -> None:
        if not (isinstance(speed_m_s, int | float) and SPEED_MIN_M_S <= speed_m_s <= SPEED_MAX_M_S):
            raise ParameterError(
                "walking_speed_m_s",
                f"must be in [{SPEED_MIN_M_S}, {SPEED_MAX_M_S}] m/s, got {speed_m_s!r}",
            )
        self.robot.subject.set_stride_time(normal_gait(speed_m_s, 1.746).stride_time_s)

    def set_body_weight_support(self, fraction: float) -> None:
        _check_support(fraction)
        self.robot.set_body_weight_support(fraction)

    def inject_fault(self, kind: str, joint: str, value: float | None = None) -> None:
        self.robot.inject_fault(kind, joint, value)

    def clear_faults(self) -> None:
        self.robot.clear_faults()

    # -- the tick ------------------------------------------------------------------

    def tick(self, tick_late_s: float = 0.0) -> Snapshot:
        robot, safety = self.robot, self.safety
        frame = robot.read()
        cmd = self.controller.update(frame.t_s, self.dt_s, frame)
        cmd = safety.filter(frame, cmd, tick_late_s=tick_late_s)
        if safety.power_off_requested and robot.active:
            robot.deactivate()
        robot.write(cmd)
        robot.step(self.dt_s)
        self.last_command = cmd
        self.snapshot = self._snapshot()
        return self.snapshot

    def _snapshot(self) -> Snapshot:
        robot, c = self.robot, self.controller
        truth, subject, frame = robot.truth, robot.subject, robot.read()
        leg = self.config.leg
        ref = subject.target
        l1, l2 = leg.thigh_length_m, leg.shank_length_m
        return Snapshot(
            t_s=truth.t_s,
            walking=subject.walking,
            environment=c.world.slug,
            blend=c.blend,
            gait_phase=subject.phase,
            theta=(truth.theta1, truth.theta2),
            omega=(truth.omega1, truth.omega2),
            ankle_target_m=kinematics.ankle_position(l1, l2, ref[0], ref[1]),
            ankle_actual_m=kinematics.ankle_position(l1, l2, truth.theta1, truth.theta2),
            tau_int=(frame.tau_int1, frame.tau_int2),
            tau_ref=c.tau_ref,
            tau_motor=(truth.tau_motor1, truth.tau_motor2),
            tau_muscle=(truth.tau_muscle1, truth.tau_muscle2),
            gravity=c.gravity,
            buoyancy=c.buoyancy,
            drag=c.drag,
            grf_n=frame.grf_n,
            render_limited=c.limited,
            safety_state=self.safety.state.name,
            safety_cause=self.safety.cause,
        )
