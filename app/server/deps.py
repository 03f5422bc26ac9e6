"""Dependencies shared by the routes, as ``Annotated`` aliases (FastAPI's template style).

The runtime, store and redactor are built by the app's lifespan and kept on
``app.state``; routes receive them here instead of importing globals, so every test's
app is independent of every other's.
"""

from typing import Annotated
from urllib.parse import urlsplit

from fastapi import Depends, HTTPException, Request, WebSocket, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from app.server.auth import token_matches
from app.server.persistence import Store
from app.server.redaction import Redactor
from app.server.runtime import Runtime

# auto_error=False: a missing or malformed header gets our 401 with a readable detail,
# not FastAPI's 403; the scheme still appears in the OpenAPI document.
bearer = HTTPBearer(auto_error=False, description="the console's API token")


def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> None:
    """401 unless the request carries ``Authorization: Bearer <token>``."""
    presented = None if credentials is None else credentials.credentials
    if not token_matches(request.app.state.token, presented):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            detail="missing or wrong token: send 'Authorization: Bearer <token>' "
            "(the token is printed by 'exoworlds serve' and kept in the data dir)",
            headers={"WWW-Authenticate": "Bearer"},
        )


def websocket_token_ok(websocket: WebSocket) -> bool:
    """Browsers cannot set headers on a WebSocket, so it brings the token as ``?token=``."""
    return token_matches(websocket.app.state.token, websocket.query_params.get("token"))


def same_origin(websocket: WebSocket) -> bool:
    """Whether a WebSocket comes from a page of this server (or from no page at all).

    Browsers let any page open a WebSocket to any address and name that page in
    ``Origin``; a script sends none. A page of another site (or a sandboxed ``null``
    origin) is refused even if it got hold of the token.
    """
    origin = websocket.headers.get("origin")
    if origin is None:
        return True
    return urlsplit(origin).netloc == websocket.headers.get("host", "")


def _runtime(request: Request) -> Runtime:
    return request.app.state.runtime


def _store(request: Request) -> Store:
    return request.app.state.runtime.store


def _redactor(request: Request) -> Redactor:
    return request.app.state.runtime.redactor


RuntimeDep = Annotated[Runtime, Depends(_runtime)]
StoreDep = Annotated[Store, Depends(_store)]
RedactorDep = Annotated[Redactor, Depends(_redactor)]
