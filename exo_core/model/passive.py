"""Passive joint moments of a relaxed leg: what its tissues (muscles at rest, tendons,
ligaments, joint capsules) resist with when the joints are moved.

Riener R., Edrich T. (1999), "Identification of passive elastic joint moment-angle
relationships in the lower extremity", J. Biomech. 32(5):539-544, fitted double
exponentials to relaxed subjects' moments; with the ankle at neutral (the foot is lumped
at the ankle here), hip and knee flexion angles phi_H, phi_K in degrees (flexion
positive) and moments in Nm, positive in flexion:

    M_H = exp(1.4655 - 0.0034 phi_K - 0.0750 phi_H) - exp(1.3403 - 0.0226 phi_K + 0.0305 phi_H)
          + 8.072
    M_K = exp(1.800 - 0.0352 phi_K + 0.0217 phi_H) - exp(-3.971 + 0.0495 phi_K - 0.0128 phi_H)
          - 4.820 + exp(2.220 - 0.150 phi_K)

Both depend on the other joint: the hamstrings and rectus femoris cross both. A person
is that form with each exponential term's size (``amplitude``, equivalently the angle
its curve is shifted by) and steepness (``steepness``) and each constant scaled by their
own factors; Riener and Edrich's mean curves are all factors 1 (:data:`RIENER_EDRICH`).
The calibration identifies the factors (:mod:`exo_core.calibration.identify`).

:func:`passive_torques` takes the radians of :mod:`exo_core.model.kinematics` (the knee
negative in flexion) and gives joint torques on the leg in its sign convention. It is
written with numpy's functions on purpose: the same code runs on arrays, on floats and,
compiled, in the 1 kHz tick (on a leg record, whose ``passive_*`` fields carry the
factors; a leg without passive moments has them all 0).
"""

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from exo_core.errors import check_number

_DEG = 180.0 / np.pi
# The five exponential terms, (log size, knee-angle slope, hip-angle slope), slopes per
# degree of flexion: hip's two (the second subtracted), then knee's three (the second
# subtracted).
_TERMS = (
    (1.4655, -0.0034, -0.0750),
    (1.3403, -0.0226, 0.0305),
    (1.800, -0.0352, 0.0217),
    (-3.971, 0.0495, -0.0128),
    (2.220, -0.150, 0.0),
)
HIP_CONSTANT_NM = 8.072
KNEE_CONSTANT_NM = -4.820
TERMS = len(_TERMS)


@dataclass(frozen=True, slots=True)
class PassiveMoments:
    """One person's factors on Riener and Edrich's form (see the module docstring):
    per exponential term (hip's two, knee's three) its size and steepness, and the two
    constants'. All 1 is their mean relaxed leg; all 0, a leg without passive moments."""

    amplitude: tuple[float, float, float, float, float] = (1.0,) * TERMS
    steepness: tuple[float, float, float, float, float] = (1.0,) * TERMS
    hip_constant: float = 1.0
    knee_constant: float = 1.0

    def __post_init__(self) -> None:
        for name in ("amplitude", "steepness"):
            values = getattr(self, name)
            if len(values) != TERMS:
                raise ValueError(f"{name} needs {TERMS} factors, got {len(values)}")
            for i, value in enumerate(values):
                check_number(f"{name}[{i}]", value, 0.0, 20.0)
        check_number("hip_constant", self.hip_constant, -20.0, 20.0)
        check_number("knee_constant", self.knee_constant, -20.0, 20.0)

    @classmethod
    def from_values(cls, values) -> "PassiveMoments":
        """The factors in :data:`RECORD_FIELDS` order (a mapping by those names or a
        sequence)."""
        p = [values[name] for name in RECORD_FIELDS] if hasattr(values, "keys") else list(values)
        return cls(tuple(p[:TERMS]), tuple(p[TERMS : 2 * TERMS]), p[-2], p[-1])

    def record_values(self) -> dict[str, float]:
        """The factors under the leg record's field names (:data:`RECORD_FIELDS`)."""
        values = (*self.amplitude, *self.steepness, self.hip_constant, self.knee_constant)
        return dict(zip(RECORD_FIELDS, values, strict=True))

    def factors(self) -> SimpleNamespace:
        """The factors as :func:`passive_torques` reads them (a leg record's names)."""
        return SimpleNamespace(**self.record_values())

    def torques(self, theta1, theta2):
        """:func:`passive_torques` of these factors."""
        return passive_torques(self.factors(), theta1, theta2)


RIENER_EDRICH = PassiveMoments()
NONE = PassiveMoments((0.0,) * TERMS, (1.0,) * TERMS, 0.0, 0.0)

RECORD_FIELDS: tuple[str, ...] = (
    *(f"passive_amplitude{i}" for i in range(TERMS)),
    *(f"passive_steepness{i}" for i in range(TERMS)),
    "passive_hip_constant",
    "passive_knee_constant",
)


def passive_torques(p, theta1, theta2):
    """(hip, knee) passive torques on the leg (Nm, the convention of
    :mod:`exo_core.model.kinematics`) of the factors ``p``: a :class:`PassiveMoments`,
    or a leg record with the :data:`RECORD_FIELDS`. Arrays or floats."""
    hip = theta1 * _DEG
    knee = -theta2 * _DEG
    t = _TERMS
    h0 = p.passive_amplitude0 * np.exp(
        t[0][0] + p.passive_steepness0 * (t[0][1] * knee + t[0][2] * hip)
    )
    h1 = p.passive_amplitude1 * np.exp(
        t[1][0] + p.passive_steepness1 * (t[1][1] * knee + t[1][2] * hip)
    )
    k0 = p.passive_amplitude2 * np.exp(
        t[2][0] + p.passive_steepness2 * (t[2][1] * knee + t[2][2] * hip)
    )
    k1 = p.passive_amplitude3 * np.exp(
        t[3][0] + p.passive_steepness3 * (t[3][1] * knee + t[3][2] * hip)
    )
    k2 = p.passive_amplitude4 * np.exp(
        t[4][0] + p.passive_steepness4 * (t[4][1] * knee + t[4][2] * hip)
    )
    moment_hip = h0 - h1 + p.passive_hip_constant * HIP_CONSTANT_NM
    moment_knee = k0 - k1 + k2 + p.passive_knee_constant * KNEE_CONSTANT_NM
    return moment_hip, -moment_knee
