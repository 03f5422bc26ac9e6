"""How each world looks in the 3D viewer: fluid colour and opacity, sky, ground, label.

Fluids are drawn as a translucent volume around the leg, thicker ones more opaque;
planets by their sky and ground. While a blinded trial is on every world looks the same
(:data:`NEUTRAL`), labelled "hidden".
"""

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from exo_core.model.environments import Environment

RGB = tuple[int, int, int]


@dataclass(frozen=True, slots=True)
class WorldLook:
    """How a world is drawn: its label, fluid volume, sky gradient and ground."""

    label: str
    fluid: RGB | None
    fluid_opacity: float
    sky_top: RGB
    sky_bottom: RGB
    ground: RGB


NEUTRAL = WorldLook("hidden", None, 0.0, (236, 238, 241), (224, 226, 230), (200, 202, 206))
_FLUIDS: dict[str, tuple[RGB, float]] = {
    "water": ((60, 140, 230), 0.22),
    "olive_oil": ((180, 168, 30), 0.32),
    "honey": ((235, 150, 15), 0.42),
    "peanut_butter": ((150, 95, 50), 0.60),
}
_FLUID_SKY = ((214, 226, 238), (238, 242, 246))
_FLUID_FLOOR: RGB = (188, 192, 198)
_PLANETS: dict[str, tuple[RGB, RGB, RGB]] = {  # sky top, sky at the horizon, ground
    "earth": ((110, 170, 235), (205, 228, 247), (115, 150, 95)),
    "moon": ((4, 4, 12), (38, 38, 50), (150, 150, 152)),
    "mars": ((185, 135, 95), (232, 190, 145), (176, 86, 48)),
    "jupiter": ((196, 146, 96), (238, 210, 168), (182, 132, 90)),
}
CUSTOM_FLUID: RGB = (90, 160, 170)
# A custom world denser than this is drawn as a fluid (air is 1.2 kg/m^3).
FLUID_MIN_RHO_KG_M3 = 10.0


def look_for(env: Environment | None, *, blinded: bool, intensity: float = 1.0) -> WorldLook:
    """The look of ``env``; neutral while blinded (or with no world to show). A world
    below full intensity says so in its label; its colours stay the world's."""
    if blinded or env is None:
        return NEUTRAL
    look = _look(env)
    if intensity < 1.0:
        share = 100.0 * intensity
        shown = f"{share:.1f}" if share < 10.0 else f"{min(share, 99.0):.0f}"
        look = dataclasses.replace(look, label=f"{look.label} at {shown} %")
    return look


def _look(env: Environment) -> WorldLook:
    if env.slug in _FLUIDS:
        colour, opacity = _FLUIDS[env.slug]
        return WorldLook(env.name, colour, opacity, *_FLUID_SKY, _FLUID_FLOOR)
    if env.slug in _PLANETS:
        return WorldLook(env.name, None, 0.0, *_PLANETS[env.slug])
    if env.rho_kg_m3 >= FLUID_MIN_RHO_KG_M3:
        # Thicker looks more opaque: water's 1e-3 Pa s is the thinnest, 1e3 opaque.
        opacity = min(0.7, max(0.2, 0.2 + 0.08 * math.log10(env.mu_pa_s / 1e-3)))
        return WorldLook(env.name, CUSTOM_FLUID, opacity, *_FLUID_SKY, _FLUID_FLOOR)
    return WorldLook(env.name, None, 0.0, NEUTRAL.sky_top, NEUTRAL.sky_bottom, NEUTRAL.ground)


def sky_image(look: WorldLook) -> np.ndarray:
    """The background: a vertical gradient from the sky's top to the horizon."""
    f = np.linspace(0.0, 1.0, 64)[:, None, None]
    image = (1.0 - f) * np.array(look.sky_top, float) + f * np.array(look.sky_bottom, float)
    return np.broadcast_to(image, (64, 4, 3)).round().astype(np.uint8)
