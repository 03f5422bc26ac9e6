"""The 3D viewer behind the API's token, on the API's own origin.

viser serves its client page and its WebSocket on a port of its own, answers anyone
there (no token, no Origin check) and acts on every message it is sent, a
``ShareUrlRequest`` among them, which opens a public tunnel to the scene. So viser binds
127.0.0.1 on a port the OS picks and closes every connection that does not bring this
process's secret (:class:`ViserLock`); browsers reach it only through this gate:

- ``GET /viewer/?token=...``: viser's client page;
- ``WS /viewer/ws?token=...``: refused without the token or from another origin, else
  relayed to viser. Towards viser only the messages a view-only client has business
  sending pass (its camera pose); any other is dropped and logged, once per kind.
"""

import asyncio
import functools
import logging
import secrets
import socket
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import msgspec
import viser
from fastapi import APIRouter, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse, Response
from viser import _messages as viser_messages
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from app.server.auth import token_matches
from app.server.deps import same_origin, websocket_token_ok

log = logging.getLogger("exoworlds")

VIEWER_PATH = "/viewer/"
CLIENT_PAGE = Path(viser.__file__).parent / "client" / "build" / "index.html"
# What viser's client sends that a view-only viewer needs: where its camera looks (viser
# keeps each client's camera). Clicks, GUI input, renders and share requests are not.
ALLOWED_FROM_BROWSER = frozenset({"ViewerCameraMessage"})
PROTOCOL_PREFIX = "viser-v"
POLICY_VIOLATION = 1008
# viser's client draws on demand, but every scene update keeps it drawing for 250 ms, so
# a leg that moves at the viewer's 30 Hz is drawn at the display's rate (60 Hz and up),
# each update twice or more: in software WebGL that is most of what a console costs.
# Its page is served with animation frames held to the scene's own rate.
DRAW_RATE_HZ = 30.0
FRAME_CAP_SCRIPT = b"""<script>
(() => {
  // Animation frames at most DRAW_RATE_HZ: callbacks wait for the first display frame a
  // whole period after the last batch ran (a few ms early counts: frames jitter).
  const period = 1000 / %(rate)g - 4;
  const nativeFrame = window.requestAnimationFrame.bind(window);
  let waiting = new Map();
  let nextId = 1;
  let last = -Infinity;
  let scheduled = false;
  function run(now) {
    if (now - last < period) {
      nativeFrame(run);
      return;
    }
    scheduled = false;
    last = now;
    const batch = waiting;
    waiting = new Map();
    for (const callback of batch.values()) {
      try {
        callback(now);
      } catch (error) {
        setTimeout(() => { throw error; });
      }
    }
  }
  window.requestAnimationFrame = (callback) => {
    const id = nextId++;
    waiting.set(id, callback);
    if (!scheduled) {
      scheduled = true;
      nativeFrame(run);
    }
    return id;
  };
  window.cancelAnimationFrame = (id) => { waiting.delete(id); };
})();
</script>""" % {b"rate": DRAW_RATE_HZ}


class GateError(RuntimeError):
    """viser is not the version this gate knows how to lock; the message says so."""


class ViserLock:
    """Keeps viser's own port closed to everyone but the gate.

    viser offers no hook to refuse a connection, so this uses two of its internals,
    checked at start: its WebSocket server's connect callbacks (a connection without
    ``?key=<secret>`` is closed before viser reads from it) and its handler table (the
    share-tunnel handlers are removed, so even a message that slipped through opens
    nothing).
    """

    def __init__(self, server: viser.ViserServer):
        self.key = secrets.token_urlsafe(32)
        try:
            infra = server._websock_server
            connections = infra._live_connections
            handlers = infra._incoming_handlers
        except AttributeError as error:
            raise GateError(
                f"viser {viser.__version__} does not keep '{error.name}' where this "
                "version of exoworlds locks it; install the viser version in pyproject.toml"
            ) from error
        for kind in (viser_messages.ShareUrlRequest, viser_messages.ShareUrlDisconnect):
            handlers.pop(kind, None)
        self._connections = connections
        infra.on_client_connect(self._check)

    def url(self, port: int) -> str:
        """viser's WebSocket, with the key."""
        return f"ws://127.0.0.1:{port}/?key={self.key}"

    async def _check(self, client) -> None:
        connection = self._connections.get(client.client_id)
        if connection is None:
            return
        keys = parse_qs(urlsplit(connection.request.path).query).get("key", [])
        if not (len(keys) == 1 and token_matches(self.key, keys[0])):
            log.warning("viewer: refused a connection to viser's port without the gate's key")
            await connection.close(POLICY_VIOLATION, "connect through /viewer/ws")


def free_local_port() -> int:
    """A port of 127.0.0.1 free now, for viser (which given 0 would not say where it is)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


router = APIRouter(include_in_schema=False)


def _viewer(app):
    return getattr(app.state, "viewer", None)


@router.get(VIEWER_PATH)
def viewer_page(request: Request, token: str | None = Query(None)) -> Response:
    """viser's client page; the console opens it in an iframe with the token."""
    if _viewer(request.app) is None:
        return JSONResponse(
            {"detail": "the 3D viewer is off (the server was started with --no-viewer)"}, 404
        )
    if not token_matches(request.app.state.token, token):
        return JSONResponse(
            {"detail": "missing or wrong token: open the viewer as /viewer/?token=<token>"},
            401,
        )
    return Response(
        _client_page(),
        media_type="text/html; charset=utf-8",
        headers={"Cache-Control": "no-store", "Referrer-Policy": "no-referrer"},
    )


@functools.cache
def _client_page() -> bytes:
    """viser's client page with its animation frames held to :data:`DRAW_RATE_HZ` (the
    script runs first in its head, before viser's own)."""
    page = CLIENT_PAGE.read_bytes()
    head = page.find(b"<head>")
    if head < 0:
        raise GateError(f"viser {viser.__version__}'s client page has no <head>")
    at = head + len(b"<head>")
    return page[:at] + FRAME_CAP_SCRIPT + page[at:]


@router.websocket("/viewer/ws")
async def viewer_socket(websocket: WebSocket) -> None:
    """Relay between a browser and viser, once the browser has shown it may watch."""
    viewer = _viewer(websocket.app)
    offered = websocket.scope.get("subprotocols", [])
    protocol = next((p for p in offered if p.startswith(PROTOCOL_PREFIX)), None)
    refusal = None
    if viewer is None:
        refusal = "the 3D viewer is off (the server was started with --no-viewer)"
    elif not websocket_token_ok(websocket):
        refusal = "missing or wrong token: connect as /viewer/ws?token=<token>"
    elif not same_origin(websocket):
        refusal = "the viewer only serves pages of this server's own origin"
    elif protocol is None:
        refusal = f"a viser client must offer the subprotocol {PROTOCOL_PREFIX}<version>"
    if refusal is not None:  # before the handshake: a browser sees HTTP 403
        await websocket.close(POLICY_VIOLATION, refusal)
        return
    async with connect(
        viewer.internal_url, subprotocols=[protocol], max_size=None, compression=None
    ) as upstream:
        await websocket.accept(subprotocol=upstream.subprotocol or protocol)
        tasks = [
            asyncio.create_task(_to_browser(upstream, websocket)),
            asyncio.create_task(_to_viser(websocket, upstream)),
        ]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)


async def _to_browser(upstream: ClientConnection, websocket: WebSocket) -> None:
    try:
        async for frame in upstream:
            await websocket.send_bytes(frame)
    except (ConnectionClosed, WebSocketDisconnect, RuntimeError):
        pass  # either side went away; the other task ends with it


async def _to_viser(websocket: WebSocket, upstream: ClientConnection) -> None:
    dropped: set[str] = set()
    try:
        while True:
            frame = await websocket.receive_bytes()
            kind = _message_type(frame)
            if kind in ALLOWED_FROM_BROWSER:
                await upstream.send(frame)
            elif kind not in dropped:
                dropped.add(kind)
                log.warning("viewer: dropped a %s from a browser (the viewer is view-only)", kind)
    except (ConnectionClosed, WebSocketDisconnect, RuntimeError, KeyError):
        pass


def _message_type(frame: bytes) -> str:
    """The ``type`` of a message from viser's client (a msgpack map), or what it is."""
    try:
        decoded = msgspec.msgpack.decode(frame)
    except msgspec.DecodeError:
        return "undecodable frame"
    if isinstance(decoded, dict) and isinstance(decoded.get("type"), str):
        return decoded["type"][:64]
    return "message without a type"
