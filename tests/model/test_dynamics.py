import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exo_core.model import dynamics
from exo_core.model.body import PAPER_SUBJECT
from exo_core.model.environments import HUMAN_DENSITY_KG_M3, PRESETS, Environment
from exo_core.study.analysis import positive_work_fraction

LEG = PAPER_SUBJECT
# An off-axis leg exercises the Y terms of Eqs. 7-9 too.
SKEWED = dataclasses.replace(LEG, y1=0.12, y2=-0.08)

angle1 = st.floats(-0.6, 1.2)
angle2 = st.floats(-1.9, 0.05)
speed = st.floats(-12.0, 12.0)
density = st.floats(0.0, 3000.0)
viscosity = st.floats(1e-5, 1e5)
legs = st.sampled_from([LEG, SKEWED])


@given(legs, angle1, angle2)
def test_mass_matrix_symmetric_positive_definite(leg, t1, t2):
    m = dynamics.mass_matrix(leg, [t1, t2])
    assert m.shape == (2, 2)
    assert m[0, 1] == m[1, 0]
    assert np.all(np.linalg.eigvalsh(m) > 0)


@given(legs, angle1, angle2, speed, speed, density, viscosity)
def test_scalar_path_equals_array_path(leg, t1, t2, w1, w2, rho, mu):
    env = Environment("x", "X", 9.81, rho, mu)
    m11, m12, m22 = dynamics.mass_matrix_scalar(leg, t2)
    assert np.allclose(dynamics.mass_matrix(leg, [t1, t2]), [[m11, m12], [m12, m22]], rtol=1e-13)
    assert np.allclose(
        dynamics.coriolis(leg, [t1, t2], [w1, w2]), dynamics.coriolis_scalar(leg, t2, w1, w2)
    )
    assert np.allclose(
        dynamics.gravity(leg, [t1, t2], 9.81), dynamics.gravity_scalar(leg, t1, t2, 9.81)
    )
    for model in dynamics.DRAG_MODELS:
        array = dynamics.drag(leg, [t1, t2], [w1, w2], env, model)
        scalar = dynamics.drag_scalar(leg, t2, w1, w2, env.drag_factor, model)
        assert np.allclose(array, scalar, rtol=1e-9, atol=1e-9)
        loads = dynamics.environment_loads_scalar(leg, t1, t2, w1, w2, env, model)
        assert np.allclose(loads[4:], array, rtol=1e-9, atol=1e-9)
        assert np.allclose(loads[2:4], dynamics.buoyancy(leg, [t1, t2], env), atol=1e-12)
        assert np.allclose(loads[:2], dynamics.gravity(leg, [t1, t2], 9.81), atol=1e-12)


def test_array_functions_broadcast_over_trajectories():
    rng = np.random.default_rng(1)
    theta = rng.uniform(-1, 1, (7, 5, 2))
    omega = rng.normal(0, 3, (7, 5, 2))
    assert dynamics.mass_matrix(LEG, theta).shape == (7, 5, 2, 2)
    assert dynamics.drag(LEG, theta, omega, PRESETS["honey"]).shape == (7, 5, 2)
    one = dynamics.drag(LEG, theta[3, 2], omega[3, 2], PRESETS["honey"])
    assert np.array_equal(dynamics.drag(LEG, theta, omega, PRESETS["honey"])[3, 2], one)


@given(legs, angle1, angle2, density)
def test_buoyancy_is_scaled_negative_gravity(leg, t1, t2, rho):
    env = Environment("x", "X", 9.81, rho, 1.0)
    b = dynamics.buoyancy(leg, [t1, t2], env)
    g = dynamics.gravity(leg, [t1, t2], 9.81)
    assert np.allclose(b, -(rho / HUMAN_DENSITY_KG_M3) * g, rtol=1e-12, atol=1e-12)


@given(legs, angle1, angle2, speed, speed, density, viscosity)
def test_passive_drag_never_does_positive_work(leg, t1, t2, w1, w2, rho, mu):
    env = Environment("x", "X", 9.81, rho, mu)
    d = dynamics.drag(leg, [t1, t2], [w1, w2], env, "passive")
    # D is a load on the left of Eq. 2: the fluid's power on the leg is -D . omega.
    power_into_fluid = float(d @ [w1, w2])
    assert power_into_fluid >= -1e-9 * (1 + np.abs(d).sum() * (abs(w1) + abs(w2)))


def test_passive_drag_matches_numerical_strip_integration():
    # Strip theory by brute force: many strips, each with the normal velocity law.
    env = PRESETS["honey"]
    t2, w1, w2 = -0.7, 2.3, -4.1
    l1, l2 = LEG.thigh_length_m, LEG.shank_length_m
    s = (np.arange(200_000) + 0.5) / 200_000
    k = env.drag_factor
    v_thigh = s * l1 * w1
    hip_thigh = np.sum(k * LEG.r1 * v_thigh * np.abs(v_thigh) * s * l1) * l1 / s.size
    v_shank = l1 * w1 * math.cos(t2) + s * l2 * (w1 + w2)
    f = k * LEG.r2 * v_shank * np.abs(v_shank)
    knee = np.sum(f * s * l2) * l2 / s.size
    hip = hip_thigh + np.sum(f * (l1 * math.cos(t2) + s * l2)) * l2 / s.size
    assert np.allclose(dynamics.drag(LEG, [0.2, t2], [w1, w2], env), [hip, knee], rtol=1e-6)


def test_paper_drag_is_eq18():
    env = PRESETS["water"]
    t2, w1, w2 = -0.5, 1.5, 2.0
    l1, l2 = LEG.thigh_length_m, LEG.shank_length_m
    k = env.rho_kg_m3 * env.cd
    w12 = w1 + w2
    tau_d1 = -k * LEG.r1 * l1**4 * w1**2 / 4
    tau_d2 = (
        -k
        * LEG.r2
        * (
            l1**2 * l2**2 * w1**2 / 2
            + l2**4 * w12**2 / 4
            + l1 * l2**3 * w1 * w12 * math.cos(t2) * 2 / 3
        )
    )
    expected = -np.array([tau_d1 - tau_d2, tau_d2])
    assert np.allclose(dynamics.drag(LEG, [0.0, t2], [w1, w2], env, "paper"), expected)


def test_paper_drag_does_positive_work_often():
    share = positive_work_fraction(LEG, PRESETS["water"], "paper")
    assert 0.3 < share < 0.8
    assert positive_work_fraction(LEG, PRESETS["water"], "passive") == 0.0


def test_unknown_drag_model_is_rejected():
    with pytest.raises(ValueError, match="paper"):
        dynamics.drag(LEG, [0, 0], [1, 1], PRESETS["water"], "magic")


def _integrate_energy(leg, theta0, omega0, duration_s, dt):
    """RK4 on the passive, drag-free leg in Earth's gravity; returns the energy drift."""

    def accel(state):
        t1, t2, w1, w2 = state
        g1, g2 = dynamics.gravity_scalar(leg, t1, t2, 9.81)
        a1, a2 = dynamics.forward_dynamics_scalar(leg, t1, t2, w1, w2, -g1, -g2)
        return np.array([w1, w2, a1, a2])

    def energy(state):
        theta, omega = state[:2], state[2:]
        return float(
            dynamics.kinetic_energy(leg, theta, omega) + dynamics.potential_energy(leg, theta, 9.81)
        )

    state = np.array([*theta0, *omega0], dtype=float)
    e0 = energy(state)
    low = energy(np.array([0.0, 0.0, 0.0, 0.0]))
    worst = 0.0
    for _ in range(round(duration_s / dt)):
        k1 = accel(state)
        k2 = accel(state + dt / 2 * k1)
        k3 = accel(state + dt / 2 * k2)
        k4 = accel(state + dt * k3)
        state = state + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        worst = max(worst, abs(energy(state) - e0))
    # Relative to the energy above the hanging rest state, the energy that moves.
    return worst / (e0 - low)


@pytest.mark.parametrize("leg", [LEG, SKEWED], ids=["on-axis", "off-axis"])
def test_drag_free_leg_conserves_energy(leg):
    assert _integrate_energy(leg, (0.9, -1.2), (1.0, -2.0), 10.0, 1e-3) < 1e-6


@settings(max_examples=10, deadline=None)
@given(angle1, angle2, st.floats(-3, 3), st.floats(-3, 3))
def test_energy_conserved_from_any_start(t1, t2, w1, w2):
    if abs(t1) + abs(t2) + abs(w1) + abs(w2) < 0.2:
        return  # too little energy for a relative measure to mean anything
    assert _integrate_energy(LEG, (t1, t2), (w1, w2), 2.0, 1e-3) < 1e-6
