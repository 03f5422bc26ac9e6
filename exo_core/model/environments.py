"""Virtual worlds: gravity, fluid density and viscosity, and the drag coefficient they imply.

The eight presets are the paper's Table I. Its Reynolds numbers (Eq. 14) match a flow
velocity of 0.55 m/s (the paper states 2 km/h, 0.556 m/s) and a characteristic length of
0.2 m (a thigh's diameter); those are the reference conditions used here. The drag
coefficient of a smooth cylinder (Eq. 13) is evaluated once, at those conditions, as the
paper does, and kept constant while the leg moves.
"""

from dataclasses import dataclass, field

from exo_core.errors import Collector, ParameterError, check_number

REFERENCE_FLOW_SPEED_M_S = 0.55
REFERENCE_LENGTH_M = 0.2
HUMAN_DENSITY_KG_M3 = 1041.0  # body density used by the paper (its ref. [24])

G_RANGE_M_S2 = (0.0, 50.0)
RHO_RANGE_KG_M3 = (0.0, 3000.0)
# Eq. 14 divides by the viscosity: the floor is below every real fluid (hydrogen gas,
# 8.8e-6 Pa s at 20 C) yet keeps Re and C_D finite for any density allowed.
MU_RANGE_PA_S = (1e-6, 1e5)


def reynolds_number(
    rho_kg_m3: float,
    mu_pa_s: float,
    speed_m_s: float = REFERENCE_FLOW_SPEED_M_S,
    length_m: float = REFERENCE_LENGTH_M,
) -> float:
    """Reynolds number of Eq. 14, Re = rho * l * v / mu (dimensionless)."""
    return rho_kg_m3 * length_m * speed_m_s / mu_pa_s


def cylinder_drag_coefficient(re: float) -> float:
    """Drag coefficient of a smooth cylinder in cross-flow, Eq. 13 (the paper's ref. [25]).

    ``re`` must be positive; at Re = 0 (a vacuum) there is no drag and callers skip this.
    """
    return 1.18 + 6.8 / re**0.89 + 1.96 / re**0.5 - 0.0004 * re / (1.0 + 3.64e-7 * re * re)


@dataclass(frozen=True, slots=True)
class Environment:
    """A world the exoskeleton renders.

    g_m_s2: gravitational acceleration; rho_kg_m3: fluid density (buoyancy, Eqs. 10-11,
    and drag); mu_pa_s: dynamic viscosity (through Re into C_D). ``re`` and ``cd`` are
    derived at the reference conditions.
    """

    slug: str
    name: str
    g_m_s2: float
    rho_kg_m3: float
    mu_pa_s: float
    preset: bool = False
    re: float = field(init=False)
    cd: float = field(init=False)
    # Derived once here: the 1 kHz tick reads them as plain attributes.
    buoyancy_ratio: float = field(init=False)  # rho_F / rho_H, B = -ratio * G (Eq. 11)
    drag_factor: float = field(init=False)  # rho_F * C_D (kg/m^3); drag scales with it

    def __post_init__(self) -> None:
        if not isinstance(self.slug, str) or not self.slug:
            raise ParameterError("slug", "must be a non-empty string")
        if not isinstance(self.name, str) or not self.name.strip():
            raise ParameterError("name", "must be a non-empty string")
        found = Collector()  # a form with several wrong parameters hears of each
        with found.check():
            check_number("g", self.g_m_s2, *G_RANGE_M_S2, "m/s^2")
        with found.check():
            check_number("rho", self.rho_kg_m3, *RHO_RANGE_KG_M3, "kg/m^3")
        with found.check():
            check_number("mu", self.mu_pa_s, *MU_RANGE_PA_S, "Pa s")
        found.done()
        re = reynolds_number(self.rho_kg_m3, self.mu_pa_s)
        object.__setattr__(self, "re", re)
        # Eq. 13 diverges as Re -> 0; a fluid that thin has no drag to speak of, and an
        # empty world (rho = 0) has none at all, so C_D only matters through rho * C_D.
        cd = cylinder_drag_coefficient(re) if re > 0 else 0.0
        object.__setattr__(self, "cd", cd)
        object.__setattr__(self, "buoyancy_ratio", self.rho_kg_m3 / HUMAN_DENSITY_KG_M3)
        object.__setattr__(self, "drag_factor", self.rho_kg_m3 * cd)

    # A declared world is itself rendered at full intensity: code that renders worlds
    # reads these from either kind alike.
    @property
    def declared(self) -> "Environment":
        return self

    @property
    def intensity(self) -> float:
        return 1.0

    def at(self, intensity: float) -> "RenderedWorld":
        """This world at ``intensity`` (see :class:`RenderedWorld`)."""
        return RenderedWorld(self, intensity)


INTENSITY_RANGE = (0.0, 1.0)


@dataclass(frozen=True, slots=True)
class RenderedWorld:
    """A world at an intensity a in [0, 1], the dose a therapist sets.

    Its torque is Earth's plus ``a`` times the world's difference from Earth, in gravity,
    buoyancy and drag alike: a = 0 is the transparent robot, a = 1 the world as declared.
    Each of the three is linear in one coefficient (g, g rho_F / rho_H and rho_F C_D,
    Eqs. 9-18), so the world at ``a`` is a world with those coefficients interpolated:
    ``g_m_s2``, ``buoyancy_ratio`` and ``drag_factor`` are what the controller, the
    subject's model and Eq. 2 read, as they read an :class:`Environment`'s. A blend
    between two rendered worlds (the controller's) therefore blends their intensities.
    """

    declared: Environment
    intensity: float
    g_m_s2: float = field(init=False)
    buoyancy_ratio: float = field(init=False)
    drag_factor: float = field(init=False)

    def __post_init__(self) -> None:
        a = self.intensity
        check_number("intensity", a, *INTENSITY_RANGE)
        world, earth = self.declared, PRESETS["earth"]
        g = earth.g_m_s2 + a * (world.g_m_s2 - earth.g_m_s2)
        buoyant = earth.buoyancy_ratio * earth.g_m_s2 + a * (
            world.buoyancy_ratio * world.g_m_s2 - earth.buoyancy_ratio * earth.g_m_s2
        )
        object.__setattr__(self, "intensity", float(a))
        object.__setattr__(self, "g_m_s2", g)
        # g = 0 only for a weightless world at a = 1, whose buoyancy is then 0 as well.
        object.__setattr__(self, "buoyancy_ratio", buoyant / g if g > 0.0 else 0.0)
        object.__setattr__(
            self, "drag_factor", earth.drag_factor + a * (world.drag_factor - earth.drag_factor)
        )

    @property
    def slug(self) -> str:
        return self.declared.slug

    @property
    def name(self) -> str:
        return self.declared.name

    @property
    def preset(self) -> bool:
        return self.declared.preset


World = Environment | RenderedWorld
"""What the controller renders: a declared world (at intensity 1) or one at an intensity."""


# Table I. Blank cells there repeat the value above: fluids at Earth's gravity, planets
# in Earth's air. The paper's air viscosity, 1.8e-4 Pa s, is ten times the real value
# (1.8e-5 Pa s at 20 C); it is kept because it reproduces Table I's Re = 733, C_D = 1.03.
_AIR_RHO = 1.20
_AIR_MU = 1.80e-4
EARTH_G_M_S2 = 9.81  # standard gravity as the paper rounds it; the real leg's world

PRESETS: dict[str, Environment] = {
    env.slug: env
    for env in (
        Environment("water", "Water", EARTH_G_M_S2, 998.2, 1.00e-3, preset=True),
        Environment("olive_oil", "Olive oil", EARTH_G_M_S2, 800.0, 1.00e-1, preset=True),
        Environment("honey", "Honey", EARTH_G_M_S2, 1420.0, 5.0, preset=True),
        Environment("peanut_butter", "Peanut butter", EARTH_G_M_S2, 1283.0, 250.0, preset=True),
        Environment("earth", "The Earth", EARTH_G_M_S2, _AIR_RHO, _AIR_MU, preset=True),
        Environment("moon", "Moon", 1.63, _AIR_RHO, _AIR_MU, preset=True),
        Environment("mars", "Mars", 3.71, _AIR_RHO, _AIR_MU, preset=True),
        Environment("jupiter", "Jupiter", 24.5, _AIR_RHO, _AIR_MU, preset=True),
    )
}
PRESET_ORDER: tuple[str, ...] = tuple(PRESETS)
FLUIDS: tuple[str, ...] = ("water", "olive_oil", "honey", "peanut_butter")
PLANETS: tuple[str, ...] = ("earth", "moon", "mars", "jupiter")


def get_preset(slug: str) -> Environment:
    """The preset world ``slug``; raises ParameterError listing the known slugs."""
    try:
        return PRESETS[slug]
    except KeyError:
        known = ", ".join(PRESET_ORDER)
        raise ParameterError("environment", f"unknown world {slug!r}; known: {known}") from None
