"""``exoworlds serve``: the console's backend under uvicorn, with the rig at 1 kHz."""

import sys

import uvicorn

from app.main import create_app
from app.settings import Settings

# Python hands the GIL to a waiting thread only every switch interval (5 ms by
# default). The rig runs in its own process, but the heartbeat it watches is written by
# a thread here: a short interval keeps a busy request thread from delaying it.
GIL_SWITCH_INTERVAL_S = 0.0005


def _cpus(text: str | None) -> list[int] | None:
    """``"0,1"`` as [0, 1]; Settings checks what a number cannot be."""
    if text is None:
        return None
    try:
        return [int(part) for part in text.split(",")]
    except ValueError:
        raise ValueError(
            f"--rt-cpus: a comma-separated list of CPU numbers, got {text!r}"
        ) from None


def settings_from_args(args) -> Settings:
    """Settings from the flags given; unset flags fall back to EXOWORLDS_* or defaults."""
    given = {
        "host": args.host,
        "port": args.port,
        "data_dir": args.data_dir,
        "token": args.token,
        "rt_priority": args.rt_priority,
        "rt_cpus": _cpus(args.rt_cpus),
    }
    overrides = {key: value for key, value in given.items() if value is not None}
    if args.no_viewer:
        overrides["viewer"] = False
    return Settings(**overrides)


def run(args) -> int:
    try:
        app = create_app(settings := settings_from_args(args))
    except ValueError as error:  # a TokenError, a ValidationError, a bad --rt-cpus
        print(f"exoworlds serve: error: {error}", file=sys.stderr)
        return 2
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    shown = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
    print(
        f"exoworlds console: http://{shown}:{settings.port}/?token={app.state.token}\n"
        f"API docs: http://{shown}:{settings.port}/docs   data: {settings.data_dir.resolve()}",
        flush=True,
    )
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="info")
    return 0
