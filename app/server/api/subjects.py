"""Test subjects: pseudonymous codes with body mass and height, nothing identifying; their
edits (each change audited with its reason) and their history (blind sessions, pooled
results, recordings). Also the subject page, ``/subjects/{id}``, on :data:`page_router`.

Mass and height scale the anthropometric estimate of the subject's leg (and, in the
simulator, the leg drawn for the subject, :mod:`exo_core.model.population`); a
calibration (:mod:`app.server.api.calibration`) replaces the estimate.
"""

from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, status
from fastapi.responses import FileResponse
from pydantic import BaseModel, BeforeValidator, Field

from app.server.api.blind import ResultsOut, blind_results
from app.server.api.calibration import CalibrationOut, calibration_out
from app.server.api.recordings import RecordingOut, listed_recordings
from app.server.api.schemas import PAGE_MAX, Limit, Model, Offset, RecordId, Text, errors
from app.server.deps import RuntimeDep, StoreDep
from app.server.persistence import (
    BlindSessionRecord,
    NotFoundError,
    Store,
    SubjectChangeRecord,
    SubjectRecord,
)
from app.server.persistence.catalog import SUBJECT_CHECKS, check_reason
from app.server.persistence.records import (
    SESSION_FINISHED,
    TRIAL_GUESSED,
    TRIAL_INTERRUPTED,
    TRIAL_PENDING,
)
from exo_core.errors import ParameterError

router = APIRouter(tags=["subjects"])
# The page itself: a browser's navigation sends no Bearer header, so it is served
# without the token (it holds no data; its script asks the API with the token).
page_router = APIRouter(include_in_schema=False)
SUBJECT_PAGE = Path(__file__).resolve().parents[2] / "static" / "subject-page.html"


def _store_check(check: Callable[[Any], Any]) -> Any:
    """The store's own check of a field, run while the body is parsed: every wrong field
    of a body is then reported in one 422, in the store's words (None: not given)."""

    def validate(value: Any) -> Any:
        if value is None:
            return None
        try:
            return check(value)
        except ParameterError as error:
            raise ValueError(error.reason) from None

    return BeforeValidator(validate)


Code = Annotated[str, _store_check(SUBJECT_CHECKS["code"])]
BodyMass = Annotated[float, _store_check(SUBJECT_CHECKS["body_mass_kg"])]
Height = Annotated[float, _store_check(SUBJECT_CHECKS["height_m"])]
Notes = Annotated[Text, _store_check(SUBJECT_CHECKS["notes"])]
Reason = Annotated[Text, _store_check(check_reason)]

CODE_TEXT = "pseudonymous code: 1-32 of A-Z, a-z, 0-9, _ and -"
MASS_TEXT = "body mass, 20 to 250 kg (scales the leg's anthropometric estimate)"
HEIGHT_TEXT = "height, 1.0 to 2.3 m (scales the leg's anthropometric estimate)"
NOTES_TEXT = "free text, at most 2000 characters"


class SubjectIn(Model):
    code: Code = Field(description=CODE_TEXT)
    body_mass_kg: BodyMass = Field(description=MASS_TEXT)
    height_m: Height = Field(description=HEIGHT_TEXT)
    notes: Notes = Field("", description=NOTES_TEXT)


class SubjectPatch(Model):
    """The fields to change (omitted or null: unchanged) and why; every invalid field is
    reported together."""

    code: Code | None = Field(None, description=CODE_TEXT)
    body_mass_kg: BodyMass | None = Field(None, description=MASS_TEXT)
    height_m: Height | None = Field(None, description=HEIGHT_TEXT)
    notes: Notes | None = Field(None, description=NOTES_TEXT)
    reason: Reason = Field(description="why, 1-500 characters; kept with each change")


class SubjectOut(BaseModel):
    id: int
    code: str = Field(description="the pseudonymous code, the only identifier stored")
    body_mass_kg: float = Field(description="body mass, kg")
    height_m: float = Field(description="height, m")
    notes: str
    created_at: datetime = Field(description="when it was registered, UTC")


class SubjectChangeOut(BaseModel):
    """One field changed by an edit."""

    id: int
    subject_id: int
    field: Literal["code", "body_mass_kg", "height_m", "notes"]
    old_value: str = Field(description="as stored before: numbers in the field's unit, kg or m")
    new_value: str = Field(description="as stored after")
    reason: str
    changed_at: datetime = Field(description="UTC")


class SessionSummaryOut(BaseModel):
    """A blind session in a subject's history. Its counts say nothing of any hidden
    world; how many were named correctly is given once the session has ended."""

    id: int
    rig_id: str = Field(description="the rig that ran it (several rigs may share a database)")
    created_at: datetime
    finished_at: datetime | None
    status: str = Field(description="pending, running, complete or aborted")
    worlds: list[str] = Field(description="the worlds offered (the choices), as slugs")
    reveal: str
    operator_blind: bool
    reproducible: bool = Field(description="the seed was chosen by the caller: not blind")
    trial_duration_s: float = Field(description="presentation per trial, s")
    walking_speed_m_s: float | None = Field(description="speed fixed for the session, m/s")
    body_weight_support: float | None = Field(
        description="support fixed for the session, fraction of body weight"
    )
    n_trials: int = Field(description="trials to present (an interrupted one is re-queued)")
    n_presented: int = Field(description="trials started and not interrupted")
    n_answered: int
    n_interrupted: int
    n_correct: int | None = Field(description="answers that named the world; null until it ends")
    report_url: str | None = Field(description="the session's PDF report, once it has ended")


class SubjectHistoryOut(BaseModel):
    subject: SubjectOut
    changes: list[SubjectChangeOut] = Field(description="the audit trail, newest first")
    sessions: list[SessionSummaryOut] = Field(description="blind sessions, newest first")
    results: ResultsOut = Field(
        description="Table III pooled over the subject's finished sessions, as "
        "GET /api/blind-results?subject_id= gives it"
    )
    recordings: list[RecordingOut] = Field(description="the subject's recordings, newest first")
    calibrations: list[CalibrationOut] = Field(
        description="the subject's calibrations, newest first (the newest is used)"
    )


def _out(record: SubjectRecord) -> SubjectOut:
    return SubjectOut(
        id=record.id,
        code=record.code,
        body_mass_kg=record.body_mass_kg,
        height_m=record.height_m,
        notes=record.notes,
        created_at=record.created_at,
    )


def _change_out(record: SubjectChangeRecord) -> SubjectChangeOut:
    return SubjectChangeOut(
        id=record.id,
        subject_id=record.subject_id,
        field=record.field,
        old_value=record.old_value,
        new_value=record.new_value,
        reason=record.reason,
        changed_at=record.changed_at,
    )


def _summary(session: BlindSessionRecord) -> SessionSummaryOut:
    trials = session.trials
    interrupted = sum(t.status == TRIAL_INTERRUPTED for t in trials)
    finished = session.status in SESSION_FINISHED
    return SessionSummaryOut(
        id=session.id,
        rig_id=session.rig_id,
        created_at=session.created_at,
        finished_at=session.finished_at,
        status=session.status,
        worlds=list(session.worlds),
        reveal=session.reveal,
        operator_blind=session.operator_blind,
        reproducible=session.reproducible,
        trial_duration_s=session.trial_duration_s,
        walking_speed_m_s=session.walking_speed_m_s,
        body_weight_support=session.body_weight_support,
        n_trials=len(trials) - interrupted,
        n_presented=sum(t.status not in (TRIAL_PENDING, TRIAL_INTERRUPTED) for t in trials),
        n_answered=sum(t.status == TRIAL_GUESSED for t in trials),
        n_interrupted=interrupted,
        # Only once it ends: before that, a running count would tell which answers were right.
        n_correct=sum(t.correct is True for t in trials) if finished else None,
        report_url=f"/api/blind-sessions/{session.id}/report.pdf" if finished else None,
    )


def _subject(store: Store, subject_id: int) -> SubjectRecord:
    record = store.get_subject(subject_id)
    if record is None:
        raise NotFoundError(f"no subject has id {subject_id}")
    return record


@router.post(
    "/api/subjects",
    response_model=SubjectOut,
    status_code=status.HTTP_201_CREATED,
    responses=errors(409, 422),
)
def create_subject(body: SubjectIn, store: StoreDep) -> SubjectOut:
    return _out(store.add_subject(body.code, body.body_mass_kg, body.height_m, body.notes))


@router.get("/api/subjects", response_model=list[SubjectOut], responses=errors())
def list_subjects(store: StoreDep, limit: Limit = PAGE_MAX, offset: Offset = 0) -> list[SubjectOut]:
    """Subjects in the order they were registered, a page at a time."""
    return [_out(record) for record in store.list_subjects(limit=limit, offset=offset)]


@router.get("/api/subjects/{subject_id}", response_model=SubjectOut, responses=errors(404))
def get_subject(subject_id: RecordId, store: StoreDep) -> SubjectOut:
    return _out(_subject(store, subject_id))


@router.patch(
    "/api/subjects/{subject_id}", response_model=SubjectOut, responses=errors(404, 409, 422)
)
def update_subject(subject_id: RecordId, body: SubjectPatch, store: StoreDep) -> SubjectOut:
    """Change any of code, body mass, height and notes, with a reason; each field whose
    value changes is written to the audit trail (GET .../changes). A value equal to the
    stored one changes nothing; a body that gives no field is a 422."""
    return _out(
        store.update_subject(
            subject_id,
            code=body.code,
            body_mass_kg=body.body_mass_kg,
            height_m=body.height_m,
            notes=body.notes,
            reason=body.reason,
        )
    )


@router.get(
    "/api/subjects/{subject_id}/changes",
    response_model=list[SubjectChangeOut],
    responses=errors(404),
)
def subject_changes(subject_id: RecordId, store: StoreDep) -> list[SubjectChangeOut]:
    """The subject's audit trail, newest first."""
    _subject(store, subject_id)
    return [_change_out(record) for record in store.list_subject_changes(subject_id)]


@router.get(
    "/api/subjects/{subject_id}/history",
    response_model=SubjectHistoryOut,
    responses=errors(404),
)
def subject_history(subject_id: RecordId, runtime: RuntimeDep) -> SubjectHistoryOut:
    """Everything kept about a subject: its record and audit trail, its blind sessions,
    their results pooled (Table III), its recordings and calibrations. A recording begun
    in a blinded trial shows its world once nothing is blinded."""
    store = runtime.store
    subject = _subject(store, subject_id)
    return SubjectHistoryOut(
        subject=_out(subject),
        changes=[_change_out(record) for record in store.list_subject_changes(subject_id)],
        sessions=[_summary(session) for session in store.list_blind_sessions(subject_id)],
        results=blind_results(store, subject_id),
        recordings=listed_recordings(runtime, subject_id),
        calibrations=[calibration_out(r) for r in store.list_calibrations(subject_id)],
    )


@page_router.get("/subjects/{subject_id}")
def subject_page(subject_id: RecordId) -> FileResponse:
    """The subject page; its script reads the id from the address."""
    return FileResponse(SUBJECT_PAGE, media_type="text/html")
