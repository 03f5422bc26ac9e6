"""The ``paper_fit`` leg: parameters fitted so the model reproduces the paper's Table II.

The paper identified its segment parameters on the robot and does not print them. Its
Table II pins them down: the gravity cells fix the first mass moments (knee: x2 alone;
hip: x1 given x2) and, with the paper's drag (Eq. 18), the drag cells fix the radii
(knee: r2 alone; hip: r1 given r2). So ``x1, x2, r1, r2`` are fitted by least squares on
the relative error of every gravity and drag cell the paper prints (zero cells left
out), with the built-in gait at 2 km/h; lengths, masses, inertias and y1 = y2 = 0 stay
those of ``paper_subject``. The stored preset in :mod:`exo_core.model.body` is the output of
:func:`fit_paper_leg`, and a test refits and compares.
"""

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from exo_core.model.body import PAPER_SUBJECT, LegModel
from exo_core.model.gait import FourierGait, normal_gait
from exo_core.study import analysis, paper

FITTED_FIELDS: tuple[str, ...] = ("x1", "x2", "r1", "r2")


@dataclass(frozen=True)
class FitResult:
    leg: LegModel
    residual_pct: dict[str, float]  # "joint/world/component" -> (model - paper) / paper, %

    @property
    def max_abs_residual_pct(self) -> float:
        return max(abs(v) for v in self.residual_pct.values())

    @property
    def rms_residual_pct(self) -> float:
        return float(np.sqrt(np.mean(np.square(list(self.residual_pct.values())))))


def _cells() -> list[tuple[str, str, str, float]]:
    cells = []
    for (joint, slug), row in paper.TABLE2.items():
        for component in ("gravity", "drag"):
            value = row[component]
            if value:  # None (not printed) and 0 (no relative error) are left out
                cells.append((joint, slug, component, value))
    return cells


def _residuals(leg: LegModel, gait: FourierGait, cells) -> np.ndarray:
    rows = analysis.table2(leg, gait, "paper", n_samples=400)
    computed = {(r["joint"], r["environment"]): r for r in rows}
    return np.array([computed[(j, s)][c] / value - 1.0 for j, s, c, value in cells])


def fit_paper_leg(gait: FourierGait | None = None, base: LegModel = PAPER_SUBJECT) -> FitResult:
    """Fit x1, x2, r1, r2 of ``base`` to Table II (see the module docstring)."""
    gait = gait or normal_gait(paper.WALKING_SPEED_M_S)
    cells = _cells()
    start = np.log([getattr(base, name) for name in FITTED_FIELDS])

    def with_params(log_params) -> LegModel:
        values = {name: float(v) for name, v in zip(FITTED_FIELDS, np.exp(log_params), strict=True)}
        return dataclasses.replace(base, name="paper_fit", **values)

    # Log parameters keep every value positive; the cost is the relative cell error.
    solution = least_squares(
        lambda p: _residuals(with_params(p), gait, cells), start, xtol=1e-12, ftol=1e-12
    )
    leg = with_params(solution.x)
    residuals = _residuals(leg, gait, cells)
    return FitResult(
        leg=leg,
        residual_pct={
            f"{j}/{s}/{c}": 100.0 * float(r)
            for (j, s, c, _), r in zip(cells, residuals, strict=True)
        },
    )
