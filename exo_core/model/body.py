"""The two-link leg model: what the equations of motion need, from anthropometry or measured.

Segment 1 is the thigh (hip to knee), segment 2 the lower leg (knee to ankle) with the
foot lumped in at the ankle. Following the paper (Eqs. 7-9), the model holds

- ``x1, y1``: first mass moments (kg m) of everything the hip carries, along the thigh
  axis and perpendicular to it (forward at theta1 = 0): x1 = m1*c1 + m2*L1;
- ``x2, y2``: the same for the lower leg about the knee: x2 = m2*c2;
- ``j1``: the thigh's inertia about the hip plus the lower leg's mass at the knee,
  m2*L1^2 (kg m^2); ``j2``: the lower leg's inertia about the knee;
- ``r1, r2``: radii of the cylinders of the same volume, at body density rho_H = 1041
  kg/m^3 (buoyancy and drag, Eqs. 10-18);
- ``passive``: the relaxed leg's passive joint moments (:mod:`exo_core.model.passive`);
  none for the paper's model leg, a person's own for a simulated subject.

Anthropometry: de Leva P. (1996), "Adjustments to Zatsiorsky-Seluyanov's segment inertia
parameters", J. Biomech. 29(9):1223-1230, Table 4 (adult males): segment mass fractions,
lengths (scaled by stature from the 1741 mm reference), centre-of-mass positions and
sagittal radii of gyration, each as a fraction of segment length.
"""

import math
from dataclasses import dataclass

from exo_core.errors import ParameterError, check_number
from exo_core.model.environments import HUMAN_DENSITY_KG_M3
from exo_core.model.passive import NONE, PassiveMoments

# de Leva (1996), males: mass fraction of body mass, length as a fraction of stature
# (reference stature 1741 mm), centre of mass from the proximal joint and sagittal radius
# of gyration as fractions of the segment length.
_DE_LEVA_STATURE_MM = 1741.0
_THIGH = {"mass": 0.1416, "length_mm": 422.2, "com": 0.4095, "gyration": 0.329}
_SHANK = {"mass": 0.0433, "length_mm": 434.0, "com": 0.4459, "gyration": 0.255}
_FOOT = {"mass": 0.0137, "length_mm": 258.1, "gyration": 0.257}

BODY_MASS_RANGE_KG = (20.0, 250.0)
HEIGHT_RANGE_M = (1.0, 2.3)


def _positive(name: str, value: float, high: float) -> None:
    check_number(name, value, 0.0, high, open_low=True)


def _finite(name: str, value: float, bound: float) -> None:
    check_number(name, value, -bound, bound)


@dataclass(frozen=True, slots=True)
class LegModel:
    """Inertial and geometric parameters of one leg (SI units; see the module docstring)."""

    name: str
    thigh_length_m: float
    shank_length_m: float
    thigh_mass_kg: float
    lower_leg_mass_kg: float
    x1: float
    y1: float
    x2: float
    y2: float
    j1: float
    j2: float
    r1: float
    r2: float
    body_mass_kg: float
    passive: PassiveMoments = NONE

    def __post_init__(self) -> None:
        _positive("thigh_length_m", self.thigh_length_m, 1.0)
        _positive("shank_length_m", self.shank_length_m, 1.0)
        _positive("thigh_mass_kg", self.thigh_mass_kg, 60.0)
        _positive("lower_leg_mass_kg", self.lower_leg_mass_kg, 30.0)
        _positive("x1", self.x1, 50.0)
        _positive("x2", self.x2, 20.0)
        _finite("y1", self.y1, 10.0)
        _finite("y2", self.y2, 10.0)
        _positive("r1", self.r1, 0.3)
        _positive("r2", self.r2, 0.3)
        _positive("body_mass_kg", self.body_mass_kg, BODY_MASS_RANGE_KG[1])
        _positive("j2", self.j2, 10.0)
        # M must stay positive definite at every knee angle: with M22 = J2, that holds
        # iff J1 > max over theta2 of (L1 * |(x2, y2)|)^2 / J2 (Schur complement).
        coupling = self.thigh_length_m * math.hypot(self.x2, self.y2)
        if not (math.isfinite(self.j1) and self.j1 * self.j2 > coupling * coupling):
            raise ParameterError(
                "j1",
                f"must exceed (L1*|x2, y2|)^2 / j2 = {coupling * coupling / self.j2:.4g} kg m^2 "
                f"for a positive-definite mass matrix, got {self.j1!r}",
            )

    @classmethod
    def from_anthropometry(
        cls,
        mass_kg: float,
        height_m: float,
        name: str = "",
        segment_lengths_m: tuple[float, float] | None = None,
    ) -> "LegModel":
        """A leg scaled from body mass (kg) and height (m) with de Leva's (1996) table.

        ``segment_lengths_m``: the thigh's and shank's lengths where they are measured
        (an exoskeleton's links are set to them when it is fitted); else from stature.
        """
        check_number("mass_kg", mass_kg, *BODY_MASS_RANGE_KG, "kg")
        check_number("height_m", height_m, *HEIGHT_RANGE_M, "m")

        scale = height_m * 1000.0 / _DE_LEVA_STATURE_MM
        l1 = _THIGH["length_mm"] * scale / 1000.0
        l2 = _SHANK["length_mm"] * scale / 1000.0
        if segment_lengths_m is not None:
            l1 = check_number("thigh_length_m", segment_lengths_m[0], 0.2, 0.7, "m")
            l2 = check_number("shank_length_m", segment_lengths_m[1], 0.2, 0.7, "m")
        foot_length = _FOOT["length_mm"] * scale / 1000.0
        m_thigh = _THIGH["mass"] * mass_kg
        m_shank = _SHANK["mass"] * mass_kg
        m_foot = _FOOT["mass"] * mass_kg
        c1 = _THIGH["com"] * l1
        c_shank = _SHANK["com"] * l2
        # The foot is lumped at the ankle (its centre of mass sits a few cm from it), with
        # its own inertia about its centre of mass kept.
        m2 = m_shank + m_foot
        j_thigh = m_thigh * ((_THIGH["gyration"] * l1) ** 2 + c1 * c1)
        j_shank = m_shank * ((_SHANK["gyration"] * l2) ** 2 + c_shank * c_shank)
        j_foot = m_foot * ((_FOOT["gyration"] * foot_length) ** 2 + l2 * l2)
        return cls(
            name=name or f"anthropometric {mass_kg:g} kg, {height_m:g} m",
            thigh_length_m=l1,
            shank_length_m=l2,
            thigh_mass_kg=m_thigh,
            lower_leg_mass_kg=m2,
            x1=m_thigh * c1 + m2 * l1,
            y1=0.0,
            x2=m_shank * c_shank + m_foot * l2,
            y2=0.0,
            j1=j_thigh + m2 * l1 * l1,
            j2=j_shank + j_foot,
            r1=volume_radius(m_thigh, l1),
            r2=volume_radius(m2, l2),
            body_mass_kg=float(mass_kg),
        )

    @property
    def mass_kg(self) -> float:
        """Mass of the whole leg (thigh, shank and foot)."""
        return self.thigh_mass_kg + self.lower_leg_mass_kg

    @property
    def leg_length_m(self) -> float:
        return self.thigh_length_m + self.shank_length_m

    @property
    def stature_m(self) -> float:
        """The height (m) these segment lengths imply by de Leva's proportions: the one
        a leg from :meth:`from_anthropometry` was scaled from (to 0.1 mm)."""
        leg_mm = _THIGH["length_mm"] + _SHANK["length_mm"]
        return round(self.leg_length_m * _DE_LEVA_STATURE_MM / leg_mm, 4)


def volume_radius(mass_kg: float, length_m: float) -> float:
    """Radius (m) of a cylinder of ``length_m`` with the volume of ``mass_kg`` at rho_H."""
    return math.sqrt(mass_kg / (HUMAN_DENSITY_KG_M3 * math.pi * length_m))


PAPER_SUBJECT_MASS_KG = 70.2  # the paper's eight subjects, mean
PAPER_SUBJECT_HEIGHT_M = 1.746

PAPER_SUBJECT = LegModel.from_anthropometry(
    PAPER_SUBJECT_MASS_KG, PAPER_SUBJECT_HEIGHT_M, name="paper_subject"
)

# paper_subject with x1, x2, r1, r2 fitted to the paper's Table II (paper drag, built-in
# gait at 2 km/h); exo_core.study.paper_fit.fit_paper_leg reproduces these, residual <= 0.31 %
# per cell. The thigh radius comes out at 3.5 mm: Eq. 18's hip entry, tau_D1 - tau_D2, is
# nearly all shank term in the paper's numbers, so little is left for the thigh.
PAPER_FIT = LegModel(
    name="paper_fit",
    thigh_length_m=PAPER_SUBJECT.thigh_length_m,
    shank_length_m=PAPER_SUBJECT.shank_length_m,
    thigh_mass_kg=PAPER_SUBJECT.thigh_mass_kg,
    lower_leg_mass_kg=PAPER_SUBJECT.lower_leg_mass_kg,
    x1=3.8861657,
    y1=0.0,
    x2=1.1508840,
    y2=0.0,
    j1=PAPER_SUBJECT.j1,
    j2=PAPER_SUBJECT.j2,
    r1=0.0034605732,
    r2=0.022491752,
    body_mass_kg=PAPER_SUBJECT.body_mass_kg,
)

BODY_PRESETS: dict[str, LegModel] = {"paper_subject": PAPER_SUBJECT, "paper_fit": PAPER_FIT}


@dataclass(frozen=True, slots=True)
class LinkInertia:
    """Two-link inertial parameters in the form of Eqs. 7-9 (as in :class:`LegModel`): an
    exoskeleton's links, which the controller compensates and the simulator moves."""

    thigh_length_m: float
    x1: float
    y1: float
    x2: float
    y2: float
    j1: float
    j2: float
