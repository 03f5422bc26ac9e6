"""The simulated exoskeleton: human leg, exoskeleton links, cuffs, actuators and sensors.

Behind :class:`exo_core.robot.RobotInterface`, so the controller cannot tell it from
hardware. Inside, two two-link chains share the hip and knee axes:

- the human leg (:class:`exo_core.body.LegModel`), moved by the virtual subject's
  muscles, Earth's gravity and air, the ground reaction force and the cuffs;
- the exoskeleton's links, moved by the actuators, joint friction and the cuffs.

The cuffs are torsional spring-dampers between the two chains; their torque is what the
load cells read (positive: the robot pushes the leg towards positive angles). Actuators
follow their command through a first-order lag and saturate. Sensors quantise the
encoders, differentiate them through a low-pass filter, add noise and bias to the load
cells and read the insole's vertical force. Integration is semi-implicit Euler in
``substeps`` per tick; all noise comes from one seeded stream of normals, so a seed fixes
a run.
"""

import math
from dataclasses import dataclass

import numpy as np

from exo_core import dynamics, grf
from exo_core.body import LegModel, LinkInertia
from exo_core.dynamics import gravity_scalar
from exo_core.environments import EARTH_G_M_S2, PRESETS
from exo_core.errors import ParameterError
from exo_core.gait import FourierGait
from exo_core.grf import grf_joint_torques
from exo_core.robot import CommandFrame, SensorFrame
from exo_core.subject import SubjectParameters, VirtualSubject

JOINTS = ("hip", "knee")
FAULT_KINDS: tuple[str, ...] = (
    "loadcell_nan",
    "encoder_frozen",
    "loadcell_bias",
    "actuator_stuck",
    "loop_stall",
)
# Sensor noise is drawn in blocks of standard normals that the compiled tick
# (exo_core.tick_kernel) reads as well, so both paths use one stream.
NOISE_BLOCK = 4096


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
    substeps: int = 1
    # Servo drives disable their torque when no fresh command arrives for this long (a
    # communication timeout), so a stalled control loop cannot hold torque on a leg.
    command_timeout_s: float = 0.020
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


class SimulatedRobot:
    """The exoskeleton and its wearer in simulation; see the module docstring."""

    def __init__(
        self,
        leg: LegModel,
        gait: FourierGait,
        exo: ExoParameters = ExoParameters(),
        subject: SubjectParameters = SubjectParameters(),
        seed: int = 0,
        dt_s: float = 0.001,
        body_weight_support: float = 0.9,
    ):
        self.leg = leg
        self.exo = exo
        self.links = exo.links(leg.thigh_length_m, leg.shank_length_m)
        self.dt_s = dt_s
        self.subject = VirtualSubject(leg, gait, subject, dt_s)
        self.body_weight_support = body_weight_support
        self._air = PRESETS["earth"]
        self._rng = np.random.default_rng(seed)
        self.noise = self._rng.standard_normal(NOISE_BLOCK)
        self.noise_at = 0  # the next unread value of ``noise``
        self._active = False
        self._command = (0.0, 0.0)
        self._command_age_s = 0.0  # time since the last write, counted only while coasting
        self.command_timed_out = False
        self._faults: dict[tuple[str, int], float] = {}
        ref = self.subject.reference(0.0)
        # Human and robot start aligned at the reference's heel-strike pose, at rest.
        self._h = [ref[0], ref[1], 0.0, 0.0]
        self._r = [ref[0], ref[1], 0.0, 0.0]
        self._motor = [0.0, 0.0]
        self._t = 0.0
        self._enc_seq = 0
        self._lc_seq = 0
        self._enc = [self._quantise(ref[0]), self._quantise(ref[1])]
        self._vel = [0.0, 0.0]
        self._truth = PlantTruth(
            0.0, ref[0], ref[1], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        )
        self._frame = self._measure(0.0, 0.0, 0.0)

    # -- RobotInterface ---------------------------------------------------------------

    def activate(self) -> None:
        """Power the drives (this also re-arms drives that timed out)."""
        self._active = True
        self.command_timed_out = False

    def deactivate(self) -> None:
        """Safe torque off: the drives stop producing torque at once."""
        self._active = False
        self._motor = [0.0, 0.0]

    @property
    def active(self) -> bool:
        return self._active

    def read(self) -> SensorFrame:
        return self._frame

    def write(self, command: CommandFrame) -> None:
        self._command = (command.tau1, command.tau2)
        self._command_age_s = 0.0

    def coast(self, dt_s: float | None = None) -> None:
        """Advance one tick in which the controller sent nothing (a stalled loop).

        The drives hold their last command until it is ``command_timeout_s`` old, then
        disable their torque (latched until :meth:`activate`), as servo drives do.
        """
        dt = self.dt_s if dt_s is None else dt_s
        self._command_age_s += dt
        if self._active and self._command_age_s > self.exo.command_timeout_s + 1e-12:
            self.deactivate()
            self.command_timed_out = True
        self.step(dt)

    # -- simulation only ----------------------------------------------------------------

    @property
    def truth(self) -> PlantTruth:
        return self._truth

    @property
    def t_s(self) -> float:
        return self._t

    def set_body_weight_support(self, fraction: float) -> None:
        if not (isinstance(fraction, int | float) and 0.0 <= fraction <= 1.0):
            raise ParameterError("body_weight_support", f"must be in [0, 1], got {fraction!r}")
        self.body_weight_support = float(fraction)

    def inject_fault(self, kind: str, joint: str, value: float | None = None) -> None:
        """Break a sensor or an actuator (``loop_stall`` belongs to the runtime, not here)."""
        if kind not in FAULT_KINDS or kind == "loop_stall":
            allowed = ", ".join(k for k in FAULT_KINDS if k != "loop_stall")
            raise ParameterError("type", f"the robot simulates {allowed}; got {kind!r}")
        if joint not in JOINTS:
            raise ParameterError("joint", f"must be 'hip' or 'knee', got {joint!r}")
        j = JOINTS.index(joint)
        if kind == "loadcell_bias":
            value = 5.0 if value is None else value
            if not (isinstance(value, int | float) and math.isfinite(value) and abs(value) <= 100):
                raise ParameterError("value", "load-cell bias must be finite, within +-100 Nm")
        elif kind == "actuator_stuck":
            if value is not None and not (isinstance(value, int | float) and math.isfinite(value)):
                raise ParameterError(
                    "value", "a stuck actuator's value is its sign: a finite number"
                )
            sign = -1.0 if value is not None and value < 0 else 1.0
            value = sign * (self.exo.saturation_hip_nm, self.exo.saturation_knee_nm)[j]
        elif kind == "encoder_frozen":
            value = self._enc[j]
        else:
            value = math.nan
        self._faults[(kind, j)] = float(value)

    def clear_faults(self) -> None:
        self._faults.clear()

    @property
    def faults(self) -> dict[tuple[str, int], float]:
        return dict(self._faults)

    def refill_noise(self) -> None:
        """Move the unread normals to the front and draw the rest afresh, in place."""
        rest = NOISE_BLOCK - self.noise_at
        self.noise[:rest] = self.noise[self.noise_at :]
        self.noise[rest:] = self._rng.standard_normal(NOISE_BLOCK - rest)
        self.noise_at = 0

    def _normal(self) -> float:
        if self.noise_at == NOISE_BLOCK:
            self.refill_noise()
        z = float(self.noise[self.noise_at])
        self.noise_at += 1
        return z

    def _quantise(self, angle: float) -> float:
        step = 2.0 * math.pi / self.exo.encoder_counts_per_rev
        return round(angle / step) * step

    def step(self, dt_s: float | None = None) -> None:
        """Advance the plant by one tick (``dt_s``, default the tick the robot was built for)."""
        dt = self.dt_s if dt_s is None else dt_s
        exo, leg, links = self.exo, self.leg, self.links
        h_state, r_state, motor = self._h, self._r, self._motor
        subject = self.subject

        tau_m1, tau_m2 = subject.update(*h_state)
        phase = subject.phase
        force = (
            grf.vertical_grf_fraction(phase)
            * leg.body_mass_kg
            * EARTH_G_M_S2
            * (1.0 - self.body_weight_support)
        )
        # Air acts on the real leg too: tiny, but the controller removes it (Eq. 6).
        air = self._air
        d1, d2 = dynamics.drag_scalar(leg, h_state[1], h_state[2], h_state[3], air.drag_factor)
        stuck = self._faults
        if self._active:
            cmd1 = max(-exo.saturation_hip_nm, min(exo.saturation_hip_nm, self._command[0]))
            cmd2 = max(-exo.saturation_knee_nm, min(exo.saturation_knee_nm, self._command[1]))
        else:
            cmd1 = cmd2 = 0.0
        n = exo.substeps
        h = dt / n
        lag = 1.0 - math.exp(-2.0 * math.pi * exo.actuator_bandwidth_hz * h)
        k1, k2 = exo.cuff_stiffness_hip_nm_rad, exo.cuff_stiffness_knee_nm_rad
        c1, c2 = exo.cuff_damping_hip_nm_s_rad, exo.cuff_damping_knee_nm_s_rad
        buoy = 1.0 - air.buoyancy_ratio
        coulomb = (exo.coulomb_hip_nm, exo.coulomb_knee_nm)
        viscous = (exo.viscous_hip_nm_s_rad, exo.viscous_knee_nm_s_rad)
        for _ in range(n):
            th1, th2, om1, om2 = h_state
            q1, q2, w1, w2 = r_state
            motor[0] += lag * (cmd1 - motor[0])
            motor[1] += lag * (cmd2 - motor[1])
            if stuck and self._active:  # a drive without power produces nothing
                for (kind, j), value in stuck.items():
                    if kind == "actuator_stuck":
                        motor[j] = value
            if exo.transparent:
                cuff1, cuff2 = motor
            else:
                cuff1 = k1 * (q1 - th1) + c1 * (w1 - om1)
                cuff2 = k2 * (q2 - th2) + c2 * (w2 - om2)
            a1, a2 = leg_accelerations(
                leg, th1, th2, om1, om2, tau_m1 + cuff1, tau_m2 + cuff2, force, buoy, d1, d2
            )
            om1 += a1 * h
            om2 += a2 * h
            h_state[:] = (th1 + om1 * h, th2 + om2 * h, om1, om2)
            if exo.transparent:
                r_state[:] = h_state
                continue
            b1, b2 = frame_accelerations(
                links, q1, q2, w1, w2, motor[0], motor[1], cuff1, cuff2, coulomb, viscous
            )
            w1 += b1 * h
            w2 += b2 * h
            r_state[:] = (q1 + w1 * h, q2 + w2 * h, w1, w2)
        self._t += dt
        self._truth = PlantTruth(
            self._t, *h_state, a1, a2, tau_m1, tau_m2, cuff1, cuff2, motor[0], motor[1], force
        )
        self._frame = self._measure(cuff1, cuff2, force)

    def _measure(self, cuff1: float, cuff2: float, force: float) -> SensorFrame:
        exo, faults = self.exo, self._faults
        dt = self.dt_s
        alpha = 1.0 - math.exp(-2.0 * math.pi * exo.velocity_filter_hz * dt)
        enc, vel = self._enc, self._vel
        fresh_encoder = True
        for j in (0, 1):
            frozen = faults.get(("encoder_frozen", j)) if faults else None
            if frozen is not None:
                fresh_encoder = False
                reading = frozen
            else:
                reading = self._quantise(self._r[j])
            vel[j] += alpha * ((reading - enc[j]) / dt - vel[j])
            enc[j] = reading
        if fresh_encoder:
            self._enc_seq += 1
        noise = exo.loadcell_noise_nm
        lc1 = cuff1 + exo.loadcell_bias_hip_nm + noise * self._normal()
        lc2 = cuff2 + exo.loadcell_bias_knee_nm + noise * self._normal()
        if faults:
            lc1 += faults.get(("loadcell_bias", 0), 0.0)
            lc2 += faults.get(("loadcell_bias", 1), 0.0)
            if ("loadcell_nan", 0) in faults:
                lc1 = math.nan
            if ("loadcell_nan", 1) in faults:
                lc2 = math.nan
        self._lc_seq += 1
        insole = max(0.0, force + exo.insole_noise_n * self._normal()) if force > 0 else 0.0
        return SensorFrame(
            self._t,
            enc[0],
            enc[1],
            vel[0],
            vel[1],
            lc1,
            lc2,
            insole,
            self._enc_seq,
            self._lc_seq,
            self._motor[0],
            self._motor[1],
        )
