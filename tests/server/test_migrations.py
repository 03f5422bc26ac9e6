"""Schema migrations on real databases, SQLite and PostgreSQL: a database of an earlier
revision, with rows in every table, upgrades with every row kept; a killed or failing
upgrade leaves a database the next start can use; a newer database is refused."""

import itertools
import os
import signal
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import MetaData, create_engine, event, inspect, select, text

from app.server.persistence import Store, default_url
from app.server.persistence.models import Base
from app.server.persistence.schema import (
    SchemaError,
    alembic_config,
    current_revision,
    head_revision,
    history,
)
from tests.server.schema_support import BASELINE, before_migrations
from tests.support import exoworlds

REPO = Path(__file__).resolve().parents[2]
T0 = datetime(2026, 3, 1, 9, 30, tzinfo=UTC)
T1 = datetime(2026, 3, 1, 9, 31, 2, 500000, tzinfo=UTC)

# Rows of every table at the baseline revision, with nulls, empty and awkward text.
BASELINE_ROWS: dict[str, list[dict]] = {
    "subjects": [
        {
            "id": 1,
            "code": "S01",
            "body_mass_kg": 70.2,
            "height_m": 1.746,
            "notes": "",
            "created_at": T0,
        },
        {
            "id": 2,
            "code": "S-ü2",
            "body_mass_kg": 88.25,
            "height_m": 1.81,
            "notes": 'left knee, "mild" pain\nnone today',
            "created_at": T1,
        },
    ],
    "subject_changes": [
        {
            "id": 1,
            "subject_id": 1,
            "field": "body_mass_kg",
            "old_value": "69.0",
            "new_value": "70.2",
            "reason": "weighed",
            "changed_at": T1,
        },
    ],
    "worlds": [
        {
            "id": 1,
            "slug": "syrup",
            "name": "Syrup",
            "g_m_s2": 9.81,
            "rho_kg_m3": 1330.0,
            "mu_pa_s": 2.5,
            "created_at": T0,
            "deleted_at": None,
        },
        {
            "id": 2,
            "slug": "gone",
            "name": "Gone",
            "g_m_s2": 1.62,
            "rho_kg_m3": 0.0,
            "mu_pa_s": 0.0,
            "created_at": T0,
            "deleted_at": T1,
        },
    ],
    "calibrations": [
        {
            "id": 1,
            "subject_id": 1,
            "created_at": T0,
            "body_mass_kg": 70.2,
            "height_m": 1.746,
            "residual_hip_nm": 0.05,
            "residual_knee_nm": 0.02,
            "duration_s": 58.0,
            "result_json": '{"x1": 1.9}',
            "estimate_json": "{}",
            "friction_json": "{}",
            "replaced_json": "{}",
        },
    ],
    "blind_sessions": [
        {
            "id": 1,
            "subject_id": 1,
            "worlds_json": '["water", "honey"]',
            "repeats": 2,
            "schedule_seed": str(2**127 + 5),
            "reproducible": False,
            "operator_blind": True,
            "intensities_json": '{"water": 1.0, "honey": 0.9}',
            "walking_speed_m_s": 0.556,
            "body_weight_support": 0.0,
            "reveal": "at_end",
            "trial_duration_s": 30.0,
            "min_exposure_s": 1.5,
            "guesser": "human",
            "status": "running",
            "created_at": T0,
            "finished_at": None,
            "dose_json": None,
            "calibration_id": 1,
        },
        {
            "id": 2,
            "subject_id": 2,
            "worlds_json": '["moon"]',
            "repeats": 1,
            "schedule_seed": "7",
            "reproducible": True,
            "operator_blind": False,
            "intensities_json": None,
            "walking_speed_m_s": None,
            "body_weight_support": None,
            "reveal": "after_each",
            "trial_duration_s": 20.0,
            "min_exposure_s": None,
            "guesser": "virtual",
            "status": "complete",
            "created_at": T0,
            "finished_at": T1,
            "dose_json": '{"strides": 12}',
            "calibration_id": None,
        },
    ],
    "trials": [
        {
            "session_id": 1,
            "n": 0,
            "world": "honey",
            "intensity": 0.9,
            "status": "guessed",
            "started_at": T0,
            "ended_at": T1,
            "guess": "honey",
            "guessed_at": T1,
            "block": 0,
            "requeued_from": None,
            "exposure_s": 62.5,
            "events_json": "[]",
            "first_guess": "water",
            "corrected_at": T1,
            "calibration_id": 1,
        },
        {
            "session_id": 1,
            "n": 1,
            "world": "water",
            "intensity": None,
            "status": "running",
            "started_at": T1,
            "ended_at": None,
            "guess": None,
            "guessed_at": None,
            "block": 0,
            "requeued_from": None,
            "exposure_s": None,
            "events_json": None,
            "first_guess": None,
            "corrected_at": None,
            "calibration_id": None,
        },
        {
            "session_id": 2,
            "n": 0,
            "world": "moon",
            "intensity": 1.0,
            "status": "guessed",
            "started_at": T0,
            "ended_at": T1,
            "guess": "moon",
            "guessed_at": T1,
            "block": 0,
            "requeued_from": None,
            "exposure_s": 20.0,
            "events_json": None,
            "first_guess": None,
            "corrected_at": None,
            "calibration_id": None,
        },
    ],
    "recordings": [
        {
            "id": 1,
            "label": "walk, honey",
            "sample_rate_hz": 250.0,
            "started_at": T0,
            "stopped_at": T1,
            "n_samples": 15625,
            "lost_samples": 0,
            "stopped_samples": 3,
            "subject_id": 1,
            "subject_code": "S01",
            "world": None,
            "intensity": None,
            "walking_speed_m_s": 0.556,
            "body_weight_support": 0.0,
            "world_sealed": True,
            "software_version": "0.1.0",
        },
    ],
    "safety_events": [
        {
            "id": 1,
            "t_s": 12.345,
            "wall_time": T1,
            "kind": "fault",
            "from_state": "active",
            "to_state": "fault",
            "joint": "knee",
            "cause": "load cell: no valid number",
        },
        {
            "id": 2,
            "t_s": 13.0,
            "wall_time": T1,
            "kind": "reset",
            "from_state": "fault",
            "to_state": "idle",
            "joint": None,
            "cause": "",
        },
    ],
}


def at_revision(url: str, revision: str, rows: dict[str, list[dict]]) -> None:
    """A database built by the migrations up to ``revision``, with ``rows`` inserted."""
    engine = create_engine(url)
    with engine.begin() as connection:
        command.upgrade(alembic_config(connection, "rig-a"), revision)
        tables = MetaData()
        tables.reflect(connection)
        for table in tables.sorted_tables:
            if table.name in rows:
                connection.execute(table.insert(), rows[table.name])
    engine.dispose()


def table_rows(url: str) -> dict[str, list[dict]]:
    """Every row of every table (but alembic's), by primary key, with UTC times."""
    engine = create_engine(url)
    found = {}
    with engine.connect() as connection:
        tables = MetaData()
        tables.reflect(connection)
        for table in tables.sorted_tables:
            if table.name == "alembic_version":
                continue
            ordered = select(table).order_by(*table.primary_key.columns)
            found[table.name] = [
                {key: _utc(value) for key, value in row._mapping.items()}
                for row in connection.execute(ordered)
            ]
    engine.dispose()
    return found


def _utc(value):
    if isinstance(value, datetime):
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)
    if isinstance(value, int) and not isinstance(value, bool) and value in (0, 1):
        return value  # SQLite's booleans read back as integers: compared as such below
    return value


def same_rows(before: list[dict], after: list[dict], added: dict) -> None:
    """Every row before is there after, unchanged, with ``added`` in its new columns."""
    assert len(after) == len(before)
    for old, new in zip(before, after, strict=True):
        assert {key: new[key] for key in old} == old
        assert {key: new[key] for key in added} == added


def open_store(url: str, tmp_path: Path, rig_id: str = "rig-a") -> Store:
    return Store(url, data_dir=tmp_path / "data", rig_id=rig_id)


def test_the_revisions_form_one_line_from_the_baseline_to_the_head():
    revisions = history()
    assert revisions[0].id == BASELINE and revisions[0].down is None
    for earlier, later in itertools.pairwise(revisions):
        assert later.down == earlier.id, "a second head: merge or rebase the new revision"
    assert revisions[-1].id == head_revision()
    assert all(r.summary for r in revisions)


def test_the_head_revision_builds_exactly_the_models_schema(fresh_database_url, tmp_path):
    """A model changed without a migration (or a migration that differs from the models)
    fails here."""
    store = open_store(fresh_database_url, tmp_path)
    store.upgrade()
    with store.engine.connect() as connection:
        differences = compare_metadata(
            MigrationContext.configure(connection, opts={"compare_type": True}), Base.metadata
        )
    store.close()
    assert differences == []


def test_a_baseline_database_with_rows_in_every_table_upgrades_keeping_every_row(
    fresh_database_url, tmp_path
):
    at_revision(fresh_database_url, BASELINE, BASELINE_ROWS)
    before = table_rows(fresh_database_url)
    assert set(before) == {t.name for t in Base.metadata.sorted_tables}
    assert all(before[name] for name in before), "a table without rows proves nothing"
    store = open_store(fresh_database_url, tmp_path, rig_id="rig-a")
    outcome = store.upgrade()
    assert (outcome.before, outcome.after) == (BASELINE, head_revision())
    after = table_rows(fresh_database_url)
    owned = ("blind_sessions", "recordings", "safety_events", "calibrations")
    for name, rows in before.items():
        same_rows(rows, after[name], {"rig_id": "rig-a"} if name in owned else {})
    # The upgraded rows are the store's: its queries find this rig's running session.
    assert store.running_blind_session() == 1
    assert store.interrupt_running_trials() == 1
    assert [e.id for e in store.list_safety_events()] == [2, 1]
    store.close()
    if outcome.backup is not None:  # SQLite: the file as it was, named by revision
        assert BASELINE in outcome.backup.name
        assert table_rows(f"sqlite:///{outcome.backup}") == before


def test_a_database_from_before_migrations_is_adopted(fresh_database_url, tmp_path):
    at_revision(fresh_database_url, BASELINE, BASELINE_ROWS)
    before_migrations(fresh_database_url)  # no revision recorded, as versions before 17
    before = table_rows(fresh_database_url)
    store = open_store(fresh_database_url, tmp_path)
    assert store.upgrade().before is None
    assert current_revision(store.engine) == head_revision()
    after = table_rows(fresh_database_url)
    assert [row["id"] for row in after["subjects"]] == [row["id"] for row in before["subjects"]]
    assert len(after["trials"]) == len(before["trials"])
    store.close()


def test_an_empty_database_gets_the_whole_schema_and_no_backup(fresh_database_url, tmp_path):
    store = open_store(fresh_database_url, tmp_path)
    outcome = store.upgrade()
    assert (outcome.before, outcome.after, outcome.backup) == (None, head_revision(), None)
    assert store.upgrade().changed is False  # the next start has nothing to do
    assert store.add_subject("S01", 70.0, 1.7).id == 1
    store.close()


KILLED_UPGRADE = """
import os, signal, sys
from sqlalchemy import event
from app.server.persistence import Store

store = Store(sys.argv[1], data_dir=sys.argv[2], rig_id="rig-a")
seen = []

@event.listens_for(store.engine, "before_cursor_execute")
def _kill_midway(conn, cursor, statement, parameters, context, executemany):
    if "rig_id" in statement:
        seen.append(statement)
        if len(seen) == 5:  # some tables changed, others not yet
            os.kill(os.getpid(), signal.SIGKILL)

store.upgrade()
"""


def test_an_upgrade_killed_midway_leaves_a_database_the_next_start_upgrades(
    fresh_database_url, tmp_path
):
    at_revision(fresh_database_url, BASELINE, BASELINE_ROWS)
    before = table_rows(fresh_database_url)
    killed = subprocess.run(
        [sys.executable, "-c", KILLED_UPGRADE, fresh_database_url, str(tmp_path / "data")],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    # The upgrade was one transaction: nothing of it was kept.
    assert table_rows(fresh_database_url) == before
    store = open_store(fresh_database_url, tmp_path)
    assert store.upgrade().before == BASELINE
    assert current_revision(store.engine) == head_revision()
    store.close()
    after = table_rows(fresh_database_url)
    assert {name: len(rows) for name, rows in after.items()} == {
        name: len(rows) for name, rows in before.items()
    }


def test_a_failing_upgrade_is_rolled_back_and_says_so(fresh_database_url, tmp_path):
    at_revision(fresh_database_url, BASELINE, BASELINE_ROWS)
    before = table_rows(fresh_database_url)
    store = open_store(fresh_database_url, tmp_path)

    @event.listens_for(store.engine, "before_cursor_execute")
    def _fail_midway(conn, cursor, statement, *args):
        if statement.startswith("CREATE INDEX ix_recordings_rig_id"):
            raise RuntimeError("disk gone")

    with pytest.raises(SchemaError, match=f"{BASELINE} to {head_revision()} failed") as raised:
        store.upgrade()
    event.remove(store.engine, "before_cursor_execute", _fail_midway)
    if store.engine.dialect.name == "sqlite":
        assert "restored from" in str(raised.value) and "backups" in str(raised.value)
    else:
        assert "rolled back" in str(raised.value)
    store.close()
    assert table_rows(fresh_database_url) == before
    reopened = open_store(fresh_database_url, tmp_path)
    assert reopened.upgrade().after == head_revision()  # the next start succeeds
    reopened.close()


def test_a_database_newer_than_the_software_is_refused_naming_both_revisions(
    fresh_database_url, tmp_path
):
    store = open_store(fresh_database_url, tmp_path)
    store.upgrade()
    with store.engine.begin() as connection:
        connection.execute(text("UPDATE alembic_version SET version_num = '0099_future'"))
    with pytest.raises(SchemaError, match="0099_future") as raised:
        store.upgrade()
    assert head_revision() in str(raised.value) and "newer version" in str(raised.value)
    store.close()


def test_serve_refuses_a_newer_database_and_says_why(tmp_path):
    data_dir = tmp_path / "data"
    store = Store(data_dir=data_dir)
    store.upgrade()
    with store.engine.begin() as connection:
        connection.execute(text("UPDATE alembic_version SET version_num = '0099_future'"))
    store.close()
    served = exoworlds("serve", "--data-dir", str(data_dir), "--no-viewer", "--port", "0")
    assert served.returncode == 2
    assert "0099_future" in served.stderr and head_revision() in served.stderr


def test_the_db_command_tells_upgrades_and_backs_up(tmp_path):
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    at_revision(default_url(data_dir), BASELINE, BASELINE_ROWS)
    current = exoworlds("db", "current", "--data-dir", str(data_dir))
    assert current.returncode == 0, current.stderr
    assert BASELINE in current.stdout and f"head {head_revision()}" in current.stdout
    listed = exoworlds("db", "history")
    assert [line.split()[0] for line in listed.stdout.splitlines()] == [r.id for r in history()]
    backed = exoworlds("db", "backup", "--data-dir", str(data_dir))
    assert backed.returncode == 0, backed.stderr
    copies = list((data_dir / "backups").glob(f"exoworlds-{BASELINE}-*.db"))
    assert len(copies) == 1 and str(copies[0]) in backed.stdout
    upgraded = exoworlds("db", "upgrade", "--data-dir", str(data_dir), "--rig-id", "rig-b")
    assert upgraded.returncode == 0, upgraded.stderr
    assert f"{BASELINE} -> {head_revision()}" in upgraded.stdout
    store = Store(data_dir=data_dir, rig_id="rig-b")
    assert store.running_blind_session() == 1  # the rig that upgraded owns what was there
    assert inspect(store.engine).has_table("alembic_version")
    store.close()
    again = exoworlds("db", "upgrade", "--data-dir", str(data_dir))
    assert again.returncode == 0 and "already at" in again.stdout
