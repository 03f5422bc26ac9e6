"""Test subjects: pseudonymous codes with body mass and height, nothing identifying."""

from datetime import datetime

from fastapi import APIRouter, status
from pydantic import BaseModel, Field

from app.server.api.schemas import PAGE_MAX, Limit, Model, Offset, RecordId, Text, errors
from app.server.deps import StoreDep
from app.server.persistence import NotFoundError, SubjectRecord

router = APIRouter(tags=["subjects"])


class SubjectIn(Model):
    code: Text = Field(description="pseudonymous code: 1-32 of A-Z, a-z, 0-9, _ and -")
    body_mass_kg: float = Field(description="20 to 250 kg")
    height_m: float = Field(description="1.0 to 2.3 m")
    notes: Text = Field("", description="free text, at most 2000 characters")


class SubjectOut(BaseModel):
    id: int
    code: str
    body_mass_kg: float
    height_m: float
    notes: str
    created_at: datetime


def _out(record: SubjectRecord) -> SubjectOut:
    return SubjectOut(
        id=record.id,
        code=record.code,
        body_mass_kg=record.body_mass_kg,
        height_m=record.height_m,
        notes=record.notes,
        created_at=record.created_at,
    )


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
    record = store.get_subject(subject_id)
    if record is None:
        raise NotFoundError(f"no subject has id {subject_id}")
    return _out(record)
