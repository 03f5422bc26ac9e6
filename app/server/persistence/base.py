"""The store's foundation: the engine, its SQLite settings, and one transaction per call.

Every public method of :class:`~app.server.persistence.Store` is one short transaction of its own,
committed before it returns, and hands back frozen records (:mod:`app.server.persistence.records`),
never ORM objects.

Concurrency. Each method that writes first locks what it reads and then changes, so two
threads (or two processes) cannot both pass the same check, for example both starting a
trial. On PostgreSQL that is ``SELECT ... FOR UPDATE`` on the blind session's row, which
serialises everything that touches one session's trials. SQLite ignores ``FOR UPDATE``;
there write transactions open with ``BEGIN IMMEDIATE``, which takes the database's single
write lock up front, so the check and the change cannot interleave with another writer.
Reads use plain ``BEGIN`` and, under WAL, never wait for writers.
"""

import os
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import URL, Engine, create_engine, event, make_url
from sqlalchemy.orm import Session, sessionmaker

from app.server.persistence import schema
from app.server.persistence.schema import UpgradeOutcome
from app.server.persistence.validation import check_rig_id, default_rig_id

DATABASE_FILE = "exoworlds.db"
RECORDINGS_DIR = "recordings"
PRIVATE_DIR, PRIVATE_FILE = 0o700, 0o600
# Transactions here take milliseconds; a writer still waiting after this long means
# something is stuck, and the error should surface instead of the request hanging.
SQLITE_BUSY_TIMEOUT_S = 10.0

# The execution option that makes a transaction open with BEGIN IMMEDIATE on SQLite.
WRITE_OPTION = "exoworlds_write"


def default_url(data_dir: str | os.PathLike[str]) -> str:
    """The default database: SQLite file ``exoworlds.db`` in ``data_dir``."""
    path = Path(data_dir).resolve() / DATABASE_FILE
    return URL.create("sqlite", database=str(path)).render_as_string()


def utc_now() -> datetime:
    """The current time, timezone-aware, in UTC: the only clock the store reads."""
    return datetime.now(UTC)


def _configure_sqlite(engine: Engine) -> None:
    """WAL, foreign keys, full sync, and transactions that SQLAlchemy (not sqlite3) opens.

    WAL lets readers run while a writer commits. ``synchronous=FULL`` fsyncs the log at
    every commit, so a committed guess survives a power cut, not only a killed process.
    Foreign keys are off by default in SQLite and are a per-connection setting.

    Python's sqlite3 module (before 3.16) opens transactions itself, and only before
    INSERT/UPDATE/DELETE, so the SELECT that checks a trial's state would run outside
    the transaction that then changes it. Switching that off and emitting BEGIN here is
    the recipe in SQLAlchemy's SQLite documentation; it also lets writers choose
    IMMEDIATE (see the module docstring).
    """

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        try:
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.execute("PRAGMA synchronous=FULL")
        finally:
            cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: Any) -> None:
        write = connection.get_execution_options().get(WRITE_OPTION, False)
        connection.exec_driver_sql("BEGIN IMMEDIATE" if write else "BEGIN")


class StoreBase:
    """Engine, sessions and lifecycle shared by the parts of :class:`~app.server.persistence.Store`,
    whose docstring gives the parameters."""

    def __init__(
        self,
        url: str | None = None,
        *,
        data_dir: str | os.PathLike[str],
        rig_id: str | None = None,
    ):
        self._data_dir = Path(data_dir).resolve()
        self._rig_id = check_rig_id(rig_id or default_rig_id())
        if url is None:
            self._data_dir.mkdir(parents=True, exist_ok=True)
            url = default_url(self._data_dir)
        if make_url(url).get_backend_name() == "sqlite":
            engine = create_engine(url, connect_args={"timeout": SQLITE_BUSY_TIMEOUT_S})
            _configure_sqlite(engine)
        else:
            # A server may drop idle connections (restart, failover); test before use.
            engine = create_engine(url, pool_pre_ping=True)
        self._engine = engine
        # expire_on_commit=False: records are built from rows after the commit that the
        # method's transaction ends with, without a reload per attribute.
        self._read = sessionmaker(engine, expire_on_commit=False)
        self._write_sessions = sessionmaker(
            engine.execution_options(**{WRITE_OPTION: True}), expire_on_commit=False
        )

    def __repr__(self) -> str:
        return f"Store({self._engine.url.render_as_string(hide_password=True)!r})"

    @property
    def engine(self) -> Engine:
        """The SQLAlchemy engine (for health checks and tests; not for route code)."""
        return self._engine

    @property
    def rig_id(self) -> str:
        """The rig this store's live data (sessions, recordings, safety events) belongs to."""
        return self._rig_id

    @property
    def data_dir(self) -> Path:
        """The data directory, absolute."""
        return self._data_dir

    def upgrade(self) -> UpgradeOutcome:
        """Bring the schema to the newest revision (:mod:`~app.server.persistence.schema`:
        on SQLite with a backup first), make the recordings folder, and close the data
        directory to other users. Raises :class:`~app.server.persistence.schema.SchemaError`
        on a database newer than this software or a failed upgrade."""
        # Writing transactions: on SQLite the upgrade holds the write lock from its BEGIN.
        writer = self._engine.execution_options(**{WRITE_OPTION: True})
        outcome = schema.upgrade(writer, self._data_dir, self._rig_id)
        (self._data_dir / RECORDINGS_DIR).mkdir(parents=True, exist_ok=True)
        self._make_private()
        return outcome

    def _make_private(self) -> None:
        """The data directory and all in it readable by the service user only: it holds
        the token, subjects' data and, from a session's creation, its hidden schedule.
        Directories and files an earlier version made 0755/0644 are closed too."""
        self._data_dir.chmod(PRIVATE_DIR)
        recordings = self._data_dir / RECORDINGS_DIR
        recordings.chmod(PRIVATE_DIR)
        for path in [*self._data_dir.iterdir(), *recordings.iterdir()]:
            if path.is_file():
                path.chmod(PRIVATE_FILE)

    def close(self) -> None:
        """Close the pooled connections; the store must not be used afterwards."""
        self._engine.dispose()

    @contextmanager
    def _reading(self) -> Iterator[Session]:
        with self._read.begin() as session:
            yield session

    @contextmanager
    def _writing(self) -> Iterator[Session]:
        with self._write_sessions.begin() as session:
            yield session
