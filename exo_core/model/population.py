"""Simulated subjects: people who differ from the anthropometric table as people do.

A real leg is not the table's. A simulated subject, drawn from its seed (and its body
mass and height, or those drawn too), has its own segment lengths, masses, centres of
mass, inertias and girths, and its own passive joint moments; the controller is told
only what a clinic knows before calibrating (body mass, height, and the segment lengths
its frame was set to), so it starts from the table's estimate
(:func:`anthropometric_estimate`).

The spread, one standard deviation (sources beside each figure):

- body mass and height, when drawn: the paper's eight subjects, 70.2 +- 5.6 kg and
  174.6 +- 3.4 cm (Chang and Jeon, Section IV);
- segment masses as a fraction of body mass: 9 % (coefficient of variation): Clauser,
  McConville and Young (1969), "Weight, volume, and center of mass of segments of the
  human body", AMRL-TR-69-70, whose thigh, leg and foot fractions vary by 8-10 %;
- centres of mass along the segment: 2 % of its length (same source: about 2 % of
  length for the thigh and the leg), and 1 % of its length across it (the y1, y2 of
  Eq. 9: a leg is not symmetric about its axis);
- segment lengths about what stature predicts: 3 % (Drillis and Contini (1966), "Body
  segment parameters", New York University report 1166-03, segment-to-stature ratios);
- radii of gyration: 5 % (assumed, of the order of the cadaver studies' spread);
- girth, at a given segment mass and length (body density, shape): 2 % (assumed);
- passive moments (:mod:`exo_core.model.passive`): each term's size and each constant
  by a factor of lognormal spread 0.3, each term's steepness 10 % (assumed: Riener and
  Edrich give mean curves; stiffness differs between people by tens of percent).
"""

import math
from dataclasses import dataclass

import numpy as np

from exo_core.errors import check_number
from exo_core.model.body import (
    _DE_LEVA_STATURE_MM,
    _FOOT,
    _SHANK,
    _THIGH,
    BODY_MASS_RANGE_KG,
    HEIGHT_RANGE_M,
    LegModel,
    volume_radius,
)
from exo_core.model.passive import TERMS, PassiveMoments

PAPER_MASS_KG = (70.2, 5.6)
PAPER_HEIGHT_M = (1.746, 0.034)
MASS_FRACTION_CV = 0.09
COM_ALONG_SD = 0.02  # of the segment length
COM_ACROSS_SD = 0.01
LENGTH_CV = 0.03
GYRATION_CV = 0.05
GIRTH_CV = 0.02
PASSIVE_SIZE_SD = 0.3  # lognormal
PASSIVE_STEEPNESS_CV = 0.10
SEED_STREAM = 16  # the subjects' draws, apart from any other use of the same seed


@dataclass(frozen=True)
class SimulatedSubject:
    """A simulated person: its seed, what the clinic knows of it (body mass, height,
    the segment lengths the frame is set to) and its true leg."""

    seed: int
    body_mass_kg: float
    height_m: float
    leg: LegModel

    @property
    def segment_lengths_m(self) -> tuple[float, float]:
        return self.leg.thigh_length_m, self.leg.shank_length_m

    def anthropometric_estimate(self) -> LegModel:
        return anthropometric_estimate(self.body_mass_kg, self.height_m, self.segment_lengths_m)


def anthropometric_estimate(
    body_mass_kg: float, height_m: float, segment_lengths_m: tuple[float, float] | None = None
) -> LegModel:
    """What the controller knows before a calibration: de Leva's table scaled to the
    body mass and height, at the segment lengths the frame was set to."""
    return LegModel.from_anthropometry(
        body_mass_kg,
        height_m,
        name=f"anthropometric {body_mass_kg:g} kg, {height_m:g} m",
        segment_lengths_m=segment_lengths_m,
    )


def simulated_subject(
    seed: int, body_mass_kg: float | None = None, height_m: float | None = None
) -> SimulatedSubject:
    """The simulated person of ``seed`` (the spreads of the module docstring); its body
    mass and height are drawn too unless given."""
    check_number("seed", seed, 0, 2**63 - 1)
    rng = np.random.default_rng([int(seed), SEED_STREAM])
    drawn_mass = rng.normal(*PAPER_MASS_KG)
    drawn_height = rng.normal(*PAPER_HEIGHT_M)
    mass = float(np.clip(drawn_mass, 50.0, 95.0)) if body_mass_kg is None else body_mass_kg
    height = float(np.clip(drawn_height, 1.6, 1.9)) if height_m is None else height_m
    check_number("body_mass_kg", mass, *BODY_MASS_RANGE_KG, "kg")
    check_number("height_m", height, *HEIGHT_RANGE_M, "m")

    def factor(cv: float) -> float:
        return float(np.clip(1.0 + cv * rng.standard_normal(), 1.0 - 3 * cv, 1.0 + 3 * cv))

    table = LegModel.from_anthropometry(mass, height)
    l1 = table.thigh_length_m * factor(LENGTH_CV)
    l2 = table.shank_length_m * factor(LENGTH_CV)
    m_thigh = _THIGH["mass"] * mass * factor(MASS_FRACTION_CV)
    m_shank = _SHANK["mass"] * mass * factor(MASS_FRACTION_CV)
    m_foot = _FOOT["mass"] * mass * factor(MASS_FRACTION_CV)
    c1 = l1 * (_THIGH["com"] + COM_ALONG_SD * rng.standard_normal())
    c_shank = l2 * (_SHANK["com"] + COM_ALONG_SD * rng.standard_normal())
    a1 = l1 * COM_ACROSS_SD * rng.standard_normal()
    a2 = l2 * COM_ACROSS_SD * rng.standard_normal()
    g_thigh = _THIGH["gyration"] * l1 * factor(GYRATION_CV)
    g_shank = _SHANK["gyration"] * l2 * factor(GYRATION_CV)
    foot_length = _FOOT["length_mm"] * height / _DE_LEVA_STATURE_MM
    g_foot = _FOOT["gyration"] * foot_length * factor(GYRATION_CV)
    m2 = m_shank + m_foot
    passive = PassiveMoments(
        amplitude=tuple(
            float(math.exp(PASSIVE_SIZE_SD * rng.standard_normal())) for _ in range(TERMS)
        ),
        steepness=tuple(factor(PASSIVE_STEEPNESS_CV) for _ in range(TERMS)),
        hip_constant=float(math.exp(PASSIVE_SIZE_SD * rng.standard_normal())),
        knee_constant=float(math.exp(PASSIVE_SIZE_SD * rng.standard_normal())),
    )
    leg = LegModel(
        name=f"simulated subject {seed}",
        thigh_length_m=l1,
        shank_length_m=l2,
        thigh_mass_kg=m_thigh,
        lower_leg_mass_kg=m2,
        x1=m_thigh * c1 + m2 * l1,
        y1=m_thigh * a1,
        x2=m_shank * c_shank + m_foot * l2,
        y2=m_shank * a2,
        j1=m_thigh * (g_thigh**2 + c1 * c1 + a1 * a1) + m2 * l1 * l1,
        j2=m_shank * (g_shank**2 + c_shank**2 + a2 * a2) + m_foot * (g_foot**2 + l2 * l2),
        r1=volume_radius(m_thigh, l1) * factor(GIRTH_CV),
        r2=volume_radius(m2, l2) * factor(GIRTH_CV),
        body_mass_kg=mass,
        passive=passive,
    )
    return SimulatedSubject(int(seed), mass, height, leg)
