"""Recordings: the loop's snapshots at 200-1000 Hz in a CSV file with units in the header,
each with how it began (subject, world, intensity, speed, support, calibration) in
``# key: value`` lines before the column names; and the same samples as OpenSim files, the
joint angles (.mot) and torques (.sto), with it as ``key=value`` lines of their header."""

import csv
import dataclasses
import io
from collections.abc import Iterator
from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Query, status
from fastapi.responses import Response, StreamingResponse
from pydantic import BaseModel, Field

from app.server.api.schemas import ID_MAX, BodyId, CheckedNumber, Model, RecordId, Text, errors
from app.server.deps import RuntimeDep
from app.server.persistence import ConflictError, NotFoundError, RecordingRecord, RecordingSetup
from app.server.recorder import (
    DEFAULT_SAMPLE_RATE_HZ,
    comment_lines,
    merged_rows,
    motion_file,
    recording_metadata,
    torque_file,
)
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
    mot_url: str = Field(description="the joint angles as an OpenSim .mot file (degrees)")
    sto_url: str = Field(description="the joint torques as an OpenSim .sto file (N m)")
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
    calibration_id: int | None = Field(
        description="the calibration the controller used when it began; null: the "
        "anthropometric estimate (or made before this was kept)"
    )


def recording_out(
    record: RecordingRecord,
    setup: RecordingSetup,
    redactor: Redactor,
    write_error: str | None = None,
) -> RecordingOut:
    """A recording as shown; a setup sealed by a blinded trial shows its world only when
    the download would merge the sealed samples back (nothing is blinded)."""
    hidden = _world_hidden(setup, redactor)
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
        mot_url=f"/api/recordings/{record.id}.mot",
        sto_url=f"/api/recordings/{record.id}.sto",
        subject_id=setup.subject_id,
        subject_code=setup.subject_code,
        world=None if hidden else setup.world,
        intensity=None if hidden else setup.intensity,
        walking_speed_m_s=setup.walking_speed_m_s,
        body_weight_support=setup.body_weight_support,
        world_hidden=hidden,
        calibration_id=setup.calibration_id,
    )


def _world_hidden(setup: RecordingSetup, redactor: Redactor) -> bool:
    """Whether the setup's world and intensity are withheld: it began in a blinded trial
    and one is blinded now (the sealed samples are merged back only once none is)."""
    return setup.world_sealed and redactor.blinded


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
    """What is rendered now, and with which calibration, read under the blind lock so that
    no trial starts between reading the world and noting whether it is blinded."""
    with runtime.blind.lock:
        blinded = runtime.redactor.blinded
        world = runtime.world
        settings = runtime.settings()
        # The estimate the controller renders with: the rig's subject's calibration.
        calibration_id = runtime.on_rig.calibration_id
    return RecordingSetup(
        subject_id=subject_id,
        world=world.slug,
        intensity=world.intensity,
        walking_speed_m_s=settings["walking_speed_m_s"],
        body_weight_support=settings["body_weight_support"],
        world_sealed=blinded,
        calibration_id=calibration_id,
    )


@router.post(
    "/api/recordings/start",
    response_model=RecordingOut,
    status_code=status.HTTP_201_CREATED,
    responses=errors(409, 422),
)
def start(body: RecordingIn, runtime: RuntimeDep) -> RecordingOut:
    """Start recording, noting the subject (an unknown one is a 422, as in a blind
    session) and the world, intensity, speed, support and calibration in force now."""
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


def _downloadable(
    runtime: Runtime, recording_id: int
) -> tuple[dict[str, str], Iterator[list[str]]]:
    """A recording's header values and its rows (sealed values merged back, the column
    names first): 409 while a blinded trial is on, 404 for no such recording. A running
    one gives what is written so far."""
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
    # Nothing is blinded now, so the values sealed during the trials go back in (and
    # the header's world with them).
    metadata = recording_metadata(record, setup, hidden=_world_hidden(setup, redactor))
    return metadata, merged_rows(path, store.sealed_path(recording_id))


def _streamed(chunks: Iterator[str], recording_id: int, extension: str) -> StreamingResponse:
    """An OpenSim file sent as it is formatted: a long recording's text is never held
    whole (450 000 rows are 120 MB of it)."""
    return StreamingResponse(
        chunks, media_type="text/plain; charset=utf-8", headers=_attachment(recording_id, extension)
    )


def _attachment(recording_id: int, extension: str) -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="recording-{recording_id}.{extension}"'}


@router.get(
    "/api/recordings/{recording_id}.csv",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/csv": {}}}, **errors(404, 409)},
)
def download(recording_id: RecordId, runtime: RuntimeDep) -> StreamingResponse:
    """The samples as CSV (a running recording gives what is written so far), after
    ``# key: value`` lines saying how it began: exoworlds_recording, label, subject,
    subject_id, world, intensity, speed_m_s, body_weight_support, started_at,
    sample_rate_hz, calibration, calibrated_at, exoworlds_version. Read it with
    ``pandas.read_csv(f, comment="#")``."""
    metadata, rows = _downloadable(runtime, recording_id)
    return StreamingResponse(
        _csv_lines(comment_lines(metadata), rows),
        media_type="text/csv",
        headers=_attachment(recording_id, "csv"),
    )


@router.get(
    "/api/recordings/{recording_id}.mot",
    # Response, not a text class, so that the errors stay documented as JSON.
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}}, **errors(404, 409)},
)
def download_motion(recording_id: RecordId, runtime: RuntimeDep) -> StreamingResponse:
    """The joint angles as an OpenSim .mot file: columns time (s), hip_flexion_r and
    knee_angle_r (degrees, inDegrees=yes), the CSV's header values as ``key=value`` lines.
    A value still sealed is NaN."""
    metadata, rows = _downloadable(runtime, recording_id)
    return _streamed(motion_file(rows, metadata), recording_id, "mot")


@router.get(
    "/api/recordings/{recording_id}.sto",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}}, **errors(404, 409)},
)
def download_torques(recording_id: RecordId, runtime: RuntimeDep) -> StreamingResponse:
    """The joint torques as an OpenSim .sto file (N m, inDegrees=no), for hip_flexion_r
    and knee_angle_r: the muscles' (<coordinate>_moment) and the rendered parts
    (<coordinate>_motor_moment, _interaction_moment, _reference_moment, _gravity_moment,
    _buoyancy_moment, _drag_moment), the CSV's header values as ``key=value`` lines. A
    value still sealed is NaN."""
    metadata, rows = _downloadable(runtime, recording_id)
    return _streamed(torque_file(rows, metadata), recording_id, "sto")


CSV_CHUNK_CHARS = 1 << 16  # each chunk is a hop to a worker thread: not one per row


def _csv_lines(header: str, rows: Iterator[list[str]]) -> Iterator[str]:
    yield header
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    for row in rows:
        writer.writerow(row)
        if buffer.tell() >= CSV_CHUNK_CHARS:
            yield buffer.getvalue()
            buffer.seek(0)
            buffer.truncate()
    yield buffer.getvalue()
