"""Calibration and the subject on the rig.

The rig carries one subject at a time (``GET``/``PUT /api/rig/subject``): its leg, and
the controller's estimate of it, its latest calibration or else the anthropometric one.
``POST /api/subjects/{id}/calibration`` puts the subject on the rig and runs the
calibration routine (about a minute; ``GET /api/calibration`` follows it,
``POST /api/calibration/abort`` ends it, the e-stop ends it at once); an accepted fit is
stored and used from then on; ``GET /api/subjects/{id}/calibrations`` lists them.
"""

from datetime import datetime
from typing import Any

from fastapi import APIRouter, status
from pydantic import BaseModel, Field

from app.server.api.schemas import ID_MAX, Model, RecordId, errors
from app.server.deps import RuntimeDep, StoreDep
from app.server.persistence import CalibrationRecord, NotFoundError

router = APIRouter(tags=["calibration"])


class CalibrationRowOut(BaseModel):
    """One value: the anthropometric estimate's, the identified one and its 95 % CI."""

    parameter: str
    unit: str
    description: str
    anthropometric: float | None = Field(description="the table's value (null: none)")
    identified: float | None
    ci95: float | None = Field(description="half-width of the 95 % confidence interval")


class CalibrationOut(BaseModel):
    id: int
    subject_id: int
    created_at: datetime = Field(description="UTC")
    body_mass_kg: float = Field(description="the subject's record when it was made")
    height_m: float
    residual_nm: dict[str, float] = Field(description="RMS fit residual per joint, Nm")
    duration_s: float = Field(description="robot time the routine took, s")
    table: list[CalibrationRowOut] = Field(description="identified against anthropometric")
    estimate: dict[str, Any] = Field(description="the leg the controller uses (SI units)")
    replaced: dict[str, Any] = Field(description="the estimate in force before it")
    friction: dict[str, list[float]] = Field(
        description="the frame's friction: coulomb_nm, viscous_nm_s_rad (hip, knee)"
    )


class CalibrationStatusOut(BaseModel):
    """The latest calibration routine on this server (state idle if none has run)."""

    state: str = Field(description="idle, running, identifying, done, refused or aborted")
    subject_id: int | None
    progress: float = Field(description="0..1 of the routine's robot time")
    step: str = Field(description="what it does now, in words")
    elapsed_s: float
    duration_s: float = Field(description="the routine's robot time, s (at most 60)")
    started_at: datetime | None
    reason: str | None = Field(description="refused or aborted: why")
    advice: str | None = Field(description="refused: what to do")
    calibration_id: int | None = Field(description="done: the stored calibration")
    calibration: CalibrationOut | None = Field(description="done: what it identified")


class OnRigOut(BaseModel):
    subject_id: int | None = Field(description="null: the paper's mean subject")
    code: str | None
    calibration_id: int | None = Field(
        description="the calibration the controller uses; null: the anthropometric estimate"
    )
    calibrated_at: datetime | None
    stale: str | None = Field(description="why the subject's latest calibration is not used")


class OnRigIn(Model):
    subject_id: int | None = Field(ge=0, le=ID_MAX, description="null: no subject")


def calibration_out(record: CalibrationRecord) -> CalibrationOut:
    return CalibrationOut(
        id=record.id,
        subject_id=record.subject_id,
        created_at=record.created_at,
        body_mass_kg=record.body_mass_kg,
        height_m=record.height_m,
        residual_nm={"hip": record.residual_hip_nm, "knee": record.residual_knee_nm},
        duration_s=record.duration_s,
        table=record.result["table"],
        estimate=record.estimate,
        replaced=record.replaced,
        friction=record.friction,
    )


def on_rig_out(runtime) -> OnRigOut:
    on_rig = runtime.on_rig
    return OnRigOut(
        subject_id=on_rig.subject_id,
        code=on_rig.code,
        calibration_id=on_rig.calibration_id,
        calibrated_at=on_rig.calibrated_at,
        stale=on_rig.stale,
    )


def _status_out(runtime) -> CalibrationStatusOut:
    now = runtime.calibration.status()
    record = None
    if now["calibration_id"] is not None:
        record = runtime.store.get_calibration(now["calibration_id"])
    return CalibrationStatusOut(
        **{k: v for k, v in now.items() if k != "result"},
        calibration=None if record is None else calibration_out(record),
    )


@router.post(
    "/api/subjects/{subject_id}/calibration",
    response_model=CalibrationStatusOut,
    status_code=status.HTTP_202_ACCEPTED,
    responses=errors(404, 409),
)
def start_calibration(subject_id: RecordId, runtime: RuntimeDep) -> CalibrationStatusOut:
    """Put the subject on the rig and run the calibration routine: with the subject
    relaxed and the foot off the ground, the robot holds 16 postures and swings the leg
    slowly (58 s), then the leg's parameters are fitted. Follow it with
    ``GET /api/calibration``. 409 while the subject walks, a blind session is pending or
    running, the rig is in a fault or an e-stop, or a calibration runs."""
    runtime.calibration.start(subject_id)
    return _status_out(runtime)


@router.get("/api/calibration", response_model=CalibrationStatusOut, responses=errors())
def calibration_status(runtime: RuntimeDep) -> CalibrationStatusOut:
    """The latest calibration routine: progress while it runs, then how it ended."""
    return _status_out(runtime)


@router.post("/api/calibration/abort", response_model=CalibrationStatusOut, responses=errors(409))
def abort_calibration(runtime: RuntimeDep) -> CalibrationStatusOut:
    """Abort the running routine: the subject takes the leg back, the torque ramps out,
    nothing is stored. 409 if none runs."""
    runtime.calibration.abort()
    return _status_out(runtime)


@router.get(
    "/api/subjects/{subject_id}/calibrations",
    response_model=list[CalibrationOut],
    responses=errors(404),
)
def list_calibrations(subject_id: RecordId, store: StoreDep) -> list[CalibrationOut]:
    """The subject's stored calibrations, newest first (the newest is the one used)."""
    if store.get_subject(subject_id) is None:
        raise NotFoundError(f"no subject has id {subject_id}")
    return [calibration_out(record) for record in store.list_calibrations(subject_id)]


@router.get("/api/rig/subject", response_model=OnRigOut, responses=errors())
def subject_on_rig(runtime: RuntimeDep) -> OnRigOut:
    return on_rig_out(runtime)


@router.put("/api/rig/subject", response_model=OnRigOut, responses=errors(404, 409))
def put_subject_on_rig(body: OnRigIn, runtime: RuntimeDep) -> OnRigOut:
    """Put a subject on the rig (its leg and its latest calibration; the world goes back
    to Earth). 409 while the subject walks, a blind session runs or a calibration runs."""
    runtime.load_subject(body.subject_id)
    return on_rig_out(runtime)
