"""The database schema's revisions (Alembic): which one a database is at, and upgrading it.

Every change of :mod:`~app.server.persistence.models` comes with a revision in
``migrations/versions/``; the server upgrades its database to the newest (the head) when it
starts, and ``exoworlds db`` does the same by hand.

An upgrade is one transaction: every revision it applies commits together or not at all
(SQLite and PostgreSQL both roll back DDL), so a server killed in the middle leaves the
database at the revision it started from. On SQLite the file is also copied aside first
(``backups/``, named with the revision and the time) and copied back if the upgrade fails,
and foreign keys are off while it runs: rebuilding a table, as SQLite's limited ALTER
needs, would otherwise cascade-delete the rows that refer to it. Two servers starting on
one PostgreSQL database take turns (an advisory lock); the second finds nothing to do.
"""

import sqlite3
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine, inspect, text

MIGRATIONS_DIR = Path(__file__).parent / "migrations"
BACKUPS_DIR = "backups"
UNVERSIONED = "unversioned"  # a database from before migrations, or an empty one
# Any fixed number: the key of the PostgreSQL advisory lock that serialises upgrades.
UPGRADE_LOCK_KEY = 0x6578_6F77


class SchemaError(RuntimeError):
    """The database's schema cannot be used or upgraded; the message says why and what to do."""


@dataclass(frozen=True)
class Revision:
    """One revision: its id, the one it follows (None for the first) and its summary."""

    id: str
    down: str | None
    summary: str


@dataclass(frozen=True)
class UpgradeOutcome:
    """What :func:`upgrade` did: the revisions before and after, the backup made, and
    whether the database was empty (its schema made, not changed)."""

    before: str | None
    after: str
    backup: Path | None
    created: bool = False

    @property
    def changed(self) -> bool:
        return self.before != self.after


def _config() -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    return config


def alembic_config(connection: Connection, rig_id: str) -> Config:
    """Alembic's configuration for running revisions on ``connection`` (see env.py),
    for the commands :mod:`alembic.command` offers; ``rig_id`` as in :func:`upgrade`."""
    config = _config()
    config.attributes["connection"] = connection
    config.attributes["rig_id"] = rig_id
    return config


def _scripts() -> ScriptDirectory:
    return ScriptDirectory.from_config(_config())


def head_revision() -> str:
    """The newest revision this software knows."""
    head = _scripts().get_current_head()
    assert head is not None, "no migrations"
    return head


def history() -> list[Revision]:
    """Every revision, oldest first."""
    revisions = reversed(list(_scripts().walk_revisions()))
    return [
        Revision(r.revision, r.down_revision, (r.doc or "").strip().splitlines()[0])  # type: ignore[arg-type]
        for r in revisions
    ]


def current_revision(engine: Engine) -> str | None:
    """The revision the database is at; None if it has none (empty, or from before
    migrations)."""
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def _check_known(revision: str | None) -> None:
    known = {r.id for r in history()}
    if revision is not None and revision not in known:
        raise SchemaError(
            f"the database is at schema revision {revision}, which this software "
            f"(head {head_revision()}) does not know: it was upgraded by a newer "
            "version of exoworlds. Run that version, or restore a backup made before "
            "the upgrade."
        )


def _sqlite_file(engine: Engine) -> Path | None:
    if engine.url.get_backend_name() != "sqlite" or engine.url.database in (None, "", ":memory:"):
        return None
    return Path(engine.url.database)


def backup(engine: Engine, data_dir: Path, label: str | None = None) -> Path:
    """Copy an SQLite database to ``data_dir/backups/`` as one consistent file (SQLite's
    backup API, so a write in progress or the WAL is taken whole) and return its path.

    The name carries the revision and the UTC time: ``exoworlds-<revision>-<time>.db``.
    PostgreSQL has its own tools (pg_dump), and ``exoworlds db export`` works on both.
    """
    database = _sqlite_file(engine)
    if database is None:
        raise SchemaError(
            f"backup copies SQLite files; this database is {engine.url.get_backend_name()}: "
            "use pg_dump, or `exoworlds db export` for an archive"
        )
    revision = label or current_revision(engine) or UNVERSIONED
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")
    folder = Path(data_dir) / BACKUPS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"{database.stem}-{revision}-{stamp}.db"
    partial = target.with_suffix(".partial")
    _copy_sqlite(database, partial)
    partial.rename(target)  # a half-written copy never has a backup's name
    return target


def _copy_sqlite(source: Path, target: Path) -> None:
    origin = sqlite3.connect(source)
    try:
        copy = sqlite3.connect(target)
        try:
            origin.backup(copy)
        finally:
            copy.close()
    finally:
        origin.close()


def upgrade(engine: Engine, data_dir: Path, rig_id: str) -> UpgradeOutcome:
    """Bring the database to the head revision (an empty one gets the whole schema; one
    from before migrations is adopted, see the baseline revision).

    ``rig_id``: the rig upgrading, which owns the live data from before several rigs.
    ``engine``: on SQLite, one whose transactions open with BEGIN IMMEDIATE (the store's
    writing engine), so that two processes cannot both upgrade.
    Raises :class:`SchemaError` if the database is newer than this software, or if the
    upgrade fails (on SQLite, after copying the backup back).
    """
    head = head_revision()
    before = current_revision(engine)
    _check_known(before)
    if before == head:
        return UpgradeOutcome(before, head, None)
    database = _sqlite_file(engine)
    empty = not inspect(engine).get_table_names()
    made = None
    if database is not None and not empty:
        made = backup(engine, data_dir)
    try:
        with engine.connect() as connection:
            _upgrade_locked(connection, rig_id)
    except Exception as error:
        if made is None:
            raise SchemaError(
                f"the upgrade from schema revision {before or UNVERSIONED} to {head} failed "
                f"and was rolled back: {error}"
            ) from error
        engine.dispose()
        _copy_sqlite(made, database)  # type: ignore[arg-type]
        raise SchemaError(
            f"the upgrade from schema revision {before or UNVERSIONED} to {head} failed "
            f"({error}); the database was restored from {made}"
        ) from error
    return UpgradeOutcome(before, head, made, created=empty)


def _upgrade_locked(connection: Connection, rig_id: str) -> None:
    sqlite = connection.dialect.name == "sqlite"
    if sqlite:
        # Outside any transaction (the driver is in autocommit; see base.py), where the
        # pragma takes effect; the connection goes back to the pool with it restored.
        connection.connection.driver_connection.execute("PRAGMA foreign_keys=OFF")
    try:
        with connection.begin():
            if not sqlite:  # (SQLite: the engine's BEGIN IMMEDIATE took the write lock)
                connection.execute(
                    text("SELECT pg_advisory_xact_lock(:key)"), {"key": UPGRADE_LOCK_KEY}
                )
            # Another server may have upgraded while this one waited for the lock.
            _check_known(MigrationContext.configure(connection).get_current_revision())
            command.upgrade(alembic_config(connection, rig_id), "head")
            if sqlite:
                broken = connection.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                if broken:
                    raise SchemaError(f"rows left referring to nothing: {broken[:5]}")
    finally:
        if sqlite:
            connection.connection.driver_connection.execute("PRAGMA foreign_keys=ON")
