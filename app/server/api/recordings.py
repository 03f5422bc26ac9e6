"""Recordings: the loop's snapshots at 200-1000 Hz in a CSV file with units in the header."""

import csv
import dataclasses
import io
from collections.abc import Iterator
from datetime import datetime

from fastapi import APIRouter, status
from fastapi.responses import FileResponse, StreamingResponse
from pydantic import BaseModel, Field

from app.server.api.schemas import Model, RecordId, Text, errors
from app.server.deps import RuntimeDep
from app.server.persistence import ConflictError, NotFoundError, RecordingRecord
from app.server.recorder import DEFAULT_SAMPLE_RATE_HZ, merged_rows

router = APIRouter(tags=["recordings"])


class RecordingIn(Model):
    label: Text = Field(description="what is recorded, 1-100 characters")
    sample_rate_hz: float = Field(
        DEFAULT_SAMPLE_RATE_HZ, description="200 to 1000 Hz; rounded to divide the 1 kHz loop"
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
    write_error: str | None = Field(
        description="why samples wait in memory now (e.g. a full disk); null when written"
    )
    csv_url: str


def _out(record: RecordingRecord, write_error: str | None = None) -> RecordingOut:
    return RecordingOut(
        id=record.id,
        label=record.label,
        sample_rate_hz=record.sample_rate_hz,
        started_at=record.started_at,
        stopped_at=record.stopped_at,
        n_samples=record.n_samples,
        lost_samples=record.lost_samples,
        incomplete=record.lost_samples > 0,
        write_error=write_error,
        csv_url=f"/api/recordings/{record.id}.csv",
    )


@router.post(
    "/api/recordings/start",
    response_model=RecordingOut,
    status_code=status.HTTP_201_CREATED,
    responses=errors(409, 422),
)
def start(body: RecordingIn, runtime: RuntimeDep) -> RecordingOut:
    return _out(runtime.recorder.start(body.label, body.sample_rate_hz))


@router.post("/api/recordings/stop", response_model=RecordingOut, responses=errors(409))
def stop(runtime: RuntimeDep) -> RecordingOut:
    return _out(runtime.recorder.stop())


@router.get("/api/recordings", response_model=list[RecordingOut], responses=errors())
def list_recordings(runtime: RuntimeDep) -> list[RecordingOut]:
    """Newest first; the running one with its samples lost so far and any write error."""
    recorder = runtime.recorder
    current = recorder.current
    listed = []
    for record in runtime.store.list_recordings():
        if current is not None and record.id == current.id:
            record = dataclasses.replace(record, lost_samples=recorder.lost_samples)
            listed.append(_out(record, recorder.write_error))
        else:
            listed.append(_out(record))
    return listed


@router.get(
    "/api/recordings/{recording_id}.csv",
    response_class=FileResponse,
    responses={200: {"content": {"text/csv": {}}}, **errors(404, 409)},
)
def download(recording_id: RecordId, runtime: RuntimeDep) -> FileResponse:
    """The samples as CSV (a running recording gives what is written so far)."""
    if runtime.redactor.blinded:
        raise ConflictError(
            "recordings name the world and its torque parts; downloads are withheld while "
            "a blinded trial is on"
        )
    store = runtime.store
    record = store.get_recording(recording_id)
    path = store.recording_path(recording_id)
    if record is None or not path.exists():
        raise NotFoundError(f"no recording has id {recording_id}")
    if runtime.recorder.current is not None and runtime.recorder.current.id == recording_id:
        runtime.recorder.flush()
    filename = f"recording-{recording_id}.csv"
    sealed = store.sealed_path(recording_id)
    if not sealed.exists():
        return FileResponse(path, media_type="text/csv", filename=filename)
    # Nothing is blinded now, so the values sealed during the trials go back in.
    return StreamingResponse(
        _csv_lines(merged_rows(path, sealed)),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


def _csv_lines(rows: Iterator[list[str]]) -> Iterator[str]:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    for row in rows:
        writer.writerow(row)
        yield buffer.getvalue()
        buffer.seek(0)
        buffer.truncate()
