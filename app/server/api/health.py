"""``GET /api/health``: the rig process, its loop's timing and the safety state; the one
route without a token.

A monitor (or the Docker health check) must reach it without the secret, and gets
liveness alone; with the token it has the rig, the loop and the safety state, which
reveal nothing a blinded trial hides (causes pass the redactor).
"""

import math
from dataclasses import asdict
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Request
from fastapi.security import HTTPAuthorizationCredentials
from pydantic import BaseModel, Field

from app.server.api.schemas import SafetyEventOut, SafetyOut
from app.server.auth import token_matches
from app.server.deps import RuntimeDep, bearer, require_token
from app.server.redaction import Redactor
from app.server.runtime import Runtime

router = APIRouter(tags=["health"])


class LoopOut(BaseModel):
    running: bool
    target_rate_hz: float
    rate_hz: float = Field(description="ticks per second achieved over the last second")
    ticks: int
    sim_lag_ms: float = Field(description="wall time minus simulated time, now")
    worst_sim_lag_ms: float = Field(description="largest lag at any wake-up since start")
    worst_tick_late_ms: float
    p99_tick_late_ms: float = Field(description="99th percentile of tick lateness (10 us bins)")
    p999_tick_late_ms: float = Field(description="99.9th percentile of tick lateness")
    overruns: int = Field(description="ticks started more than 1 ms late (counted, no fault)")
    dropped_ticks: int = Field(
        description="controller ticks skipped after a late wake-up (the robot coasted)"
    )
    tick_cost_us: float = Field(description="mean cost of one tick, its publishing included")
    worst_heartbeat_age_ms: float = Field(
        description="the stalest heartbeat of the server the rig has seen (it stops itself "
        "past rig.host_timeout_ms)"
    )


class RigOut(BaseModel):
    alive: bool = Field(description="false once the rig process has stopped")
    pid: int | None
    phase: Literal["starting", "running", "host_lost", "stopping", "stopped"]
    exit: str | None = Field(description="how the process ended, e.g. 'killed by SIGKILL'")
    restarts: int = Field(description="fresh rigs started by a reset since the server started")
    scheduler: Literal["SCHED_FIFO", "SCHED_OTHER"] | None
    priority: int | None = Field(description="FIFO priority, or niceness under SCHED_OTHER")
    memory_locked: bool | None = Field(description="mlockall succeeded")
    cpus: list[int] | None = Field(description="the CPUs the rig may run on")
    host_timeout_ms: float = Field(description="heartbeat age at which the rig stops itself")


class TimingOut(BaseModel):
    """The timing policy (README, "Timing"): late ticks are counted, degraded timing is a
    warning, and only lost control is a protective stop."""

    degraded: bool = Field(description="an episode of degraded timing is running (a warning)")
    since_s: float | None = Field(description="seconds since the running episode began")
    worst_stall_ms: float = Field(description="the worst loop stall in the last 10 s")
    late_share: float = Field(description="share of the last 10 s's ticks more than 1 ms late")
    episodes: int = Field(description="degraded episodes since the rig started")
    degraded_s: float = Field(description="seconds degraded since the rig started")
    late_ticks: int = Field(description="ticks more than 1 ms late since the rig started")
    host_stalls: int = Field(
        description="stalls past the drive timeout in which the machine did not run the rig"
    )
    rig_stalls: int = Field(
        description="stalls past the drive timeout in which the rig itself was busy (a bug)"
    )
    protective_stops: int = Field(description="entries into FAULT since the rig started")
    host_stall_stops: int = Field(
        description="of them, on waking from a host stall: the machine, not the rig, lost control"
    )
    drive_timeout_ms: float = Field(
        description="the drives cut their torque after this long without a command: a "
        "protective stop (a start-up setting)"
    )
    hint: str | None = Field(description="what to do about degraded timing, while it lasts")


class HealthOut(BaseModel):
    status: Literal["ok", "rig_stopped"]
    rig_id: str = Field(description="this console's rig, on a database several rigs may share")
    rig: RigOut
    loop: LoopOut
    timing: TimingOut
    safety: SafetyOut
    blinded: bool


class LatenessOut(BaseModel):
    upper_edge_us: list[int | None] = Field(
        description="each bin's upper edge (us): 10 us bins to 5 ms, 1 ms bins to 100 ms, "
        "then one open bin (null)"
    )
    ticks: list[int] = Field(description="ticks that started that late, since the rig started")


def safety_view(runtime: Runtime, redactor: Redactor) -> SafetyOut:
    """The supervisor's state now, and the latest event stored."""
    state, cause = runtime.safety_state()
    event = runtime.last_safety_event
    last = None
    if event is not None:
        last = SafetyEventOut(
            t_s=event.t_s,
            wall_time=None,
            kind=event.kind,
            from_state=event.from_state.value,
            to_state=event.to_state.value,
            joint=event.joint,
            cause=redactor.text(event.cause) or "",
        )
    return SafetyOut(
        state=state, cause=redactor.text(cause), last_event=last, ramping=runtime.ramping_down
    )


class LivenessOut(BaseModel):
    status: Literal["ok", "rig_stopped"] = Field(
        description="the server answers; rig_stopped once the rig process has stopped"
    )


@router.get("/api/health", response_model=HealthOut | LivenessOut)
def health(
    request: Request,
    runtime: RuntimeDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> HealthOut | LivenessOut:
    """Liveness for anyone (a monitor, the container's health check); the rig, its
    loop's timing and the safety state only with the token: the last safety event's
    cause can say more than a monitor needs."""
    redactor = runtime.redactor
    rig = runtime.rig_status()
    status = "ok" if rig["alive"] else "rig_stopped"
    presented = None if credentials is None else credentials.credentials
    if not token_matches(request.app.state.token, presented):
        return LivenessOut(status=status)
    return HealthOut(
        status=status,
        rig_id=runtime.store.rig_id,
        rig=RigOut(**rig),
        loop=LoopOut(**asdict(runtime.loop_stats())),
        timing=TimingOut(**asdict(runtime.timing())),
        safety=safety_view(runtime, redactor),
        blinded=redactor.blinded,
    )


@router.get(
    "/api/health/lateness", response_model=LatenessOut, dependencies=[Depends(require_token)]
)
def lateness(runtime: RuntimeDep) -> LatenessOut:
    """The histogram of every tick's lateness since the rig started, for a benchmark or
    a monitor to take quantiles over its own window (two reads, subtracted)."""
    edges, counts = runtime.lateness()
    return LatenessOut(
        upper_edge_us=[round(edge * 1e3) if math.isfinite(edge) else None for edge in edges],
        ticks=counts,
    )
