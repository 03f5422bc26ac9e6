"""The simulated exoskeleton: human leg, exoskeleton links, cuffs, actuators and sensors.

Behind :class:`exo_core.rig.robot.RobotInterface`, so the controller cannot tell it from
hardware. Inside, two two-link chains share the hip and knee axes:

- the human leg (:class:`exo_core.model.body.LegModel`), moved by the virtual subject's
  muscles and its passive joint moments, Earth's gravity and air, the ground reaction
  force and the cuffs;
- the exoskeleton's links, moved by the actuators, joint friction and the cuffs.

The cuffs are torsional spring-dampers between the two chains; their torque is what the
load cells read (positive: the robot pushes the leg towards positive angles). Actuators
follow their command through a first-order lag and saturate. Sensors quantise the
encoders, differentiate them through a low-pass filter, add noise and bias to the load
cells and read the insole's vertical force. Integration is semi-implicit Euler in
``substeps`` per tick; all noise comes from one seeded stream of normals, so a seed fixes
a run.

The step is :func:`plant_stage`, compiled, over the rig's state (:mod:`exo_core.rig.layout`);
it moves the subject on first (:func:`exo_core.rig.subject.subject_stage`) and writes the
sensor frame the next tick reads. :class:`SimulatedRobot` is the view of that state.
"""

import math
from dataclasses import dataclass

import numpy as np

from exo_core.errors import ParameterError, check_number
from exo_core.model.body import LegModel, LinkInertia
from exo_core.model.dynamics import gravity_scalar
from exo_core.model.environments import EARTH_G_M_S2, PRESETS
from exo_core.model.gait import FourierGait
from exo_core.model.grf import grf_joint_torques
from exo_core.rig.compiled import gravity as _gravity
from exo_core.rig.compiled import grf_torques, leaf, leaf_calling, stage
from exo_core.rig.compiled import passive_drag as _drag
from exo_core.rig.compiled import passive_torques as _passive
from exo_core.rig.compiled import stance_fraction as _stance
from exo_core.rig.layout import TRUE_LEG, TRUE_LINKS, K, S, Slot, fill
from exo_core.rig.robot import SensorFrame
from exo_core.rig.subject import SubjectParameters, VirtualSubject, subject_stage

JOINTS = ("hip", "knee")
FAULT_KINDS: tuple[str, ...] = (
    "loadcell_nan",
    "encoder_frozen",
    "loadcell_bias",
    "actuator_stuck",
    "loop_stall",
)
# Sensor noise is drawn in blocks of standard normals the compiled step reads; a tick
# reads up to three, and the block is refilled in place when fewer are left.
NOISE_BLOCK = 4096
NOISE_PER_TICK = 3


@dataclass(frozen=True, slots=True)
class ExoParameters:
    """The exoskeleton's hardware, with defaults of a light carbon-and-aluminium frame."""

    thigh_link_mass_kg: float = 2.0
    shank_link_mass_kg: float = 1.2
    thigh_link_com_fraction: float = 0.45  # of the thigh length, from the hip
    shank_link_com_fraction: float = 0.40
    thigh_link_inertia_kg_m2: float = 0.030  # about the link's own centre of mass
    shank_link_inertia_kg_m2: float = 0.018
    cuff_stiffness_hip_nm_rad: float = 3000.0
    cuff_stiffness_knee_nm_rad: float = 2000.0
    cuff_damping_hip_nm_s_rad: float = 30.0
    cuff_damping_knee_nm_s_rad: float = 16.0
    actuator_bandwidth_hz: float = 30.0
    saturation_hip_nm: float = 80.0
    saturation_knee_nm: float = 60.0
    coulomb_hip_nm: float = 1.5
    coulomb_knee_nm: float = 1.0
    viscous_hip_nm_s_rad: float = 0.3
    viscous_knee_nm_s_rad: float = 0.2
    encoder_counts_per_rev: int = 2**19
    velocity_filter_hz: float = 80.0
    loadcell_noise_nm: float = 0.08
    loadcell_bias_hip_nm: float = 0.05
    loadcell_bias_knee_nm: float = -0.04
    insole_noise_n: float = 2.0
    # Two integration steps a tick: with one, the frame's lightest mode (near a straight
    # knee, the two links turning against each other on the cuffs) is at the explicit
    # step's stability limit, and a relaxed leg held there chattered tick to tick.
    substeps: int = 2
    # Servo drives disable their torque when no fresh command arrives for this long (a
    # communication timeout), so a stalled control loop cannot hold torque on a leg.
    # 50 ms as Project March's EtherCAT drives (their sync-manager watchdog); the
    # server's setting drive_timeout_ms allows 10-100 ms.
    command_timeout_s: float = 0.050
    # An ideal transmission: a massless, rigid, frictionless frame whose motor torque
    # reaches the leg whole. Not hardware: the check that Eq. 6 in Eq. 4 gives Eq. 2.
    transparent: bool = False

    def __post_init__(self) -> None:
        for name in self.__slots__:
            value = getattr(self, name)
            signed = name.startswith("loadcell_bias")
            if not (math.isfinite(value) and (signed or value >= 0)):
                raise ParameterError(name, f"must be finite and >= 0, got {value!r}")
        for name in (
            "thigh_link_mass_kg",
            "shank_link_mass_kg",
            "actuator_bandwidth_hz",
            "saturation_hip_nm",
            "saturation_knee_nm",
            "encoder_counts_per_rev",
            "substeps",
            "thigh_link_inertia_kg_m2",
            "shank_link_inertia_kg_m2",
            "command_timeout_s",
        ):
            if getattr(self, name) <= 0:
                raise ParameterError(name, "must be > 0")

    def links(self, thigh_length_m: float, shank_length_m: float) -> LinkInertia:
        """The links' parameters for a leg of these segment lengths (the frame is fitted)."""
        if self.transparent:
            return LinkInertia(thigh_length_m, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        m1, m2 = self.thigh_link_mass_kg, self.shank_link_mass_kg
        c1 = self.thigh_link_com_fraction * thigh_length_m
        c2 = self.shank_link_com_fraction * shank_length_m
        return LinkInertia(
            thigh_length_m=thigh_length_m,
            x1=m1 * c1 + m2 * thigh_length_m,
            y1=0.0,
            x2=m2 * c2,
            y2=0.0,
            j1=self.thigh_link_inertia_kg_m2 + m1 * c1 * c1 + m2 * thigh_length_m**2,
            j2=self.shank_link_inertia_kg_m2 + m2 * c2 * c2,
        )


@dataclass(frozen=True, slots=True)
class PlantTruth:
    """What only a simulation knows: the human leg's true state and efforts (SI units)."""

    t_s: float
    theta1: float
    theta2: float
    omega1: float
    omega2: float
    alpha1: float
    alpha2: float
    tau_muscle1: float
    tau_muscle2: float
    tau_cuff1: float
    tau_cuff2: float
    tau_motor1: float
    tau_motor2: float
    grf_n: float


def _accelerations(links, th2, om1, om2, tau1, tau2):
    """M^-1 (tau - V) for a two-link chain, with one sin/cos of the knee angle."""
    s2 = math.sin(th2)
    c2 = math.cos(th2)
    l1 = links.thigh_length_m
    coupling = l1 * (links.x2 * c2 - links.y2 * s2)
    h = l1 * (links.x2 * s2 + links.y2 * c2)
    m11 = links.j1 + links.j2 + 2.0 * coupling
    m12 = links.j2 + coupling
    m22 = links.j2
    r1 = tau1 + h * (om2 * om2 + 2.0 * om1 * om2)
    r2 = tau2 - h * om1 * om1
    det = m11 * m22 - m12 * m12
    return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det


def leg_accelerations(leg, th1, th2, om1, om2, tau1, tau2, force, buoyancy, drag1, drag2):
    """The human leg's joint accelerations under ``tau`` (muscles plus cuffs, Nm), the
    ground reaction (J^T F of the vertical ``force`` at the ankle, N) and Earth's air:
    its weight less ``buoyancy`` (1 - rho_F/rho_H) and its drag (Nm)."""
    gh1, gh2 = gravity_scalar(leg, th1, th2, EARTH_G_M_S2)
    f1, f2 = grf_joint_torques(leg.thigh_length_m, leg.shank_length_m, th1, th2, force)
    return _accelerations(
        leg,
        th2,
        om1,
        om2,
        tau1 + f1 - buoyancy * gh1 - drag1,
        tau2 + f2 - buoyancy * gh2 - drag2,
    )


def frame_accelerations(links, q1, q2, w1, w2, motor1, motor2, cuff1, cuff2, coulomb, viscous):
    """The exoskeleton links' joint accelerations under the motors and the cuffs (Nm),
    their weight and the joints' Coulomb and viscous friction (per joint, hip first)."""
    gr1, gr2 = gravity_scalar(links, q1, q2, EARTH_G_M_S2)
    fr1 = coulomb[0] * math.tanh(w1 / 0.05) + viscous[0] * w1
    fr2 = coulomb[1] * math.tanh(w2 / 0.05) + viscous[1] * w2
    return _accelerations(links, q2, w1, w2, motor1 - fr1 - cuff1 - gr1, motor2 - fr2 - cuff2 - gr2)


_accelerations = leaf(_accelerations)
_leg_accelerations = leaf_calling(
    leg_accelerations,
    gravity_scalar=_gravity,
    grf_joint_torques=grf_torques,
    _accelerations=_accelerations,
)
_frame_accelerations = leaf_calling(
    frame_accelerations, gravity_scalar=_gravity, _accelerations=_accelerations
)

AIR = PRESETS["earth"]  # what the real leg walks in


def plant_constants(k: np.ndarray, exo: ExoParameters, dt_s: float) -> None:
    """Fill the plant's constants in ``k``: the hardware and its sensors' filters."""
    values = {
        K.A_VEL: 1.0 - math.exp(-2.0 * math.pi * exo.velocity_filter_hz * dt_s),
        K.A_MOTOR: 1.0 - math.exp(-2.0 * math.pi * exo.actuator_bandwidth_hz * dt_s / exo.substeps),
        K.SAT1: exo.saturation_hip_nm,
        K.SAT2: exo.saturation_knee_nm,
        K.SUBSTEPS: exo.substeps,
        K.CK1: exo.cuff_stiffness_hip_nm_rad,
        K.CK2: exo.cuff_stiffness_knee_nm_rad,
        K.CC1: exo.cuff_damping_hip_nm_s_rad,
        K.CC2: exo.cuff_damping_knee_nm_s_rad,
        K.COUL1: exo.coulomb_hip_nm,
        K.COUL2: exo.coulomb_knee_nm,
        K.VISC1: exo.viscous_hip_nm_s_rad,
        K.VISC2: exo.viscous_knee_nm_s_rad,
        K.ENC_STEP: 2.0 * math.pi / exo.encoder_counts_per_rev,
        K.BIAS1: exo.loadcell_bias_hip_nm,
        K.BIAS2: exo.loadcell_bias_knee_nm,
        K.LC_NOISE: exo.loadcell_noise_nm,
        K.INSOLE_NOISE: exo.insole_noise_n,
        # Air acts on the real leg too: tiny, but the controller removes it (Eq. 6).
        K.AIR_BUOY: 1.0 - AIR.buoyancy_ratio,
        K.REAL_AIR_DRAG: AIR.drag_factor,
        K.TRANSPARENT: float(exo.transparent),
        K.CMD_TIMEOUT: exo.command_timeout_s,
    }
    fill(k, values)


@stage
def quantise(k, angle):
    step = k[K.ENC_STEP]
    return round(angle / step) * step


@stage
def deactivate(s):
    """Safe torque off: the drives stop producing torque at once."""
    s[S.DRIVES_ON] = 0.0
    s[S.MOTOR1] = s[S.MOTOR2] = 0.0


@stage
def plant_stage(s, k, legs, noise):
    """Advance the plant by one tick: the subject, the leg and the frame, then the sensors."""
    dt = k[K.DT]
    leg, links = legs[TRUE_LEG], legs[TRUE_LINKS]
    tau_m1, tau_m2 = subject_stage(s, k, legs)
    force = _stance(s[S.PHASE]) * leg.body_mass_kg * EARTH_G_M_S2 * (1.0 - s[S.SUPPORT])
    if s[S.RELAX] != 0.0:
        force = 0.0  # relaxed for a calibration, the foot is off the ground
    d1, d2 = _drag(leg, s[S.TH2], s[S.OM1], s[S.OM2], k[K.REAL_AIR_DRAG])
    # The leg's own tissues (a person's passive moments) act with the muscles.
    p1, p2 = _passive(leg, s[S.TH1], s[S.TH2])
    active = s[S.DRIVES_ON] != 0.0
    cmd1 = cmd2 = 0.0
    if active:
        cmd1 = max(-k[K.SAT1], min(k[K.SAT1], s[S.CMD1]))
        cmd2 = max(-k[K.SAT2], min(k[K.SAT2], s[S.CMD2]))
    n = int(k[K.SUBSTEPS])
    h = dt / n
    lag = k[K.A_MOTOR]
    buoy = k[K.AIR_BUOY]
    transparent = k[K.TRANSPARENT] != 0.0
    coulomb, viscous = (k[K.COUL1], k[K.COUL2]), (k[K.VISC1], k[K.VISC2])
    a1 = a2 = cuff1 = cuff2 = 0.0
    for _ in range(n):
        th1, th2, om1, om2 = s[S.TH1], s[S.TH2], s[S.OM1], s[S.OM2]
        q1, q2, w1, w2 = s[S.Q1], s[S.Q2], s[S.W1], s[S.W2]
        s[S.MOTOR1] += lag * (cmd1 - s[S.MOTOR1])
        s[S.MOTOR2] += lag * (cmd2 - s[S.MOTOR2])
        if active:  # a stuck drive produces its torque only while powered
            if not math.isnan(s[S.STUCK1]):
                s[S.MOTOR1] = s[S.STUCK1]
            if not math.isnan(s[S.STUCK2]):
                s[S.MOTOR2] = s[S.STUCK2]
        if transparent:
            cuff1, cuff2 = s[S.MOTOR1], s[S.MOTOR2]
        else:
            cuff1 = k[K.CK1] * (q1 - th1) + k[K.CC1] * (w1 - om1)
            cuff2 = k[K.CK2] * (q2 - th2) + k[K.CC2] * (w2 - om2)
        a1, a2 = _leg_accelerations(
            leg, th1, th2, om1, om2, tau_m1 + p1 + cuff1, tau_m2 + p2 + cuff2, force, buoy, d1, d2
        )
        om1 += a1 * h
        om2 += a2 * h
        s[S.TH1], s[S.TH2], s[S.OM1], s[S.OM2] = th1 + om1 * h, th2 + om2 * h, om1, om2
        if transparent:
            s[S.Q1], s[S.Q2], s[S.W1], s[S.W2] = s[S.TH1], s[S.TH2], om1, om2
            continue
        b1, b2 = _frame_accelerations(
            links, q1, q2, w1, w2, s[S.MOTOR1], s[S.MOTOR2], cuff1, cuff2, coulomb, viscous
        )
        w1 += b1 * h
        w2 += b2 * h
        s[S.Q1], s[S.Q2], s[S.W1], s[S.W2] = q1 + w1 * h, q2 + w2 * h, w1, w2
    s[S.T] += dt
    s[S.ALPHA1], s[S.ALPHA2], s[S.MUSCLE1], s[S.MUSCLE2] = a1, a2, tau_m1, tau_m2
    s[S.CUFF1], s[S.CUFF2], s[S.FORCE] = cuff1, cuff2, force
    measure(s, k, noise, cuff1, cuff2, force)


@stage
def measure(s, k, noise, cuff1, cuff2, force):
    """The sensor frame of the plant's state: encoders (quantised, differentiated through
    a low-pass), load cells (bias and noise), the insole, the drives' torques."""
    dt = k[K.DT]
    fresh_encoder = True
    for j in range(2):
        frozen = s[S.FROZEN1 + j]
        if math.isnan(frozen):
            reading = quantise(k, s[S.Q1 + j])
        else:
            fresh_encoder = False
            reading = frozen
        s[S.VEL1 + j] += k[K.A_VEL] * ((reading - s[S.ENC1 + j]) / dt - s[S.VEL1 + j])
        s[S.ENC1 + j] = reading
    if fresh_encoder:
        s[S.ENC_SEQ] += 1.0
    at = int(s[S.NOISE_AT])
    lc1 = cuff1 + k[K.BIAS1] + k[K.LC_NOISE] * noise[at]
    lc2 = cuff2 + k[K.BIAS2] + k[K.LC_NOISE] * noise[at + 1]
    at += 2
    # The simulated faults (a NaN slot: none).
    if not math.isnan(s[S.LC_BIAS1]):
        lc1 += s[S.LC_BIAS1]
    if not math.isnan(s[S.LC_BIAS2]):
        lc2 += s[S.LC_BIAS2]
    if not math.isnan(s[S.LC_NAN1]):
        lc1 = math.nan
    if not math.isnan(s[S.LC_NAN2]):
        lc2 = math.nan
    s[S.LC_SEQ] += 1.0
    insole = 0.0
    if force > 0:
        insole = max(0.0, force + k[K.INSOLE_NOISE] * noise[at])
        at += 1
    s[S.NOISE_AT] = at
    s[S.F_T], s[S.F_TH1], s[S.F_TH2] = s[S.T], s[S.ENC1], s[S.ENC2]
    s[S.F_OM1], s[S.F_OM2], s[S.F_TI1], s[S.F_TI2] = s[S.VEL1], s[S.VEL2], lc1, lc2
    s[S.F_GRF], s[S.F_ENC_SEQ], s[S.F_LC_SEQ] = insole, s[S.ENC_SEQ], s[S.LC_SEQ]
    s[S.F_TM1], s[S.F_TM2], s[S.F_TIMED_OUT] = s[S.MOTOR1], s[S.MOTOR2], s[S.TIMED_OUT]


@stage
def coast_stage(s, k, legs, noise):
    """A tick in which the controller sent nothing (a stalled loop): the drives hold their
    last command until it is ``command_timeout_s`` old, then disable their torque
    (latched until activated again), as servo drives do; the plant moves on."""
    s[S.CMD_AGE] += k[K.DT]
    if s[S.DRIVES_ON] != 0.0 and s[S.CMD_AGE] > k[K.CMD_TIMEOUT] + 1e-12:
        deactivate(s)
        s[S.TIMED_OUT] = 1.0
    plant_stage(s, k, legs, noise)


_FAULT_SLOTS = {
    "encoder_frozen": (S.FROZEN1, S.FROZEN2),
    "loadcell_bias": (S.LC_BIAS1, S.LC_BIAS2),
    "loadcell_nan": (S.LC_NAN1, S.LC_NAN2),
    "actuator_stuck": (S.STUCK1, S.STUCK2),
}
# A fault's slot holds its value (a broken load cell's: 1), NaN while it is not injected.


class SimulatedRobot:
    """The plant's part of a rig's state ``s`` (constants ``k``, its noise block), seen as
    the robot; see the module docstring."""

    def __init__(
        self,
        s: np.ndarray,
        k: np.ndarray,
        leg: LegModel,
        gait: FourierGait,
        exo: ExoParameters = ExoParameters(),
        subject: SubjectParameters = SubjectParameters(),
        seed: int = 0,
        dt_s: float = 0.001,
        body_weight_support: float = 0.9,
        noise: np.ndarray | None = None,
    ):
        self._s, self._k = s, k
        self.leg = leg
        self.exo = exo
        self.links = exo.links(leg.thigh_length_m, leg.shank_length_m)
        self.dt_s = dt_s
        plant_constants(k, exo, dt_s)
        self.subject = VirtualSubject(s, k, leg, gait, subject, dt_s)
        s[S.SUPPORT] = body_weight_support
        self._rng = np.random.default_rng(seed)
        # The noise block: by default a NOISE_BLOCK of its own, else the one given (a
        # batch's row); filled from the seed's stream either way.
        self.noise = np.empty(NOISE_BLOCK) if noise is None else noise
        self.noise[:] = self._rng.standard_normal(len(self.noise))
        s[S.NOISE_AT] = 0  # the next unread value of ``noise``
        self.clear_faults()
        ref = self.subject.reference(0.0)
        # Human and robot start aligned at the reference's heel-strike pose, at rest.
        s[S.TH1], s[S.TH2], s[S.Q1], s[S.Q2] = ref[0], ref[1], ref[0], ref[1]
        s[S.ENC1], s[S.ENC2] = quantise(k, ref[0]), quantise(k, ref[1])
        measure(s, k, self.noise, 0.0, 0.0, 0.0)

    # -- RobotInterface ---------------------------------------------------------------

    def activate(self) -> None:
        """Power the drives (this also re-arms drives that timed out)."""
        self._s[S.DRIVES_ON] = 1.0
        self._s[S.TIMED_OUT] = 0.0

    def deactivate(self) -> None:
        """Safe torque off: the drives stop producing torque at once."""
        deactivate(self._s)

    active = Slot(S.DRIVES_ON, bool, doc="Whether the drives are powered.")
    command_timed_out = Slot(
        S.TIMED_OUT,
        bool,
        doc="Whether the drives disabled their torque for want of a fresh command.",
    )

    def read(self) -> SensorFrame:
        return frame_of(self._s)

    # -- simulation only ----------------------------------------------------------------

    @property
    def truth(self) -> PlantTruth:
        return truth_of(self._s)

    t_s = Slot(S.T, doc="The robot's clock (s).")
    body_weight_support = Slot(S.SUPPORT, doc="The share of body weight the harness holds.")

    def set_body_weight_support(self, fraction: float) -> None:
        self._s[S.SUPPORT] = check_number("body_weight_support", fraction, 0.0, 1.0)

    def inject_fault(self, kind: str, joint: str, value: float | None = None) -> None:
        """Break a sensor or an actuator (``loop_stall`` belongs to the runtime, not here)."""
        if kind not in FAULT_KINDS or kind == "loop_stall":
            allowed = ", ".join(k for k in FAULT_KINDS if k != "loop_stall")
            raise ParameterError("type", f"the robot simulates {allowed}; got {kind!r}")
        if joint not in JOINTS:
            raise ParameterError("joint", f"must be 'hip' or 'knee', got {joint!r}")
        j = JOINTS.index(joint)
        if kind == "loadcell_bias":
            value = 5.0 if value is None else check_number("value", value, -100.0, 100.0, "Nm")
        elif kind == "actuator_stuck":
            if value is not None:
                check_number("value", value, why=": a stuck drive's value is its sign")
            sign = -1.0 if value is not None and value < 0 else 1.0
            value = sign * (self.exo.saturation_hip_nm, self.exo.saturation_knee_nm)[j]
        elif kind == "encoder_frozen":
            value = self._s[S.ENC1 + j]
        else:  # loadcell_nan: broken, whatever the value
            value = 1.0
        self._s[_FAULT_SLOTS[kind][j]] = float(value)

    def clear_faults(self) -> None:
        for slots in _FAULT_SLOTS.values():
            for slot in slots:
                self._s[slot] = math.nan

    @property
    def faults(self) -> dict[tuple[str, int], float]:
        """The injected faults by (kind, joint index): a bias's or a stuck drive's torque
        (Nm), a frozen encoder's angle (rad), NaN for a broken load cell."""
        return {
            (kind, j): math.nan if kind == "loadcell_nan" else float(self._s[slot])
            for kind, slots in _FAULT_SLOTS.items()
            for j, slot in enumerate(slots)
            if not math.isnan(self._s[slot])
        }

    def refill_noise(self) -> None:
        """Move the unread normals to the front and draw the rest afresh, in place."""
        at = int(self._s[S.NOISE_AT])
        rest = len(self.noise) - at
        self.noise[:rest] = self.noise[at:]
        self.noise[rest:] = self._rng.standard_normal(len(self.noise) - rest)
        self._s[S.NOISE_AT] = 0


def truth_of(s) -> PlantTruth:
    """The plant's truth from a state (array or list)."""
    return PlantTruth(*(float(s[i]) for i in _TRUTH))


def frame_of(s) -> SensorFrame:
    """The sensor frame the next tick reads, from a state (array or list)."""
    values = [float(s[i]) for i in _FRAME]
    values[8], values[9] = int(values[8]), int(values[9])  # the sample counters
    values[12] = bool(values[12])  # the drives' timed-out flag
    return SensorFrame(*values)


_TRUTH = tuple(
    int(i)
    for i in (
        *(S.T, S.TH1, S.TH2, S.OM1, S.OM2, S.ALPHA1, S.ALPHA2, S.MUSCLE1, S.MUSCLE2),
        *(S.CUFF1, S.CUFF2, S.MOTOR1, S.MOTOR2, S.FORCE),
    )
)
_FRAME = tuple(range(int(S.F_T), int(S.F_TIMED_OUT) + 1))
