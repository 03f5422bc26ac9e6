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

The estimated parameters (``leg``, ``links``) may differ from the truth; that mismatch
is how a real identification error shows up.
"""

import math
from dataclasses import dataclass

from exo_core import dynamics, grf
from exo_core.body import LegModel, LinkInertia
from exo_core.dynamics import DRAG_MODELS, DragModel, gravity_scalar
from exo_core.environments import EARTH_G_M_S2, PRESETS, World
from exo_core.errors import ParameterError
from exo_core.robot import CommandFrame, SensorFrame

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
    # alone no longer reaches the supervisor's rate limit.
    grf_filter_hz: float = 30.0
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


class WorldController:
    """Renders a world on the leg; ``update`` runs once per tick."""

    def __init__(
        self,
        leg: LegModel,
        links: LinkInertia,
        params: ControllerParameters = ControllerParameters(),
        world: World = AIR,
    ):
        self.leg = leg
        self.links = links
        self.params = params
        self._sources: list[tuple[World, float]] = []
        self._target = world
        self._blend_start = -math.inf
        self._blend = 1.0
        self._clear_filters()
        # Published each tick for telemetry (Nm).
        self.tau_ref = (0.0, 0.0)
        self.gravity = (0.0, 0.0)
        self.buoyancy = (0.0, 0.0)
        self.drag = (0.0, 0.0)
        self.limited = False
        self.limited_ever = False  # since construction: a report says so

    @property
    def world(self) -> World:
        """The world rendered, at its intensity (the target of a blend in progress)."""
        return self._target

    @property
    def blend(self) -> float:
        """Progress of the latest world change, 0..1 (1: the world is fully rendered)."""
        return self._blend

    def set_world(self, env: World, t_s: float) -> None:
        """Start blending to ``env`` (a world, or a world at an intensity) from whatever is
        rendered now, without a step."""
        s = self._blend
        weights: dict[World, float] = {}
        for source, w in self._sources:
            weights[source] = weights.get(source, 0.0) + w * (1.0 - s)
        weights[self._target] = weights.get(self._target, 0.0) + s
        self._sources = [(e, w) for e, w in weights.items() if w > 1e-12]
        self._target = env
        self._blend_start = t_s
        self._blend = 0.0

    def _clear_filters(self) -> None:
        """Forget the filters' history (a NaN reading, say, would otherwise stay in it)."""
        self._prev_omega = None
        self._alpha = [0.0, 0.0]
        self._lead = [0.0, 0.0]
        self._prev_ref = None
        self._prev_err = [0.0, 0.0]
        self._grf_stage = 0.0  # the insole filter's first stage
        self._grf = 0.0
        self._engage_start: float | None = None
        self._err_rate = [0.0, 0.0]
        self._prev_command: tuple[float, float] | None = None

    def engage(self, t_s: float) -> None:
        """Fade the command in from zero, starting now (the drives were just enabled)."""
        self._clear_filters()
        self._engage_start = t_s

    def update(self, t_s: float, dt_s: float, frame: SensorFrame) -> CommandFrame:
        p, leg = self.params, self.leg
        ti1, ti2 = frame.tau_int1, frame.tau_int2
        total = frame.theta1 + frame.theta2 + frame.omega1 + frame.omega2 + ti1 + ti2 + frame.grf_n
        if total - total != 0.0:
            # A broken reading: the supervisor faults on it; the filters must not keep it,
            # or the command would stay broken after the sensor is repaired.
            self._clear_filters()
            return CommandFrame(math.nan, math.nan)
        # The leg's posture, from the frame's and the cuff's: what the world acts on.
        th1 = frame.theta1 - ti1 / p.cuff_stiffness_hip_nm_rad
        th2 = frame.theta2 - ti2 / p.cuff_stiffness_knee_nm_rad
        om1, om2 = frame.omega1, frame.omega2
        model = p.drag_model

        s = smoothstep((t_s - self._blend_start) / p.blend_time_s)
        self._blend = s
        # Every world's G, B and D are g, -rho/rho_H * g and rho * C_D times the same
        # unit-world torques, so one evaluation serves the world, the blend and the air.
        gu1, gu2 = dynamics.gravity_scalar(leg, th1, th2, 1.0)
        du1, du2 = dynamics.drag_scalar(leg, th2, om1, om2, 1.0, model)
        env = self._target
        gravity = env.g_m_s2 * s
        buoyancy = -env.buoyancy_ratio * gravity
        drag = env.drag_factor * s
        if s >= 1.0:
            self._sources = []
        else:
            for source, w in self._sources:
                weight = w * (1.0 - s)
                gravity += source.g_m_s2 * weight
                buoyancy -= source.buoyancy_ratio * source.g_m_s2 * weight
                drag += source.drag_factor * weight
        g1, g2 = gravity * gu1, gravity * gu2
        b1, b2 = buoyancy * gu1, buoyancy * gu2
        d1, d2 = drag * du1, drag * du2
        self.gravity, self.buoyancy, self.drag = (g1, g2), (b1, b2), (d1, d2)

        air_weight = AIR.g_m_s2 * (1.0 - AIR.buoyancy_ratio)
        ag1, ag2 = air_weight * gu1, air_weight * gu2
        ad1, ad2 = AIR.drag_factor * du1, AIR.drag_factor * du2
        a_grf = 1.0 - math.exp(-4.0 * math.pi * p.grf_filter_hz * dt_s)
        self._grf_stage += a_grf * (frame.grf_n - self._grf_stage)
        self._grf += a_grf * (self._grf_stage - self._grf)
        f1, f2 = grf.grf_joint_torques(leg.thigh_length_m, leg.shank_length_m, th1, th2, self._grf)
        raw1 = ag1 + ad1 - (g1 + b1 + d1) - f1
        raw2 = ag2 + ad2 - (g2 + b2 + d2) - f2
        ref1 = soft_limit(raw1, p.render_limit_hip_nm)
        ref2 = soft_limit(raw2, p.render_limit_knee_nm)
        self.limited = ref1 != raw1 or ref2 != raw2
        self.limited_ever = self.limited_ever or self.limited
        self.tau_ref = (ref1, ref2)

        # From here on, the frame's own state: Eq. 5 compensates the exoskeleton itself.
        th1, th2, om1, om2 = frame.theta1, frame.theta2, frame.omega1, frame.omega2
        # Acceleration and the reference's rate, through first-order filters: both come
        # from differences of noisy measurements.
        a_acc = 1.0 - math.exp(-2.0 * math.pi * p.acceleration_filter_hz * dt_s)
        a_lead = 1.0 - math.exp(-2.0 * math.pi * p.lead_filter_hz * dt_s)
        if self._prev_omega is not None:
            self._alpha[0] += a_acc * ((om1 - self._prev_omega[0]) / dt_s - self._alpha[0])
            self._alpha[1] += a_acc * ((om2 - self._prev_omega[1]) / dt_s - self._alpha[1])
            self._lead[0] += a_lead * ((ref1 - self._prev_ref[0]) / dt_s - self._lead[0])
            self._lead[1] += a_lead * ((ref2 - self._prev_ref[1]) / dt_s - self._lead[1])
        self._prev_omega = (om1, om2)
        self._prev_ref = (ref1, ref2)

        # Eq. 5: the exoskeleton's own dynamics and friction, from the estimates.
        comp1, comp2 = frame_compensation(
            self.links,
            th1,
            th2,
            om1,
            om2,
            p.inertia_compensation * self._alpha[0],
            p.inertia_compensation * self._alpha[1],
            (p.coulomb_hip_nm, p.coulomb_knee_nm),
            (p.viscous_hip_nm_s_rad, p.viscous_knee_nm_s_rad),
        )

        # Fig. 3: PD on the interaction-torque error, plus a lead for the actuator lag.
        e1 = ref1 - ti1
        e2 = ref2 - ti2
        self._err_rate[0] += a_lead * ((e1 - self._prev_err[0]) / dt_s - self._err_rate[0])
        self._err_rate[1] += a_lead * ((e2 - self._prev_err[1]) / dt_s - self._err_rate[1])
        self._prev_err = [e1, e2]
        tc = 1.0 / (2.0 * math.pi * p.actuator_bandwidth_hz)
        u1 = (
            comp1 + ref1 + tc * self._lead[0] + p.torque_kp * e1 + p.torque_kd_s * self._err_rate[0]
        )
        u2 = (
            comp2 + ref2 + tc * self._lead[1] + p.torque_kp * e2 + p.torque_kd_s * self._err_rate[1]
        )
        if self._engage_start is not None:
            k = smoothstep((t_s - self._engage_start) / p.engage_time_s)
            if k >= 1.0:
                self._engage_start = None
            u1 *= k
            u2 *= k
        if self._prev_command is not None:
            step = p.command_rate_max_nm_s * dt_s
            c1, c2 = self._prev_command
            u1 = min(max(u1, c1 - step), c1 + step)
            u2 = min(max(u2, c2 - step), c2 + step)
        self._prev_command = (u1, u2)
        total = u1 + u2
        if total - total != 0.0:
            # A non-finite world or estimate: the supervisor faults on the command, and
            # the filters must not keep it, or no later world could be rendered.
            self._clear_filters()
        return CommandFrame(u1, u2)
