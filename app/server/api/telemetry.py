"""``WS /api/telemetry?token=...&rate_hz=50[&view=subject]``: snapshots at 1-100 Hz.

``view=operator`` (the default) sends what the console shows, redacted as every
operator channel is; ``view=subject`` sends only what the subject's display draws (the
ankle's target and position), which an operator-blind session leaves in place.

Frames are sent on absolute deadlines, each the latest snapshot at send time (the
loop never waits for a client; a slow client misses frames instead of queueing them).
"""

import asyncio
import math
import time

from fastapi import APIRouter, WebSocket, WebSocketDisconnect, status

from app.server.deps import same_origin, websocket_token_ok
from app.server.settings import TELEMETRY_RATE_RANGE_HZ

router = APIRouter(tags=["telemetry"])
VIEWS = ("operator", "subject")


def _rate(websocket: WebSocket) -> float | None:
    raw = websocket.query_params.get("rate_hz")
    if raw is None:
        return websocket.app.state.settings.telemetry_rate_hz
    try:
        rate = float(raw)
    except ValueError:
        return None
    low, high = TELEMETRY_RATE_RANGE_HZ
    return rate if math.isfinite(rate) and low <= rate <= high else None


@router.websocket("/api/telemetry")
async def telemetry(websocket: WebSocket) -> None:
    if not websocket_token_ok(websocket):
        # Refused before the handshake completes: the client sees HTTP 403.
        await websocket.close(code=status.WS_1008_POLICY_VIOLATION, reason="missing or wrong token")
        return
    if not same_origin(websocket):
        await websocket.close(
            code=status.WS_1008_POLICY_VIOLATION,
            reason="telemetry is served to pages of this server's own origin only",
        )
        return
    await websocket.accept()
    rate = _rate(websocket)
    if rate is None:
        low, high = TELEMETRY_RATE_RANGE_HZ
        await websocket.close(
            code=status.WS_1008_POLICY_VIOLATION,
            reason=f"rate_hz: must be a number in [{low:g}, {high:g}] Hz",
        )
        return
    view = websocket.query_params.get("view", "operator")
    if view not in VIEWS:
        await websocket.close(
            code=status.WS_1008_POLICY_VIOLATION,
            reason=f"view: must be one of {', '.join(VIEWS)}, got {view[:40]!r}",
        )
        return
    runtime = websocket.app.state.runtime
    frame = runtime.subject_view if view == "subject" else runtime.view
    period = 1.0 / rate
    deadline = time.monotonic()
    try:
        while True:
            await websocket.send_json(frame())
            deadline += period
            delay = deadline - time.monotonic()
            if delay < -period:  # fell behind (slow client): skip, don't burst
                deadline = time.monotonic()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))
    except (WebSocketDisconnect, RuntimeError):
        # RuntimeError: the socket closed between two sends; the client has gone.
        return
