"""Equations of motion of the two-link leg and the environment torques of the paper.

Every torque here is a *load* in the sense of Eqs. 1-2: a term on the left-hand side,
what the muscles (and the robot) must supply. With theta, omega and alpha the joint
angles, velocities and accelerations (rad, rad/s, rad/s^2; convention in
:mod:`exo_core.model.kinematics`):

    M(theta) alpha + V(theta, omega) + G*(theta) + B*(theta) + D*(theta, omega) = tau_M

- M (Eq. 7) and V (Eq. 8) come from one kinetic energy, so they agree with each other
  and with G (Eq. 9) = dU/dtheta: the drag-free leg conserves energy.
- B (Eqs. 10-11) = -(rho_F / rho_H) G.
- D has two forms. ``"paper"`` is Eq. 18 as printed, whose terms the paper derives as the
  fluid's torque on the leg (Eqs. 15-17); it is negated here so that it enters Eq. 2 as a
  load, like G and B. Its hip entry, tau_D1 - tau_D2, is not the shank drag's moment
  about the hip, so it can feed energy into the leg. ``"passive"`` integrates the
  cross-flow drag of every strip of both cylinders (the velocity component normal to
  each segment's axis, the same quadratic law and rho_F * C_D * r per unit length) and
  maps it to the joints through the strips' own Jacobians: its power D . omega is an
  integral of |v_n|^3, never negative, so it never pushes the leg.

Two paths compute the same numbers: ``*_scalar`` functions of floats for the 1 kHz tick,
and the public array functions, vectorized over any leading axes of ``theta``.
"""

import math
from typing import Literal

import numpy as np

from exo_core.model.body import LegModel
from exo_core.model.environments import Environment

DragModel = Literal["paper", "passive"]
DRAG_MODELS: tuple[str, ...] = ("paper", "passive")


# ---------------------------------------------------------------- scalar path (1 kHz)


def mass_matrix_scalar(leg: LegModel, theta2: float) -> tuple[float, float, float]:
    """(M11, M12, M22) of Eq. 7 in kg m^2; M depends on the knee angle only."""
    coupling = leg.thigh_length_m * (leg.x2 * math.cos(theta2) - leg.y2 * math.sin(theta2))
    return leg.j1 + leg.j2 + 2.0 * coupling, leg.j2 + coupling, leg.j2


def coriolis_scalar(
    leg: LegModel, theta2: float, omega1: float, omega2: float
) -> tuple[float, float]:
    """Coriolis and centrifugal torques V of Eq. 8 (Nm)."""
    h = leg.thigh_length_m * (leg.x2 * math.sin(theta2) + leg.y2 * math.cos(theta2))
    return -h * (omega2 * omega2 + 2.0 * omega1 * omega2), h * omega1 * omega1


def gravity_scalar(leg: LegModel, theta1: float, theta2: float, g: float) -> tuple[float, float]:
    """Gravity torques G of Eq. 9 (Nm) for gravitational acceleration ``g`` (m/s^2)."""
    theta12 = theta1 + theta2
    knee = g * (leg.x2 * math.sin(theta12) + leg.y2 * math.cos(theta12))
    return g * (leg.x1 * math.sin(theta1) + leg.y1 * math.cos(theta1)) + knee, knee


def strip_integrals(a: float, b: float, length: float) -> tuple[float, float]:
    """I0 = int_0^L u|u| ds and I1 = int_0^L u|u| s ds for u = a + b s, exactly.

    Where u keeps its sign the integrands are polynomials; where it crosses zero inside
    the segment, |b| L > |a| so dividing by b is well conditioned.
    """
    u_end = a + b * length
    if a * u_end >= 0.0:
        sign = 1.0 if a + u_end > 0.0 else -1.0 if a + u_end < 0.0 else 0.0
        bl = b * length
        i0 = sign * length * (a * a + a * bl + bl * bl / 3.0)
        i1 = sign * length * length * (a * a * 0.5 + a * bl * (2.0 / 3.0) + bl * bl * 0.25)
        return i0, i1
    abs_end = abs(u_end)
    cube_end = abs_end * abs_end * abs_end
    cube_a = a * a * abs(a)
    i0 = (cube_end - abs(cube_a)) / (3.0 * b)
    i1 = length * cube_end / (3.0 * b) - (u_end * cube_end - a * cube_a) / (12.0 * b * b)
    return i0, i1


def passive_drag_scalar(
    leg: LegModel, theta2: float, omega1: float, omega2: float, drag_factor: float
) -> tuple[float, float]:
    """Passive drag torques D (Nm) for ``drag_factor`` = rho_F * C_D (kg/m^3)."""
    l1 = leg.thigh_length_m
    k2 = drag_factor * leg.r2
    l1_sq = l1 * l1
    thigh = drag_factor * leg.r1 * l1_sq * l1_sq * 0.25 * omega1 * abs(omega1)
    cos2 = math.cos(theta2)
    i0, i1 = strip_integrals(l1 * omega1 * cos2, omega1 + omega2, leg.shank_length_m)
    return thigh + k2 * (l1 * cos2 * i0 + i1), k2 * i1


def paper_drag_scalar(
    leg: LegModel, theta2: float, omega1: float, omega2: float, drag_factor: float
) -> tuple[float, float]:
    """Eq. 18's drag torques as printed, negated (see the module docstring), in Nm, for
    ``drag_factor`` = rho_F * C_D (kg/m^3)."""
    l1 = leg.thigh_length_m
    l2 = leg.shank_length_m
    k2 = drag_factor * leg.r2
    omega12 = omega1 + omega2
    l1_sq = l1 * l1
    thigh = drag_factor * leg.r1 * l1_sq * l1_sq * 0.25 * omega1 * abs(omega1)
    sgn1 = math.copysign(1.0, omega1) if omega1 else 0.0
    sgn12 = math.copysign(1.0, omega12) if omega12 else 0.0
    l2_sq = l2 * l2
    tau_d2 = k2 * (
        l1_sq * l2_sq * 0.5 * omega1 * abs(omega1)
        + l2_sq * l2_sq * 0.25 * omega12 * abs(omega12)
        + l1 * l2_sq * l2 / 3.0 * omega1 * omega12 * math.cos(theta2) * (sgn1 + sgn12)
    )
    return thigh - tau_d2, tau_d2


def drag_scalar(
    leg: LegModel,
    theta2: float,
    omega1: float,
    omega2: float,
    drag_factor: float,
    model: DragModel = "passive",
) -> tuple[float, float]:
    """Drag torques D (Nm) for ``drag_factor`` = rho_F * C_D (kg/m^3)."""
    if model == "passive":
        return passive_drag_scalar(leg, theta2, omega1, omega2, drag_factor)
    if model == "paper":
        return paper_drag_scalar(leg, theta2, omega1, omega2, drag_factor)
    raise ValueError(f"drag model must be one of {DRAG_MODELS}, got {model!r}")


def environment_loads_scalar(
    leg: LegModel,
    theta1: float,
    theta2: float,
    omega1: float,
    omega2: float,
    env: Environment,
    model: DragModel = "passive",
) -> tuple[float, float, float, float, float, float]:
    """(G1, G2, B1, B2, D1, D2) of world ``env`` in Nm: what the controller renders per tick."""
    g1, g2 = gravity_scalar(leg, theta1, theta2, env.g_m_s2)
    ratio = env.buoyancy_ratio
    d1, d2 = drag_scalar(leg, theta2, omega1, omega2, env.drag_factor, model)
    return g1, g2, -ratio * g1, -ratio * g2, d1, d2


def forward_dynamics_scalar(
    leg: LegModel,
    theta1: float,
    theta2: float,
    omega1: float,
    omega2: float,
    tau1: float,
    tau2: float,
) -> tuple[float, float]:
    """Joint accelerations (rad/s^2) from M alpha = tau - V: ``tau`` is every other torque.

    Callers fold gravity, environment, muscle and interaction torques into ``tau``.
    """
    m11, m12, m22 = mass_matrix_scalar(leg, theta2)
    v1, v2 = coriolis_scalar(leg, theta2, omega1, omega2)
    r1 = tau1 - v1
    r2 = tau2 - v2
    det = m11 * m22 - m12 * m12
    return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det


# ---------------------------------------------------------------- array path


def _split(theta) -> tuple[np.ndarray, np.ndarray]:
    theta = np.asarray(theta, dtype=float)
    if theta.shape[-1:] != (2,):
        raise ValueError(f"joint arrays must have a last axis of length 2, got {theta.shape}")
    return theta[..., 0], theta[..., 1]


def mass_matrix(leg: LegModel, theta) -> np.ndarray:
    """Inertia matrix M(theta) of Eq. 7, shape (..., 2, 2), kg m^2."""
    _, theta2 = _split(theta)
    coupling = leg.thigh_length_m * (leg.x2 * np.cos(theta2) - leg.y2 * np.sin(theta2))
    m11 = leg.j1 + leg.j2 + 2.0 * coupling
    m12 = leg.j2 + coupling
    m22 = np.full_like(m11, leg.j2)
    return np.stack([np.stack([m11, m12], -1), np.stack([m12, m22], -1)], -2)


def coriolis(leg: LegModel, theta, omega) -> np.ndarray:
    """Coriolis and centrifugal torques V(theta, omega) of Eq. 8, shape (..., 2), Nm."""
    _, theta2 = _split(theta)
    omega1, omega2 = _split(omega)
    h = leg.thigh_length_m * (leg.x2 * np.sin(theta2) + leg.y2 * np.cos(theta2))
    return np.stack([-h * (omega2**2 + 2.0 * omega1 * omega2), h * omega1**2], -1)


def gravity(leg: LegModel, theta, g: float) -> np.ndarray:
    """Gravity torques G(theta) of Eq. 9 for acceleration ``g`` (m/s^2), shape (..., 2), Nm."""
    theta1, theta2 = _split(theta)
    theta12 = theta1 + theta2
    knee = g * (leg.x2 * np.sin(theta12) + leg.y2 * np.cos(theta12))
    hip = g * (leg.x1 * np.sin(theta1) + leg.y1 * np.cos(theta1)) + knee
    return np.stack([hip, knee], -1)


def buoyancy(leg: LegModel, theta, env: Environment) -> np.ndarray:
    """Buoyant torques B(theta) = -(rho_F / rho_H) G(theta) of Eqs. 10-11, Nm."""
    # The ratio, not rho: a world at an intensity below 1 has no single fluid density.
    ratio = env.buoyancy_ratio
    return -ratio * gravity(leg, theta, env.g_m_s2)


def _strip_integrals_array(a: np.ndarray, b: np.ndarray, length: float):
    u_end = a + b * length
    l2 = length * length
    same_sign = a * u_end >= 0.0
    sign = np.sign(a + u_end)
    i0_poly = sign * length * (a * a + a * b * length + b * b * l2 / 3.0)
    i1_poly = sign * l2 * (a * a / 2.0 + 2.0 * a * b * length / 3.0 + b * b * l2 / 4.0)
    safe_b = np.where(same_sign, 1.0, b)
    cube_end = np.abs(u_end) ** 3
    i0_split = (cube_end - np.abs(a) ** 3) / (3.0 * safe_b)
    i1_split = length * cube_end / (3.0 * safe_b) - (u_end * cube_end - a * np.abs(a) ** 3) / (
        12.0 * safe_b * safe_b
    )
    return np.where(same_sign, i0_poly, i0_split), np.where(same_sign, i1_poly, i1_split)


def drag(leg: LegModel, theta, omega, env: Environment, model: DragModel = "passive") -> np.ndarray:
    """Drag torques D(theta, omega) in world ``env``, shape (..., 2), Nm.

    ``model="passive"`` (default, rendered on the robot) or ``"paper"`` (Eq. 18).
    """
    _, theta2 = _split(theta)
    omega1, omega2 = _split(omega)
    l1 = leg.thigh_length_m
    l2 = leg.shank_length_m
    k1 = env.drag_factor * leg.r1
    k2 = env.drag_factor * leg.r2
    omega12 = omega1 + omega2
    cos2 = np.cos(theta2)
    thigh = k1 * l1**4 / 4.0 * omega1 * np.abs(omega1)
    if model == "passive":
        i0, i1 = _strip_integrals_array(l1 * omega1 * cos2, omega12, l2)
        return np.stack([thigh + k2 * (l1 * cos2 * i0 + i1), k2 * i1], -1)
    if model == "paper":
        tau_d2 = k2 * (
            l1 * l1 * l2 * l2 / 2.0 * omega1 * np.abs(omega1)
            + l2**4 / 4.0 * omega12 * np.abs(omega12)
            + l1 * l2**3 / 3.0 * omega1 * omega12 * cos2 * (np.sign(omega1) + np.sign(omega12))
        )
        return np.stack([thigh - tau_d2, tau_d2], -1)
    raise ValueError(f"drag model must be one of {DRAG_MODELS}, got {model!r}")


def potential_energy(leg: LegModel, theta, g: float) -> np.ndarray:
    """Gravitational potential energy U (J) with G = dU/dtheta; zero at the hip's height."""
    theta1, theta2 = _split(theta)
    theta12 = theta1 + theta2
    return g * (
        -leg.x1 * np.cos(theta1)
        + leg.y1 * np.sin(theta1)
        - leg.x2 * np.cos(theta12)
        + leg.y2 * np.sin(theta12)
    )


def kinetic_energy(leg: LegModel, theta, omega) -> np.ndarray:
    """Kinetic energy 1/2 omega^T M omega (J)."""
    m = mass_matrix(leg, theta)
    omega = np.asarray(omega, dtype=float)
    return 0.5 * np.einsum("...i,...ij,...j->...", omega, m, omega)


def inverse_dynamics(
    leg: LegModel,
    theta,
    omega,
    alpha,
    env: Environment,
    model: DragModel = "passive",
) -> np.ndarray:
    """Muscle torque tau_M that Eq. 2 needs for the motion (theta, omega, alpha) in ``env``."""
    m = mass_matrix(leg, theta)
    inertial = np.einsum("...ij,...j->...i", m, np.asarray(alpha, dtype=float))
    return (
        inertial
        + coriolis(leg, theta, omega)
        + gravity(leg, theta, env.g_m_s2)
        + buoyancy(leg, theta, env)
        + drag(leg, theta, omega, env, model)
    )
