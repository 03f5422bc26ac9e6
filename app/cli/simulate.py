"""``exoworlds simulate``: closed-loop runs of the virtual subject in each world, headless."""

import json

from matplotlib.figure import Figure

from exo_core.errors import ParameterError
from exo_core.model import dynamics
from exo_core.model.environments import PRESET_ORDER, PRESETS
from exo_core.rig.feasibility import AUTO, Predictor, choose_intensity
from exo_core.rig.rig import RigConfig
from exo_core.study import headless


def intensity_argument(text: str) -> float | str:
    """``--intensity``: "auto" or a number (checked against each world's a_max later)."""
    if text == AUTO:
        return AUTO
    try:
        return float(text)
    except ValueError:
        message = f'--intensity: must be "auto" or a number in [0, 1], got {text!r}'
        raise ValueError(message) from None


def _format(report: dict) -> str:
    def pair(key, scale=1.0, fmt="{:.1f}"):
        return " / ".join(fmt.format(report[key][j] * scale) for j in ("hip", "knee"))

    events = report["safety_events"]
    return (
        f"{report['environment']:<14} at {100 * report['intensity']:5.1f} % "
        f"(max {100 * report['a_max']:5.1f} %)   "
        f"render {pair('rendering_error', 100):>11} %   "
        f"felt {pair('felt_error_nrms', 100):>11} %  r {pair('felt_r', 1, '{:.3f}'):>13}   "
        f"ankle {report['ankle_error_cm_rms']:4.1f} / {report['ankle_error_cm_peak']:4.1f} cm   "
        f"motor peak {pair('predicted_peak_motor_nm'):>11} predicted, "
        f"{pair('measured_peak_motor_nm'):>11} measured Nm   events {len(events)}"
        + (
            "   (beyond the actuators: rendered up to the limit)"
            if report["render_limited"]
            else ""
        )
    )


def _plot(path: str, runs) -> None:
    fig = Figure(figsize=(11, 2.2 * len(runs)), layout="constrained")
    axes = fig.subplots(len(runs), 2, squeeze=False)
    for row, (env, trace, rig) in enumerate(runs):
        last = trace.stride == trace.stride.max() - 1
        felt = dynamics.inverse_dynamics(
            rig.config.leg, trace.theta[last], trace.omega[last], trace.alpha[last], env
        )
        t = trace.t_s[last] - trace.t_s[last][0]
        for j, joint in enumerate(("hip", "knee")):
            ax = axes[row, j]
            ax.plot(t, trace.tau_muscle[last, j], label="muscle torque")
            ax.plot(t, felt[:, j], "--", label="Eq. 2 in the world")
            ax.plot(t, trace.tau_int[last, j], label="interaction (load cell)")
            ax.set_title(f"{env.name} at {100 * env.intensity:.0f} %, {joint}")
            ax.set_ylabel("Nm")
    axes[0, 0].legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time in the last stride (s)")
    fig.savefig(path, dpi=100)


def run(args) -> int:
    slugs = list(PRESET_ORDER) if args.env == "all" else [args.env]
    for slug in slugs:
        if slug not in PRESETS:
            raise ValueError(
                f"--env: unknown world {slug!r}; use one of {', '.join(PRESET_ORDER)} or all"
            )
    if args.strides <= headless.WARMUP_STRIDES:
        raise ValueError(f"--strides: must exceed the {headless.WARMUP_STRIDES} warm-up strides")
    requested = intensity_argument(args.intensity)
    config = RigConfig(seed=args.seed, walking_speed_m_s=args.speed)
    predictor = Predictor(config, config.walking_speed_m_s, config.body_weight_support)
    runs, reports = [], []
    for slug in slugs:
        feasibility = predictor.of(PRESETS[slug])
        try:
            env = PRESETS[slug].at(choose_intensity(requested, feasibility))
        except ParameterError as error:
            raise ValueError(f"--intensity: {error.reason}") from None
        trace, rig = headless.run(env, args.strides, config, familiar=args.familiar)
        runs.append((env, trace, rig))
        reports.append(headless.evaluate(env, trace, rig, feasibility))
        if not args.json:
            print(_format(reports[-1]), flush=True)
    if args.json:
        print(json.dumps(reports, indent=2))
    if args.plot:
        _plot(args.plot, runs)
        if not args.json:
            print(f"wrote {args.plot}")
    return 0
