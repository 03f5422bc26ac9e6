"""Calibration over a population of simulated subjects: does it find each leg, and does
the world feel right afterwards?

For each subject seed (:func:`exo_core.model.population.simulated_subject`): the routine
runs on its rig and identifies the leg (:func:`exo_core.calibration.calibrate`); the
identified mass moments are compared with the simulation's truth; then the subject walks
every world twice, the controller using the anthropometric estimate and then the
calibrated one, and the felt-world error and correlation
(:func:`exo_core.study.headless.evaluate`) are kept for both. Each world is rendered at
its automatic intensity (all of it, or as much as the actuators render) as the
calibrated controller predicts it, the same intensity in both runs.
"""

import dataclasses
import statistics
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

from exo_core.calibration import CalibrationRefused, calibrate
from exo_core.calibration.identify import mass_moment_errors
from exo_core.model.environments import PRESET_ORDER, PRESETS
from exo_core.model.population import simulated_subject
from exo_core.rig.feasibility import AUTO, Predictor, choose_intensity
from exo_core.rig.rig import Rig, RigConfig
from exo_core.study import headless

JOINTS = ("hip", "knee")
ESTIMATES = ("anthropometric", "calibrated")


@dataclass
class SubjectResult:
    """One simulated subject: how well its leg was identified and each world felt."""

    seed: int
    body_mass_kg: float
    height_m: float
    refused: str | None = None
    error: dict[str, float] = field(default_factory=dict)  # identified / true - 1
    anthropometric_error: dict[str, float] = field(default_factory=dict)
    ci95: dict[str, float] = field(default_factory=dict)  # relative half-widths
    residual_nm: tuple[float, float] = (0.0, 0.0)
    # world -> estimate -> {"felt_error_nrms": {joint: x}, "felt_r": {...}, "intensity": a}
    worlds: dict[str, dict[str, dict]] = field(default_factory=dict)


def study_subject(
    seed: int, worlds: tuple[str, ...] = PRESET_ORDER, strides: int = 10, rig_seed: int = 2
) -> SubjectResult:
    """Calibrate simulated subject ``seed`` and walk ``worlds`` with both estimates."""
    person = simulated_subject(seed)
    base = RigConfig(seed=rig_seed, leg=person.leg)
    result = SubjectResult(seed, person.body_mass_kg, person.height_m)
    anthropometric = person.anthropometric_estimate()
    result.anthropometric_error = {
        name: getattr(anthropometric, name) / getattr(person.leg, name) - 1.0
        for name in ("x1", "x2")
    }
    try:
        identified = calibrate(Rig(base))
    except CalibrationRefused as refusal:
        result.refused = refusal.reason
        return result
    result.error = mass_moment_errors(identified, person.leg)
    result.ci95 = {
        name: identified.parameters[name].ci95 / identified.parameters[name].value
        for name in ("x1", "x2")
    }
    result.residual_nm = identified.residual_nm
    configs = {
        "anthropometric": dataclasses.replace(base, estimate=anthropometric),
        "calibrated": dataclasses.replace(
            base,
            estimate=identified.leg,
            controller=identified.friction.applied_to(base.controller),
        ),
    }
    calibrated = configs["calibrated"]
    predictor = Predictor(calibrated, calibrated.walking_speed_m_s, calibrated.body_weight_support)
    for slug in worlds:
        env = PRESETS[slug]
        world = env.at(choose_intensity(AUTO, predictor.of(env)))
        result.worlds[slug] = {}
        for estimate, config in configs.items():
            trace, rig = headless.run(world, strides, config)
            report = headless.evaluate(world, trace, rig)
            result.worlds[slug][estimate] = {
                "intensity": world.intensity,
                "felt_error_nrms": report["felt_error_nrms"],
                "felt_r": report["felt_r"],
                "safety_events": len(report["safety_events"]),
            }
    return result


def study(
    seeds, worlds: tuple[str, ...] = PRESET_ORDER, strides: int = 10, workers: int = 2
) -> list[SubjectResult]:
    """:func:`study_subject` for every seed, ``workers`` processes at a time."""
    seeds = list(seeds)
    if workers <= 1:
        return [study_subject(seed, worlds, strides) for seed in seeds]
    with ProcessPoolExecutor(workers) as pool:
        futures = [pool.submit(study_subject, seed, worlds, strides) for seed in seeds]
        return [future.result() for future in futures]


def summary(results: list[SubjectResult]) -> dict:
    """Median and worst over the subjects: mass-moment errors, and each world's felt error
    (per joint, worst of the two joints) and lowest r, with either estimate."""
    accepted = [r for r in results if r.refused is None]

    def spread(values: list[float]) -> dict[str, float]:
        return {"median": statistics.median(values), "worst": max(values)}

    out: dict = {
        "subjects": len(results),
        "refused": [{"seed": r.seed, "reason": r.refused} for r in results if r.refused],
        "mass_moment_error": {
            name: spread([abs(r.error[name]) for r in accepted]) for name in ("x1", "x2")
        },
        "anthropometric_mass_moment_error": {
            name: spread([abs(r.anthropometric_error[name]) for r in results])
            for name in ("x1", "x2")
        },
        "worlds": {},
    }
    slugs = list(accepted[0].worlds) if accepted else []
    for slug in slugs:
        row = {
            "intensity": statistics.median(
                r.worlds[slug]["calibrated"]["intensity"] for r in accepted
            )
        }
        for estimate in ESTIMATES:
            runs = [r.worlds[slug][estimate] for r in accepted]
            row[estimate] = {
                "felt_error_nrms": {
                    joint: spread([run["felt_error_nrms"][joint] for run in runs])
                    for joint in JOINTS
                },
                "felt_r_lowest": min(min(run["felt_r"].values()) for run in runs),
                "safety_events": sum(run["safety_events"] for run in runs),
            }
        out["worlds"][slug] = row
    return out


def format_summary(s: dict) -> str:
    """The summary as the CLI prints it (percentages)."""
    lines = [f"{s['subjects']} simulated subjects; refused: {len(s['refused'])}"]
    for item in s["refused"]:
        lines.append(f"  seed {item['seed']}: {item['reason']}")
    lines.append("")
    lines.append("mass moment error |identified / true - 1|    median    worst")
    for name in ("x1", "x2"):
        m = s["mass_moment_error"][name]
        a = s["anthropometric_mass_moment_error"][name]
        for label, v in (("calibrated", m), ("anthropometric (before)", a)):
            median, worst = 100 * v["median"], 100 * v["worst"]
            lines.append(f"  {name} {label:<38}{median:6.2f} %  {worst:6.2f} %")
    lines.append("")
    lines.append("felt-world error, median / worst over subjects (hip | knee), lowest r")
    lines.append(f"{'world':<14}{'intensity':>10}  {'anthropometric':<34}{'calibrated':<34}")
    for slug, row in s["worlds"].items():
        cells = []
        for estimate in ESTIMATES:
            e = row[estimate]["felt_error_nrms"]
            cells.append(
                f"{100 * e['hip']['median']:4.1f}/{100 * e['hip']['worst']:4.1f} | "
                f"{100 * e['knee']['median']:4.1f}/{100 * e['knee']['worst']:4.1f} %  "
                f"r {row[estimate]['felt_r_lowest']:.3f}"
            )
        lines.append(f"{slug:<14}{100 * row['intensity']:9.1f}%  {cells[0]:<34}{cells[1]:<34}")
    return "\n".join(lines)
