"""Calibrations: each subject's leg as identified on the robot, newest last. A stored
calibration is never changed; a new one supersedes it. Only accepted fits are stored
(a refused or aborted routine leaves nothing)."""

import json
import math
from typing import Any

from sqlalchemy import select

from app.server.persistence.base import StoreBase, utc_now
from app.server.persistence.models import Calibration, Subject
from app.server.persistence.records import CalibrationRecord, NotFoundError


def _finite(value: Any) -> Any:
    """JSON without NaN or infinity (null instead): what every reader can parse."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def _dumps(value: Any) -> str:
    return json.dumps(_finite(value), allow_nan=False)


class CalibrationsMixin(StoreBase):
    def add_calibration(
        self,
        subject_id: int,
        *,
        body_mass_kg: float,
        height_m: float,
        residual_nm: tuple[float, float],
        duration_s: float,
        result: dict,
        estimate: dict,
        friction: dict,
        replaced: dict,
    ) -> CalibrationRecord:
        """Store an accepted calibration of the subject (NotFoundError if it is unknown)."""
        with self._writing() as db:
            if db.get(Subject, subject_id) is None:
                raise NotFoundError(f"no subject has id {subject_id}")
            row = Calibration(
                subject_id=subject_id,
                created_at=utc_now(),
                body_mass_kg=float(body_mass_kg),
                height_m=float(height_m),
                residual_hip_nm=float(residual_nm[0]),
                residual_knee_nm=float(residual_nm[1]),
                duration_s=float(duration_s),
                result_json=_dumps(result),
                estimate_json=_dumps(estimate),
                friction_json=_dumps(friction),
                replaced_json=_dumps(replaced),
                rig_id=self._rig_id,
            )
            db.add(row)
            db.flush()
            return _record(row)

    def list_calibrations(self, subject_id: int) -> list[CalibrationRecord]:
        """The subject's calibrations, newest first."""
        with self._reading() as db:
            rows = db.scalars(
                select(Calibration)
                .where(Calibration.subject_id == subject_id)
                .order_by(Calibration.id.desc())
            )
            return [_record(row) for row in rows]

    def latest_calibration(self, subject_id: int) -> CalibrationRecord | None:
        found = self.list_calibrations(subject_id)
        return found[0] if found else None

    def get_calibration(self, calibration_id: int) -> CalibrationRecord | None:
        with self._reading() as db:
            row = db.get(Calibration, calibration_id)
            return None if row is None else _record(row)


def _record(row: Calibration) -> CalibrationRecord:
    return CalibrationRecord(
        id=row.id,
        subject_id=row.subject_id,
        created_at=row.created_at,
        body_mass_kg=row.body_mass_kg,
        height_m=row.height_m,
        residual_hip_nm=row.residual_hip_nm,
        residual_knee_nm=row.residual_knee_nm,
        duration_s=row.duration_s,
        result=json.loads(row.result_json),
        estimate=json.loads(row.estimate_json),
        friction=json.loads(row.friction_json),
        replaced=json.loads(row.replaced_json),
        rig_id=row.rig_id,
    )
