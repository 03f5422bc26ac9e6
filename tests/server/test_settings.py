"""The server's start-up settings that are safety limits: the drives' command timeout
and the host timeout above it, and the deprecated tick overrun limit."""

import logging

import pytest
from pydantic import ValidationError

from app.server.settings import Settings, describe


def test_the_timeouts_default_to_the_products_and_nest():
    settings = Settings()
    assert (settings.drive_timeout_ms, settings.host_timeout_ms) == (50.0, 100.0)
    assert Settings(drive_timeout_ms=10, host_timeout_ms=20).drive_timeout_ms == 10.0


@pytest.mark.parametrize("value", [9.9, 100.5, float("nan")])
def test_a_drive_timeout_outside_10_to_100_ms_is_refused_with_the_range(value):
    with pytest.raises(ValidationError) as refused:
        Settings(drive_timeout_ms=value, host_timeout_ms=1000)
    assert describe(refused.value) == f"drive_timeout_ms: must be 10-100 ms, got {value:g}"


def test_the_deprecated_overrun_limit_says_what_replaced_it(caplog):
    with caplog.at_level(logging.WARNING, logger="exoworlds.settings"):
        Settings(tick_overrun_limit_ms=5.0)
    (record,) = caplog.records
    assert "tick_overrun_limit_ms is deprecated and has no effect" in record.getMessage()
    assert "drive_timeout_ms, now 50 ms" in record.getMessage()
