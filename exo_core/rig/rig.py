"""The rig: simulated robot, controller and safety supervisor, ticked together at 1 kHz.

Every tick is :func:`exo_core.rig.tick.tick`, compiled, on the rig's state (one float array,
laid out by :mod:`exo_core.rig.layout`): controller, supervisor, write, plant, with nothing
reaching the robot except through the supervisor (docs/architecture.md, "The tick").
``robot``, ``controller`` and ``safety`` are views of that state: what they show is the
latest tick's, and they are changed through the rig's methods (operator actions).
:attr:`Rig.snapshot` is the latest tick's state for the console, immutable.
"""

import dataclasses
import math
import operator
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from exo_core.errors import ParameterError, check_number
from exo_core.model import kinematics
from exo_core.model.body import PAPER_SUBJECT, LegModel, LinkInertia
from exo_core.model.environments import PRESETS, World
from exo_core.model.gait import SPEED_MAX_M_S, SPEED_MIN_M_S, normal_gait
from exo_core.model.population import anthropometric_estimate
from exo_core.rig.compiled import LEG_DTYPE, leg_record
from exo_core.rig.controller import ControllerParameters, FrictionEstimate, WorldController
from exo_core.rig.layout import (
    EST_LEG,
    EST_LINKS,
    TRUE_LEG,
    TRUE_LINKS,
    K,
    S,
    Slot,
    new_constants,
    state_size,
)
from exo_core.rig.plant import (
    FAULT_KINDS,
    NOISE_PER_TICK,
    ExoParameters,
    PlantTruth,
    SimulatedRobot,
    deactivate,
    truth_of,
)
from exo_core.rig.robot import CommandFrame
from exo_core.rig.safety import (
    SafetyEvent,
    SafetyLimits,
    SafetyState,
    SafetySupervisor,
    SafetyTransitionError,
    transition,
)
from exo_core.rig.subject import SubjectParameters, history_cap
from exo_core.rig.tick import coast as _coast
from exo_core.rig.tick import tick as _tick

__all__ = ["FAULT_KINDS", "PUBLISHED_FIELDS", "Rig", "RigConfig", "Snapshot"]

# What Rig.published gives, in order (pairs hip, knee): the console's numbers of a tick,
# and the slot of the state each comes from.
_PUBLISHED_SLOTS = {
    "t_s": S.T,
    "theta_hip": S.TH1,
    "theta_knee": S.TH2,
    "omega_hip": S.OM1,
    "omega_knee": S.OM2,
    "target_hip": S.TGT0,
    "target_knee": S.TGT1,
    "tau_int_hip": S.F_TI1,
    "tau_int_knee": S.F_TI2,
    "tau_ref_hip": S.REF1,
    "tau_ref_knee": S.REF2,
    "tau_motor_hip": S.MOTOR1,
    "tau_motor_knee": S.MOTOR2,
    "tau_muscle_hip": S.MUSCLE1,
    "tau_muscle_knee": S.MUSCLE2,
    "gravity_hip": S.GRAV1,
    "gravity_knee": S.GRAV2,
    "buoyancy_hip": S.BUOY1,
    "buoyancy_knee": S.BUOY2,
    "drag_hip": S.DRAG1,
    "drag_knee": S.DRAG2,
    "air_hip": S.AIR1,
    "air_knee": S.AIR2,
    "grf_hip": S.GRFT1,
    "grf_knee": S.GRFT2,
    "grf_n": S.F_GRF,
    "render_limited": S.LIMITED,
    "blend": S.BLEND,
    "gait_phase": S.PHASE,
}
PUBLISHED_FIELDS = tuple(_PUBLISHED_SLOTS)

# With the hip held, the controller cancels the ground reaction's joint torques (Eq. 6).
# Below 83 % support that alone comes within 10 % of the render limit's soft bend at
# every speed (exo_core.rig.feasibility; a test holds the floor to it), so even the
# transparent robot would clip; below 70 % the simulated leg is pushed past its range
# (measured at 0.6). A rig on this robot refuses less than 85 %.
BODY_WEIGHT_SUPPORT_RANGE = (0.85, 1.0)


@dataclass(frozen=True)
class RigConfig:
    """Everything that defines a simulated session; the defaults are the console's.

    ``leg`` is the subject's true leg; ``estimate`` the controller's belief of it: by
    default the anthropometric one (de Leva's table at the leg's body mass, stature and
    segment lengths, :func:`exo_core.model.population.anthropometric_estimate`), the
    estimate a calibration replaces. The frame's links are known (its design).
    """

    seed: int = 0
    dt_s: float = 0.001
    leg: LegModel = PAPER_SUBJECT
    estimate: LegModel | None = None
    world: str = "earth"
    walking_speed_m_s: float = 2.0 / 3.6
    body_weight_support: float = 0.9
    exo: ExoParameters = field(default_factory=ExoParameters)
    subject: SubjectParameters = field(default_factory=SubjectParameters)
    controller: ControllerParameters = field(default_factory=ControllerParameters)
    limits: SafetyLimits = field(default_factory=SafetyLimits)

    def __post_init__(self) -> None:
        if self.world not in PRESETS:
            raise ParameterError("world", f"unknown preset {self.world!r}")
        check_support(self.body_weight_support)


def check_walking_speed(speed_m_s: float) -> None:
    """ParameterError unless ``speed_m_s`` is a walking speed the rig takes."""
    check_number("walking_speed_m_s", speed_m_s, SPEED_MIN_M_S, SPEED_MAX_M_S, "m/s")


def check_support(fraction: float) -> None:
    """ParameterError unless ``fraction`` is a body-weight support the rig takes."""
    check_number(
        "body_weight_support",
        fraction,
        *BODY_WEIGHT_SUPPORT_RANGE,
        why=": with less support the ground reaction's torques exceed what the actuators "
        "can cancel",
    )


class Snapshot(NamedTuple):
    """One tick's state for the console. Angles rad, torques Nm, positions m, time s.

    Pairs are (hip, knee); positions (x forward, y up) relative to the hip.
    ``gravity``, ``buoyancy`` and ``drag`` are the world's parts as rendered (G*, B*, D*);
    ``air`` the leg's own weight and air drag the robot cancels (W), ``grf`` the ground
    reaction's joint torques it cancels: ``tau_ref = air - (gravity + buoyancy + drag) -
    grf``, less whatever the soft limit cut.
    Immutable like the frames; a named tuple because the server builds one every tick,
    and that costs a quarter of a frozen dataclass's construction.
    """

    t_s: float
    walking: bool
    environment: str
    intensity: float  # of the world rendered (the target of a blend in progress), 0..1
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
    air: tuple[float, float]
    grf: tuple[float, float]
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
        velocity_lead_s=0.0,
    )
    config = dataclasses.replace(
        RigConfig(exo=exo, controller=controller, dt_s=0.0005), **overrides
    )
    if "estimate" not in overrides:
        config = dataclasses.replace(config, estimate=config.leg)
    return config


def controller_estimates(config: RigConfig) -> tuple[LegModel, LinkInertia]:
    """The controller's estimates of the leg (``config.estimate``, by default the
    anthropometric one) and of the frame's links (its design's, exact)."""
    leg = config.leg
    estimate = config.estimate or anthropometric_estimate(
        leg.body_mass_kg, leg.stature_m, (leg.thigh_length_m, leg.shank_length_m)
    )
    return estimate, config.exo.links(leg.thigh_length_m, leg.shank_length_m)


class Rig:
    """A simulated exoskeleton session under control; see the module docstring.

    ``state`` and ``noise``: where the rig's state and its block of sensor noise live (a
    row of a batch, say); by default arrays of its own.
    """

    def __init__(
        self,
        config: RigConfig = RigConfig(),
        state: np.ndarray | None = None,
        noise: np.ndarray | None = None,
    ):
        self.config = config
        self.dt_s = config.dt_s
        size = state_size(history_cap(config.subject, config.dt_s))
        if state is None:
            state = np.zeros(size)
        elif state.shape != (size,):
            raise ValueError(f"a rig's state has {size} numbers, got {state.shape}")
        self._s = s = state
        self._k = k = new_constants(config.dt_s)
        gait = normal_gait(config.walking_speed_m_s, config.leg.stature_m)
        self._robot = SimulatedRobot(
            s,
            k,
            config.leg,
            gait,
            config.exo,
            config.subject,
            config.seed,
            config.dt_s,
            config.body_weight_support,
            noise,
        )
        estimate, links_estimate = controller_estimates(config)
        self.estimated_leg = estimate
        self._controller = WorldController(
            s,
            k,
            estimate,
            links_estimate,
            config.dt_s,
            config.controller,
            world=PRESETS[config.world],
        )
        self._safety = SafetySupervisor(config.limits, config.dt_s, s, k)
        self.legs = np.zeros(4, LEG_DTYPE)
        for row, leg in (
            (TRUE_LEG, config.leg),
            (TRUE_LINKS, self._robot.links),
            (EST_LEG, estimate),
            (EST_LINKS, links_estimate),
        ):
            self.legs[row] = leg_record(leg)
        # The frames' shank lengths are the leg's (the links record only the thigh's).
        self.legs[TRUE_LINKS]["shank_length_m"] = config.leg.shank_length_m
        self.legs[EST_LINKS]["shank_length_m"] = estimate.shank_length_m
        self._refill_at = len(self._robot.noise) - NOISE_PER_TICK
        self._snapshot: Snapshot | None = None  # built on first read after each tick
        self._compile()

    def _compile(self) -> None:
        """Compile (or load from the cache) now, not in the first tick or the first
        operator action: that takes from a tenth of a second to many, far past a tick's
        deadline. Each compiled function the rig calls runs once, on a copy of the state."""
        s, noise = self._s.copy(), self._robot.noise.copy()
        _tick(s, self._k, self.legs, noise)
        _coast(s, self._k, self.legs, noise)
        transition(s, self._k, s[S.SAFETY])
        deactivate(s)

    @property
    def state(self) -> np.ndarray:
        """The rig's state (read-only by convention: change it through the methods)."""
        return self._s

    @property
    def constants(self) -> np.ndarray:
        return self._k

    # -- the views -------------------------------------------------------------------

    @property
    def robot(self) -> SimulatedRobot:
        return self._robot

    @property
    def controller(self) -> WorldController:
        return self._controller

    @property
    def safety(self) -> SafetySupervisor:
        return self._safety

    t_s = Slot(S.T, doc="The robot's clock (s).")

    @property
    def world(self) -> World:
        return self._controller.world

    @property
    def walking(self) -> bool:
        return self._robot.subject.walking

    @property
    def body_weight_support(self) -> float:
        return self._robot.body_weight_support

    strides_completed = Slot(S.STRIDES, int, doc="Strides completed since the start.")

    @property
    def truth(self) -> PlantTruth:
        return truth_of(self._s)

    @property
    def last_command(self) -> CommandFrame:
        """What the supervisor let through to the robot in the latest tick (Nm)."""
        return self._safety.last_output

    @property
    def safety_state(self) -> tuple[SafetyState, str | None]:
        """The supervisor's state and cause."""
        return self._safety.state, self._safety.cause

    def drain_safety_events(self) -> list[SafetyEvent]:
        """The supervisor's undrained events."""
        return self._safety.drain_events()

    # -- operator actions ----------------------------------------------------------

    def start_walking(self) -> None:
        """Enable the drives and the rendering; the subject starts to walk."""
        self._safety.activate(self.t_s)  # refuses from FAULT or ESTOP
        self._robot.activate()
        self._controller.engage(self.t_s)
        self._robot.subject.walking = True

    def stop_walking(self) -> None:
        """The subject stops; the torque ramps to zero and the drives stay powered."""
        self._robot.subject.walking = False
        if self._safety.state is SafetyState.ACTIVE:
            self._safety.deactivate(self.t_s)

    def set_world(self, env: World) -> None:
        self._controller.set_world(env, self.t_s)

    def estop(self, cause: str = "operator") -> None:
        self._safety.estop(self.t_s, cause)
        self._robot.subject.walking = False

    def lose_control(self, cause: str) -> None:
        """The loop found it can no longer control the robot (see
        :mod:`exo_core.rig.safety.timing`): while rendering, a protective stop (FAULT);
        standing or stopped, there is no torque to lose."""
        if self._safety.state is SafetyState.ACTIVE:
            self._safety.fault(self.t_s, cause)

    def reset(self) -> None:
        """Leave FAULT or ESTOP (see SafetySupervisor.reset); refused while a simulated
        fault is still injected, since the drives would be re-armed onto it. The subject
        stands afterwards: IDLE renders nothing, so walking on would be walking unaided
        (start walking again to go on)."""
        if self._robot.faults:
            kinds = ", ".join(sorted({kind for kind, _ in self._robot.faults}))
            raise SafetyTransitionError(
                f"reset refused: simulated faults still injected ({kinds}); clear them first"
            )
        self._safety.reset(self.t_s)
        self._robot.subject.walking = False

    def set_walking_speed(self, speed_m_s: float) -> None:
        check_walking_speed(speed_m_s)
        stride_time_s = normal_gait(speed_m_s, self.config.leg.stature_m).stride_time_s
        self._robot.subject.set_stride_time(stride_time_s)

    def set_body_weight_support(self, fraction: float) -> None:
        check_support(fraction)
        self._robot.set_body_weight_support(fraction)

    def inject_fault(self, kind: str, joint: str, value: float | None = None) -> None:
        self._robot.inject_fault(kind, joint, value)

    # -- calibration -------------------------------------------------------------------

    def hold_postures(self) -> None:
        """Enter posture control for a calibration (see :mod:`exo_core.calibration`):
        the drives are enabled, the torque fades in and the robot holds the leg where
        it is until :meth:`set_pose` moves it; relaxing the subject is the routine's
        next step. Refused from FAULT or ESTOP, and while the subject walks or has not
        come to a stop."""
        if self.walking or self._robot.subject.cadence > 0.0:
            raise SafetyTransitionError("posture control needs the subject standing still")
        s = self._s
        s[S.POSE1] = s[S.F_TH1] - s[S.F_TI1] / self._k[K.EST_K1]
        s[S.POSE2] = s[S.F_TH2] - s[S.F_TI2] / self._k[K.EST_K2]
        s[S.POSE_VEL1] = s[S.POSE_VEL2] = 0.0
        if self._safety.state is not SafetyState.ACTIVE:  # standing with the drives on: on
            self._safety.activate(self.t_s)
        self._robot.activate()
        self._controller.engage(self.t_s)
        s[S.POSTURE] = 1.0

    def set_pose(self, pose: tuple[float, float], velocity: tuple[float, float]) -> None:
        """The leg's target pose (rad) and velocity (rad/s) under posture control."""
        s = self._s
        s[S.POSE1], s[S.POSE2] = pose
        s[S.POSE_VEL1], s[S.POSE_VEL2] = velocity

    def release_postures(self) -> None:
        """Leave posture control: the subject takes its leg back (stands), the torque
        ramps to zero, and the next start renders the world again."""
        self._robot.subject.relaxed = False
        if self._safety.state is SafetyState.ACTIVE:
            self._safety.deactivate(self.t_s)
        self._s[S.POSTURE] = 0.0

    @property
    def holding_postures(self) -> bool:
        return bool(self._s[S.POSTURE])

    def use_estimate(self, leg: LegModel, friction: FrictionEstimate | None = None) -> None:
        """Render with ``leg`` as the controller's estimate of the subject's leg (and,
        given, the frame's friction): what a calibration identified. Between ticks."""
        self.estimated_leg = leg
        self.legs[EST_LEG] = leg_record(leg)
        self.legs[EST_LEG]["shank_length_m"] = leg.shank_length_m
        if friction is not None:
            k = self._k
            k[K.EST_COUL1], k[K.EST_COUL2] = friction.coulomb_nm
            k[K.EST_VISC1], k[K.EST_VISC2] = friction.viscous_nm_s_rad

    def clear_faults(self) -> None:
        self._robot.clear_faults()

    # -- the tick ------------------------------------------------------------------

    def tick(self) -> None:
        """Read, control, supervise, write, step: one tick of ``dt_s``."""
        self._snapshot = None
        s = self._s
        if s[_NOISE_AT] > self._refill_at:
            self._robot.refill_noise()
        _tick(s, self._k, self.legs, self._robot.noise)
        if s[_EVENT]:
            self._safety.take_events()

    def coast(self, ticks: int) -> None:
        """Advance ``ticks`` ticks with no controller and no fresh command: what the robot
        and the subject go through while the control loop is stalled (the drives hold
        their command for at most their timeout, then disable their torque)."""
        self._snapshot = None
        s = self._s
        for _ in range(ticks):
            if s[_NOISE_AT] > self._refill_at:
                self._robot.refill_noise()
            _coast(s, self._k, self.legs, self._robot.noise)

    @property
    def drives_on(self) -> bool:
        """Whether the drives are powered."""
        return self._robot.active

    @property
    def drives_timed_out(self) -> bool:
        """Whether the drives disabled their torque for want of a fresh command."""
        return self._robot.command_timed_out

    def published(self) -> tuple:
        """The latest tick's numbers for the console as one flat tuple (the order of
        :data:`PUBLISHED_FIELDS`), without building a :class:`Snapshot`: what the rig
        process writes into shared memory every tick."""
        return _PUBLISHED(self._s[:_SCALARS].tolist())

    @property
    def snapshot(self) -> Snapshot:
        """The latest tick's numbers for the console, with the world and safety state as
        they are when it is first read (built once per tick, on demand; the control loop
        reads it right after each tick)."""
        if self._snapshot is None:
            safety = self._safety
            self._snapshot = snapshot_of(
                self.published(),
                self.config.leg,
                walking=self.walking,
                environment=self._controller.world.slug,
                intensity=self._controller.world.intensity,
                safety_state=safety.state.name,
                safety_cause=safety.cause,
            )
        return self._snapshot


# Python reads members of an IntEnum slowly (a quarter of a microsecond each); what is
# read every tick takes plain indices once.
_NOISE_AT, _EVENT = int(S.NOISE_AT), int(S.EVENT)
_SCALARS = int(S.COUNT)
_PUBLISHED = operator.itemgetter(*(int(i) for i in _PUBLISHED_SLOTS.values()))
"""A state's scalars (as a list) in PUBLISHED_FIELDS' order."""


def snapshot_of(
    v,
    leg: LegModel,
    *,
    walking: bool,
    environment: str,
    intensity: float,
    safety_state: str,
    safety_cause: str | None,
) -> Snapshot:
    """The snapshot of ``v``, a tick's numbers in :data:`PUBLISHED_FIELDS` order."""
    t, th1, th2, om1, om2, target1, target2, ti1, ti2, r1, r2, m1, m2, mu1, mu2, *v = v
    g1, g2, b1, b2, d1, d2, a1, a2, f1, f2, grf_n, limited, blend, phase = v
    l1, l2 = leg.thigh_length_m, leg.shank_length_m
    return Snapshot(
        t,
        walking,
        environment,
        intensity,
        blend,
        phase,
        (th1, th2),
        (om1, om2),
        kinematics.ankle_position(l1, l2, target1, target2),
        kinematics.ankle_position(l1, l2, th1, th2),
        (ti1, ti2),
        (r1, r2),
        (m1, m2),
        (mu1, mu2),
        (g1, g2),
        (b1, b2),
        (d1, d2),
        (a1, a2),
        (f1, f2),
        grf_n,
        bool(limited),
        safety_state,
        safety_cause,
    )
