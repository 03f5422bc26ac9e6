"""The virtual-world controller: Eqs. 5-6 and the torque loop of Fig. 3.

Every tick, from the measured kinematics only (it never sees the simulation's truth):

- the world torque W = G* + B* + D* of the chosen world (Eqs. 9-18, passive drag by
  default), blended over ``blend_time_s`` along a quintic smoothstep when the world
  changes, so the torque on the leg never steps;
- the reference interaction torque of Eq. 6 with zero impedance (tau_imp = 0):
  tau_ref = (G_H + B_H + D_H)^ - W - (J^T F_GRF)^: remove the estimated real gravity,
  buoyancy and drag of Earth's air, add the world's, and cancel the insole-measured
  ground reaction torque (the tau_GRF of Eqs. 3-5; it acts on the leg, so it is rendered
  through the cuffs like the rest);
- a soft limit keeps tau_ref inside what the actuators can render, so a world beyond the
  hardware is rendered as far as it can be and flagged, never clamped by the safety layer;
- the motor command: compensation of the exoskeleton's own inertia, Coriolis, gravity
  and friction (Eq. 5), tau_ref with a lead that cancels the actuator lag, and a PD loop
  on tau_ref - tau_int (Fig. 3).

For a calibration the controller holds postures instead (:func:`posture_reference`),
through the same torque loop; the supervisor checks everything alike.

The estimated parameters (``leg``, ``links``) may differ from the truth; that mismatch
is how a real identification error shows up.

The tick is :func:`controller_stage`, compiled, over the rig's state
(:mod:`exo_core.rig.layout`): it reads the sensor frame there and returns the command.
:class:`WorldController` is the view of its part of that state. Nothing here knows the
simulator: the frame slots are written by whatever robot the rig drives.
"""

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from exo_core.errors import ParameterError
from exo_core.model.body import LegModel, LinkInertia
from exo_core.model.dynamics import DRAG_MODELS, DragModel, gravity_scalar
from exo_core.model.environments import EARTH_G_M_S2, PRESETS, World
from exo_core.rig.compiled import gravity as _gravity
from exo_core.rig.compiled import grf_torques as _grf_torques
from exo_core.rig.compiled import leaf, leaf_calling, stage
from exo_core.rig.compiled import paper_drag as _paper_drag
from exo_core.rig.compiled import passive_drag as _passive_drag
from exo_core.rig.layout import EST_LEG, EST_LINKS, K, Pair, S, Slot, fill

AIR = PRESETS["earth"]


@dataclass(frozen=True, slots=True)
class ControllerParameters:
    """Gains and settings of the torque controller (SI units)."""

    torque_kp: float = 2.5  # per unit of torque error
    torque_kd_s: float = 0.002
    blend_time_s: float = 1.5
    drag_model: DragModel = "passive"
    actuator_bandwidth_hz: float = 30.0  # estimate, for the lead
    coulomb_hip_nm: float = 1.4  # friction estimates (Eq. 5's friction compensation)
    coulomb_knee_nm: float = 0.9
    viscous_hip_nm_s_rad: float = 0.3
    viscous_knee_nm_s_rad: float = 0.2
    acceleration_filter_hz: float = 10.0
    # The frame's inertia is compensated from its own measured acceleration, which the
    # motor itself causes: at a fraction of 1 that loop sits on its stability limit.
    inertia_compensation: float = 0.8
    lead_filter_hz: float = 25.0
    # The insole is noisy, and its torque goes straight to tau_ref and, through the PD
    # loop, 1 + kp times into the command: two first-order stages at twice this cutoff
    # (the delay of one at it) take its tick-to-tick steps down by half, so the noise
    # alone no longer reaches the supervisor's rate limit. The filter's lag at heel strike
    # and toe-off is felt: at 30 Hz it was a third of a simulated subject's knee error in
    # water (9.9 %; 6.6 % unfiltered, 9.3 % at 35 Hz), but from 40 Hz on the noise it lets
    # through takes the torque loop's error in Mars past 5 %.
    grf_filter_hz: float = 35.0
    # The drag is computed from the velocity this far ahead, to first order: the
    # encoders' filter (80 Hz), the frame's tick and the actuators' lag delay what is
    # rendered. Its rate goes through a 20 Hz filter: unfiltered, a 6 ms lead rang in
    # honey (3 Nm steps of tau_ref from tick to tick, a loop through the drag). A
    # simulated subject's felt knee error fell from 10.4 to 7.9 % in honey, 10.9 to
    # 7.9 % in peanut butter and 9.3 to 7.8 % in water; the torque loop's error is
    # unchanged and tau_ref's steps at a world change stay under 0.5 Nm a tick.
    velocity_lead_s: float = 0.006
    velocity_lead_filter_hz: float = 20.0
    # Cuff stiffness estimates: the encoders sit on the frame, and the leg is off it by
    # the cuff's deflection, tau_int / K. (Correcting the velocity by d(tau_int)/dt / K
    # too would close a loop through the drag torque that destabilises thick fluids.)
    cuff_stiffness_hip_nm_rad: float = 3000.0
    cuff_stiffness_knee_nm_rad: float = 2000.0
    render_limit_hip_nm: float = 55.0
    render_limit_knee_nm: float = 40.0
    engage_time_s: float = 1.0  # the command fades in after the drives are enabled
    # The command's own slew limit, 10 % under the supervisor's rate limit (4000 Nm/s):
    # at a brisk walk the knee's stop at the end of swing jolts the cuff, and the PD loop
    # would answer faster than the supervisor lets through (from 1.2 m/s, in every world),
    # which made the safety layer shape the command and log it, a dozen times a minute.
    command_rate_max_nm_s: float = 3600.0
    # Posture control (a calibration): the spring-damper to the target pose (Nm/rad,
    # Nm s/rad). With the leg's weight rendered from its estimate, what the spring
    # carries is the estimate's error and the passive moments, a few Nm: a degree or so.
    posture_kp_hip: float = 300.0
    posture_kp_knee: float = 150.0
    posture_kd_hip: float = 20.0
    posture_kd_knee: float = 8.0

    def __post_init__(self) -> None:
        if self.blend_time_s < 1.0:
            raise ParameterError("blend_time_s", f"must be >= 1 s, got {self.blend_time_s!r}")
        if self.drag_model not in DRAG_MODELS:
            raise ParameterError("drag_model", f"must be one of {DRAG_MODELS}")
        for name in (
            "torque_kp",
            "torque_kd_s",
            "actuator_bandwidth_hz",
            "render_limit_hip_nm",
            "render_limit_knee_nm",
            "command_rate_max_nm_s",
        ):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ParameterError(name, "must be finite and >= 0")


@dataclass(frozen=True, slots=True)
class FrictionEstimate:
    """The frame's joint friction as the controller compensates it (Eq. 5), per joint
    (hip, knee): Coulomb (Nm) and viscous (Nm s/rad)."""

    coulomb_nm: tuple[float, float]
    viscous_nm_s_rad: tuple[float, float]

    def to_dict(self) -> dict[str, list[float]]:
        return {
            "coulomb_nm": list(self.coulomb_nm),
            "viscous_nm_s_rad": list(self.viscous_nm_s_rad),
        }

    @classmethod
    def from_dict(cls, values: dict) -> "FrictionEstimate":
        return cls(tuple(values["coulomb_nm"]), tuple(values["viscous_nm_s_rad"]))

    @classmethod
    def of(cls, params: ControllerParameters) -> "FrictionEstimate":
        """The estimates ``params`` hold."""
        return cls(
            (params.coulomb_hip_nm, params.coulomb_knee_nm),
            (params.viscous_hip_nm_s_rad, params.viscous_knee_nm_s_rad),
        )

    def applied_to(self, params: ControllerParameters) -> ControllerParameters:
        return dataclasses.replace(
            params,
            coulomb_hip_nm=self.coulomb_nm[0],
            coulomb_knee_nm=self.coulomb_nm[1],
            viscous_hip_nm_s_rad=self.viscous_nm_s_rad[0],
            viscous_knee_nm_s_rad=self.viscous_nm_s_rad[1],
        )


def smoothstep(s: float) -> float:
    """Quintic 0 -> 1 with zero first and second derivatives at both ends."""
    if s <= 0.0:
        return 0.0
    if s >= 1.0:
        return 1.0
    return s * s * s * (s * (6.0 * s - 15.0) + 10.0)


def soft_limit(x: float, limit: float) -> float:
    """Identity well inside +-limit, bending smoothly to approach it (tanh above 80 %)."""
    knee = 0.8 * limit
    if -knee <= x <= knee:
        return x
    span = limit - knee
    sign = 1.0 if x > 0 else -1.0
    return sign * (knee + span * math.tanh((abs(x) - knee) / span))


def frame_compensation(
    links: LinkInertia,
    theta1: float,
    theta2: float,
    omega1: float,
    omega2: float,
    alpha1: float,
    alpha2: float,
    coulomb: tuple[float, float],
    viscous: tuple[float, float],
) -> tuple[float, float]:
    """Eq. 5 for the exoskeleton's own links (Nm): M alpha + V + G + friction, from the
    estimated links, the frame's measured state and the acceleration to compensate."""
    s2, c2 = math.sin(theta2), math.cos(theta2)
    l1 = links.thigh_length_m
    coupling = l1 * (links.x2 * c2 - links.y2 * s2)
    hv = l1 * (links.x2 * s2 + links.y2 * c2)
    m11 = links.j1 + links.j2 + 2.0 * coupling
    m12 = links.j2 + coupling
    gr1, gr2 = gravity_scalar(links, theta1, theta2, EARTH_G_M_S2)
    comp1 = (
        m11 * alpha1
        + m12 * alpha2
        - hv * (omega2 * omega2 + 2.0 * omega1 * omega2)
        + gr1
        + coulomb[0] * math.tanh(omega1 / 0.05)
        + viscous[0] * omega1
    )
    comp2 = (
        m12 * alpha1
        + links.j2 * alpha2
        + hv * omega1 * omega1
        + gr2
        + coulomb[1] * math.tanh(omega2 / 0.05)
        + viscous[1] * omega2
    )
    return comp1, comp2


_smoothstep = leaf(smoothstep)
_soft_limit = leaf(soft_limit)
_frame_compensation = leaf_calling(frame_compensation, gravity_scalar=_gravity)


def controller_constants(k: np.ndarray, p: ControllerParameters, dt_s: float) -> None:
    """Fill the controller's constants in ``k``: its settings and its filters' gains."""

    def lag(hz: float) -> float:
        return 1.0 - math.exp(-2.0 * math.pi * hz * dt_s)

    values = {
        # The insole filter's two stages, each at twice grf_filter_hz (see its comment).
        K.A_GRF: lag(2.0 * p.grf_filter_hz),
        K.A_ACC: lag(p.acceleration_filter_hz),
        K.A_LEAD: lag(p.lead_filter_hz),
        K.EST_K1: p.cuff_stiffness_hip_nm_rad,
        K.EST_K2: p.cuff_stiffness_knee_nm_rad,
        K.RENDER1: p.render_limit_hip_nm,
        K.RENDER2: p.render_limit_knee_nm,
        K.INERTIA_COMP: p.inertia_compensation,
        K.EST_COUL1: p.coulomb_hip_nm,
        K.EST_COUL2: p.coulomb_knee_nm,
        K.EST_VISC1: p.viscous_hip_nm_s_rad,
        K.EST_VISC2: p.viscous_knee_nm_s_rad,
        K.LEAD_TC: 1.0 / (2.0 * math.pi * p.actuator_bandwidth_hz),
        K.KP: p.torque_kp,
        K.KD: p.torque_kd_s,
        K.CMD_STEP: p.command_rate_max_nm_s * dt_s,
        K.BLEND_TIME: p.blend_time_s,
        K.ENGAGE_TIME: p.engage_time_s,
        K.AIR_WEIGHT: AIR.g_m_s2 * (1.0 - AIR.buoyancy_ratio),
        K.AIR_DRAG: AIR.drag_factor,
        K.DRAG_MODEL: float(p.drag_model == "paper"),  # else passive
        K.VEL_LEAD: p.velocity_lead_s,
        K.A_VLEAD: lag(p.velocity_lead_filter_hz),
        K.POSE_KP1: p.posture_kp_hip,
        K.POSE_KP2: p.posture_kp_knee,
        K.POSE_KD1: p.posture_kd_hip,
        K.POSE_KD2: p.posture_kd_knee,
    }
    fill(k, values)


@stage
def clear_filters(s):
    """Forget the filters' history (a NaN reading, say, would otherwise stay in it)."""
    s[S.PRIMED] = 0.0
    s[S.ACC1] = s[S.ACC2] = s[S.LEAD1] = s[S.LEAD2] = 0.0
    s[S.PREV_ERR1] = s[S.PREV_ERR2] = s[S.ERR_RATE1] = s[S.ERR_RATE2] = 0.0
    s[S.GRF_STAGE] = s[S.GRF] = 0.0
    s[S.VRATE1] = s[S.VRATE2] = 0.0
    s[S.ENGAGE_START] = math.nan
    s[S.PREV_CMD1] = s[S.PREV_CMD2] = math.nan


@stage
def world_reference(s, k, legs):
    """Eq. 6: the reference interaction torque that renders the world (Nm)."""
    ti1, ti2 = s[S.F_TI1], s[S.F_TI2]
    om1, om2 = s[S.F_OM1], s[S.F_OM2]
    # The leg's posture, from the frame's and the cuff's: what the world acts on.
    th1 = s[S.F_TH1] - ti1 / k[K.EST_K1]
    th2 = s[S.F_TH2] - ti2 / k[K.EST_K2]
    blend = _smoothstep((s[S.F_T] - s[S.BLEND_START]) / k[K.BLEND_TIME])
    s[S.BLEND] = blend
    # Every world's G, B and D are g, -rho/rho_H * g and rho * C_D times the same
    # unit-world torques, so one evaluation serves the world, the blend and the air.
    leg = legs[EST_LEG]
    gu1, gu2 = _gravity(leg, th1, th2, 1.0)
    if s[S.PRIMED] != 0.0:
        # The drag of the velocity a few ms ahead (see velocity_lead_s).
        a_v = k[K.A_VLEAD]
        s[S.VRATE1] += a_v * ((om1 - s[S.PREV_OM1]) / k[K.DT] - s[S.VRATE1])
        s[S.VRATE2] += a_v * ((om2 - s[S.PREV_OM2]) / k[K.DT] - s[S.VRATE2])
        om1 += k[K.VEL_LEAD] * s[S.VRATE1]
        om2 += k[K.VEL_LEAD] * s[S.VRATE2]
    if k[K.DRAG_MODEL] != 0.0:
        du1, du2 = _paper_drag(leg, th2, om1, om2, 1.0)
    else:
        du1, du2 = _passive_drag(leg, th2, om1, om2, 1.0)
    gravity = s[S.WORLD_G] * blend
    buoyancy = -s[S.WORLD_RATIO] * gravity
    drag = s[S.WORLD_DRAG] * blend
    if blend < 1.0:
        rest = 1.0 - blend
        gravity += s[S.SOURCE_G] * rest
        buoyancy -= s[S.SOURCE_RG] * rest
        drag += s[S.SOURCE_DRAG] * rest
    g1, g2 = gravity * gu1, gravity * gu2
    b1, b2 = buoyancy * gu1, buoyancy * gu2
    d1, d2 = drag * du1, drag * du2
    s[S.GRAV1], s[S.GRAV2], s[S.BUOY1], s[S.BUOY2], s[S.DRAG1], s[S.DRAG2] = g1, g2, b1, b2, d1, d2
    air = k[K.AIR_WEIGHT]
    ag1, ag2 = air * gu1, air * gu2
    ad1, ad2 = k[K.AIR_DRAG] * du1, k[K.AIR_DRAG] * du2
    s[S.GRF_STAGE] += k[K.A_GRF] * (s[S.F_GRF] - s[S.GRF_STAGE])
    s[S.GRF] += k[K.A_GRF] * (s[S.GRF_STAGE] - s[S.GRF])
    f1, f2 = _grf_torques(leg.thigh_length_m, leg.shank_length_m, th1, th2, s[S.GRF])
    # Kept for the console, whose torque bars show every term of tau_ref.
    s[S.AIR1], s[S.AIR2], s[S.GRFT1], s[S.GRFT2] = ag1 + ad1, ag2 + ad2, f1, f2
    raw1 = ag1 + ad1 - (g1 + b1 + d1) - f1
    raw2 = ag2 + ad2 - (g2 + b2 + d2) - f2
    return raw1, raw2


@stage
def posture_reference(s, k, legs):
    """For a calibration, the reference interaction torque that holds the leg at its
    target pose (Nm): the leg's estimated weight, and a spring-damper to the target
    (the posture gains), rendered by the same torque loop as a world, so the frame's own
    compensation and the loop's stability are those of rendering. No world is rendered."""
    ti1, ti2 = s[S.F_TI1], s[S.F_TI2]
    th1 = s[S.F_TH1] - ti1 / k[K.EST_K1]
    th2 = s[S.F_TH2] - ti2 / k[K.EST_K2]
    air = k[K.AIR_WEIGHT]
    w1, w2 = _gravity(legs[EST_LEG], th1, th2, air)
    s[S.GRAV1] = s[S.GRAV2] = s[S.BUOY1] = s[S.BUOY2] = s[S.DRAG1] = s[S.DRAG2] = 0.0
    s[S.AIR1], s[S.AIR2], s[S.GRFT1], s[S.GRFT2] = w1, w2, 0.0, 0.0
    hold1 = k[K.POSE_KP1] * (s[S.POSE1] - th1) + k[K.POSE_KD1] * (s[S.POSE_VEL1] - s[S.F_OM1])
    hold2 = k[K.POSE_KP2] * (s[S.POSE2] - th2) + k[K.POSE_KD2] * (s[S.POSE_VEL2] - s[S.F_OM2])
    return w1 + hold1, w2 + hold2


@stage
def torque_loop(s, k, legs, raw1, raw2, inertia_compensation):
    """The reference, within the render limits, through the torque loop of Fig. 3 with
    the frame's compensation (Eq. 5, its inertia's by the fraction given): the motor
    command (Nm)."""
    dt = k[K.DT]
    ti1, ti2 = s[S.F_TI1], s[S.F_TI2]
    om1, om2 = s[S.F_OM1], s[S.F_OM2]
    ref1 = _soft_limit(raw1, k[K.RENDER1])
    ref2 = _soft_limit(raw2, k[K.RENDER2])
    limited = ref1 != raw1 or ref2 != raw2
    s[S.LIMITED] = 1.0 if limited else 0.0
    if limited:
        s[S.LIMITED_EVER] = 1.0
    s[S.REF1], s[S.REF2] = ref1, ref2

    # From here on, the frame's own state: Eq. 5 compensates the exoskeleton itself.
    # Acceleration and the reference's rate, through first-order filters: both come from
    # differences of noisy measurements.
    th1, th2 = s[S.F_TH1], s[S.F_TH2]
    a_acc, a_lead = k[K.A_ACC], k[K.A_LEAD]
    if s[S.PRIMED] != 0.0:
        s[S.ACC1] += a_acc * ((om1 - s[S.PREV_OM1]) / dt - s[S.ACC1])
        s[S.ACC2] += a_acc * ((om2 - s[S.PREV_OM2]) / dt - s[S.ACC2])
        s[S.LEAD1] += a_lead * ((ref1 - s[S.PREV_REF1]) / dt - s[S.LEAD1])
        s[S.LEAD2] += a_lead * ((ref2 - s[S.PREV_REF2]) / dt - s[S.LEAD2])
    s[S.PREV_OM1], s[S.PREV_OM2], s[S.PREV_REF1], s[S.PREV_REF2] = om1, om2, ref1, ref2
    s[S.PRIMED] = 1.0

    comp1, comp2 = _frame_compensation(
        legs[EST_LINKS],
        th1,
        th2,
        om1,
        om2,
        inertia_compensation * s[S.ACC1],
        inertia_compensation * s[S.ACC2],
        (k[K.EST_COUL1], k[K.EST_COUL2]),
        (k[K.EST_VISC1], k[K.EST_VISC2]),
    )
    # Fig. 3: PD on the interaction-torque error, plus a lead for the actuator lag.
    e1 = ref1 - ti1
    e2 = ref2 - ti2
    s[S.ERR_RATE1] += a_lead * ((e1 - s[S.PREV_ERR1]) / dt - s[S.ERR_RATE1])
    s[S.ERR_RATE2] += a_lead * ((e2 - s[S.PREV_ERR2]) / dt - s[S.ERR_RATE2])
    s[S.PREV_ERR1], s[S.PREV_ERR2] = e1, e2
    tc = k[K.LEAD_TC]
    u1 = comp1 + ref1 + tc * s[S.LEAD1] + k[K.KP] * e1 + k[K.KD] * s[S.ERR_RATE1]
    u2 = comp2 + ref2 + tc * s[S.LEAD2] + k[K.KP] * e2 + k[K.KD] * s[S.ERR_RATE2]
    return u1, u2


@stage
def controller_stage(s, k, legs):
    """Eqs. 5-6 and the torque loop on the sensor frame in ``s``; returns the command
    (Nm). A broken reading or a non-finite result returns NaN (the supervisor faults on
    it) and clears the filters, or the command would stay broken after a repair."""
    ti1, ti2 = s[S.F_TI1], s[S.F_TI2]
    om1, om2 = s[S.F_OM1], s[S.F_OM2]
    total = s[S.F_TH1] + s[S.F_TH2] + om1 + om2 + ti1 + ti2 + s[S.F_GRF]
    if total - total != 0.0:
        clear_filters(s)
        return math.nan, math.nan
    if s[S.POSTURE] != 0.0:
        # Slow moves and holds need no inertia compensation, and near a straight knee
        # the frame's coupled inertia takes that loop past its stability limit (the
        # load cells chattered tick to tick in holds there).
        raw1, raw2 = posture_reference(s, k, legs)
        u1, u2 = torque_loop(s, k, legs, raw1, raw2, 0.0)
    else:
        raw1, raw2 = world_reference(s, k, legs)
        u1, u2 = torque_loop(s, k, legs, raw1, raw2, k[K.INERTIA_COMP])
    if not math.isnan(s[S.ENGAGE_START]):
        fade = _smoothstep((s[S.F_T] - s[S.ENGAGE_START]) / k[K.ENGAGE_TIME])
        if fade >= 1.0:
            s[S.ENGAGE_START] = math.nan
        u1 *= fade
        u2 *= fade
    if not math.isnan(s[S.PREV_CMD1]):
        step = k[K.CMD_STEP]
        u1 = min(max(u1, s[S.PREV_CMD1] - step), s[S.PREV_CMD1] + step)
        u2 = min(max(u2, s[S.PREV_CMD2] - step), s[S.PREV_CMD2] + step)
    s[S.PREV_CMD1], s[S.PREV_CMD2] = u1, u2
    total = u1 + u2
    if total - total != 0.0:
        # A non-finite world or estimate: the filters must not keep it, or no later world
        # could be rendered.
        clear_filters(s)
    return u1, u2


class WorldController:
    """The controller's part of a rig's state ``s`` (constants ``k``), seen as an object:
    the world it renders, its blend and what it rendered in the latest tick."""

    def __init__(
        self,
        s: np.ndarray,
        k: np.ndarray,
        leg: LegModel,
        links: LinkInertia,
        dt_s: float,
        params: ControllerParameters = ControllerParameters(),
        world: World = AIR,
    ):
        self._s = s
        self.leg = leg
        self.links = links
        self.params = params
        controller_constants(k, params, dt_s)
        self._target = world
        s[S.WORLD_G], s[S.WORLD_RATIO], s[S.WORLD_DRAG] = (
            world.g_m_s2,
            world.buoyancy_ratio,
            world.drag_factor,
        )
        s[S.BLEND_START], s[S.BLEND] = -math.inf, 1.0
        clear_filters(s)

    @property
    def world(self) -> World:
        """The world rendered, at its intensity (the target of a blend in progress)."""
        return self._target

    blend = Slot(
        S.BLEND, doc="Progress of the latest world change, 0..1 (1: the world is fully rendered)."
    )

    def set_world(self, env: World, t_s: float) -> None:
        """Start blending to ``env`` (a world, or a world at an intensity) from whatever is
        rendered now, without a step. The torque is linear in the three coefficients, so
        what is rendered now is one mix of them: the new blend starts from it."""
        s = self._s
        b = s[S.BLEND]
        now = self._target.g_m_s2, self._target.buoyancy_ratio * self._target.g_m_s2
        rendered = (*now, self._target.drag_factor)
        if b < 1.0:
            rendered = tuple(
                x * b + s[source] * (1.0 - b)
                for x, source in zip(
                    rendered, (S.SOURCE_G, S.SOURCE_RG, S.SOURCE_DRAG), strict=True
                )
            )
        s[S.SOURCE_G], s[S.SOURCE_RG], s[S.SOURCE_DRAG] = rendered
        self._target = env
        s[S.WORLD_G], s[S.WORLD_RATIO], s[S.WORLD_DRAG] = (
            env.g_m_s2,
            env.buoyancy_ratio,
            env.drag_factor,
        )
        s[S.BLEND_START], s[S.BLEND] = t_s, 0.0

    def engage(self, t_s: float) -> None:
        """Fade the command in from zero, starting now (the drives were just enabled)."""
        clear_filters(self._s)
        self._s[S.ENGAGE_START] = t_s

    tau_ref = Pair(S.REF1, doc="Eq. 6's reference interaction torque (Nm) of the latest tick.")
    gravity = Pair(S.GRAV1, doc="The world's G* as rendered (Nm).")
    buoyancy = Pair(S.BUOY1, doc="The world's B* as rendered (Nm).")
    drag = Pair(S.DRAG1, doc="The world's D* as rendered (Nm).")
    limited = Slot(S.LIMITED, bool, doc="Whether the soft limit bent tau_ref in the latest tick.")
    limited_ever = Slot(
        S.LIMITED_EVER, bool, doc="Whether it ever did, since construction: a report says so."
    )
