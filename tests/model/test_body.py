import dataclasses
import math

import pytest

from exo_core.errors import ParameterError
from exo_core.model.body import PAPER_SUBJECT, LegModel, volume_radius
from exo_core.model.environments import HUMAN_DENSITY_KG_M3


def test_paper_subject_follows_de_leva():
    leg = PAPER_SUBJECT
    assert leg.body_mass_kg == 70.2
    # de Leva (1996) males: thigh 14.16 %, shank 4.33 %, foot 1.37 % of body mass.
    assert leg.thigh_mass_kg == pytest.approx(0.1416 * 70.2)
    assert leg.lower_leg_mass_kg == pytest.approx((0.0433 + 0.0137) * 70.2)
    # Lengths scale with stature from the 1741 mm reference: 422.2 and 434.0 mm.
    assert leg.thigh_length_m == pytest.approx(0.4222 * 1746 / 1741)
    assert leg.shank_length_m == pytest.approx(0.4340 * 1746 / 1741)
    assert leg.y1 == 0.0 and leg.y2 == 0.0


def test_first_moments_and_inertias_are_consistent():
    leg = LegModel.from_anthropometry(80.0, 1.80)
    l1 = leg.thigh_length_m
    # x1 holds the thigh's own moment plus the lower leg's mass at the knee.
    thigh_moment = leg.x1 - leg.lower_leg_mass_kg * l1
    assert 0.3 * l1 < thigh_moment / leg.thigh_mass_kg < 0.5 * l1
    assert 0.3 * leg.shank_length_m < leg.x2 / leg.lower_leg_mass_kg < leg.shank_length_m
    assert leg.j1 > leg.lower_leg_mass_kg * l1 * l1


def test_radii_give_the_segment_volume_at_body_density():
    leg = PAPER_SUBJECT
    volume = math.pi * leg.r1**2 * leg.thigh_length_m
    assert volume * HUMAN_DENSITY_KG_M3 == pytest.approx(leg.thigh_mass_kg)
    assert volume_radius(leg.lower_leg_mass_kg, leg.shank_length_m) == pytest.approx(leg.r2)
    # A 70 kg man's thigh is about 0.17 m across (the paper takes 0.2 m).
    assert 0.07 < leg.r1 < 0.1


def test_scales_with_mass_and_height():
    small = LegModel.from_anthropometry(50.0, 1.5)
    large = LegModel.from_anthropometry(100.0, 2.0)
    assert large.thigh_mass_kg == pytest.approx(2 * small.thigh_mass_kg)
    assert large.thigh_length_m / small.thigh_length_m == pytest.approx(2.0 / 1.5)


@pytest.mark.parametrize(
    ("mass", "height", "field"),
    [
        (10.0, 1.7, "mass_kg"),
        (300.0, 1.7, "mass_kg"),
        (70.0, 0.5, "height_m"),
        (70.0, math.nan, "height_m"),
        (math.inf, 1.7, "mass_kg"),
    ],
)
def test_anthropometry_rejects_out_of_range(mass, height, field):
    with pytest.raises(ParameterError) as info:
        LegModel.from_anthropometry(mass, height)
    assert info.value.field == field
    assert "must be a finite number in" in str(info.value)


def test_explicit_values_are_validated():
    with pytest.raises(ParameterError, match="r1"):
        dataclasses.replace(PAPER_SUBJECT, r1=-0.1)
    with pytest.raises(ParameterError, match="positive-definite"):
        dataclasses.replace(PAPER_SUBJECT, j1=0.1)
