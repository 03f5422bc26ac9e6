"""The ``exoworlds`` command line: one sub-command per job, each in its own module."""

import argparse
import sys

from exo_core.model.body import BODY_PRESETS
from exo_core.model.dynamics import DRAG_MODELS
from exo_core.model.environments import PRESET_ORDER
from exo_core.study.paper import WALKING_SPEED_M_S


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="exoworlds", description="Virtual worlds on a lower-limb exoskeleton."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    tables = sub.add_parser("tables", help="print the paper's Tables I and II, computed")
    tables.add_argument("--body", choices=sorted(BODY_PRESETS), default="paper_subject")
    tables.add_argument(
        "--gait", metavar="FILE", help="the measured motion: OpenSim .mot/.sto, or a C3D's angles"
    )
    tables.add_argument(
        "--side",
        choices=["left", "right"],
        help="the leg of --gait (default: the one the file has; the right if both)",
    )
    tables.add_argument(
        "--speed",
        type=float,
        default=WALKING_SPEED_M_S,
        metavar="M_S",
        help="walking speed of the built-in gait (0.3-1.5 m/s; default 2 km/h)",
    )
    tables.add_argument("--drag", choices=DRAG_MODELS, default="paper")
    tables.add_argument("--json", action="store_true", help="machine-readable output")

    figure = sub.add_parser("figure", help="draw one of the paper's figures")
    figure.add_argument("name", choices=["gait-torques"])
    figure.add_argument("--out", required=True, metavar="FILE.png")
    figure.add_argument("--body", choices=sorted(BODY_PRESETS), default="paper_subject")
    figure.add_argument("--drag", choices=DRAG_MODELS, default="paper")

    bench = sub.add_parser("bench", help="run a benchmark (figures beside a same-run reference)")
    bench.add_argument("which", choices=["core", "tick", "campaign", "server"])
    bench.add_argument("--json", action="store_true")
    bench.add_argument(
        "--duration", type=float, default=30.0, metavar="S", help="server: load time (s)"
    )
    bench.add_argument(
        "--browsers",
        type=int,
        default=0,
        metavar="N",
        help="server: headless Chromium tabs on the console with its 3D view open",
    )
    bench.add_argument(
        "--rt-cpus", metavar="LIST", help="server: CPUs for the rig process (serve --rt-cpus)"
    )
    bench.add_argument(
        "--browser-cpus", metavar="LIST", help="server: CPUs the browsers may run on"
    )

    simulate = sub.add_parser("simulate", help="closed-loop runs of the virtual subject")
    simulate.add_argument("--env", default="all", metavar="NAME|all", help="world slug or all")
    simulate.add_argument("--strides", type=int, default=20, metavar="N")
    simulate.add_argument(
        "--speed",
        type=float,
        default=WALKING_SPEED_M_S,
        metavar="M_S",
        help="walking speed (0.3-1.5 m/s; default 2 km/h)",
    )
    simulate.add_argument(
        "--intensity",
        default="auto",
        metavar="auto|A",
        help="the worlds' intensity, 0-1 (default auto: all of a world, or as much as the "
        "actuators render with 10 %% to spare)",
    )
    simulate.add_argument(
        "--familiar",
        action="store_true",
        help="the subject knows each world from the start (as after familiarisation) "
        "instead of adapting to it from Earth's",
    )
    simulate.add_argument("--seed", type=int, default=0, metavar="S")
    simulate.add_argument("--json", action="store_true")
    simulate.add_argument("--plot", metavar="FILE.png", help="muscle vs Eq. 2 torque per world")

    cal = sub.add_parser(
        "calibrate", help="calibrate simulated subjects: identify each leg on the robot"
    )
    who = cal.add_mutually_exclusive_group(required=True)
    who.add_argument(
        "--subject-seed",
        type=int,
        metavar="S",
        help="one simulated subject: its identified leg against the anthropometric and the true",
    )
    who.add_argument(
        "--population",
        metavar="A-B",
        help="subjects A to B (e.g. 0-19): mass-moment errors, and every world's felt error "
        "with the anthropometric and the calibrated estimate",
    )
    cal.add_argument("--strides", type=int, default=10, metavar="N", help="per world (population)")
    cal.add_argument("--workers", type=int, default=2, metavar="N", help="processes (population)")
    cal.add_argument("--json", action="store_true")

    emg = sub.add_parser(
        "emg",
        help="a measured trial's EMG against the muscle forces Eq. 2 estimates for its motion",
        description="The paper's Figs. 5-6 check on lab data: the HAM and RF EMG envelopes "
        "(the paper's chain) against the forces estimated from Eq. 2 for the trial's own "
        "motion in a world, Pearson r, over the trial's strides.",
    )
    emg.add_argument(
        "--gait", required=True, metavar="FILE", help="OpenSim .mot/.sto, or a C3D (angles, EMG)"
    )
    emg.add_argument("--side", choices=["left", "right"], help="the leg (default: the file's)")
    emg.add_argument(
        "--emg",
        metavar="FILE.csv",
        help="EMG as CSV (time_s, then channels ham and rf); default: the C3D's analog channels",
    )
    emg.add_argument(
        "--channel",
        action="append",
        default=[],
        metavar="MUSCLE=LABEL",
        help="a C3D analog channel for ham or rf (default: channels labelled ham and rf)",
    )
    emg.add_argument("--world", default="earth", choices=list(PRESET_ORDER))
    emg.add_argument("--body", choices=sorted(BODY_PRESETS), default="paper_subject")
    emg.add_argument("--json", action="store_true")

    camp = sub.add_parser("campaign", help="simulated blind test and EMG over virtual subjects")
    camp.add_argument("--subjects", type=int, default=8)
    camp.add_argument("--repeats", type=int, default=1)
    camp.add_argument("--seed", type=int, default=0)
    camp.add_argument("--json", action="store_true")
    camp.add_argument("--plot", metavar="FILE.png", help="confusion heat map and profiles")

    plan = sub.add_parser(
        "plan-study",
        help="the power of a blind-test design, by simulated campaigns (on Dask)",
        description="For each design (subjects x repeats), simulated studies with fresh "
        "virtual cohorts: the share that show every world identified above chance and "
        "every named pair told apart, and the smallest design reaching the target power.",
    )
    plan.add_argument(
        "--worlds",
        default=",".join(PRESET_ORDER),
        metavar="A,B,...",
        help="the study's worlds (default all eight)",
    )
    plan.add_argument(
        "--pairs",
        metavar="A:B,...|none",
        help="pairs the study must tell apart (default the paper's water:olive_oil and "
        "moon:mars, those of the study's worlds)",
    )
    plan.add_argument("--subjects-range", default="4:40", metavar="A:B[:STEP]")
    plan.add_argument("--repeats-range", default="1:5", metavar="A:B[:STEP]")
    plan.add_argument("--target-power", type=float, default=0.8, metavar="P")
    plan.add_argument("--alpha", type=float, default=0.05)
    plan.add_argument(
        "--correction",
        choices=["holm", "none"],
        default="holm",
        help="over the study's claims (default holm: the family holds at alpha)",
    )
    plan.add_argument(
        "--campaigns", type=int, default=100, metavar="N", help="simulated studies per design"
    )
    plan.add_argument("--seed", type=int, default=0)
    where = plan.add_mutually_exclusive_group()
    where.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="an existing Dask cluster's scheduler, e.g. tcp://10.0.0.5:8786",
    )
    where.add_argument(
        "--in-process", action="store_true", help="no cluster: every campaign in this process"
    )
    plan.add_argument(
        "--workers", type=int, metavar="N", help="the local cluster's workers (default: cores)"
    )
    plan.add_argument("--json", action="store_true")
    plan.add_argument("--plot", metavar="FILE.png", help="the power curves")

    db = sub.add_parser(
        "db", help="the database: schema revision, upgrade, backup, the study's archive"
    )
    db.add_argument(
        "action", choices=["current", "history", "upgrade", "backup", "export", "import"]
    )
    db.add_argument("archive", nargs="?", help="import: the archive (a ZIP file)")
    db.add_argument("--out", metavar="FILE.zip", help="export: the archive to write")
    db.add_argument("--data-dir", help="the server's data directory (default ./data)")
    db.add_argument(
        "--database-url", help="SQLAlchemy URL (default: EXOWORLDS_DATABASE_URL, else SQLite)"
    )
    db.add_argument("--rig-id", help="upgrade: the rig that owns the data from before rigs")

    serve = sub.add_parser("serve", help="run the console's server with the rig at 1 kHz")
    serve.add_argument("--host", help="bind address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, help="HTTP port (default 8000)")
    serve.add_argument("--data-dir", help="database, token and recordings (default ./data)")
    serve.add_argument("--token", help="API token (default: EXOWORLDS_TOKEN, else generated)")
    serve.add_argument("--no-viewer", action="store_true", help="do not start the 3D viewer")
    serve.add_argument(
        "--rig-id",
        help="this rig's name on a database several rigs share (default: the host name)",
    )
    serve.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help="SCHED_FIFO priority of the rig process, 1-99 (default 80)",
    )
    serve.add_argument(
        "--drive-timeout-ms",
        type=float,
        metavar="MS",
        help="the drives cut their torque after this long without a command, a protective "
        "stop (10-100, default 50; EXOWORLDS_DRIVE_TIMEOUT_MS)",
    )
    serve.add_argument(
        "--host-timeout-ms",
        type=float,
        metavar="MS",
        help="the rig stops itself when the server's heartbeat is this old (above the drive "
        "timeout; default 100; EXOWORLDS_HOST_TIMEOUT_MS)",
    )
    serve.add_argument(
        "--rt-cpus",
        metavar="LIST",
        help="CPUs the rig process may run on, e.g. 1 or 0,1 (default: any)",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # Imports stay inside so `exoworlds tables` does not pay for the server's packages.
    if args.command == "tables":
        from app.cli import tables as command
    elif args.command == "figure":
        from app.cli import figures as command
    elif args.command == "campaign":
        from app.cli import campaign as command
    elif args.command == "simulate":
        from app.cli import simulate as command
    elif args.command == "calibrate":
        from app.cli import calibrate as command
    elif args.command == "serve":
        from app.cli import serve as command
    elif args.command == "emg":
        from app.cli import emg as command
    elif args.command == "plan-study":
        from app.cli import plan_study as command
    elif args.command == "db":
        from app.cli import db as command
    elif args.which == "server":
        from app.cli import bench_server as command
    else:
        from app.cli import bench as command
    try:
        return command.run(args)
    except ValueError as error:  # ParameterError, GaitFileError: the user's input was wrong
        print(f"exoworlds {args.command}: error: {error}", file=sys.stderr)
        return 2
