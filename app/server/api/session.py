"""The walking session: the world rendered, start/stop, settings, e-stop and the state."""

import asyncio
import dataclasses
import math
import time
from datetime import datetime
from typing import Literal

from fastapi import APIRouter, Request
from pydantic import BaseModel, Field

from app.server.api.calibration import OnRigOut, on_rig_out
from app.server.api.health import safety_view
from app.server.api.schemas import (
    CheckedNumber,
    EnvironmentOut,
    Intensity,
    Model,
    Pair,
    SafetyOut,
    StateOut,
    Text,
    errors,
)
from app.server.deps import RuntimeDep
from app.server.runtime import Runtime

router = APIRouter(tags=["session"])


class SettingsOut(BaseModel):
    walking_speed_m_s: float
    body_weight_support: float = Field(description="fraction of body weight carried, 0.85-1")


class BlindStatusOut(BaseModel):
    session_id: int
    trial_n: int | None = Field(description="the trial running or awaiting its guess")
    trial_ends_in_s: float | None = Field(description="time left in the presentation")
    presented_s: float | None = Field(description="how long the running trial has run, s")
    blending_out_s: float | None = Field(
        description="time until an interrupted trial's world has blended out; the next "
        "trial waits for it"
    )
    answers_unlock_in_s: float | None = Field(
        description="time until the running trial takes answers (0: it does now); null "
        "when no trial is being presented (one awaiting its guess takes them)"
    )


class IntensityOut(BaseModel):
    value: float = Field(description="the intensity rendered, 0 (transparent) to 1 (as declared)")
    requested: float | Literal["auto"] = Field(
        description='what was asked: "auto" (min(1, a_max), following the settings) or a number'
    )
    a_max: float = Field(description="the most the actuators render at the current settings")


class LiveDoseOut(BaseModel):
    walking_time_s: float = Field(description="time walked with the drives active, s")
    strides: int
    distance_m: float = Field(description="belt speed times time walked, m")
    since: datetime = Field(description="counted since the server started")


class SessionOut(BaseModel):
    walking: bool
    environment: EnvironmentOut | None = Field(description="null while a blinded trial is on")
    intensity: IntensityOut | None = Field(description="null while a blinded trial is on")
    blinded: bool
    operator_blind: bool = Field(
        description="an operator-blind session runs: torques and angles are withheld"
    )
    blind: BlindStatusOut | None
    settings: SettingsOut
    safety_state: Literal["idle", "active", "fault", "estop"]
    recording_id: int | None
    render_limited: bool | None = Field(
        description="the world's torque reached the actuators' soft limit in the last 2 s "
        "(a world beyond the actuators at this speed); null while blinded"
    )
    dose: LiveDoseOut = Field(description="what the subject has walked (therapy dose)")
    tracking_error_deg: Pair = Field(
        description="(hip, knee) RMS of angle minus target over the last strides, degrees; "
        "null before any walking and while an operator-blind session withholds angles"
    )
    subject_on_rig: OnRigOut = Field(
        description="the subject on the rig and the calibration the controller uses"
    )
    calibrating: bool = Field(description="a calibration routine runs (GET /api/calibration)")
    notice: str | None = Field(
        None, description="what the request changed besides what it asked (an intensity lowered)"
    )


class EnvironmentChoiceIn(Model):
    environment: Text = Field(description="slug of a preset or custom world")
    intensity: Intensity = Field(
        "auto",
        description="0 (the transparent robot) to 1 (the world as declared), at most the "
        'world\'s a_max at the current settings; "auto" (default): min(1, a_max)',
    )


class SettingsIn(Model):
    walking_speed_m_s: CheckedNumber | None = Field(None, description="0.3 to 1.5 m/s")
    body_weight_support: CheckedNumber | None = Field(
        None,
        description="fraction carried, 0.85 to 1 (with less, the ground reaction's torque "
        "alone nears the render limit)",
    )


class EstopIn(Model):
    cause: Text = Field("operator", max_length=200, description="why, for the safety log")


def session_view(runtime: Runtime, notice: str | None = None) -> SessionOut:
    redactor = runtime.redactor
    world = redactor.world(runtime.world)
    scope = redactor.scope
    intensity = None
    if world is not None:
        intensity = IntensityOut(
            value=world.intensity,
            requested=runtime.intensity_request,
            a_max=runtime.feasibility(world.declared).a_max,
        )
    blind = None
    if scope is not None:
        blind = BlindStatusOut(
            session_id=scope.session_id,
            trial_n=scope.trial_n,
            trial_ends_in_s=runtime.blind.trial_ends_in_s,
            presented_s=runtime.blind.trial_elapsed_s,
            answers_unlock_in_s=runtime.blind.answers_unlock_in_s,
            blending_out_s=runtime.blind.blending_out_s,
        )
    recording = runtime.recorder.current
    return SessionOut(
        walking=runtime.walking,
        environment=None
        if world is None
        else EnvironmentOut(**redactor.environment(world.declared)),
        intensity=intensity,
        blinded=scope is not None,
        operator_blind=redactor.operator_blind,
        blind=blind,
        settings=SettingsOut(**runtime.settings()),
        safety_state=runtime.safety_state()[0],
        recording_id=None if recording is None else recording.id,
        # Only the thickest world reaches the limit: while blinded the flag would name it.
        # A stop's reference torque reaches no actuator: only an active rig can be capped.
        render_limited=None
        if scope is not None
        else runtime.render_limited and runtime.safety_state()[0] == "active",
        dose=LiveDoseOut(**dataclasses.asdict(runtime.dose())),
        tracking_error_deg=[None, None]
        if redactor.operator_blind
        else [None if e is None else math.degrees(e) for e in runtime.tracking_error_rad()],
        subject_on_rig=on_rig_out(runtime),
        calibrating=runtime.calibration.running,
        notice=notice,
    )


@router.get("/api/session", response_model=SessionOut, responses=errors())
def get_session(runtime: RuntimeDep) -> SessionOut:
    return session_view(runtime)


@router.put(
    "/api/session/environment", response_model=SessionOut, responses=errors(404, 409, 422, 503)
)
def set_environment(body: EnvironmentChoiceIn, runtime: RuntimeDep) -> SessionOut:
    """Blend to a world at an intensity; 422 names a_max for an intensity beyond it."""
    runtime.set_environment(runtime.resolve_world(body.environment), body.intensity)
    return session_view(runtime)


@router.post("/api/session/start", response_model=SessionOut, responses=errors(409, 503))
def start(runtime: RuntimeDep) -> SessionOut:
    runtime.start_walking()
    return session_view(runtime)


@router.post("/api/session/stop", response_model=SessionOut, responses=errors(503))
def stop(runtime: RuntimeDep) -> SessionOut:
    runtime.stop_walking()
    return session_view(runtime)


@router.put("/api/session/settings", response_model=SessionOut, responses=errors(409, 422, 503))
def update_settings(body: SettingsIn, runtime: RuntimeDep) -> SessionOut:
    """Change speed or support. The world stays within the actuators: "auto" follows the
    new a_max, and a fixed intensity beyond it is lowered to it (``notice`` says so; the
    reply then waits the 1.5 s blend, which is done before the settings change). 409
    while a blind session runs."""
    notice = runtime.update_settings(body.walking_speed_m_s, body.body_weight_support)
    return session_view(runtime, notice)


ESTOP_REPLY_WAIT_S = 0.05


class EstopOut(SafetyOut):
    applied: bool = Field(description="the rig has applied the e-stop (false: not within 50 ms)")
    applied_after_ticks: int | None = Field(
        description="controller ticks from the request to the one that applied it (1: the "
        "next tick; ticks a stalled loop coasted through run no controller, so they do not count)"
    )
    latency_ms: float | None = Field(description="from the request to the tick that applied it")


ESTOP_CAUSE_UNREADABLE = "operator (the request's cause was not readable)"


def estop_cause(raw: bytes) -> str:
    """The cause named by an e-stop request's body, or a stand-in: a body that is not
    ``{"cause": text}`` is only a bad cause, never a reason not to stop."""
    if not raw.strip():
        return "operator"
    try:
        return EstopIn.model_validate_json(raw).cause
    except ValueError:
        return ESTOP_CAUSE_UNREADABLE


@router.post(
    "/api/estop",
    response_model=EstopOut,
    responses=errors(503),
    openapi_extra={
        "requestBody": {
            "required": False,
            "content": {"application/json": {"schema": EstopIn.model_json_schema()}},
        }
    },
)
async def estop(request: Request, runtime: RuntimeDep) -> EstopOut:
    """Engage the e-stop; it acts whatever the body holds (the cause is optional).

    The rig applies it at its next tick; the reply waits up to 50 ms to say so.
    """
    raw = await request.body()
    number = runtime.estop(estop_cause(raw))
    deadline = time.monotonic() + ESTOP_REPLY_WAIT_S
    while not (result := runtime.estop_result(number)).applied and time.monotonic() < deadline:
        await asyncio.sleep(0.0005)
    return EstopOut(
        **safety_view(runtime, runtime.redactor).model_dump(),
        applied=result.applied,
        applied_after_ticks=result.ticks,
        latency_ms=result.latency_ms,
    )


@router.post("/api/estop/reset", response_model=SafetyOut, responses=errors(409))
def reset(runtime: RuntimeDep) -> SafetyOut:
    """Leave FAULT or ESTOP for IDLE, once the torque has ramped down (409 before)."""
    runtime.reset()
    return safety_view(runtime, runtime.redactor)


@router.get("/api/state", response_model=StateOut, responses=errors())
def state(runtime: RuntimeDep) -> StateOut:
    return StateOut(**runtime.view())
