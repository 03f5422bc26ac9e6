"""``exoworlds figure gait-torques``: the paper's Fig. 4, drawn with matplotlib."""

import numpy as np
from matplotlib.figure import Figure  # no pyplot: files only, no GUI backend or global state

from exo_core.model.body import BODY_PRESETS
from exo_core.model.environments import PRESET_ORDER, PRESETS
from exo_core.model.gait import normal_gait
from exo_core.study import analysis

WORLD_COLOURS = {
    "water": "#1f77b4",
    "olive_oil": "#bcbd22",
    "honey": "#ff7f0e",
    "peanut_butter": "#8c564b",
    "earth": "#2ca02c",
    "moon": "#7f7f7f",
    "mars": "#d62728",
    "jupiter": "#9467bd",
}


def draw_gait_torques(path: str, body: str, drag_model: str) -> None:
    """Fig. 4: (a) angles and velocities; (b)-(e) G, B, D and total per joint, eight worlds."""
    leg = BODY_PRESETS[body]
    gait = normal_gait()
    cycles = analysis.cycle_torques(leg, gait, [PRESETS[s] for s in PRESET_ORDER], drag_model)
    percent = 100.0 * cycles[0].t_s / gait.stride_time_s
    fig = Figure(figsize=(11, 16), layout="constrained")
    axes = fig.subplots(5, 2, sharex=True)
    theta = np.degrees(cycles[0].theta)
    omega = np.degrees(cycles[0].omega)
    for j, joint in enumerate(analysis.JOINTS):
        ax = axes[0, j]
        ax.plot(percent, theta[:, j], "k", label="angle (deg)")
        ax.set_ylabel("angle (deg)")
        twin = ax.twinx()
        twin.plot(percent, omega[:, j], "k--", label="velocity (deg/s)")
        twin.set_ylabel("velocity (deg/s)")
        ax.set_title(f"(a) {joint} angle (solid) and velocity (dashed)")
        for row, (component, label) in enumerate(
            [
                ("gravity", "(b) gravity"),
                ("buoyancy", "(c) buoyancy"),
                ("drag", f"(d) drag ({drag_model})"),
                ("total", "(e) total"),
            ],
            start=1,
        ):
            ax = axes[row, j]
            for c in cycles:
                values = c.total if component == "total" else getattr(c, component)
                ax.plot(
                    percent,
                    values[:, j],
                    color=WORLD_COLOURS[c.environment.slug],
                    label=c.environment.name,
                )
            ax.set_title(f"{label} torque, {joint}")
            ax.set_ylabel("torque (Nm)")
            ax.axhline(0.0, color="0.8", lw=0.8)
    for ax in axes[-1]:
        ax.set_xlabel("gait cycle (%)")
    axes[1, 1].legend(loc="upper right", fontsize=8, ncol=2)
    fig.suptitle(
        f"Environment torques over one gait cycle at {gait.stride_time_s:.2f} s stride ({leg.name})"
    )
    fig.savefig(path, dpi=110)


def run(args) -> int:
    draw_gait_torques(args.out, args.body, args.drag)
    print(f"wrote {args.out}")
    return 0
