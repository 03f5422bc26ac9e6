"""What every request to ``/api`` passes before a route sees it (plain ASGI middleware).

- ``HEAD`` is answered as ``GET`` would be (headers, no body; uvicorn drops the body),
  instead of falling through to the console's static files as a 404;
- a body is read whole, at most ``MAX_BODY_BYTES`` (413 beyond), and a JSON body with a
  key twice is refused (422): Python's parser keeps the last value silently, so
  ``{"speed": 0.5, "speed": 1.5}`` would mean whatever the last writer meant.
"""

import json
from typing import Any

from starlette.types import ASGIApp, Receive, Scope, Send

MAX_BODY_BYTES = 1_000_000  # the largest body any route takes is a few kilobytes


class _Duplicate(ValueError):
    pass


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    seen: dict[str, Any] = {}
    for key, value in pairs:
        if key in seen:
            raise _Duplicate(key)
        seen[key] = value
    return seen


async def _refuse(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class ApiGuard:
    """The checks of the module docstring, around ``app``."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope["path"].startswith("/api/"):
            await self.app(scope, receive, send)
            return
        if scope["method"] == "HEAD":
            scope = {**scope, "method": "GET"}
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > MAX_BODY_BYTES:
                await _refuse(send, 413, f"body: at most {MAX_BODY_BYTES} bytes")
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        if body.lstrip()[:1] in (b"{", b"["):
            try:
                json.loads(body, object_pairs_hook=_no_duplicates)
            except _Duplicate as duplicate:
                await _refuse(send, 422, f"body: the key {str(duplicate)[:40]!r} appears twice")
                return
            except ValueError:
                pass  # not JSON after all: the route says what is wrong with it
        replayed = False

        async def replay() -> dict:
            nonlocal replayed
            if replayed:
                return await receive()  # after the body: wait for the disconnect
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        await self.app(scope, replay, send)
