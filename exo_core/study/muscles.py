"""Seven hip and knee muscle groups, and static optimization of their forces.

Model. The groups, their maximum isometric forces and their moment arms are those of
Song S, Geyer H (2015), "A neural circuitry that emphasizes spinal feedback generates
diverse behaviours of human locomotion", J. Physiol. 593(16):3493-3511, the sagittal
groups of its musculoskeletal model (the Geyer & Herr 2010 model, IEEE TNSRE
18(3):263-273, extended by RF and BFSH). The numbers below are the values of the
authors' public model-parameter script (``nms_MechInit.m``, S. Song 2014, "modified
from Hartmut Geyer"):

=====  =======================  ========  ==================  ==========================
group  muscle                   Fmax (N)  hip arm (m)         knee arm (m)
=====  =======================  ========  ==================  ==========================
HFL    hip flexors (iliopsoas)  2000      0.08, flexion       -
GLU    gluteals                 1500      0.08, extension     -
HAM    hamstrings               3000      0.08, extension     0.05, flexion
RF     rectus femoris           1200      0.08, flexion       0.06 -> 0.04, extension
VAS    vasti                    6000      -                   0.06 -> 0.04, extension
BFSH   biceps femoris s. h.     350       -                   0.04, flexion
GAS    gastrocnemius            1500      -                   0.05 -> 0.02, flexion
=====  =======================  ========  ==================  ==========================

Hip arms are constant. An entry ``r_max -> r_min`` is Geyer & Herr's angle-dependent arm
``r(phi) = r_max cos(s (phi - phi_max))``, with ``s`` chosen so that ``r(phi_min) =
r_min``; ``phi`` is their knee angle, the inner angle between thigh and shank (pi when
straight), so ``phi = pi + theta2`` here. RF and VAS: ``phi_max`` 165 deg, ``phi_min``
45 deg; GAS: 140 deg and 45 deg. The gastrocnemius also crosses the ankle; the ankle is
not modelled, so it acts here as a knee flexor only. The model is Song & Geyer's generic
80 kg adult; it is not rescaled to the subject.

Signs follow :mod:`exo_core.model.kinematics`: a muscle's torque on joint j is ``R[j, i] F_i``
with ``R`` signed, positive towards positive angle. Hip flexors therefore have a
positive hip arm; knee flexion is negative ``theta2``, so knee flexors (HAM, BFSH, GAS)
have a negative knee arm and knee extensors (RF, VAS) a positive one.

Static optimization. For joint torques ``tau`` (Nm, hip and knee) it finds the forces
that minimise the sum of squared activations ``a_i = F_i / Fmax_i`` subject to
``R(theta) F = tau`` and ``0 <= F <= Fmax``. In activations the problem is
``min |a|^2 / 2`` s.t. ``C a = tau``, ``0 <= a <= 1``, with ``C = R diag(Fmax)``: two
equations, seven bounded unknowns, solved exactly for every sample at once:

- Its dual is a smooth convex function of two multipliers ``lambda`` whose gradient is
  ``C clip(C^T lambda, 0, 1) - tau``; the primal solution is ``a = clip(C^T lambda, 0,
  1)``. A damped (Levenberg-Marquardt) semismooth Newton iteration with Armijo
  backtracking finds the root; once the set of muscles at their bounds is right, one
  step solves the remaining linear system exactly.
- The torques the bounds allow form a zonotope (a convex polygon, the sum of the seven
  segments ``[0, 1] c_i``). A torque outside it is infeasible: the solver returns the
  least-violating forces instead (the polygon's nearest point in hip/knee Nm, reached
  with the smallest sum of squared activations) and flags the sample. Torques within
  ``FEASIBILITY_TOL_NM`` of the boundary, inside or out, are solved the same exact way
  on the boundary; those inside count as feasible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from exo_core.errors import ParameterError
from exo_core.model import dynamics

if TYPE_CHECKING:
    from exo_core.model.body import LegModel
    from exo_core.model.environments import Environment
    from exo_core.model.gait import FourierGait

TorqueBasis = Literal["environment", "muscle"]
TORQUE_BASES: tuple[str, ...] = ("environment", "muscle")

FEASIBILITY_TOL_NM = 1e-9
"""Torques closer than this to the feasible set's boundary are solved on the boundary."""

_RESIDUAL_TOL_NM = 1e-10
_MAX_NEWTON_STEPS = 100
_ARMIJO = 1e-4
_BACKTRACKS = np.float64(0.5) ** np.arange(40)
# The bisection's bracket on nu, 2 / min|d_j| wide, shrinks by 2^-110: far below the
# resolution of a double.
_BISECTIONS = 110


@dataclass(frozen=True, slots=True)
class MuscleGroup:
    """One muscle group: maximum isometric force and signed moment arms.

    ``hip_arm_m`` is constant (m, signed as in the module docstring). The knee arm is
    ``knee_sign * r_max * cos(s * (phi - phi_max))`` with ``phi = pi + theta2`` and
    ``s`` such that the arm is ``knee_min_m`` at ``knee_phi_min_rad``; a constant knee
    arm has ``knee_min_m == knee_max_m``.
    """

    name: str
    short: str
    fmax_n: float
    hip_arm_m: float
    knee_sign: float
    knee_max_m: float
    knee_min_m: float
    knee_phi_max_rad: float
    knee_phi_min_rad: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.fmax_n) and self.fmax_n > 0.0):
            raise ParameterError("fmax_n", f"must be finite and > 0 N, got {self.fmax_n!r}")
        if not 0.0 <= self.knee_min_m <= self.knee_max_m < 0.2:
            raise ParameterError(
                "knee_min_m", "knee arms must satisfy 0 <= knee_min_m <= knee_max_m < 0.2 m"
            )
        if self.knee_min_m < self.knee_max_m and self.knee_phi_min_rad == self.knee_phi_max_rad:
            raise ParameterError(
                "knee_phi_min_rad", "an angle-dependent knee arm needs phi_min != phi_max"
            )
        if self.knee_sign not in (-1.0, 0.0, 1.0):
            raise ParameterError("knee_sign", f"must be -1, 0 or 1, got {self.knee_sign!r}")

    @property
    def knee_scale(self) -> float:
        """``s`` of the knee arm's cosine (1/rad); 0 for a constant arm."""
        if self.knee_max_m == 0.0 or self.knee_min_m == self.knee_max_m:
            return 0.0
        return math.acos(self.knee_min_m / self.knee_max_m) / (
            self.knee_phi_min_rad - self.knee_phi_max_rad
        )


_FLEXOR, _EXTENSOR = 1.0, -1.0  # hip: flexion is positive theta1
_KNEE_EXTENSOR, _KNEE_FLEXOR = 1.0, -1.0  # knee: flexion is negative theta2


def _group(
    name: str,
    short: str,
    fmax_n: float,
    hip_arm_m: float = 0.0,
    knee: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0),
) -> MuscleGroup:
    """A group from Song & Geyer's table; ``knee`` is (sign, r_max m, r_min m, phi_max
    deg, phi_min deg), with r_min = r_max for a constant arm."""
    sign, r_max, r_min, phi_max_deg, phi_min_deg = knee
    return MuscleGroup(
        name, short, fmax_n, hip_arm_m, sign, r_max, r_min,
        math.radians(phi_max_deg), math.radians(phi_min_deg),
    )  # fmt: skip


SONG_GEYER_2015: tuple[MuscleGroup, ...] = (
    _group("hip_flexors", "HFL", 2000.0, _FLEXOR * 0.08),
    _group("gluteals", "GLU", 1500.0, _EXTENSOR * 0.08),
    _group("hamstrings", "HAM", 3000.0, _EXTENSOR * 0.08, (_KNEE_FLEXOR, 0.05, 0.05, 0.0, 0.0)),
    _group(
        "rectus_femoris", "RF", 1200.0, _FLEXOR * 0.08, (_KNEE_EXTENSOR, 0.06, 0.04, 165.0, 45.0)
    ),
    _group("vasti", "VAS", 6000.0, knee=(_KNEE_EXTENSOR, 0.06, 0.04, 165.0, 45.0)),
    _group("biceps_femoris_short_head", "BFSH", 350.0, knee=(_KNEE_FLEXOR, 0.04, 0.04, 0.0, 0.0)),
    _group("gastrocnemius", "GAS", 1500.0, knee=(_KNEE_FLEXOR, 0.05, 0.02, 140.0, 45.0)),
)
"""The seven groups of Song & Geyer (2015), in the order of every (..., 7) array here."""

MUSCLE_NAMES: tuple[str, ...] = tuple(m.name for m in SONG_GEYER_2015)
HAMSTRINGS = MUSCLE_NAMES.index("hamstrings")
RECTUS_FEMORIS = MUSCLE_NAMES.index("rectus_femoris")


def _theta(theta) -> np.ndarray:
    theta = np.asarray(theta, dtype=float)
    if theta.ndim != 2 or theta.shape[1] != 2:
        raise ParameterError("theta", f"must have shape (n, 2) (hip, knee; rad), got {theta.shape}")
    if not np.all(np.isfinite(theta)):
        raise ParameterError("theta", "joint angles must be finite")
    return theta


def moment_arms(theta, muscles: tuple[MuscleGroup, ...] = SONG_GEYER_2015) -> np.ndarray:
    """Signed moment-arm matrices ``R(theta)``, shape (n, 2, n_muscles), in m.

    ``theta`` is (n, 2) (hip, knee; rad). Row 0 is the hip, row 1 the knee; a force
    ``F`` (N) gives joint torques ``R @ F`` (Nm).
    """
    theta = _theta(theta)
    phi = math.pi + theta[:, 1]
    arms = np.zeros((theta.shape[0], 2, len(muscles)))
    for i, m in enumerate(muscles):
        arms[:, 0, i] = m.hip_arm_m
        arms[:, 1, i] = (
            m.knee_sign * m.knee_max_m * np.cos(m.knee_scale * (phi - m.knee_phi_max_rad))
        )
    return arms


@dataclass(frozen=True, slots=True, eq=False)
class MuscleSolution:
    """Static-optimization result for n samples.

    Attributes
    ----------
    forces_n : ndarray, shape (n, n_muscles)
        Muscle forces, N, within ``[0, Fmax]``.
    activations : ndarray, shape (n, n_muscles)
        ``forces_n / Fmax``, in [0, 1].
    residual_nm : ndarray, shape (n, 2)
        ``R F - tau`` per joint, Nm: below 1e-9 Nm where ``feasible``, else what the
        bounds leave unmet (the smallest possible, in the Euclidean norm).
    feasible : ndarray of bool, shape (n,)
        Whether ``tau`` lies within what the muscles can produce at that posture.
    names : tuple of str
        Muscle group of each column.
    """

    forces_n: np.ndarray
    activations: np.ndarray
    residual_nm: np.ndarray
    feasible: np.ndarray
    names: tuple[str, ...]

    @property
    def infeasible_samples(self) -> np.ndarray:
        """Indices of the samples whose torque the muscles cannot produce."""
        return np.flatnonzero(~self.feasible)

    def force(self, name: str) -> np.ndarray:
        """Force of muscle group ``name`` over the samples, N."""
        if name not in self.names:
            raise ParameterError("name", f"unknown muscle {name!r}; known: {', '.join(self.names)}")
        return self.forces_n[:, self.names.index(name)]


def _dual_value(s: np.ndarray, lam: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Dual objective sum_i h(s_i) - lambda . tau, with h the conjugate of a^2/2 on [0, 1]."""
    h = np.where(s <= 0.0, 0.0, np.where(s >= 1.0, s - 0.5, 0.5 * s * s))
    return h.sum(axis=-1) - np.einsum("...j,...j->...", lam, tau)


def _accepted(ca, ta, la, s, grad, norm, step, t):
    """Which steps ``t`` (m, j) along ``step`` to accept, and the dual values there.

    Armijo's sufficient decrease of the dual, or, where that decrease drops below the
    dual's rounding error near the solution, a shrinking gradient.
    """
    trial = la[:, None, :] + t[..., None] * step[:, None, :]
    s_trial = np.einsum("mjk,mtj->mtk", ca, trial)
    value = _dual_value(s_trial, trial, ta[:, None, :])
    slope = np.einsum("mj,mj->m", grad, step)
    armijo = value <= _dual_value(s, la, ta)[:, None] + _ARMIJO * t * slope[:, None]
    grad_trial = np.einsum("mjk,mtk->mtj", ca, np.clip(s_trial, 0.0, 1.0)) - ta[:, None, :]
    shrinks = np.linalg.norm(grad_trial, axis=-1) <= (1.0 - _ARMIJO * t) * norm[:, None]
    return armijo | shrinks, value


def _step_length(ca, ta, la, s, grad, norm, step) -> np.ndarray:
    """Step length (m,) for each sample: the full step where accepted, else backtracked."""
    ok, _ = _accepted(ca, ta, la, s, grad, norm, step, np.ones((la.shape[0], 1)))
    length = np.ones(la.shape[0])
    retry = ~ok[:, 0]
    if retry.any():
        t = np.broadcast_to(_BACKTRACKS[1:], (int(retry.sum()), _BACKTRACKS.size - 1))
        ok, value = _accepted(
            ca[retry], ta[retry], la[retry], s[retry], grad[retry], norm[retry], step[retry], t
        )
        pick = np.where(ok.any(axis=1), np.argmax(ok, axis=1), np.argmin(value, axis=1))
        length[retry] = _BACKTRACKS[1:][pick]
    return length


def _solve_interior(c: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Activations (m, k) for torques strictly inside the feasible set.

    ``c`` is (m, 2, k) (Nm per unit activation), ``tau`` (m, 2). The dual function is
    coercive there, so the damped Newton iteration converges from any start; the start
    is the multiplier of the unbounded least-norm solution.
    """
    lam = np.linalg.solve(c @ np.swapaxes(c, -1, -2), tau[..., None])[..., 0]
    scale = np.linalg.norm(c, axis=-2).mean(axis=-1)  # Nm, sets the damping's units
    active = np.arange(tau.shape[0])
    for _ in range(_MAX_NEWTON_STEPS):
        ca, ta, la = c[active], tau[active], lam[active]
        s = np.einsum("mjk,mj->mk", ca, la)
        a = np.clip(s, 0.0, 1.0)
        grad = np.einsum("mjk,mk->mj", ca, a) - ta
        norm = np.linalg.norm(grad, axis=-1)
        going = norm > _RESIDUAL_TOL_NM
        if not going.any():
            break
        active = active[going]
        ca, ta, la, s, grad, norm = (v[going] for v in (ca, ta, la, s, grad, norm))
        free = ((s > 0.0) & (s < 1.0)).astype(float)
        hess = np.einsum("mjk,mk,mlk->mjl", ca, free, ca)
        # The free muscles may span fewer than two directions (their Hessian is then
        # singular); damping in proportion to the gradient keeps the step finite and
        # vanishes at the solution, so convergence stays quadratic.
        damping = (norm * scale[active])[:, None, None] * np.eye(2)
        step = -np.linalg.solve(hess + damping, grad[..., None])[..., 0]
        lam[active] = la + _step_length(ca, ta, la, s, grad, norm, step)[:, None] * step
    s = np.einsum("mjk,mj->mk", c, lam)
    return np.clip(s, 0.0, 1.0)


@dataclass(frozen=True, slots=True, eq=False)
class _Boundary:
    """Each sample's feasible polygon relative to its torque (see :func:`_boundary`).

    ``signed_nm`` (m,): distance from the torque to the polygon's boundary, negative
    inside. ``full`` (m, k): muscles at full activation on the nearest edge. ``shared``
    (m, k): signed length (Nm) along that edge of the muscles parallel to it, zero for
    the others. ``position_nm`` (m,): where the nearest point lies along the edge, as the
    sum those parallel muscles must contribute.
    """

    signed_nm: np.ndarray
    full: np.ndarray
    shared: np.ndarray
    position_nm: np.ndarray


def _boundary(c: np.ndarray, tau: np.ndarray) -> _Boundary:
    """Distance from ``tau`` (m, 2) to the boundary of the torques ``C a``, 0 <= a <= 1.

    That set is a zonotope, a convex polygon whose every edge is parallel to a
    generator ``c_i`` (a column of ``c``, (m, 2, k)). On the edge with outward unit
    normal ``u``, the muscles with ``u . c_j > 0`` are at full activation, those with
    ``u . c_j < 0`` off, and those parallel to the edge (``c_i`` among them) together
    span the edge.
    """
    m = c.shape[0]
    cx, cy = c[:, 0, :], c[:, 1, :]  # (m, k): hip and knee parts of each generator
    length = np.hypot(cx, cy)
    # A muscle with no arm at this posture adds nothing; any direction then gives a
    # valid supporting halfplane, so its edge is taken along the hip axis.
    some = length > 0.0
    ex = np.tile(np.where(some, cx / np.where(some, length, 1.0), 1.0), 2)
    ey = np.tile(np.where(some, cy / np.where(some, length, 1.0), 0.0), 2)
    sign = np.repeat([1.0, -1.0], c.shape[2])
    ux, uy = -ey * sign, ex * sign  # (m, 2k): outward normals, both edges per c_i
    dots = ux[:, :, None] * cx[:, None, :] + uy[:, :, None] * cy[:, None, :]  # (m, 2k, k)
    # Pure hip or pure knee muscles are exactly parallel; the tolerance only absorbs
    # rounding in u . c_j.
    tol = 1e-12 * length.max(axis=-1)[:, None, None]
    full = dots > tol
    shared = (ex[:, :, None] * cx[:, None, :] + ey[:, :, None] * cy[:, None, :]) * (
        np.abs(dots) <= tol
    )
    dx = tau[:, 0, None] - np.where(full, cx[:, None, :], 0.0).sum(axis=-1)  # (m, 2k):
    dy = tau[:, 1, None] - np.where(full, cy[:, None, :], 0.0).sum(axis=-1)  # from edge base
    low = np.minimum(shared, 0.0).sum(axis=-1)
    high = np.maximum(shared, 0.0).sum(axis=-1)
    position = np.clip(dx * ex + dy * ey, low, high)
    distance = np.hypot(dx - position * ex, dy - position * ey)
    # Inside, every edge's halfplane holds and the distance to the boundary is the
    # smallest distance to an edge line: the largest (least negative) excess.
    excess = dx * ux + dy * uy
    inside = np.all(excess <= 0.0, axis=1)
    edge = np.argmin(distance, axis=1)
    rows = np.arange(m)
    return _Boundary(
        signed_nm=np.where(inside, excess.max(axis=1), distance[rows, edge]),
        full=full[rows, edge],
        shared=shared[rows, edge],
        position_nm=position[rows, edge],
    )


def _solve_on_edge(full: np.ndarray, shared: np.ndarray, position: np.ndarray) -> np.ndarray:
    """Activations (m, k) of the nearest boundary point found by :func:`_boundary`.

    Muscles not parallel to the edge are at their bounds; the parallel ones contribute
    ``position`` with the least sum of squares, ``a_j = clip(nu d_j, 0, 1)`` for their
    signed lengths ``d_j``, with ``nu`` found by bisection on the nondecreasing sum.
    """
    parallel = shared != 0.0
    bound = 1.0 / np.min(np.where(parallel, np.abs(shared), np.inf), axis=1)
    low, high = -bound, bound.copy()
    for _ in range(_BISECTIONS):
        mid = 0.5 * (low + high)
        below = np.sum(shared * np.clip(mid[:, None] * shared, 0.0, 1.0), axis=1) < position
        low = np.where(below, mid, low)
        high = np.where(below, high, mid)
    nu = 0.5 * (low + high)
    return np.where(parallel, np.clip(nu[:, None] * shared, 0.0, 1.0), full.astype(float))


def static_optimization(
    tau, theta, muscles: tuple[MuscleGroup, ...] = SONG_GEYER_2015
) -> MuscleSolution:
    """Muscle forces that produce joint torques ``tau`` at angles ``theta``.

    Minimises the sum of squared activations subject to ``R(theta) F = tau`` and
    ``0 <= F <= Fmax`` (module docstring), for every sample at once.

    Parameters
    ----------
    tau : array_like, shape (n, 2)
        Hip and knee torques the muscles must supply, Nm (``inverse_dynamics``).
    theta : array_like, shape (n, 2)
        Hip and knee angles, rad (:mod:`exo_core.model.kinematics`).
    muscles : tuple of MuscleGroup
        The model; Song & Geyer (2015) by default.

    Returns
    -------
    MuscleSolution
        Forces, activations, the unmet torque and which samples were feasible.
    """
    theta = _theta(theta)
    tau = np.asarray(tau, dtype=float)
    if tau.shape != theta.shape:
        raise ParameterError("tau", f"must have shape {theta.shape} like theta, got {tau.shape}")
    if not np.all(np.isfinite(tau)):
        raise ParameterError("tau", "joint torques must be finite")
    fmax = np.array([m.fmax_n for m in muscles])
    c = moment_arms(theta, muscles) * fmax
    edge = _boundary(c, tau)
    interior = edge.signed_nm < -FEASIBILITY_TOL_NM
    a = np.empty_like(c[:, 0, :])
    if interior.any():
        a[interior] = _solve_interior(c[interior], tau[interior])
    rim = ~interior
    if rim.any():
        a[rim] = _solve_on_edge(edge.full[rim], edge.shared[rim], edge.position_nm[rim])
    residual = np.einsum("njk,nk->nj", c, a) - tau
    return MuscleSolution(
        forces_n=a * fmax,
        activations=a,
        residual_nm=residual,
        feasible=edge.signed_nm <= FEASIBILITY_TOL_NM,
        names=tuple(m.name for m in muscles),
    )


@dataclass(frozen=True, slots=True, eq=False)
class WorldMuscleForces:
    """Muscle forces over one gait cycle in one world (the "simulation" of Figs. 5-6).

    ``t_s`` (n,) s from heel strike, ``phase_pct`` (n,) 0-100 %, ``theta`` (n, 2) rad,
    ``tau_nm`` (n, 2) the torque the muscles supply (Nm; see
    :func:`muscle_forces_for_world`), ``solution`` its static optimization.
    """

    environment: Environment
    t_s: np.ndarray
    phase_pct: np.ndarray
    theta: np.ndarray
    tau_nm: np.ndarray
    solution: MuscleSolution

    @property
    def hamstrings_n(self) -> np.ndarray:
        """HAM force over the cycle, N."""
        return self.solution.forces_n[:, HAMSTRINGS]

    @property
    def rectus_femoris_n(self) -> np.ndarray:
        """RF force over the cycle, N."""
        return self.solution.forces_n[:, RECTUS_FEMORIS]


def muscle_forces_for_world(
    leg: LegModel,
    gait: FourierGait,
    env: Environment,
    torque: TorqueBasis = "environment",
    n_samples: int = 1000,
    drag_model: dynamics.DragModel = "passive",
    muscles: tuple[MuscleGroup, ...] = SONG_GEYER_2015,
) -> WorldMuscleForces:
    """Static-optimization muscle forces along one cycle of ``gait`` walked in ``env``.

    ``torque`` picks what the muscles must supply:

    - ``"environment"`` (the paper's "simulation" line of Figs. 5-6): the world's
      gravity, buoyancy and drag, ``G* + B* + D*`` of Fig. 4(e), from which the paper
      estimates the RF and HAM forces.
    - ``"muscle"``: the whole muscle torque of Eq. 2, those loads plus the leg's own
      inertia and Coriolis terms: what a subject walking this gait must produce.
    """
    if torque not in TORQUE_BASES:
        raise ParameterError("torque", f"must be one of {TORQUE_BASES}, got {torque!r}")
    t, theta, omega, alpha = gait.cycle(n_samples)
    if torque == "muscle":
        tau = dynamics.inverse_dynamics(leg, theta, omega, alpha, env, drag_model)
    else:
        tau = (
            dynamics.gravity(leg, theta, env.g_m_s2)
            + dynamics.buoyancy(leg, theta, env)
            + dynamics.drag(leg, theta, omega, env, drag_model)
        )
    return WorldMuscleForces(
        environment=env,
        t_s=t,
        phase_pct=100.0 * t / gait.stride_time_s,
        theta=theta,
        tau_nm=tau,
        solution=static_optimization(tau, theta, muscles),
    )
