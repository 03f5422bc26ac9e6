"""``create_app(settings)``: the FastAPI app, its lifespan and its routes.

The lifespan opens the store (creating tables), installs the blinding log filter, starts
the runtime (crash recovery, the rig process, housekeeping) and the viewer; on shutdown
it stops them in reverse order. Nothing starts at import time, so each test builds its own app.
"""

import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import Depends, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from app.server.api import (
    analysis,
    blind,
    calibration,
    environments,
    health,
    recordings,
    reports,
    safety,
    session,
    subjects,
    telemetry,
)
from app.server.api import errors as api_errors
from app.server.api.guards import ApiGuard
from app.server.auth import resolve_token
from app.server.deps import require_token
from app.server.persistence import Store
from app.server.redaction import Redactor, TokenFilter
from app.server.rig_process.realtime import RealtimeOptions
from app.server.runtime import Runtime
from app.server.settings import Settings
from app.viewer import gate as viewer_gate
from app.viewer.viewer import Viewer
from app.viewer.viewer import router as viewer_router

STATIC_DIR = Path(__file__).parent.parent / "static"
# Loggers whose lines an operator sees: ours, and uvicorn's (its access log names paths
# and queries): each is blinded during a trial and never shows the token.
REDACTED_LOGGERS = ("exoworlds", "uvicorn.access", "uvicorn.error")
_OPENAPI_SCHEMA: list[dict] = []  # the first app's, for the next ones (see the lifespan)


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the server from ``settings`` (default: from ``EXOWORLDS_*`` variables)."""
    settings = settings or Settings()
    configured = None if settings.token is None else settings.token.get_secret_value()
    token = resolve_token(configured, settings.data_dir)
    redactor = Redactor()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = Store(settings.database_url, data_dir=settings.data_dir, rig_id=settings.rig_id)
        store.upgrade()
        runtime = Runtime(
            store,
            redactor,
            seed=settings.rig_seed,
            housekeeping_period_s=settings.housekeeping_period_s,
            realtime=RealtimeOptions(
                priority=settings.rt_priority,
                lock_memory=settings.rt_lock_memory,
                cpus=None if settings.rt_cpus is None else tuple(settings.rt_cpus),
            ),
            host_timeout_s=settings.host_timeout_ms / 1000.0,
            drive_timeout_s=settings.drive_timeout_ms / 1000.0,
        )
        # FastAPI builds its routes and schemas lazily, on the first request, in pydantic's
        # compiled core, which holds the GIL for ~100 ms: long enough to delay the rig's
        # heartbeat and every other request. Build them now; every app this function
        # builds has the same routes, so a process that builds several (the tests) builds
        # the schema once.
        if _OPENAPI_SCHEMA:
            app.openapi_schema = _OPENAPI_SCHEMA[0]
        else:
            _OPENAPI_SCHEMA.append(app.openapi())
        log_filters = (TokenFilter(token), redactor.log_filter())
        for name in REDACTED_LOGGERS:
            for log_filter in log_filters:
                logging.getLogger(name).addFilter(log_filter)
        runtime.start()  # the rig process first: the viewer draws from its ticks
        viewer = None
        if settings.viewer:
            viewer = Viewer(runtime)
            try:
                viewer.start()
            except Exception:
                runtime.stop()
                store.close()
                raise
        app.state.viewer = viewer
        # A full garbage collection walks every object in the process (numpy, scipy,
        # SQLAlchemy, FastAPI, viser: ~80 ms here, GIL held) and can start at any
        # allocation, delaying the heartbeat the rig watches. Freezing what exists after
        # start-up keeps it out of every later collection, so a collection only walks
        # what was allocated since.
        gc.freeze()
        app.state.runtime = runtime
        try:
            yield
        finally:
            if viewer is not None:
                viewer.stop()
            runtime.stop()
            store.close()
            for name in REDACTED_LOGGERS:
                for log_filter in log_filters:
                    logging.getLogger(name).removeFilter(log_filter)

    app = FastAPI(
        title="exoworlds",
        version="0.1.0",
        summary="Operator API of a hip/knee exoskeleton that renders virtual worlds",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.token = token
    api_errors.install(app)
    app.add_middleware(ApiGuard)
    app.include_router(health.router)
    app.include_router(telemetry.router)  # checks its query token itself
    app.include_router(viewer_gate.router)  # as do the viewer's page and socket
    # A page a browser navigates to carries no token header: its script sends one.
    app.include_router(subjects.page_router)
    guarded = [Depends(require_token)]
    for module in (
        environments,
        session,
        safety,
        subjects,
        calibration,
        blind,
        reports,
        recordings,
        analysis,
    ):
        app.include_router(module.router, dependencies=guarded)
    app.include_router(viewer_router, dependencies=guarded)
    _mount_console(app)
    return app


def _mount_console(app: FastAPI) -> None:
    """Serve the console's pages if they are installed (they are optional for the API)."""
    subject_page = STATIC_DIR / "subject.html"
    if subject_page.is_file():

        @app.get("/subject", include_in_schema=False)
        def subject() -> FileResponse:
            return FileResponse(subject_page)

    if (STATIC_DIR / "index.html").is_file():
        app.mount("/", StaticFiles(directory=STATIC_DIR, html=True), name="console")
