"""``exoworlds serve``: the console's backend under uvicorn, with the rig at 1 kHz."""

import os
import signal
import socket
import sys
from pathlib import Path

import uvicorn
from pydantic import ValidationError

from app.server.auth import TOKEN_FILE
from app.server.main import create_app
from app.server.persistence import Store
from app.server.persistence.schema import SchemaError
from app.server.settings import Settings, describe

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
        "rig_id": args.rig_id,
        "rt_priority": args.rt_priority,
        "rt_cpus": _cpus(args.rt_cpus),
        "drive_timeout_ms": args.drive_timeout_ms,
        "host_timeout_ms": args.host_timeout_ms,
    }
    overrides = {key: value for key, value in given.items() if value is not None}
    if args.no_viewer:
        overrides["viewer"] = False
    return Settings(**overrides)


def unusable(data_dir: Path) -> str | None:
    """Why the server could not keep its data in ``data_dir`` (None if it can)."""
    probe = data_dir / ".write-test"
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        return (
            f"data directory {data_dir.resolve()} is unusable ({error.strerror}); "
            "fix it or pass --data-dir"
        )
    return None


def run(args) -> int:
    # Whatever the server creates (database, recordings, token) is the service user's.
    os.umask(0o077)
    # A file grown past a size limit is a write error the server reports (EFBIG, then
    # 503 and queued data), not a reason for the kernel to kill it.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    listener = None
    try:
        settings = settings_from_args(args)
        problem = unusable(settings.data_dir)
        if problem is None:
            listener, problem = _listen(settings.host, settings.port)
        if problem is None:
            problem = _upgrade_database(settings)
        if problem is None:
            app = create_app(settings)
    except ValidationError as error:
        problem = describe(error)
    except ValueError as error:  # a TokenError, a bad --rt-cpus
        problem = str(error)
    if problem is not None:
        if listener is not None:
            listener.close()
        print(f"exoworlds serve: error: {problem}", file=sys.stderr)
        return 2
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    shown = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
    port = listener.getsockname()[1]
    # The token goes to a terminal only: a service's output is kept in logs
    # (journald, docker logs), and the token opens the robot.
    token = app.state.token if sys.stdout.isatty() else "<the token>"
    print(
        f"exoworlds console: http://{shown}:{port}/?token={token}\n"
        f"token: {_token_source(settings)}   API docs: http://{shown}:{port}/docs\n"
        "starting the rig (its control loop compiles on a first start, about a minute); "
        "the console answers once it runs",
        flush=True,
    )
    uvicorn.Server(uvicorn.Config(app, log_level="info")).run(sockets=[listener])
    return 0


def _listen(host: str, port: int) -> tuple[socket.socket | None, str | None]:
    """The server's socket, listening already: a browser opened on the URL while the rig
    starts waits for the page instead of being refused. (uvicorn binds only after the
    app's start-up, which compiles the rig's loop on a first start.) Or why not."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        return socket.create_server((host, port), family=family, backlog=2048), None
    except OSError as error:
        return None, f"cannot listen on {host} port {port} ({error.strerror}); pass another --port"


def _upgrade_database(settings: Settings) -> str | None:
    """Bring the database to this software's schema before anything uses it, and say so;
    why it cannot be (a newer database, a failed upgrade), or None."""
    store = Store(settings.database_url, data_dir=settings.data_dir, rig_id=settings.rig_id)
    try:
        outcome = store.upgrade()
    except SchemaError as error:
        return str(error)
    finally:
        store.close()
    if outcome.created:
        print(f"database created at schema revision {outcome.after}", flush=True)
    elif outcome.changed:
        backup = f"; the database before is in {outcome.backup}" if outcome.backup else ""
        print(
            f"database upgraded from schema revision {outcome.before or 'unversioned'} "
            f"to {outcome.after}{backup}",
            flush=True,
        )
    return None


def _token_source(settings: Settings) -> str:
    if settings.token is not None:
        return "as given (--token or EXOWORLDS_TOKEN)"
    return f"in {(settings.data_dir / TOKEN_FILE).resolve()} (mode 0600)"
