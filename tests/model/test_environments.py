import json
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from exo_core.errors import ParameterError
from exo_core.model.environments import (
    PRESET_ORDER,
    PRESETS,
    Environment,
    cylinder_drag_coefficient,
    get_preset,
    reynolds_number,
)
from tests.conftest import SHARED


def _paper_table1():
    return {
        row["environment"]: row
        for row in json.loads((SHARED / "reference/paper_tables.json").read_text())["table1"]
    }


def test_presets_are_the_eight_worlds_in_order():
    assert PRESET_ORDER == (
        "water",
        "olive_oil",
        "honey",
        "peanut_butter",
        "earth",
        "moon",
        "mars",
        "jupiter",
    )


@pytest.mark.parametrize("slug", PRESET_ORDER)
def test_table1_reproduced(slug):
    published = _paper_table1()[slug]
    env = PRESETS[slug]
    assert (env.g_m_s2, env.rho_kg_m3, env.mu_pa_s) == (
        published["g"],
        published["rho"],
        published["mu"],
    )
    assert env.re == pytest.approx(published["re"], rel=0.01)
    assert abs(env.cd - published["cd"]) <= 0.01


def test_reynolds_number_is_eq14():
    assert reynolds_number(1000.0, 1e-3, speed_m_s=1.0, length_m=0.1) == pytest.approx(1e5)


def test_drag_coefficient_known_values():
    # Eq. 13 by hand at Re = 1: 1.18 + 6.8 + 1.96 - 0.0004/(1 + 3.64e-7)
    assert cylinder_drag_coefficient(1.0) == pytest.approx(9.94 - 0.0004 / (1 + 3.64e-7))


@pytest.mark.parametrize(
    ("field", "kwargs", "allowed"),
    [
        ("g", {"g_m_s2": 51.0}, "[0, 50]"),
        ("g", {"g_m_s2": -1.0}, "[0, 50]"),
        ("g", {"g_m_s2": math.nan}, "finite"),
        ("rho", {"rho_kg_m3": 3000.5}, "[0, 3000]"),
        ("rho", {"rho_kg_m3": math.inf}, "finite"),
        ("mu", {"mu_pa_s": 0.0}, "[1e-06, 100000]"),
        ("mu", {"mu_pa_s": 2e5}, "[1e-06, 100000]"),
        ("mu", {"mu_pa_s": "thick"}, "number"),
    ],
)
def test_custom_world_validation_names_field_and_range(field, kwargs, allowed):
    args = {"g_m_s2": 9.81, "rho_kg_m3": 1000.0, "mu_pa_s": 1.0} | kwargs
    with pytest.raises(ParameterError) as info:
        Environment("custom", "Custom", **args)
    assert info.value.field == field
    assert str(info.value).startswith(f"{field}:")
    assert allowed in str(info.value)


@given(
    g=st.floats(0, 50),
    rho=st.floats(0, 3000),
    mu=st.floats(1e-6, 1e5),
)
def test_any_valid_custom_world_has_finite_drag(g, rho, mu):
    env = Environment("custom", "Custom", g, rho, mu)
    assert math.isfinite(env.re) and math.isfinite(env.cd)
    assert env.cd >= 0.0
    assert env.drag_factor >= 0.0


def test_vacuum_has_no_drag():
    env = Environment("space", "Space", 0.0, 0.0, 1e-5)
    assert env.re == 0.0 and env.cd == 0.0 and env.drag_factor == 0.0


def test_unknown_preset_lists_known_slugs():
    with pytest.raises(ParameterError, match="known: water, olive_oil"):
        get_preset("lava")
