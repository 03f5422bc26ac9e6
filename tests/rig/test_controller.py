"""The controller's stage on its own: a sensor frame in, Eq. 6's reference and a command out."""

import math

import numpy as np
import pytest

from exo_core.model.body import PAPER_SUBJECT
from exo_core.model.dynamics import drag_scalar, gravity_scalar
from exo_core.model.environments import PRESETS
from exo_core.rig.compiled import LEG_DTYPE, leg_record
from exo_core.rig.controller import (
    AIR,
    ControllerParameters,
    WorldController,
    controller_stage,
    smoothstep,
)
from exo_core.rig.layout import EST_LEG, EST_LINKS, K, S, new_constants, state_size
from exo_core.rig.plant import ExoParameters

DT = 0.001
LINKS = ExoParameters().links(PAPER_SUBJECT.thigh_length_m, PAPER_SUBJECT.shank_length_m)


def _controller(world=AIR, params=ControllerParameters()):
    s, k = np.zeros(state_size(1)), new_constants(DT)
    controller = WorldController(s, k, PAPER_SUBJECT, LINKS, DT, params, world)
    legs = np.zeros(4, LEG_DTYPE)
    legs[EST_LEG] = leg_record(PAPER_SUBJECT)
    legs[EST_LINKS] = leg_record(LINKS)
    legs[EST_LINKS]["shank_length_m"] = PAPER_SUBJECT.shank_length_m
    return controller, s, k, legs


def _frame(s, t, theta=(0.3, -0.4), omega=(0.0, 0.0), tau_int=(0.0, 0.0), grf=0.0):
    s[S.F_T], s[S.F_GRF] = t, grf
    s[S.F_TH1], s[S.F_TH2] = theta
    s[S.F_OM1], s[S.F_OM2] = omega
    s[S.F_TI1], s[S.F_TI2] = tau_int


def _weight(env) -> float:
    return env.g_m_s2 * (1.0 - env.buoyancy_ratio)


@pytest.mark.parametrize("slug", ["moon", "water", "jupiter"])
def test_a_leg_held_still_feels_the_worlds_weight_in_place_of_the_airs(slug):
    env = PRESETS[slug]
    controller, s, k, legs = _controller(env)
    _frame(s, 0.0)
    controller_stage(s, k, legs)
    unit = gravity_scalar(PAPER_SUBJECT, 0.3, -0.4, 1.0)
    expected = np.multiply(_weight(AIR) - _weight(env), unit)
    assert np.allclose(controller.tau_ref, expected, rtol=1e-12, atol=1e-12)
    assert np.allclose(controller.gravity, np.multiply(env.g_m_s2, unit), rtol=1e-12)
    assert not controller.limited


def test_a_moving_leg_in_honey_feels_its_drag_and_the_ground_reaction_is_cancelled():
    honey = PRESETS["honey"]
    controller, s, k, legs = _controller(honey)
    theta, omega, grf = (0.2, -0.9), (1.1, -3.0), 120.0
    _frame(s, 0.0, theta, omega, grf=grf)
    controller_stage(s, k, legs)
    drag = drag_scalar(PAPER_SUBJECT, theta[1], *omega, honey.drag_factor)
    assert np.allclose(controller.drag, drag, rtol=1e-12)
    # The insole's force reaches tau_ref through the two filter stages.
    a = k[K.A_GRF]
    filtered = a * (a * grf)
    l1, l2 = PAPER_SUBJECT.thigh_length_m, PAPER_SUBJECT.shank_length_m
    grf_knee = filtered * l2 * math.sin(sum(theta))
    grf_hip = filtered * l1 * math.sin(theta[0]) + grf_knee
    unit = gravity_scalar(PAPER_SUBJECT, *theta, 1.0)
    air_drag = drag_scalar(PAPER_SUBJECT, theta[1], *omega, AIR.drag_factor)
    for j, grf_torque in enumerate((grf_hip, grf_knee)):
        world = _weight(honey) * unit[j] + drag[j]
        air = _weight(AIR) * unit[j] + air_drag[j]
        raw = air - world - grf_torque
        assert controller.tau_ref[j] == pytest.approx(raw, rel=1e-12)


def test_a_world_change_blends_along_the_smoothstep():
    controller, s, k, legs = _controller(AIR)
    moon = PRESETS["moon"]
    controller.set_world(moon, 0.0)
    unit = gravity_scalar(PAPER_SUBJECT, 0.3, -0.4, 1.0)
    blend_time = ControllerParameters().blend_time_s
    for t in (0.0, 0.3 * blend_time, 0.5 * blend_time, blend_time):
        _frame(s, t)
        controller_stage(s, k, legs)
        b = smoothstep(t / blend_time)
        weight = b * _weight(moon) + (1.0 - b) * _weight(AIR)
        assert controller.blend == b
        assert controller.tau_ref[1] == pytest.approx((_weight(AIR) - weight) * unit[1], rel=1e-9)


def test_a_change_mid_blend_starts_from_what_is_rendered():
    controller, s, k, legs = _controller(AIR)
    controller.set_world(PRESETS["jupiter"], 0.0)
    _frame(s, 0.6)
    controller_stage(s, k, legs)
    before = controller.tau_ref
    controller.set_world(PRESETS["moon"], 0.6)
    _frame(s, 0.6)
    controller_stage(s, k, legs)
    assert controller.tau_ref == pytest.approx(before, rel=1e-12)


def test_a_world_beyond_the_render_limit_is_bent_inside_it_and_flagged():
    strong = PRESETS["jupiter"]
    params = ControllerParameters(render_limit_hip_nm=10.0, render_limit_knee_nm=5.0)
    controller, s, k, legs = _controller(strong, params)
    _frame(s, 0.0, theta=(1.0, -0.2))
    controller_stage(s, k, legs)
    assert controller.limited and controller.limited_ever
    assert abs(controller.tau_ref[0]) <= 10.0 and abs(controller.tau_ref[1]) <= 5.0


def test_the_command_fades_in_after_engaging_and_keeps_its_slew_limit():
    controller, s, k, legs = _controller(PRESETS["jupiter"])
    controller.engage(0.0)
    _frame(s, 0.0, theta=(0.9, -0.3))
    first = controller_stage(s, k, legs)
    assert first == (0.0, 0.0)  # the fade starts at zero
    previous = first
    for n in range(1, 200):
        _frame(s, n * DT, theta=(0.9, -0.3), tau_int=(30.0 * (n % 2), -20.0 * (n % 2)))
        command = controller_stage(s, k, legs)
        assert all(
            abs(c - p) <= k[K.CMD_STEP] + 1e-12 for c, p in zip(command, previous, strict=True)
        )
        previous = command


def test_a_broken_reading_gives_no_command_and_clears_the_filters():
    _, s, k, legs = _controller(PRESETS["water"])
    for n in range(50):
        _frame(s, n * DT, omega=(0.5, -0.5), grf=100.0)
        controller_stage(s, k, legs)
    assert s[S.PRIMED] == 1.0 and s[S.GRF] > 0.0
    _frame(s, 0.05, tau_int=(math.nan, 0.0))
    command = controller_stage(s, k, legs)
    assert all(math.isnan(c) for c in command)
    assert s[S.PRIMED] == 0.0 and s[S.GRF] == 0.0 and math.isnan(s[S.PREV_CMD1])
    _frame(s, 0.051)
    assert all(math.isfinite(c) for c in controller_stage(s, k, legs))  # repaired: renders
