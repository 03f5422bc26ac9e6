"""Every error leaves as JSON ``{"detail": "..."}`` with the status the issue assigns.

Core and store errors carry messages written for a person (field and allowed range,
what clashed and what to do), so they are passed through unchanged. A 422 also lists
every invalid field of the request, ``"errors": [{"field", "message"}]``, so a form can
flag them all at once.
"""

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import OperationalError

from app.server.persistence import STORAGE_ERRORS, ConflictError, NotFoundError
from app.server.rig_process.host import RigUnavailable
from exo_core.errors import ParameterError, ParameterErrors
from exo_core.rig.safety import SafetyTransitionError

log = logging.getLogger("exoworlds")


def _json(status: int, detail: str) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status)


def storage_detail(error: Exception) -> str:
    """What a failed write or read of the data says to the person who must fix it."""
    if isinstance(error, OperationalError):
        reason = str(error.orig) if error.orig is not None else "database error"
    else:
        reason = getattr(error, "strerror", None) or str(error)
    return (
        f"storage failed ({reason}): nothing was changed; free space in the data directory "
        "(or bring the database back) and retry"
    )


def _location(loc: tuple) -> str:
    # ("body", "walking_speed_m_s") -> "walking_speed_m_s"; keep query/path prefixes so a
    # reader knows where to look.
    parts = [str(part) for part in loc]
    if parts and parts[0] == "body":
        parts = parts[1:]
    return ".".join(parts) or "body"


def field_errors(error: RequestValidationError) -> list[dict[str, str]]:
    """Every problem of a request as ``{"field", "message"}``, in our validators' words."""
    found = []
    for item in error.errors():
        message = item.get("msg", "invalid")
        # Our validators' own words, without pydantic's label in front.
        message = message.removeprefix("Value error, ")
        if item.get("type") == "missing":
            message = "is required"
        found.append({"field": _location(tuple(item.get("loc", ()))), "message": message})
    return found


def validation_detail(error: RequestValidationError) -> str:
    """One readable line per problem: ``field: message (got value)``."""
    lines = [f"{item['field']}: {item['message']}" for item in field_errors(error)]
    return "; ".join(lines) or "invalid request"


def _invalid_fields(found: list[dict[str, str]]) -> JSONResponse:
    detail = "; ".join(f"{item['field']}: {item['message']}" for item in found)
    return JSONResponse({"detail": detail or "invalid request", "errors": found}, 422)


def _parameter_fields(errors: list[ParameterError]) -> list[dict[str, str]]:
    return [{"field": error.field, "message": error.reason} for error in errors]


def install(app: FastAPI) -> None:
    """Register the handlers on ``app``."""

    async def _storage(_request: Request, error: Exception) -> JSONResponse:
        log.warning("storage failed: %s", error)
        return _json(503, storage_detail(error))

    for storage_error in STORAGE_ERRORS:
        app.add_exception_handler(storage_error, _storage)

    @app.exception_handler(Exception)
    async def _unexpected(_request: Request, error: Exception) -> JSONResponse:
        # Starlette logs the traceback after this answer; the client still gets JSON.
        return _json(500, f"internal error ({type(error).__name__}); the server logged it")

    @app.exception_handler(RequestValidationError)
    async def _invalid(_request: Request, error: RequestValidationError) -> JSONResponse:
        return _invalid_fields(field_errors(error))

    @app.exception_handler(ParameterError)
    async def _parameter(_request: Request, error: ParameterError) -> JSONResponse:
        return _invalid_fields(_parameter_fields([error]))

    @app.exception_handler(ParameterErrors)
    async def _parameters(_request: Request, error: ParameterErrors) -> JSONResponse:
        return _invalid_fields(_parameter_fields(error.errors))

    @app.exception_handler(NotFoundError)
    async def _not_found(_request: Request, error: NotFoundError) -> JSONResponse:
        return _json(404, str(error))

    @app.exception_handler(ConflictError)
    async def _conflict(_request: Request, error: ConflictError) -> JSONResponse:
        return _json(409, str(error))

    @app.exception_handler(RigUnavailable)
    async def _rig_unavailable(_request: Request, error: RigUnavailable) -> JSONResponse:
        return _json(503, str(error))

    @app.exception_handler(SafetyTransitionError)
    async def _transition(_request: Request, error: SafetyTransitionError) -> JSONResponse:
        return _json(409, str(error))
