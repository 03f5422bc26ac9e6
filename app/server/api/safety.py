"""Fault injection into the simulated robot, and the persisted safety log."""

from typing import Annotated, Literal

from fastapi import APIRouter, Query
from pydantic import BaseModel, Field

from app.server.api.health import safety_view
from app.server.api.schemas import Model, SafetyEventOut, SafetyOut, errors
from app.server.deps import RuntimeDep
from exo_core.rig.rig import FAULT_KINDS

router = APIRouter(tags=["safety"])


class FaultIn(Model):
    type: str = Field(description=f"one of {', '.join(FAULT_KINDS)}")
    joint: Literal["hip", "knee"]
    value: float | None = Field(
        None,
        description="loadcell_bias: Nm (default 5, within +-100); actuator_stuck: sign of "
        "the saturation; loop_stall: stall length in ms, 1 to 2000 (required)",
    )


class FaultOut(BaseModel):
    type: str
    joint: str
    value: float | None
    injected_at_t_s: float = Field(description="robot clock when the fault was injected, s")
    safety: SafetyOut


@router.post("/api/sim/faults", response_model=FaultOut, responses=errors(422, 503))
def inject_fault(body: FaultIn, runtime: RuntimeDep) -> FaultOut:
    """Break the simulated robot (or stall the loop) to exercise the safety layer."""
    t_s = runtime.inject_fault(body.type, body.joint, body.value)
    return FaultOut(
        type=body.type,
        joint=body.joint,
        value=body.value,
        injected_at_t_s=t_s,
        safety=safety_view(runtime, runtime.redactor),
    )


@router.delete("/api/sim/faults", response_model=SafetyOut, responses=errors(503))
def clear_faults(runtime: RuntimeDep) -> SafetyOut:
    """Repair the robot; the supervisor stays latched until ``POST /api/estop/reset``."""
    runtime.clear_faults()
    return safety_view(runtime, runtime.redactor)


@router.get("/api/safety-events", response_model=list[SafetyEventOut], responses=errors(422))
def safety_events(
    runtime: RuntimeDep, limit: Annotated[int, Query(ge=1, le=10_000)] = 200
) -> list[SafetyEventOut]:
    """The persisted safety log, newest first."""
    text = runtime.redactor.text
    return [
        SafetyEventOut(
            t_s=event.t_s,
            wall_time=event.wall_time,
            kind=event.kind,
            from_state=event.from_state,
            to_state=event.to_state,
            joint=event.joint,
            cause=text(event.cause) or "",
        )
        for event in runtime.safety_events(limit)
    ]
