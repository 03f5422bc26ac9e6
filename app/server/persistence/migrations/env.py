"""Alembic's environment: migrations run on the connection the caller opened.

:mod:`app.server.persistence.migrations` passes its connection in
``config.attributes["connection"]``, already inside the transaction that takes the
upgrade lock, so every revision of one upgrade commits together or not at all (SQLite and
PostgreSQL both roll back DDL). There is no alembic.ini and no offline (SQL script) mode.
"""

from alembic import context

from app.server.persistence.models import Base

connection = context.config.attributes["connection"]
context.configure(
    connection=connection,
    target_metadata=Base.metadata,
    # SQLite cannot ALTER most things; batch operations copy the table instead.
    render_as_batch=True,
    compare_type=True,
)
context.run_migrations()
