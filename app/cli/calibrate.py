"""``exoworlds calibrate``: the calibration routine on simulated subjects, headless.

``--subject-seed S`` calibrates one simulated subject and prints what was identified
beside the anthropometric estimate and the simulation's truth; ``--population A-B`` runs
:mod:`exo_core.study.calibration_study` over subjects A to B.
"""

import json

from exo_core.calibration import CalibrationRefused, calibrate
from exo_core.errors import ParameterError
from exo_core.model.population import simulated_subject
from exo_core.rig.plant import ExoParameters
from exo_core.rig.rig import Rig, RigConfig
from exo_core.study import calibration_study


def _seeds(text: str) -> range:
    try:
        first, last = (int(part) for part in text.split("-"))
    except ValueError:
        raise ParameterError("population", f"must be A-B, two seeds, got {text!r}") from None
    if not 0 <= first <= last:
        raise ParameterError("population", f"needs 0 <= A <= B, got {text!r}")
    return range(first, last + 1)


def _truth(leg, exo: ExoParameters) -> dict[str, float]:
    return {
        "x1": leg.x1,
        "y1": leg.y1,
        "x2": leg.x2,
        "y2": leg.y2,
        "r1": leg.r1,
        "r2": leg.r2,
        "coulomb_hip": exo.coulomb_hip_nm,
        "coulomb_knee": exo.coulomb_knee_nm,
        "viscous_hip": exo.viscous_hip_nm_s_rad,
        "viscous_knee": exo.viscous_knee_nm_s_rad,
    }


def _one(seed: int, as_json: bool) -> int:
    person = simulated_subject(seed)
    config = RigConfig(leg=person.leg)
    truth = _truth(person.leg, config.exo)
    try:
        found = calibrate(Rig(config))
    except CalibrationRefused as refusal:
        if as_json:
            print(json.dumps({"seed": seed, "refused": refusal.reason, "advice": refusal.advice}))
        else:
            print(f"subject {seed}: refused: {refusal.reason}. {refusal.advice}")
        return 1
    rows = found.table()
    for row in rows:
        row["truth"] = truth[row["parameter"]]
    if as_json:
        out = {
            "seed": seed,
            "body_mass_kg": person.body_mass_kg,
            "height_m": person.height_m,
            **found.to_dict(),
            "table": rows,
        }
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"simulated subject {seed}: {person.body_mass_kg:.1f} kg, {person.height_m:.3f} m; "
        f"{found.holds} postures, {found.duration_s:.1f} s of robot time; fit residual "
        f"{found.residual_nm[0]:.3f} Nm (hip), {found.residual_nm[1]:.3f} Nm (knee)"
    )
    print(
        f"{'value':<14}{'unit':<10}{'anthropometric':>15}{'identified':>13}{'95 % CI':>10}"
        f"{'true':>10}{'error':>9}"
    )
    for row in rows:
        a, v, ci, t = row["anthropometric"], row["identified"], row["ci95"], row["truth"]
        error = "" if not t else f"{100 * (v / t - 1):+.2f} %"
        print(
            f"{row['parameter']:<14}{row['unit']:<10}"
            f"{'' if a is None else f'{a:.4f}':>15}{v:>13.4f}"
            f"{'' if ci is None else f'+-{ci:.4f}':>10}{t:>10.4f}{error:>9}"
        )
    return 0


def run(args) -> int:
    if args.subject_seed is not None:
        return _one(args.subject_seed, args.json)
    results = calibration_study.study(
        _seeds(args.population), strides=args.strides, workers=args.workers
    )
    summary = calibration_study.summary(results)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(calibration_study.format_summary(summary))
    return 0
