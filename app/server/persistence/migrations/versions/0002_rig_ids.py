"""Several rigs on one database: the rig's id on its live data.

Blind sessions, recordings and safety events belong to the rig that made them; a
calibration records the rig it was measured on. Rows from before belong to the rig that
upgrades the database (the only one there was): its id comes in the migration's
``rig_id`` attribute.

Revision ID: 0002_rig_ids
Revises: 0001_baseline
"""

import sqlalchemy as sa
from alembic import context, op

revision = "0002_rig_ids"
down_revision = "0001_baseline"
branch_labels = None
depends_on = None

RIG_ID_LEN = 64
INDEXED = ("blind_sessions", "recordings", "safety_events")
TABLES = (*INDEXED, "calibrations")


def upgrade() -> None:
    rig_id = context.config.attributes["rig_id"]
    for table in TABLES:
        op.add_column(table, sa.Column("rig_id", sa.String(RIG_ID_LEN)))
        op.execute(sa.table(table, sa.column("rig_id")).update().values(rig_id=rig_id))
        # NOT NULL after the fill; on SQLite this rebuilds the table (foreign keys are
        # off meanwhile, so the trials of a rebuilt blind_sessions stay).
        with op.batch_alter_table(table) as batch:
            batch.alter_column("rig_id", existing_type=sa.String(RIG_ID_LEN), nullable=False)
    for table in INDEXED:
        op.create_index(f"ix_{table}_rig_id", table, ["rig_id"])


def downgrade() -> None:
    for table in INDEXED:
        op.drop_index(f"ix_{table}_rig_id", table_name=table)
    for table in TABLES:
        with op.batch_alter_table(table) as batch:
            batch.drop_column("rig_id")
