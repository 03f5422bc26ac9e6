"""Recordings' metadata and the safety log: what the running robot leaves behind."""

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from sqlalchemy import insert, select

from app.server.persistence import validation as check
from app.server.persistence.base import RECORDINGS_DIR, StoreBase, utc_now
from app.server.persistence.models import RECORDING_LABEL_MAX_LEN, Recording, SafetyEventRow
from app.server.persistence.records import (
    ConflictError,
    NotFoundError,
    RecordingRecord,
    SafetyEventRecord,
)
from exo_core.errors import check_int, check_number

# Nothing is sampled faster than the 1 kHz control loop that produces the samples.
SAMPLE_RATE_MAX_HZ = 1000.0
SAFETY_EVENTS_LIMIT_MAX = 10_000


class LogsMixin(StoreBase):
    """Recordings and safety events."""

    def start_recording(self, label: str, sample_rate_hz: float) -> RecordingRecord:
        """Register a recording that starts now; write its samples to :meth:`recording_path`."""
        row = Recording(
            label=check.check_text("label", label, RECORDING_LABEL_MAX_LEN, min_len=1),
            sample_rate_hz=check_number(
                "sample_rate_hz", sample_rate_hz, 0.0, SAMPLE_RATE_MAX_HZ, "Hz", open_low=True
            ),
            started_at=utc_now(),
            rig_id=self._rig_id,
        )
        (self._data_dir / RECORDINGS_DIR).mkdir(parents=True, exist_ok=True)
        with self._writing() as db:
            db.add(row)
        return recording_record(row)

    def finish_recording(
        self, recording_id: int, n_samples: int, lost_samples: int = 0, stopped_samples: int = 0
    ) -> RecordingRecord:
        """Mark the recording stopped now with ``n_samples`` rows written,
        ``lost_samples`` missing and ``stopped_samples`` taken in a fault or e-stop.

        NotFoundError for an unknown id; ConflictError if it was already finished.
        """
        n_samples = check_int("n_samples", n_samples, 0, 2**63 - 1)
        lost_samples = check_int("lost_samples", lost_samples, 0, 2**63 - 1)
        stopped_samples = check_int("stopped_samples", stopped_samples, 0, 2**63 - 1)
        with self._writing() as db:
            row = db.scalar(select(Recording).where(Recording.id == recording_id).with_for_update())
            if row is None:
                raise NotFoundError(f"no recording has id {recording_id!r}")
            if row.stopped_at is not None:
                raise ConflictError(f"recording {recording_id} was already finished")
            row.stopped_at = utc_now()
            row.n_samples = n_samples
            row.lost_samples = lost_samples
            row.stopped_samples = stopped_samples
            return recording_record(row)

    def get_recording(self, recording_id: int) -> RecordingRecord | None:
        """The recording's metadata, or None."""
        with self._reading() as db:
            row = db.get(Recording, recording_id)
            return None if row is None else recording_record(row)

    def list_recordings(self) -> list[RecordingRecord]:
        """This rig's recordings (their files are in its data directory), newest first."""
        query = select(Recording).where(Recording.rig_id == self._rig_id)
        with self._reading() as db:
            rows = db.scalars(query.order_by(Recording.id.desc()))
            return [recording_record(row) for row in rows]

    def recording_path(self, recording_id: int) -> Path:
        """Absolute path of the recording's CSV file (``data_dir / record.csv_path``)."""
        return self._data_dir / RECORDINGS_DIR / f"{int(recording_id)}.csv"

    def sealed_path(self, recording_id: int) -> Path:
        """Where the recording's values hidden by a blinded trial wait for the reveal."""
        return self._data_dir / RECORDINGS_DIR / f"{int(recording_id)}.sealed.csv"

    # --- safety log ----------------------------------------------------------------

    def add_safety_events(self, events: Iterable[Any]) -> int:
        """Append safety events in one transaction (all or none); return how many.

        Each event is an ``exo_core.rig.safety.SafetyEvent``-like object or a tuple
        ``(t_s, wall_time, kind, from_state, to_state, joint, cause)``; see
        :func:`app.server.persistence.validation.safety_event_values`.
        """
        now = utc_now()
        rows = [
            {**check.safety_event_values(e, i, now), "rig_id": self._rig_id}
            for i, e in enumerate(events)
        ]
        if rows:
            with self._writing() as db:
                db.execute(insert(SafetyEventRow), rows)
        return len(rows)

    def list_safety_events(self, limit: int = 200) -> list[SafetyEventRecord]:
        """This rig's latest ``limit`` events (1 to 10000), newest first."""
        limit = check_int("limit", limit, 1, SAFETY_EVENTS_LIMIT_MAX)
        query = (
            select(SafetyEventRow)
            .where(SafetyEventRow.rig_id == self._rig_id)
            .order_by(SafetyEventRow.id.desc())
            .limit(limit)
        )
        with self._reading() as db:
            return [_safety_record(row) for row in db.scalars(query)]


def recording_record(row: Recording) -> RecordingRecord:
    return RecordingRecord(
        row.id,
        row.label,
        row.sample_rate_hz,
        row.started_at,
        row.stopped_at,
        row.n_samples,
        row.lost_samples,
        row.stopped_samples,
        rig_id=row.rig_id,
    )


def _safety_record(row: SafetyEventRow) -> SafetyEventRecord:
    return SafetyEventRecord(
        row.id,
        row.t_s,
        row.wall_time,
        row.kind,
        row.from_state,
        row.to_state,
        row.joint,
        row.cause,
        row.rig_id,
    )
