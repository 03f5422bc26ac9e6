"""Response and request models shared by several routers, and the input types they use."""

from datetime import datetime
from typing import Annotated, Any, Literal

from fastapi import Path, Query
from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, WithJsonSchema

ID_MAX = 2**63 - 1  # the largest id a signed 64-bit column holds; larger cannot exist


def _storable(text: str) -> str:
    # A lone surrogate (valid in JSON's \u escapes) cannot be encoded as UTF-8, and NUL
    # is refused by PostgreSQL: both would fail deep in the database driver.
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("must be valid Unicode text (no lone surrogates)") from None
    if "\x00" in text:
        raise ValueError("must not contain NUL characters")
    return text


Text = Annotated[str, AfterValidator(_storable)]


def intensity_value(value: Any) -> Any:
    """An intensity as sent: a number from 0 to 1, or "auto" (in any case)."""
    if isinstance(value, str) and value.strip().lower() == "auto":
        return "auto"
    if isinstance(value, int | float) and not isinstance(value, bool) and 0.0 <= value <= 1.0:
        return float(value)
    shown = repr(value) if len(repr(value)) <= 40 else f"{repr(value)[:40]}..."
    raise ValueError(f'must be a number from 0 to 1 or "auto", got {shown}')


# A number the core or the store range-checks itself: taken as sent, so a text where a
# number belongs is reported beside every other wrong field of the form (check_number:
# "must be a finite number in [0, 50] m/s^2, got 'abc'"), not alone before them.
CheckedNumber = Annotated[Any, WithJsonSchema({"type": "number"})]
CheckedInteger = Annotated[Any, WithJsonSchema({"type": "integer"})]

Intensity = Annotated[float | str, BeforeValidator(intensity_value)]
"""0 (the transparent robot) to 1 (the world as declared), or "auto"."""


def decimal_digits(value: Any) -> Any:
    """A path's id as written: pydantic would take ``1.0``, ``01``, ``+1``, `` 1`` and
    ``1_000`` for numbers, so one record would have many addresses."""
    if isinstance(value, str) and not (
        value.isascii() and value.isdigit() and (value == "0" or value[0] != "0")
    ):
        raise ValueError("must be a whole number in decimal digits without a leading 0, e.g. 12")
    return value


# The validator after Path(): so the OpenAPI document keeps the bounds.
RecordId = Annotated[
    int, Path(ge=0, le=ID_MAX, description="record id"), BeforeValidator(decimal_digits)
]
BodyId = Annotated[int, Field(ge=0, le=ID_MAX)]

# A list of two, not a tuple: FastAPI writes tuples in a form OpenAPI 3.1 validators reject.
Pair = Annotated[list[float | None], Field(min_length=2, max_length=2)]
"""(hip, knee), or (x, y) for positions; None where a reading is not a finite number."""


class Model(BaseModel):
    """Request bodies refuse unknown fields, so a misspelt setting is an error, not a
    no-op, and take values as typed: ``true`` is no speed and ``"70"`` no mass (an
    integer still serves for a number)."""

    model_config = ConfigDict(extra="forbid", strict=True)


class FieldErrorOut(BaseModel):
    field: str = Field(description="the field, dotted for a nested one (query./path. prefixed)")
    message: str = Field(description="what is wrong with it and what is allowed")


class ErrorOut(BaseModel):
    detail: str = Field(description="what went wrong and what to do, readable by a person")
    errors: list[FieldErrorOut] | None = Field(
        None, description="422 only: every invalid field of the request, not just the first"
    )


ERRORS = {
    401: {"model": ErrorOut, "description": "missing or wrong token"},
    404: {"model": ErrorOut, "description": "unknown id or slug"},
    409: {"model": ErrorOut, "description": "conflicts with the current state"},
    422: {"model": ErrorOut, "description": "invalid input; names the field and its range"},
    503: {
        "model": ErrorOut,
        "description": "storage failed (e.g. a full disk: nothing was changed), or the rig "
        "process has stopped (a reset starts one)",
    },
}


def errors(*codes: int) -> dict:
    """The documented error responses of a route: 401, 422 and 503 are on every guarded
    route (a body with a key twice is refused before any route sees it; any route may
    find its storage failing)."""
    return {code: ERRORS[code] for code in sorted({401, 422, 503, *codes})}


class EnvironmentOut(BaseModel):
    """A world of the catalogue. While a blinded trial is on, the parameters are null."""

    slug: str
    name: str
    preset: bool
    g: float | None = Field(description="gravitational acceleration, m/s^2")
    rho: float | None = Field(description="fluid density, kg/m^3")
    mu: float | None = Field(description="dynamic viscosity, Pa s")
    re: float | None = Field(description="Reynolds number at 0.55 m/s and 0.2 m (Eq. 14)")
    cd: float | None = Field(description="drag coefficient of a cylinder (Eq. 13)")
    parameters_hidden: bool = Field(description="true while a blinded trial hides them")


class SafetyEventOut(BaseModel):
    t_s: float = Field(description="robot clock, s")
    wall_time: datetime | None
    kind: str
    from_state: str
    to_state: str
    joint: str | None
    cause: str


class SafetyOut(BaseModel):
    state: Literal["idle", "active", "fault", "estop"]
    cause: str | None
    last_event: SafetyEventOut | None
    ramping: bool = Field(
        False,
        description="drives leaving ACTIVE still ramp their torque to zero (a stop under "
        "way; a reset waits for it)",
    )


class StateOut(BaseModel):
    """The latest control tick. Angles rad (OpenSim convention), torques Nm, positions m.

    While a blinded trial is on, ``environment``, ``intensity``, ``blend``, the world's parts of the
    torque (``gravity``, ``buoyancy``, ``drag``) and ``render_limited`` are null; the
    totals stay. During an operator-blind session every angle, torque and position pair
    is ``[null, null]`` and ``grf_n`` null as well, from its first trial to its end.
    """

    t_s: float = Field(description="simulated time, s")
    walking: bool
    environment: str | None
    intensity: float | None = Field(
        description="the world's intensity, 0 (transparent) to 1 (as declared); null while blinded"
    )
    blend: float | None = Field(description="progress of a world change, 0..1")
    gait_phase: float
    theta: Pair
    omega: Pair
    ankle_target_m: Pair
    ankle_actual_m: Pair
    tau_int: Pair
    tau_ref: Pair
    tau_motor: Pair
    tau_muscle: Pair
    gravity: Pair | None
    buoyancy: Pair | None
    drag: Pair | None
    air: Pair | None = Field(
        description="the leg's own weight and air drag, which the robot cancels (W); null "
        "while blinded"
    )
    grf: Pair | None = Field(
        description="the ground reaction's joint torques, which the robot cancels; null "
        "while blinded. tau_ref = air - (gravity + buoyancy + drag) - grf, less the soft "
        "limit's cut"
    )
    grf_n: float | None
    render_limited: bool | None = Field(
        description="the world's torque reached the actuators' soft limit; null while blinded"
    )
    safety_state: Literal["idle", "active", "fault", "estop"]
    safety_cause: str | None
    blinded: bool
    operator_blind: bool = Field(description="torques and angles withheld from the operator")
    rig_alive: bool = Field(description="false once the rig process has stopped")
    fresh: bool = Field(
        description="the rig ticked within the last 5 ms; false for a stalled or stopped rig"
    )


PAGE_MAX = 1000
Limit = Annotated[int, Query(ge=1, le=PAGE_MAX, description=f"at most this many, 1-{PAGE_MAX}")]
Offset = Annotated[int, Query(ge=0, le=ID_MAX, description="skip this many first")]
