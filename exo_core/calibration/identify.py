"""From what the calibration routine measured to the subject's leg, or a refusal.

At rest the relaxed leg hangs on the cuffs, so each hold's load-cell torque is the leg's
weight in air (Eq. 9 at g (1 - rho_air / rho_H)) less its passive joint moments
(:mod:`exo_core.model.passive`) plus the cells' offsets, at the leg's posture (the
frame's encoders less the cuffs' deflection, tau_int / K):

    tau_int,1 = g' (x1 sin th1 + y1 cos th1 + x2 sin th12 + y2 cos th12) - P1(th) + b1
    tau_int,2 = g' (x2 sin th12 + y2 cos th12) - P2(th) + b2

Nonlinear least squares over every hold gives x1, y1, x2, y2 and the passive moments'
factors (each term's size and steepness; the offsets merge with the constant terms).
Holding the knee while the hip moves turns the shank against gravity at an unchanged
knee angle, which separates x2 from the knee's passive moment; the hip's exponential
shapes, unlike a sine, separate x1 from the hip's. Each value has a 95 % confidence
interval from the fit's Jacobian and residual (Student's t), and the fit is refused,
saying why and what to do, when the holds were not still, the model does not fit, a
mass moment is poorly determined or implausible for the subject's size.

The swing gives the frame's friction: the drives' torque less the load cells' and the
frame's own dynamics (its design's links, :func:`exo_core.rig.controller.frame_compensation`)
is fitted to the controller's friction law, Coulomb tanh(omega / 0.05) plus viscous.

The estimate that replaces the anthropometric one keeps its segment lengths; the masses
follow the identified mass moments at the table's centre-of-mass fractions, and with
them the girths (volume radii, for buoyancy's volume and the drag) and inertias.
"""

import dataclasses
import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from scipy import stats
from scipy.optimize import least_squares

from exo_core.calibration.protocol import Collected
from exo_core.model.body import LegModel, LinkInertia, volume_radius
from exo_core.model.environments import EARTH_G_M_S2, PRESETS
from exo_core.model.passive import RECORD_FIELDS, TERMS, PassiveMoments, passive_torques
from exo_core.rig.controller import FrictionEstimate, frame_compensation

AIR_WEIGHT_M_S2 = EARTH_G_M_S2 * (1.0 - PRESETS["earth"].buoyancy_ratio)
GRAVITY_FIELDS = ("x1", "y1", "x2", "y2")
FIELDS = (*GRAVITY_FIELDS, *RECORD_FIELDS)
# What the fit may reach.
_LOW = (0.0, -1.0, 0.0, -1.0, *(0.0,) * TERMS, *(0.2,) * TERMS, -20.0, -20.0)
_HIGH = (50.0, 1.0, 20.0, 1.0, *(20.0,) * TERMS, *(5.0,) * TERMS, 20.0, 20.0)

# The checks. A relaxed leg on still cuffs: the cells' noise (0.08 Nm in the simulator)
# over a held posture; a leg the model fits: well under a tenth of a newton metre.
HOLD_SD_MAX_NM = 0.3
RESIDUAL_MAX_NM = 0.3
MASS_MOMENT_CI_MAX = 0.03  # of the value
PLAUSIBLE_RATIO = (0.6, 1.6)  # of the anthropometric value
CONFIDENCE = 0.95
COULOMB_SMOOTHING_RAD_S = 0.05  # the controller's friction law (frame_compensation)
SWING_MOVING_RAD_S = 0.05
# A held posture the leg sags from by more than this is left out (see _reached); the
# spring to the target leaves it a few degrees short anyway.
REACH_TOLERANCE_RAD = math.radians(6.0)
MAX_UNREACHED = 3


class CalibrationRefused(Exception):
    """A fit not to be used: ``reason`` says why, ``advice`` what to do."""

    def __init__(self, reason: str, advice: str):
        super().__init__(f"{reason}. {advice}")
        self.reason, self.advice = reason, advice


@dataclass(frozen=True)
class Value:
    """An identified value and its 95 % confidence interval's half-width."""

    value: float
    ci95: float


@dataclass(frozen=True)
class Identification:
    """What a calibration identified (SI units), with the estimate it replaces."""

    parameters: dict[str, Value]  # x1, y1, x2, y2 and the passive factors
    coulomb_nm: tuple[Value, Value]
    viscous_nm_s_rad: tuple[Value, Value]
    residual_nm: tuple[float, float]  # RMS over the holds, hip and knee
    holds: int  # the postures fitted
    duration_s: float
    anthropometric: LegModel
    left_out: int = 0  # postures the leg did not reach (see _reached)

    @property
    def passive(self) -> PassiveMoments:
        return PassiveMoments.from_values({k: v.value for k, v in self.parameters.items()})

    @property
    def friction(self) -> FrictionEstimate:
        return FrictionEstimate(
            tuple(v.value for v in self.coulomb_nm), tuple(v.value for v in self.viscous_nm_s_rad)
        )

    @property
    def leg(self) -> LegModel:
        """The controller's new estimate of the leg (see the module docstring)."""
        return estimate_from(self.anthropometric, {k: v.value for k, v in self.parameters.items()})

    def table(self) -> list[dict]:
        """Identified against anthropometric, a row per value the controller uses."""
        a, leg = self.anthropometric, self.leg
        rows = []
        for name, unit, what in (
            ("x1", "kg m", "hip's first mass moment along the thigh"),
            ("y1", "kg m", "hip's first mass moment across the thigh"),
            ("x2", "kg m", "knee's first mass moment along the shank"),
            ("y2", "kg m", "knee's first mass moment across the shank"),
        ):
            v = self.parameters[name]
            rows.append(_row(name, unit, what, getattr(a, name), v.value, v.ci95))
        for name, what in (("r1", "thigh's girth (volume radius)"), ("r2", "shank's girth")):
            rows.append(_row(name, "m", what, getattr(a, name), getattr(leg, name), None))
        for j, joint in enumerate(("hip", "knee")):
            c, v = self.coulomb_nm[j], self.viscous_nm_s_rad[j]
            rows.append(
                _row(
                    f"coulomb_{joint}",
                    "Nm",
                    f"frame's {joint} Coulomb friction",
                    None,
                    c.value,
                    c.ci95,
                )
            )
            rows.append(
                _row(
                    f"viscous_{joint}",
                    "Nm s/rad",
                    f"frame's {joint} viscous friction",
                    None,
                    v.value,
                    v.ci95,
                )
            )
        return rows

    def to_dict(self) -> dict:
        leg = self.leg
        return {
            "table": self.table(),
            "parameters": {k: dataclasses.asdict(v) for k, v in self.parameters.items()},
            "residual_nm": {"hip": self.residual_nm[0], "knee": self.residual_nm[1]},
            "holds": self.holds,
            "left_out": self.left_out,
            "duration_s": self.duration_s,
            "estimate": leg_values(leg),
            "anthropometric": leg_values(self.anthropometric),
            "friction": {
                "coulomb_nm": [v.value for v in self.coulomb_nm],
                "viscous_nm_s_rad": [v.value for v in self.viscous_nm_s_rad],
            },
        }


def _row(name, unit, what, anthropometric, identified, ci95) -> dict:
    return {
        "parameter": name,
        "unit": unit,
        "description": what,
        "anthropometric": anthropometric,
        "identified": identified,
        "ci95": ci95,
    }


# A leg's numbers, all but its name and passive moments (stored beside them).
LEG_FIELDS = tuple(
    f.name for f in dataclasses.fields(LegModel) if f.name not in ("name", "passive")
)


def leg_values(leg: LegModel) -> dict:
    """A leg's numbers for storing (SI units; the passive factors under their names)."""
    return {
        "name": leg.name,
        **{name: getattr(leg, name) for name in LEG_FIELDS},
        "passive": leg.passive.record_values(),
    }


def leg_from_values(values: dict) -> LegModel:
    """The leg :func:`leg_values` stored."""
    return LegModel(
        name=values["name"],
        **{name: values[name] for name in LEG_FIELDS},
        passive=PassiveMoments.from_values(values["passive"]),
    )


def estimate_from(anthropometric: LegModel, values: dict[str, float]) -> LegModel:
    """The anthropometric leg with the identified mass moments, centre-of-mass offsets
    and passive moments, and the masses, girths and inertias that follow."""
    a = anthropometric
    l1, l2 = a.thigh_length_m, a.shank_length_m
    m2 = a.lower_leg_mass_kg * values["x2"] / a.x2
    c1 = (a.x1 - a.lower_leg_mass_kg * l1) / a.thigh_mass_kg  # the table's fraction, in m
    m1 = max((values["x1"] - m2 * l1) / c1, 0.05 * a.thigh_mass_kg)
    own1 = (a.j1 - a.lower_leg_mass_kg * l1 * l1) * m1 / a.thigh_mass_kg
    return dataclasses.replace(
        a,
        name=f"{a.name}, calibrated",
        thigh_mass_kg=m1,
        lower_leg_mass_kg=m2,
        x1=values["x1"],
        y1=values["y1"],
        x2=values["x2"],
        y2=values["y2"],
        j1=own1 + m2 * l1 * l1,
        j2=a.j2 * m2 / a.lower_leg_mass_kg,
        r1=volume_radius(m1, l1),
        r2=volume_radius(m2, l2),
        passive=PassiveMoments.from_values(values),
    )


def hold_model(p, theta1, theta2):
    """The load cells' torques (hip, knee; Nm) a leg of parameters ``p`` (x1, y1, x2, y2
    and the passive factors by name) carries at rest at the posture ``theta``."""
    s12, c12 = np.sin(theta1 + theta2), np.cos(theta1 + theta2)
    knee = AIR_WEIGHT_M_S2 * (p.x2 * s12 + p.y2 * c12)
    hip = AIR_WEIGHT_M_S2 * (p.x1 * np.sin(theta1) + p.y1 * np.cos(theta1)) + knee
    passive_hip, passive_knee = passive_torques(p, theta1, theta2)
    return hip - passive_hip, knee - passive_knee


def identify(
    collected: Collected,
    anthropometric: LegModel,
    cuff_stiffness_nm_rad: tuple[float, float],
    links: LinkInertia,
) -> Identification:
    """The leg and the frame's friction from ``collected`` (see the module docstring);
    CalibrationRefused if the fit is not to be used."""
    _check_still(collected.holds)
    holds = _reached(collected.holds, cuff_stiffness_nm_rad)
    n = len(holds)
    measured = holds[:, 2:4]
    theta1 = holds[:, 0] - measured[:, 0] / cuff_stiffness_nm_rad[0]
    theta2 = holds[:, 1] - measured[:, 1] / cuff_stiffness_nm_rad[1]

    def residuals(x: np.ndarray) -> np.ndarray:
        hip, knee = hold_model(SimpleNamespace(**dict(zip(FIELDS, x, strict=True))), theta1, theta2)
        return np.concatenate([hip - measured[:, 0], knee - measured[:, 1]])

    start = _projected_start(theta1, theta2, measured)
    fit = least_squares(residuals, np.clip(start, _LOW, _HIGH), bounds=(_LOW, _HIGH), x_scale="jac")
    error = fit.fun.reshape(2, n)
    rms = tuple(float(v) for v in np.sqrt(np.mean(error**2, axis=1)))
    half = _half_widths(fit.jac, fit.fun)
    parameters = {
        name: Value(float(v), float(h)) for name, v, h in zip(FIELDS, fit.x, half, strict=True)
    }
    if max(rms) > RESIDUAL_MAX_NM:
        raise CalibrationRefused(
            f"the leg's model does not fit the held postures (residual {rms[0]:.2f} Nm at the "
            f"hip, {rms[1]:.2f} Nm at the knee; at most {RESIDUAL_MAX_NM} Nm is accepted)",
            "Ask the subject to let the leg hang loose throughout, check the cuffs and the "
            "segment lengths set on the frame, then calibrate again.",
        )
    for name in ("x1", "x2"):
        value, a = parameters[name], getattr(anthropometric, name)
        ratio = value.value / a
        if not PLAUSIBLE_RATIO[0] <= ratio <= PLAUSIBLE_RATIO[1]:
            raise CalibrationRefused(
                f"the identified {name} is {value.value:.3f} kg m, {100 * (ratio - 1):+.0f} % "
                f"from the anthropometric {a:.3f} kg m: implausible for this subject's size",
                "Check the subject's recorded body mass and height and the frame's segment "
                "lengths, then calibrate again.",
            )
        if not value.ci95 <= MASS_MOMENT_CI_MAX * value.value:
            raise CalibrationRefused(
                f"{name} is poorly determined (+-{100 * value.ci95 / value.value:.1f} % at 95 %, "
                f"at most {100 * MASS_MOMENT_CI_MAX:.0f} % is accepted)",
                "Calibrate again with the subject relaxed; if it recurs, check that the frame "
                "reaches the postures (its range of motion).",
            )
    coulomb, viscous = _friction(collected.swing, links)
    return Identification(
        parameters=parameters,
        coulomb_nm=coulomb,
        viscous_nm_s_rad=viscous,
        residual_nm=rms,
        holds=n,
        left_out=len(collected.holds) - n,
        duration_s=collected.duration_s,
        anthropometric=anthropometric,
    )


STEEPNESS = tuple(f"passive_steepness{i}" for i in range(TERMS))
LINEAR = tuple(name for name in FIELDS if name not in STEEPNESS)
# The model is linear in everything but the steepness factors: for given ones, least
# squares gives the rest exactly. Searching the five factors alone (variable projection)
# from a few starts finds the global fit where the full search from the mean curves
# could stop in a local one (1 of 20 simulated subjects: x1 12 % off, residual 0.16 Nm).
STEEPNESS_STARTS = (1.0, 0.8, 1.25)


def _columns(steepness, theta1, theta2) -> np.ndarray:
    """The model's column for each linear parameter, at these steepness factors."""
    columns = []
    for name in LINEAR:
        values = dict.fromkeys(FIELDS, 0.0) | dict(zip(STEEPNESS, steepness, strict=True))
        values[name] = 1.0
        hip, knee = hold_model(SimpleNamespace(**values), theta1, theta2)
        columns.append(np.concatenate([hip, knee]))
    return np.column_stack(columns)


def _projected_start(theta1, theta2, measured) -> np.ndarray:
    """The full fit's start: the best steepness factors with the linear rest solved."""
    target = np.concatenate([measured[:, 0], measured[:, 1]])

    def projected(steepness: np.ndarray) -> np.ndarray:
        a = _columns(steepness, theta1, theta2)
        return a @ np.linalg.lstsq(a, target, rcond=None)[0] - target

    best = min(
        (
            least_squares(projected, np.full(TERMS, factor), bounds=(0.2, 5.0))
            for factor in STEEPNESS_STARTS
        ),
        key=lambda fit: fit.cost,
    )
    a = _columns(best.x, theta1, theta2)
    linear = dict(zip(LINEAR, np.linalg.lstsq(a, target, rcond=None)[0], strict=True))
    steep = dict(zip(STEEPNESS, best.x, strict=True))
    return np.array([linear[name] if name in linear else steep[name] for name in FIELDS])


def _reached(holds: np.ndarray, stiffness: tuple[float, float]) -> np.ndarray:
    """The holds whose posture the leg reached. One that needs more than the render
    limit (a heavy leg held straight out, with tight hamstrings) sags under it, still
    settling when it is averaged: it is left out. Refused if more than a few are."""
    leg = holds[:, 0:2] - holds[:, 2:4] / np.array(stiffness)
    off = np.abs(leg - holds[:, 8:10]).max(axis=1)
    reached = holds[off <= REACH_TOLERANCE_RAD]
    if len(holds) - len(reached) > MAX_UNREACHED:
        raise CalibrationRefused(
            f"the leg did not reach {len(holds) - len(reached)} of {len(holds)} postures "
            f"(off by up to {math.degrees(off.max()):.0f} degrees; at most {MAX_UNREACHED} may "
            "be missed): the robot could not hold it there",
            "Check that nothing blocks the leg or the frame and that the subject does not "
            "resist, then calibrate again.",
        )
    return reached


def _check_still(holds: np.ndarray) -> None:
    spread = holds[:, 6:8].max(axis=1)
    moving = int(np.sum(spread > HOLD_SD_MAX_NM))
    if moving:
        raise CalibrationRefused(
            f"the load cells kept changing in {moving} of {len(holds)} held postures (by up "
            f"to {spread.max():.2f} Nm, one standard deviation; a relaxed leg varies by less "
            f"than {HOLD_SD_MAX_NM} Nm): the subject did not relax, or a cuff or sensor moved",
            "Ask the subject to let the leg hang loose and neither help nor resist the robot, "
            "check that the cuffs are snug, then calibrate again.",
        )


def _half_widths(jacobian: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """95 % confidence half-widths of a least-squares fit's parameters."""
    n, p = jacobian.shape
    dof = max(n - p, 1)
    variance = float(residual @ residual) / dof
    covariance = np.linalg.pinv(jacobian.T @ jacobian) * variance
    return stats.t.ppf(0.5 + CONFIDENCE / 2, dof) * np.sqrt(np.clip(np.diag(covariance), 0, None))


def _friction(
    swing: np.ndarray, links: LinkInertia
) -> tuple[tuple[Value, Value], tuple[Value, Value]]:
    """Coulomb and viscous friction per joint from the swing's samples."""
    q1, q2, w1, w2, tau1, tau2, m1, m2, a1, a2 = swing.T
    own = np.array(
        [
            frame_compensation(links, *row, (0.0, 0.0), (0.0, 0.0))
            for row in zip(q1, q2, w1, w2, a1, a2, strict=True)
        ]
    )
    coulomb, viscous = [], []
    for j, (w, motor, tau) in enumerate(((w1, m1, tau1), (w2, m2, tau2))):
        friction = motor - tau - own[:, j]
        moving = np.abs(w) > SWING_MOVING_RAD_S
        basis = np.column_stack([np.tanh(w / COULOMB_SMOOTHING_RAD_S), w])[moving]
        solution, *_ = np.linalg.lstsq(basis, friction[moving], rcond=None)
        half = _half_widths(basis, basis @ solution - friction[moving])
        coulomb.append(Value(max(float(solution[0]), 0.0), float(half[0])))
        viscous.append(Value(max(float(solution[1]), 0.0), float(half[1])))
    return (coulomb[0], coulomb[1]), (viscous[0], viscous[1])


def mass_moment_errors(identified: Identification, truth: LegModel) -> dict[str, float]:
    """Relative errors of the identified x1, x2 against a simulated leg's truth."""
    return {
        name: identified.parameters[name].value / getattr(truth, name) - 1.0
        for name in ("x1", "x2")
    }
