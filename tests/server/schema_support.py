"""Databases as earlier versions of exoworlds left them, for the tests of upgrades."""

from alembic import command
from sqlalchemy import create_engine, text

from app.server.persistence.schema import alembic_config

BASELINE = "0001_baseline"


def downgrade(url: str, revision: str) -> None:
    """Take the database at ``url`` back to ``revision``, its rows kept where they fit."""
    engine = create_engine(url)
    try:
        with engine.begin() as connection:
            command.downgrade(alembic_config(connection, "test-rig"), revision)
    finally:
        engine.dispose()


def before_migrations(url: str) -> None:
    """The database as the last version before migrations made it: the baseline's
    tables and no revision recorded."""
    downgrade(url, BASELINE)
    engine = create_engine(url)
    try:
        with engine.begin() as connection:
            connection.execute(text("DROP TABLE alembic_version"))
    finally:
        engine.dispose()
