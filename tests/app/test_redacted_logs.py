"""Log records during a blinded trial: blinded, and still formatted by their loggers."""

import logging
import sys

from uvicorn.logging import AccessFormatter

from app.redaction import BlindScope, Redactor
from exo_core.environments import PRESETS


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
