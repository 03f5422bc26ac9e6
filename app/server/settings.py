"""Server settings: ``EXOWORLDS_*`` environment variables, overridden by CLI flags.

``exoworlds serve`` passes its flags as keyword arguments, which pydantic-settings ranks
above the environment, so a flag always wins over a variable and a variable over the
default.
"""

import logging
from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from app.server.persistence.models import RIG_ID_MAX_LEN
from app.server.persistence.validation import RIG_ID_CHARS

TELEMETRY_RATE_RANGE_HZ = (1.0, 100.0)
DRIVE_TIMEOUT_RANGE_MS = (10.0, 100.0)

log = logging.getLogger("exoworlds.settings")


class Settings(BaseSettings):
    """Everything :func:`app.server.main.create_app` needs to build a server."""

    model_config = SettingsConfigDict(env_prefix="EXOWORLDS_", extra="ignore")

    host: str = Field("127.0.0.1", description="address uvicorn binds; 0.0.0.0 only in a container")
    port: int = Field(8000, ge=0, le=65535, description="HTTP port of the API and console")
    viewer: bool = Field(True, description="start the 3D viewer (served at /viewer/)")
    data_dir: Path = Field(Path("data"), description="database, token and recordings live here")
    database_url: str | None = Field(
        None, description="any SQLAlchemy URL; default: SQLite file in data_dir"
    )
    rig_id: str | None = Field(
        None,
        min_length=1,
        max_length=RIG_ID_MAX_LEN,
        pattern=rf"^[{RIG_ID_CHARS}]+$",
        description="this rig's name on a database several rigs share; default: the host name",
    )
    token: SecretStr | None = Field(
        None, description="API token; default: generated once and kept in data_dir/token"
    )
    rig_seed: int = Field(0, ge=0, description="seed of the simulated robot and subject")
    telemetry_rate_hz: float = Field(
        50.0,
        ge=TELEMETRY_RATE_RANGE_HZ[0],
        le=TELEMETRY_RATE_RANGE_HZ[1],
        description="default rate of the telemetry WebSocket",
    )
    tick_overrun_limit_ms: float | None = Field(
        None,
        deprecated=True,
        description="deprecated, no effect: a late tick is no longer a fault; control lost "
        "is (drive_timeout_ms, and a loop below half its rate for a second)",
    )
    drive_timeout_ms: float = Field(
        50.0,
        description="the drives cut their torque after this long without a command, and "
        "the supervisor latches a protective stop: control was lost",
    )
    rt_priority: int = Field(
        80, ge=1, le=99, description="SCHED_FIFO priority of the rig process, where permitted"
    )
    rt_lock_memory: bool = Field(True, description="mlockall the rig process, where permitted")
    rt_cpus: list[Annotated[int, Field(ge=0)]] | None = Field(
        None, min_length=1, description="CPUs the rig process may run on (e.g. [1]); default: any"
    )
    host_timeout_ms: float = Field(
        100.0,
        ge=20.0,
        le=10_000.0,
        description="the rig stops itself (torque ramped to zero) when the server's "
        "heartbeat is this old; above drive_timeout_ms",
    )
    housekeeping_period_s: float = Field(
        0.02,
        gt=0.0,
        le=1.0,
        description="how often safety events are stored, recordings flushed, trials timed",
    )

    @field_validator("drive_timeout_ms")
    @classmethod
    def _drive_timeout_in_range(cls, value: float) -> float:
        low, high = DRIVE_TIMEOUT_RANGE_MS
        if not low <= value <= high:  # NaN too
            raise ValueError(f"must be {low:g}-{high:g} ms, got {value:g}")
        return value

    @model_validator(mode="after")
    def _timeouts_nest(self) -> "Settings":
        """The rig must notice a lost server after its drives would notice a lost rig."""
        if self.host_timeout_ms <= self.drive_timeout_ms:
            raise ValueError(
                f"host_timeout_ms ({self.host_timeout_ms:g}) must be above drive_timeout_ms "
                f"({self.drive_timeout_ms:g}); allowed drive timeouts: "
                f"{DRIVE_TIMEOUT_RANGE_MS[0]:g}-{DRIVE_TIMEOUT_RANGE_MS[1]:g} ms"
            )
        if "tick_overrun_limit_ms" in self.model_fields_set:  # reading it would warn
            log.warning(
                "tick_overrun_limit_ms is deprecated and has no effect: a late tick is "
                "counted, not a fault; a protective stop comes when control is lost "
                "(drive_timeout_ms, now %g ms)",
                self.drive_timeout_ms,
            )
        return self


def describe(error: ValidationError) -> str:
    """A settings error as one line: each field, what was wrong and what is allowed."""
    parts = []
    for problem in error.errors():
        field = ".".join(str(part) for part in problem["loc"])
        message = problem["msg"].removeprefix("Value error, ")
        parts.append(f"{field}: {message}" if field else message)
    return "; ".join(parts)
