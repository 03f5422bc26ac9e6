"""The paper's published numbers (Chang and Jeon, Tables I and II), for comparison.

Blank cells in the paper repeat the value above. The paper prints buoyancy and drag for
the planets once (0.01 and 0 Nm, Earth's row) and leaves the other planets blank: those
cells are ``None`` here and are not compared.
"""

# Table I: Reynolds number and drag coefficient per world.
TABLE1: dict[str, dict[str, float]] = {
    "water": {"re": 109800.0, "cd": 1.17},
    "olive_oil": {"re": 880.0, "cd": 0.99},
    "honey": {"re": 31.0, "cd": 1.84},
    "peanut_butter": {"re": 0.56, "cd": 15.1},
    "earth": {"re": 733.0, "cd": 1.03},
    "moon": {"re": 733.0, "cd": 1.03},
    "mars": {"re": 733.0, "cd": 1.03},
    "jupiter": {"re": 733.0, "cd": 1.03},
}

# Table II: RMS torque (Nm) over one gait cycle at 2 km/h, (joint, world) -> components.
_FLUID_GRAVITY_NM = {"hip": 12.88, "knee": 4.56}
_FLUID_ROWS = {  # world: (buoyancy, drag) per joint
    "hip": {
        "water": (12.35, 2.03),
        "olive_oil": (9.90, 1.37),
        "honey": (17.56, 4.5),
        "peanut_butter": (15.87, 33.47),
        "earth": (0.01, 0.0),
    },
    "knee": {
        "water": (4.37, 2.06),
        "olive_oil": (3.50, 1.39),
        "honey": (6.22, 4.57),
        "peanut_butter": (5.62, 33.99),
        "earth": (0.01, 0.0),
    },
}
_PLANET_GRAVITY_NM = {
    "hip": {"moon": 2.14, "mars": 4.87, "jupiter": 32.16},
    "knee": {"moon": 0.76, "mars": 1.72, "jupiter": 11.38},
}


def _table2() -> dict[tuple[str, str], dict[str, float | None]]:
    table: dict[tuple[str, str], dict[str, float | None]] = {}
    for joint in ("hip", "knee"):
        for slug, (buoyancy, drag) in _FLUID_ROWS[joint].items():
            gravity = _FLUID_GRAVITY_NM[joint]
            table[(joint, slug)] = {"gravity": gravity, "buoyancy": buoyancy, "drag": drag}
        for slug, gravity in _PLANET_GRAVITY_NM[joint].items():
            table[(joint, slug)] = {"gravity": gravity, "buoyancy": None, "drag": None}
    return table


TABLE2: dict[tuple[str, str], dict[str, float | None]] = _table2()

WALKING_SPEED_M_S = 2.0 / 3.6  # the paper's 2 km/h
