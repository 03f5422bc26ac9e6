import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear, minimize

from exo_core.errors import ParameterError
from exo_core.model import dynamics
from exo_core.model.body import PAPER_SUBJECT
from exo_core.model.environments import PRESETS
from exo_core.model.gait import normal_gait
from exo_core.study.muscles import (
    HAMSTRINGS,
    MUSCLE_NAMES,
    RECTUS_FEMORIS,
    SONG_GEYER_2015,
    moment_arms,
    muscle_forces_for_world,
    static_optimization,
)

FMAX = np.array([m.fmax_n for m in SONG_GEYER_2015])
INDEX = {name: MUSCLE_NAMES.index(name) for name in MUSCLE_NAMES}
KNEE_FLEXORS = ("hamstrings", "biceps_femoris_short_head", "gastrocnemius")
KNEE_EXTENSORS = ("rectus_femoris", "vasti")


def _postures(rng, n):
    """Joint angles over the walking range and beyond (hip -0.6..1.2, knee -2.3..0.05)."""
    return np.column_stack([rng.uniform(-0.6, 1.2, n), rng.uniform(-2.3, 0.05, n)])


def _torques_of(theta, a):
    return np.einsum("njk,nk->nj", moment_arms(theta) * FMAX, a)


def test_moment_arms_match_song_geyer_and_the_sign_convention():
    straight = np.zeros((1, 2))
    r = moment_arms(straight)[0]
    # Hip: flexors positive (theta1 grows in flexion), extensors negative.
    assert r[0, INDEX["hip_flexors"]] == 0.08
    assert r[0, INDEX["gluteals"]] == -0.08
    assert r[0, INDEX["hamstrings"]] == -0.08
    assert r[0, INDEX["rectus_femoris"]] == 0.08
    assert r[0, INDEX["vasti"]] == r[0, INDEX["gastrocnemius"]] == 0.0
    # Knee: flexion is negative theta2, so flexors have negative arms.
    assert r[1, INDEX["hamstrings"]] == -0.05
    assert r[1, INDEX["biceps_femoris_short_head"]] == -0.04
    s_rf = math.acos(0.04 / 0.06) / math.radians(45.0 - 165.0)
    assert r[1, INDEX["rectus_femoris"]] == pytest.approx(
        0.06 * math.cos(s_rf * math.radians(180.0 - 165.0)), rel=1e-12
    )
    assert r[1, INDEX["rectus_femoris"]] == pytest.approx(0.059669, abs=1e-6)
    s_gas = math.acos(0.02 / 0.05) / math.radians(45.0 - 140.0)
    assert r[1, INDEX["gastrocnemius"]] == pytest.approx(
        -0.05 * math.cos(s_gas * math.radians(40.0)), rel=1e-12
    )
    # The angle-dependent arms reach r_max at phi_max and r_min at phi_min (phi = pi + theta2).
    at = np.array([[0.0, math.radians(v - 180.0)] for v in (165.0, 45.0, 140.0)])
    arms = moment_arms(at)
    assert arms[0, 1, INDEX["vasti"]] == pytest.approx(0.06, rel=1e-12)
    assert arms[1, 1, INDEX["vasti"]] == pytest.approx(0.04, rel=1e-12)
    assert arms[2, 1, INDEX["gastrocnemius"]] == pytest.approx(-0.05, rel=1e-12)
    assert arms[1, 1, INDEX["gastrocnemius"]] == pytest.approx(-0.02, rel=1e-12)


def test_a_flexed_knee_held_against_gravity_uses_knee_flexors_only():
    # Thigh vertical, shank 90 deg back: gravity pulls the shank forward (towards
    # extension), so the muscles must supply a flexing (negative) knee torque.
    theta = np.array([[0.0, -math.pi / 2]])
    tau = dynamics.gravity(PAPER_SUBJECT, theta, 9.81)
    assert tau[0, 1] < -5.0
    sol = static_optimization(tau, theta)
    assert sol.feasible.all()
    assert np.abs(sol.residual_nm).max() < 1e-9
    for name in KNEE_FLEXORS:
        assert sol.force(name)[0] > 0.0
    for name in KNEE_EXTENSORS:
        assert sol.force(name)[0] == 0.0


def test_meets_feasible_torques_within_1e_6_nm_over_a_large_batch():
    rng = np.random.default_rng(7)
    n = 20_000
    theta = _postures(rng, n)
    # Random activations, many at a bound, give torques anywhere in the feasible set.
    a = np.where(
        rng.uniform(size=(n, 7)) < 0.3, rng.integers(0, 2, (n, 7)), rng.uniform(size=(n, 7))
    )
    tau = _torques_of(theta, a)
    sol = static_optimization(tau, theta)
    assert sol.feasible.all()
    assert sol.infeasible_samples.size == 0
    assert np.abs(sol.residual_nm).max() < 1e-6
    assert sol.activations.min() >= 0.0 and sol.activations.max() <= 1.0
    assert np.allclose(sol.forces_n, sol.activations * FMAX, rtol=0, atol=0)
    # Minimising the sum of squares never needs more effort than the activations used.
    assert np.all(np.sum(sol.activations**2, axis=1) <= np.sum(a**2, axis=1) + 1e-9)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-0.6, 1.2),
    st.floats(-2.3, 0.05),
    st.lists(st.one_of(st.just(0.0), st.just(1.0), st.floats(0.0, 1.0)), min_size=7, max_size=7),
)
def test_every_reachable_torque_is_met(hip, knee, a):
    theta = np.array([[hip, knee]])
    tau = _torques_of(theta, np.array([a]))
    sol = static_optimization(tau, theta)
    assert sol.feasible[0]
    assert np.abs(sol.residual_nm).max() < 1e-6


def test_is_the_minimum_of_the_sum_of_squared_activations():
    rng = np.random.default_rng(11)
    n = 25
    theta = _postures(rng, n)
    tau = _torques_of(theta, rng.uniform(0.0, 0.7, (n, 7)))
    sol = static_optimization(tau, theta)
    c = moment_arms(theta) * FMAX
    for i in range(n):
        reference = minimize(
            lambda x: 0.5 * x @ x,
            np.full(7, 0.5),
            jac=lambda x: x,
            bounds=[(0.0, 1.0)] * 7,
            constraints=[
                {"type": "eq", "fun": lambda x, i=i: c[i] @ x - tau[i], "jac": lambda x, i=i: c[i]}
            ],
            method="SLSQP",
            options={"ftol": 1e-12, "maxiter": 1000},
        )
        assert np.abs(c[i] @ reference.x - tau[i]).max() < 1e-6
        ours = 0.5 * sol.activations[i] @ sol.activations[i]
        assert ours <= 0.5 * reference.x @ reference.x + 1e-12
        assert ours == pytest.approx(0.5 * reference.x @ reference.x, rel=1e-6)
        assert np.abs(sol.activations[i] - reference.x).max() < 1e-4


def test_reports_infeasible_samples_with_the_least_violating_forces():
    rng = np.random.default_rng(3)
    n = 400
    theta = _postures(rng, n)
    tau = 4.0 * _torques_of(theta, rng.uniform(size=(n, 7)))
    sol = static_optimization(tau, theta)
    c = moment_arms(theta) * FMAX
    assert 0.5 < (~sol.feasible).mean() < 1.0  # both kinds are exercised
    for i in range(n):
        best = lsq_linear(c[i], tau[i], bounds=(0.0, 1.0), method="bvls", tol=1e-15)
        least = np.linalg.norm(c[i] @ best.x - tau[i])
        ours = np.linalg.norm(sol.residual_nm[i])
        assert ours <= least + 1e-8
        assert sol.feasible[i] == (least <= 1e-9)
    assert np.array_equal(sol.infeasible_samples, np.flatnonzero(~sol.feasible))
    assert sol.activations.min() >= 0.0 and sol.activations.max() <= 1.0
    assert np.abs(sol.residual_nm[sol.feasible]).max() < 1e-9


def test_torques_at_the_polygon_vertices_are_feasible_and_met():
    rng = np.random.default_rng(5)
    n = 2000
    theta = _postures(rng, n)
    corner = rng.integers(0, 2, (n, 7)).astype(float)  # every muscle off or full
    sol = static_optimization(_torques_of(theta, corner), theta)
    assert sol.feasible.all()
    assert np.abs(sol.residual_nm).max() < 1e-6


def test_zero_torque_needs_no_force():
    theta = _postures(np.random.default_rng(0), 10)
    sol = static_optimization(np.zeros((10, 2)), theta)
    assert sol.feasible.all()
    assert np.all(sol.forces_n == 0.0)


@pytest.mark.parametrize(
    ("tau", "theta", "field"),
    [
        (np.zeros((3, 2)), np.zeros((3, 3)), "theta"),
        (np.zeros((2, 2)), np.zeros((3, 2)), "tau"),
        (np.array([[np.nan, 0.0]]), np.zeros((1, 2)), "tau"),
        (np.zeros((1, 2)), np.array([[np.inf, 0.0]]), "theta"),
    ],
)
def test_rejects_malformed_inputs(tau, theta, field):
    with pytest.raises(ParameterError) as error:
        static_optimization(tau, theta)
    assert error.value.field == field


def test_unknown_muscle_and_basis_are_rejected():
    sol = static_optimization(np.zeros((1, 2)), np.zeros((1, 2)))
    with pytest.raises(ParameterError, match="unknown muscle 'soleus'"):
        sol.force("soleus")
    with pytest.raises(ParameterError, match="torque"):
        muscle_forces_for_world(PAPER_SUBJECT, normal_gait(), PRESETS["earth"], torque="total")


GAIT = normal_gait()


def _peak(world, name="hamstrings"):
    force = world.solution.force(name)
    return force.max(), world.phase_pct[np.argmax(force)]


def test_environment_torque_forces_follow_the_papers_figure_5():
    worlds = {
        slug: muscle_forces_for_world(PAPER_SUBJECT, GAIT, PRESETS[slug], n_samples=500)
        for slug in ("moon", "mars", "earth", "jupiter", "honey")
    }
    # Fig. 5(a): under Earth's gravity HAM works as the knee flexor in 40-80 % GC.
    peak, phase = _peak(worlds["earth"])
    assert 40.0 <= phase <= 80.0
    assert peak == pytest.approx(146.0, rel=0.02)
    # Fig. 5(b)-(d): its peak grows with gravity.
    peaks = [_peak(worlds[s])[0] for s in ("moon", "mars", "earth", "jupiter")]
    assert peaks == sorted(peaks)
    assert peaks[-1] / peaks[0] > 10.0
    # Fig. 5(g): in honey strong buoyancy makes it a hip extensor, at 0-40 % or 80-100 % GC.
    assert not 40.0 < _peak(worlds["honey"])[1] < 80.0
    for world in worlds.values():
        assert world.solution.feasible.all()
        assert np.abs(world.solution.residual_nm).max() < 1e-6
        assert np.array_equal(world.hamstrings_n, world.solution.forces_n[:, HAMSTRINGS])
        assert np.array_equal(world.rectus_femoris_n, world.solution.forces_n[:, RECTUS_FEMORIS])


def test_muscle_basis_is_the_torque_of_eq_2_and_peanut_butter_exceeds_the_muscles():
    world = muscle_forces_for_world(PAPER_SUBJECT, GAIT, PRESETS["earth"], "muscle", 400)
    t, theta, omega, alpha = GAIT.cycle(400)
    expected = dynamics.inverse_dynamics(PAPER_SUBJECT, theta, omega, alpha, PRESETS["earth"])
    assert np.array_equal(world.tau_nm, expected)
    assert np.allclose(world.phase_pct, 100.0 * t / GAIT.stride_time_s)
    # With anthropometric radii, peanut butter's passive drag asks more than Fmax allows
    # over part of the swing; those samples are flagged, the rest met exactly.
    sticky = muscle_forces_for_world(PAPER_SUBJECT, GAIT, PRESETS["peanut_butter"], "muscle")
    assert 0.05 < (~sticky.solution.feasible).mean() < 0.3
    assert np.abs(sticky.solution.residual_nm[sticky.solution.feasible]).max() < 1e-6
    assert np.linalg.norm(sticky.solution.residual_nm, axis=1).max() > 50.0
