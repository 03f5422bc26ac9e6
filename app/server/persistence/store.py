"""The persistence facade: one :class:`Store` per process, safe to share between threads.

The methods are grouped by topic in mixins (:mod:`~app.server.persistence.catalog`,
:mod:`~app.server.persistence.sessions`, :mod:`~app.server.persistence.logs`,
:mod:`~app.server.persistence.recording_setups`, :mod:`~app.server.persistence.calibrations`)
over one engine and transaction discipline (:mod:`~app.server.persistence.base`, whose
docstring explains the locking).
"""

from app.server.persistence.calibrations import CalibrationsMixin
from app.server.persistence.catalog import CatalogMixin
from app.server.persistence.logs import LogsMixin
from app.server.persistence.recording_setups import RecordingSetupsMixin
from app.server.persistence.sessions import BlindSessionsMixin


class Store(CatalogMixin, BlindSessionsMixin, LogsMixin, RecordingSetupsMixin, CalibrationsMixin):
    """Thread-safe persistence for subjects, worlds, blind sessions, recordings, safety
    and calibrations.

    Parameters
    ----------
    url : str or None
        Any SQLAlchemy database URL. None (the default) means
        :func:`~app.server.persistence.base.default_url`, an SQLite file in ``data_dir``, which
        is created if missing. Call :meth:`upgrade` once before first use.
    data_dir : path
        The data directory; recordings' CSV files live in its ``recordings/`` folder.
    """
