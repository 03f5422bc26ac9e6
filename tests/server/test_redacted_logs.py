"""Log records during a blinded trial: blinded, and still formatted by their loggers."""

import logging
import sys

import httpx
from uvicorn.logging import AccessFormatter
from websockets.sync.client import connect

from app.server.redaction import BlindScope, Redactor, TokenFilter
from exo_core.model.environments import PRESETS
from tests.server.conftest import TOKEN


def _blinded() -> logging.Filter:
    redactor = Redactor()
    redactor.set_scope(BlindScope(1, 0, (PRESETS["honey"], PRESETS["water"])))
    return redactor.log_filter()


def test_uvicorns_access_lines_keep_their_shape_and_lose_the_world():
    record = logging.LogRecord(
        "uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5000", "DELETE", "/api/environments/honey", "1.1", 409), None,
    )  # fmt: skip
    assert _blinded().filter(record)
    line = AccessFormatter("%(client_addr)s %(request_line)s %(status_code)s").format(record)
    assert "honey" not in line.lower()
    assert "DELETE /api/environments/[blinded]" in line and "409" in line


def test_a_traceback_in_a_log_record_is_blinded_too():
    try:
        raise RuntimeError("world 'honey' is being rendered")
    except RuntimeError:
        record = logging.LogRecord(
            "exoworlds", logging.ERROR, __file__, 1, "request failed", None, sys.exc_info()
        )
    assert _blinded().filter(record)
    text = logging.Formatter().format(record)
    assert "RuntimeError" in text and "honey" not in text.lower()


def test_the_token_never_reaches_an_access_line_or_a_message():
    token = "secret-token-0123456789abcdef"
    scrub = TokenFilter(token)
    record = logging.LogRecord(
        "uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5000", "GET", f"/api/telemetry?token={token}&rate_hz=50", "1.1", 101),
        None,
    )  # fmt: skip
    assert scrub.filter(record)
    line = AccessFormatter("%(client_addr)s %(request_line)s %(status_code)s").format(record)
    assert token not in line and "/api/telemetry?token=[token]&rate_hz=50" in line
    wrong = logging.LogRecord(
        "uvicorn.error", logging.INFO, __file__, 1, "GET /?token=%s", ("not-the-token",), None
    )
    assert scrub.filter(wrong)
    assert logging.Formatter().format(wrong) == "GET /?token=[token]"  # any token, even wrong
    told = logging.LogRecord("exoworlds", logging.INFO, __file__, 1, "%s", (token,), None)
    assert scrub.filter(told) and token not in logging.Formatter().format(told)


def test_a_served_console_leaves_no_token_in_the_server_log(serve):
    server = serve()
    assert httpx.get(f"{server.base}/?token={TOKEN}").status_code == 200
    with connect(f"ws://127.0.0.1:{server.port}/api/telemetry?token={TOKEN}") as ws:
        ws.recv(timeout=10.0)
    server.stop()
    lines = server.output().splitlines()
    logged = [line for line in lines if not line.startswith("exoworlds console:")]
    assert any("GET /?token=[token]" in line for line in logged), logged[-5:]
    assert not [line for line in logged if TOKEN in line]
