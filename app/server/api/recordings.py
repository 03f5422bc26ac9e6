"""Recordings: the loop's snapshots at 200-1000 Hz in a CSV file with units in the header,
each with how it began (subject, world, intensity, speed, support) in ``# key: value``
lines before the column names."""

import csv
import dataclasses
import io
from collections.abc import Iterator
from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Query, status
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, Field

from app.server.api.schemas import ID_MAX, BodyId, CheckedNumber, Model, RecordId, Text, errors
from app.server.deps import RuntimeDep
from app.server.persistence import ConflictError, NotFoundError, RecordingRecord, RecordingSetup
from app.server.recorder import DEFAULT_SAMPLE_RATE_HZ, merged_rows, metadata_header
from app.server.redaction import Redactor
from app.server.runtime import Runtime

router = APIRouter(tags=["recordings"])


class RecordingIn(Model):
    label: Text = Field(description="what is recorded, 1-100 characters")
    sample_rate_hz: CheckedNumber = Field(
        DEFAULT_SAMPLE_RATE_HZ, description="200 to 1000 Hz; rounded to divide the 1 kHz loop"
    )
    subject_id: BodyId | None = Field(
        None, description="the subject walking, if any: its code goes into the recording"
    )


class RecordingOut(BaseModel):
    id: int
    label: str
    sample_rate_hz: float
    started_at: datetime
    stopped_at: datetime | None
    n_samples: int | None
    lost_samples: int = Field(
        description="samples that never reached the file (the server read the rig's ring "
        "too late, or the disk refused them for longer than the server keeps them); 0 for "
        "a complete recording"
    )
    incomplete: bool = Field(description="true if any sample was lost")
    stopped_samples: int = Field(
        description="samples taken in a fault or an e-stop, where nothing was rendered"
    )
    all_stopped: bool = Field(
        description="every sample was taken in a fault or an e-stop: the recording holds no walk"
    )
    write_error: str | None = Field(
        description="why samples wait in memory now (e.g. a full disk); null when written"
    )
    csv_url: str
    subject_id: int | None = Field(description="the subject recorded; null for none")
    subject_code: str | None = Field(
        description="the subject's code when the recording began (codes can be edited later)"
    )
    world: str | None = Field(
        description="slug of the world rendered when it began; null if unknown, or while "
        "world_hidden"
    )
    intensity: float | None = Field(
        description="that world's intensity, 0 (transparent) to 1 (as declared); null if "
        "unknown, or while world_hidden"
    )
    walking_speed_m_s: float | None = Field(description="walking speed when it began, m/s")
    body_weight_support: float | None = Field(
        description="body-weight support when it began, fraction of body weight, 0.85 to 1"
    )
    world_hidden: bool = Field(
        description="it began during a blinded trial that is still blinded: world and "
        "intensity are withheld, as its sealed samples are"
    )


def recording_out(
    record: RecordingRecord,
    setup: RecordingSetup,
    redactor: Redactor,
    write_error: str | None = None,
) -> RecordingOut:
    """A recording as shown; a setup sealed by a blinded trial shows its world only when
    the download would merge the sealed samples back (nothing is blinded)."""
    hidden = setup.world_sealed and redactor.blinded
    return RecordingOut(
        id=record.id,
        label=record.label,
        sample_rate_hz=record.sample_rate_hz,
        started_at=record.started_at,
        stopped_at=record.stopped_at,
        n_samples=record.n_samples,
        lost_samples=record.lost_samples,
        incomplete=record.lost_samples > 0,
        stopped_samples=record.stopped_samples,
        all_stopped=bool(record.n_samples) and record.stopped_samples >= record.n_samples,
        write_error=write_error,
        csv_url=f"/api/recordings/{record.id}.csv",
        subject_id=setup.subject_id,
        subject_code=setup.subject_code,
        world=None if hidden else setup.world,
        intensity=None if hidden else setup.intensity,
        walking_speed_m_s=setup.walking_speed_m_s,
        body_weight_support=setup.body_weight_support,
        world_hidden=hidden,
    )


def listed_recordings(runtime: Runtime, subject_id: int | None = None) -> list[RecordingOut]:
    """Newest first (one subject's, or all); the running one with its samples lost so far
    and any write error."""
    recorder = runtime.recorder
    current = recorder.current
    listed = []
    for record, setup in runtime.store.list_recordings_with_setups(subject_id):
        if current is not None and record.id == current.id:
            record = dataclasses.replace(
                record,
                lost_samples=recorder.lost_samples,
                stopped_samples=recorder.stopped_samples,
            )
            listed.append(recording_out(record, setup, runtime.redactor, recorder.write_error))
        else:
            listed.append(recording_out(record, setup, runtime.redactor))
    return listed


def _setup_now(runtime: Runtime, subject_id: int | None) -> RecordingSetup:
    """What is rendered now, read under the blind lock so that no trial starts between
    reading the world and noting whether it is blinded."""
    with runtime.blind.lock:
        blinded = runtime.redactor.blinded
        world = runtime.world
        settings = runtime.settings()
    return RecordingSetup(
        subject_id=subject_id,
        world=world.slug,
        intensity=world.intensity,
        walking_speed_m_s=settings["walking_speed_m_s"],
        body_weight_support=settings["body_weight_support"],
        world_sealed=blinded,
    )


@router.post(
    "/api/recordings/start",
    response_model=RecordingOut,
    status_code=status.HTTP_201_CREATED,
    responses=errors(409, 422),
)
def start(body: RecordingIn, runtime: RuntimeDep) -> RecordingOut:
    """Start recording, noting the subject (an unknown one is a 422, as in a blind
    session) and the world, intensity, speed and support now."""
    record = runtime.recorder.start(
        body.label, body.sample_rate_hz, _setup_now(runtime, body.subject_id)
    )
    return _shown(runtime, record)


@router.post("/api/recordings/stop", response_model=RecordingOut, responses=errors(409))
def stop(runtime: RuntimeDep) -> RecordingOut:
    return _shown(runtime, runtime.recorder.stop())


def _shown(runtime: Runtime, record: RecordingRecord) -> RecordingOut:
    setup = runtime.store.recording_setup(record.id) or RecordingSetup()
    return recording_out(record, setup, runtime.redactor)


@router.get("/api/recordings", response_model=list[RecordingOut], responses=errors(404))
def list_recordings(
    runtime: RuntimeDep,
    subject_id: Annotated[
        int | None, Query(ge=0, le=ID_MAX, description="only this subject's recordings")
    ] = None,
) -> list[RecordingOut]:
    """Newest first; the running one with its samples lost so far and any write error."""
    if subject_id is not None and runtime.store.get_subject(subject_id) is None:
        raise NotFoundError(f"no subject has id {subject_id}")
    return listed_recordings(runtime, subject_id)


@router.get(
    "/api/recordings/{recording_id}.csv",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/csv": {}}}, **errors(404, 409)},
)
def download(recording_id: RecordId, runtime: RuntimeDep) -> StreamingResponse:
    """The samples as CSV (a running recording gives what is written so far), after
    ``# key: value`` lines saying how it began: exoworlds_recording, label, subject,
    subject_id, world, intensity, speed_m_s, body_weight_support, started_at,
    sample_rate_hz, exoworlds_version. Read it with ``pandas.read_csv(f, comment="#")``."""
    redactor = runtime.redactor
    if redactor.blinded:
        raise ConflictError(
            "recordings name the world and its torque parts; downloads are withheld while "
            "a blinded trial is on"
        )
    store = runtime.store
    record = store.get_recording(recording_id)
    setup = store.recording_setup(recording_id)
    path = store.recording_path(recording_id)
    if record is None or setup is None or not path.exists():
        raise NotFoundError(f"no recording has id {recording_id}")
    if runtime.recorder.current is not None and runtime.recorder.current.id == recording_id:
        runtime.recorder.flush()
    filename = f"recording-{recording_id}.csv"
    # Nothing is blinded now, so the values sealed during the trials go back in (and
    # the header's world with them).
    header = metadata_header(record, setup, hidden=setup.world_sealed and redactor.blinded)
    return StreamingResponse(
        _csv_lines(header, merged_rows(path, store.sealed_path(recording_id))),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


def _csv_lines(header: str, rows: Iterator[list[str]]) -> Iterator[str]:
    yield header
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    for row in rows:
        writer.writerow(row)
        yield buffer.getvalue()
        buffer.seek(0)
        buffer.truncate()
