"""Baseline: the schema as it was when migrations began (version 0.1.0).

An empty database gets every table. A database made before migrations existed (its
tables made by ``create_all``, its later columns added at start) is adopted: the tables it
lacks are made and the columns it lacks are added, as the start-up code of those versions
did, so it reaches exactly this schema with every row kept.
"""

import sqlalchemy as sa
from alembic import op

revision = "0001_baseline"
down_revision = None
branch_labels = None
depends_on = None

# The sizes and types of this revision's day, written out rather than imported from the
# models: a migration must mean the same whatever the models say later.
SLUG, SUBJECT_CODE, SEED_DIGITS, VERSION = 40, 32, 39, 40
TIME = sa.DateTime(timezone=True)
SESSION_STATUSES = ("pending", "running", "complete", "aborted")
TRIAL_STATUSES = ("pending", "running", "awaiting_guess", "guessed", "interrupted")


def _allowed(column: str, values: tuple[str, ...]) -> sa.CheckConstraint:
    listed = ", ".join(f"'{value}'" for value in values)
    return sa.CheckConstraint(f"{column} IN ({listed})", name=f"{column}_allowed")


def _create_missing_tables(existing: set[str]) -> None:
    def table(name: str, *items) -> None:
        if name not in existing:
            op.create_table(name, *items)

    table(
        "safety_events",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("t_s", sa.Double(), nullable=False),
        sa.Column("wall_time", TIME, nullable=False),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("from_state", sa.String(32), nullable=False),
        sa.Column("to_state", sa.String(32), nullable=False),
        sa.Column("joint", sa.String(16)),
        sa.Column("cause", sa.Text(), nullable=False),
    )
    table(
        "subjects",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("code", sa.String(SUBJECT_CODE), nullable=False, unique=True),
        sa.Column("body_mass_kg", sa.Double(), nullable=False),
        sa.Column("height_m", sa.Double(), nullable=False),
        sa.Column("notes", sa.Text(), nullable=False),
        sa.Column("created_at", TIME, nullable=False),
    )
    table(
        "worlds",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("slug", sa.String(SLUG), nullable=False, unique=True),
        sa.Column("name", sa.String(60), nullable=False),
        sa.Column("g_m_s2", sa.Double(), nullable=False),
        sa.Column("rho_kg_m3", sa.Double(), nullable=False),
        sa.Column("mu_pa_s", sa.Double(), nullable=False),
        sa.Column("created_at", TIME, nullable=False),
        sa.Column("deleted_at", TIME),
    )
    table(
        "calibrations",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("subject_id", sa.Integer(), sa.ForeignKey("subjects.id"), nullable=False),
        sa.Column("created_at", TIME, nullable=False),
        sa.Column("body_mass_kg", sa.Double(), nullable=False),
        sa.Column("height_m", sa.Double(), nullable=False),
        sa.Column("residual_hip_nm", sa.Double(), nullable=False),
        sa.Column("residual_knee_nm", sa.Double(), nullable=False),
        sa.Column("duration_s", sa.Double(), nullable=False),
        sa.Column("result_json", sa.Text(), nullable=False),
        sa.Column("estimate_json", sa.Text(), nullable=False),
        sa.Column("friction_json", sa.Text(), nullable=False),
        sa.Column("replaced_json", sa.Text(), nullable=False),
    )
    if "calibrations" not in existing:
        op.create_index("ix_calibrations_subject_id", "calibrations", ["subject_id"])
    table(
        "recordings",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("label", sa.String(100), nullable=False),
        sa.Column("sample_rate_hz", sa.Double(), nullable=False),
        sa.Column("started_at", TIME, nullable=False),
        sa.Column("stopped_at", TIME),
        sa.Column("n_samples", sa.Integer()),
        sa.Column("lost_samples", sa.Integer(), server_default="0", nullable=False),
        sa.Column("stopped_samples", sa.Integer(), server_default="0", nullable=False),
        sa.Column("subject_id", sa.Integer(), sa.ForeignKey("subjects.id")),
        sa.Column("subject_code", sa.String(SUBJECT_CODE)),
        sa.Column("world", sa.String(SLUG)),
        sa.Column("intensity", sa.Double()),
        sa.Column("walking_speed_m_s", sa.Double()),
        sa.Column("body_weight_support", sa.Double()),
        sa.Column("world_sealed", sa.Boolean(), server_default=sa.false(), nullable=False),
        sa.Column("software_version", sa.String(VERSION)),
    )
    if "recordings" not in existing:
        op.create_index("ix_recordings_subject_id", "recordings", ["subject_id"])
    table(
        "subject_changes",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("subject_id", sa.Integer(), sa.ForeignKey("subjects.id"), nullable=False),
        sa.Column("field", sa.String(32), nullable=False),
        sa.Column("old_value", sa.Text(), nullable=False),
        sa.Column("new_value", sa.Text(), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("changed_at", TIME, nullable=False),
    )
    if "subject_changes" not in existing:
        op.create_index("ix_subject_changes_subject_id", "subject_changes", ["subject_id"])
    table(
        "blind_sessions",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("subject_id", sa.Integer(), sa.ForeignKey("subjects.id"), nullable=False),
        sa.Column("worlds_json", sa.Text(), nullable=False),
        sa.Column("repeats", sa.Integer(), nullable=False),
        sa.Column("schedule_seed", sa.String(SEED_DIGITS), nullable=False),
        sa.Column("reproducible", sa.Boolean(), nullable=False),
        sa.Column("operator_blind", sa.Boolean(), nullable=False),
        sa.Column("intensities_json", sa.Text()),
        sa.Column("walking_speed_m_s", sa.Double()),
        sa.Column("body_weight_support", sa.Double()),
        sa.Column("reveal", sa.String(16), nullable=False),
        sa.Column("trial_duration_s", sa.Double(), nullable=False),
        sa.Column("min_exposure_s", sa.Double()),
        sa.Column("guesser", sa.String(16), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("created_at", TIME, nullable=False),
        sa.Column("finished_at", TIME),
        sa.Column("dose_json", sa.Text()),
        sa.Column("calibration_id", sa.Integer(), sa.ForeignKey("calibrations.id")),
        _allowed("guesser", ("human", "virtual")),
        _allowed("reveal", ("at_end", "after_each")),
        _allowed("status", SESSION_STATUSES),
    )
    if "blind_sessions" not in existing:
        op.create_index("ix_blind_sessions_subject_id", "blind_sessions", ["subject_id"])
    table(
        "trials",
        sa.Column(
            "session_id",
            sa.Integer(),
            sa.ForeignKey("blind_sessions.id", ondelete="CASCADE"),
            primary_key=True,
        ),
        sa.Column("n", sa.Integer(), primary_key=True, autoincrement=False),
        sa.Column("world", sa.String(SLUG), nullable=False),
        sa.Column("intensity", sa.Double()),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("started_at", TIME),
        sa.Column("ended_at", TIME),
        sa.Column("guess", sa.String(SLUG)),
        sa.Column("guessed_at", TIME),
        sa.Column("block", sa.Integer(), server_default="0", nullable=False),
        sa.Column("requeued_from", sa.Integer()),
        sa.Column("exposure_s", sa.Double()),
        sa.Column("events_json", sa.Text()),
        sa.Column("first_guess", sa.String(SLUG)),
        sa.Column("corrected_at", TIME),
        sa.Column("calibration_id", sa.Integer(), sa.ForeignKey("calibrations.id")),
        _allowed("status", TRIAL_STATUSES),
    )
    if "trials" not in existing:
        op.create_index("ix_trials_status", "trials", ["status"])


def _add_missing_columns() -> None:
    """The columns that versions before migrations added at start, in their order."""
    inspector = sa.inspect(op.get_bind())

    def columns(table: str) -> set[str]:
        return {column["name"] for column in inspector.get_columns(table)}

    def run(*statements: str) -> None:
        for statement in statements:
            op.execute(statement)

    add = "ALTER TABLE recordings ADD COLUMN"
    recording_columns = columns("recordings")
    if "stopped_samples" not in recording_columns:
        run(f"{add} stopped_samples INTEGER NOT NULL DEFAULT 0")
    if "lost_samples" not in recording_columns:
        run(f"{add} lost_samples INTEGER NOT NULL DEFAULT 0")
    if "subject_id" not in recording_columns:
        # How a recording began; earlier recordings keep nulls (unknown).
        run(
            f"{add} subject_id INTEGER REFERENCES subjects (id)",
            f"{add} subject_code VARCHAR({SUBJECT_CODE})",
            f"{add} world VARCHAR({SLUG})",
            f"{add} intensity FLOAT",
            f"{add} walking_speed_m_s FLOAT",
            f"{add} body_weight_support FLOAT",
            f"{add} world_sealed BOOLEAN NOT NULL DEFAULT FALSE",
            f"{add} software_version VARCHAR({VERSION})",
            "CREATE INDEX ix_recordings_subject_id ON recordings (subject_id)",
        )
    add = "ALTER TABLE blind_sessions ADD COLUMN"
    session_columns = columns("blind_sessions")
    if "schedule_seed" not in session_columns:
        # Seeds were 64-bit integers and could be chosen by the caller: they moved to
        # text, and every earlier session counts as reproducible (not blind), since
        # nothing tells which seeds were chosen.
        run(
            f"{add} schedule_seed VARCHAR({SEED_DIGITS})",
            "UPDATE blind_sessions SET schedule_seed = CAST(seed AS VARCHAR(40))",
            f"{add} reproducible BOOLEAN NOT NULL DEFAULT TRUE",
            "ALTER TABLE blind_sessions DROP COLUMN seed",
        )
    if "operator_blind" not in session_columns:
        run(f"{add} operator_blind BOOLEAN NOT NULL DEFAULT FALSE")
    if "intensities_json" not in session_columns:
        run(
            f"{add} intensities_json TEXT",
            f"{add} walking_speed_m_s FLOAT",
            f"{add} body_weight_support FLOAT",
            "ALTER TABLE trials ADD COLUMN intensity FLOAT",
        )
    if "min_exposure_s" not in session_columns:
        run(f"{add} min_exposure_s FLOAT", f"{add} dose_json TEXT")
    if "calibration_id" not in session_columns:
        run(f"{add} calibration_id INTEGER REFERENCES calibrations (id)")
    add = "ALTER TABLE trials ADD COLUMN"
    trial_columns = columns("trials")
    if "calibration_id" not in trial_columns:
        run(f"{add} calibration_id INTEGER REFERENCES calibrations (id)")
    if "block" not in trial_columns:
        # Earlier sessions have no blocks; one block keeps their order by n.
        run(
            f"{add} block INTEGER NOT NULL DEFAULT 0",
            f"{add} requeued_from INTEGER",
            f"{add} exposure_s FLOAT",
            f"{add} events_json TEXT",
            f"{add} first_guess VARCHAR({SLUG})",
            f"{add} corrected_at TIMESTAMP WITH TIME ZONE",
        )


def upgrade() -> None:
    existing = set(sa.inspect(op.get_bind()).get_table_names())
    _create_missing_tables(existing)
    if existing:
        _add_missing_columns()


def downgrade() -> None:
    for name in (
        "trials",
        "blind_sessions",
        "subject_changes",
        "recordings",
        "calibrations",
        "worlds",
        "subjects",
        "safety_events",
    ):
        op.drop_table(name)
