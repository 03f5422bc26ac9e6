"""Persistence for the console: subjects, custom worlds, blind sessions, recordings, safety.

:class:`Store` is the only entry point; it returns the frozen records defined in
:mod:`app.server.persistence.records` and raises :class:`ConflictError`, :class:`NotFoundError`
or :class:`exo_core.errors.ParameterError`, which the API maps to 409, 404 and 422.
"""

from sqlalchemy.exc import OperationalError

from app.server.persistence.base import default_url
from app.server.persistence.records import (
    GUESSERS,
    REVEAL_MODES,
    SESSION_STATUSES,
    TRIAL_STATUSES,
    BlindSessionRecord,
    CalibrationRecord,
    ConflictError,
    NotFoundError,
    RecordingRecord,
    RecordingSetup,
    SafetyEventRecord,
    SubjectChangeRecord,
    SubjectRecord,
    TrialRecord,
    WorldRecord,
)
from app.server.persistence.store import Store

# What a failing disk or database raises (full, read-only, gone): callers keep what they
# hold queued and retry, and the API answers 503.
STORAGE_ERRORS: tuple[type[Exception], ...] = (OperationalError, OSError)

__all__ = [
    "GUESSERS",
    "REVEAL_MODES",
    "SESSION_STATUSES",
    "STORAGE_ERRORS",
    "TRIAL_STATUSES",
    "BlindSessionRecord",
    "CalibrationRecord",
    "ConflictError",
    "NotFoundError",
    "RecordingRecord",
    "RecordingSetup",
    "SafetyEventRecord",
    "Store",
    "SubjectChangeRecord",
    "SubjectRecord",
    "TrialRecord",
    "WorldRecord",
    "default_url",
]
