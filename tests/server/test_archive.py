"""Tests for app.server.persistence.archive: real databases filled through the Store, no mocks.

The round trip exports a database holding rows in every table, awkward values among them,
imports the archive into an empty database and compares every row of every table and every
recording's bytes.
"""

import csv
import hashlib
import io
import json
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

import pytest
from sqlalchemy import Engine, func, inspect, make_url, select, text

from app.server.persistence import ConflictError, RecordingSetup, Store
from app.server.persistence.archive import (
    COLUMN_DESCRIPTIONS,
    CSV_CONVENTIONS,
    ArchiveError,
    export_archive,
    import_archive,
)
from app.server.persistence.base import default_url
from app.server.persistence.models import Base
from app.server.persistence.schema import head_revision
from app.server.persistence.sessions import BLEND_TIME_S
from exo_core.rig.safety import SafetyEvent, SafetyState
from tests.support import exoworlds

SEED_128_BITS = 2**128 - 1
# Every character a CSV field can trip over: separator, quotes, both line ends, non-ASCII.
AWKWARD_NOTES = 'Ünïcødé 日本語 — "quoted", a comma,\nsecond line\r\nthird line; NA'
TINY = 5e-324  # the smallest subnormal double
HUGE = 1.7976931348623157e308  # the largest finite double
CALIBRATION_RESULT = {"x1": {"value": 0.1 + 0.2, "ci95": [0.25, 0.35]}, "note": "fit, «ok»"}
REVISION = head_revision()  # where upgrade() puts both databases


@contextmanager
def empty_store(url: str, data_dir: Path) -> Iterator[Store]:
    """A store on an empty database with its schema made (at schema revision REVISION)."""
    store = Store(url, data_dir=data_dir)
    try:
        store.upgrade()
        yield store
    finally:
        store.close()


def fill(store: Store) -> None:
    """Rows in every table, through the Store as the console makes them."""
    quiet = store.add_subject("S01", 70.0 + 0.1, 1.78)  # notes "" (the default)
    awkward = store.add_subject("S-02_b", 20.0, 2.3, AWKWARD_NOTES)
    store.update_subject(quiet.id, notes="NULL", height_m=1.7800000000000002, reason='typo, "x"')
    honey = store.add_world("Thick honey (40 °C)", 9.81, 1400.0, 1e-6)
    store.add_world("Crème, brûlée", 0.0, 0.0, 1e5)
    calibration = store.add_calibration(
        awkward.id,
        body_mass_kg=20.0,
        height_m=2.3,
        residual_nm=(TINY, HUGE),
        duration_s=-0.0,
        result=CALIBRATION_RESULT,
        estimate={"m1_kg": 7.25},
        friction={"coulomb_nm": [0.1, 0.2], "viscous_nm_s_rad": [0.01, 0.02]},
        replaced={},
    )
    worlds = ("water", "honey", honey.slug)
    session = store.create_blind_session(
        awkward.id,
        worlds,
        repeats=1,
        seed=SEED_128_BITS,
        reveal="at_end",
        trial_duration_s=30.0,
        reproducible=True,
        operator_blind=True,
        intensities={"water": 0.0, "honey": 1.0, honey.slug: 0.1 + 0.2},
        walking_speed_m_s=1.2345678901234567,
        body_weight_support=0.3,
        min_exposure_s=BLEND_TIME_S,
        calibration_id=calibration.id,
    )
    trials = session.trials
    store.start_trial(session.id, calibration_id=calibration.id)
    store.end_trial(session.id, 0)
    store.record_guess(session.id, 0, trials[1].world)
    store.correct_guess(session.id, 0, trials[0].world)
    store.start_trial(session.id)
    store.interrupt_trial(session.id, 1, 'the e-stop, "pressed", was engaged')
    for n in (2, 3):  # the last presents trial 1's world again
        store.start_trial(session.id)
        store.end_trial(session.id, n)
        store.record_guess(session.id, n, "water")
    store.set_session_dose(session.id, {"walking_time_s": 120.5, "strides": 99, "partial": False})
    store.delete_world(honey.slug)  # a finished session used it: deleted_at is set
    pending = store.create_blind_session(
        quiet.id, ("moon", "mars"), repeats=2, seed=7, reveal="after_each", trial_duration_s=1.0
    )
    store.abort_session(pending.id)

    recording, _ = store.start_recording_with_setup(
        'walk, "honey"',
        1000.0,
        RecordingSetup(
            subject_id=awkward.id,
            world="honey",
            intensity=1.0,
            walking_speed_m_s=HUGE,
            body_weight_support=0.0,
            world_sealed=True,
            software_version="0.1.0+local",
        ),
    )
    store.finish_recording(recording.id, 3, lost_samples=1, stopped_samples=2)
    running = store.start_recording("still running", TINY)  # setup and end all NULL
    store.recording_path(recording.id).write_bytes('t_s,tau\r\n0.0,1e-300\r\nü,""\n'.encode())
    store.sealed_path(recording.id).write_bytes(b"world\nhoney")  # no final line end
    store.recording_path(running.id).write_bytes(b"")

    store.add_safety_events(
        [
            SafetyEvent(TINY, "transition", SafetyState.IDLE, SafetyState.ACTIVE, None, "activate"),
            (-0.0, datetime(2000, 1, 1, tzinfo=UTC), "limit", "active", "active", "knee", ""),
            (
                HUGE,
                datetime(2038, 1, 19, 3, 14, 8, 999999, UTC),
                "fault",
                "active",
                "fault",
                "hip",
                'torque, "spike"\nnext',
            ),
        ]
    )


def exact(value):
    """A value as compared: floats by their bits (-0.0 is not 0.0), times with their zone,
    booleans apart from integers, NULL apart from ""."""
    if isinstance(value, float):
        return ("float", value.hex())
    if isinstance(value, datetime):
        return ("time", value.isoformat())
    return (type(value).__name__, value)


def snapshot(engine: Engine) -> dict[str, list[tuple]]:
    """Every row of every table, ordered by primary key, as compared exactly."""
    with engine.connect() as connection:
        return {
            table.name: [
                tuple(map(exact, row))
                for row in connection.execute(select(table).order_by(*table.primary_key.columns))
            ]
            for table in Base.metadata.sorted_tables
        }


def recordings_of(data_dir: Path) -> dict[str, bytes]:
    return {path.name: path.read_bytes() for path in sorted((data_dir / "recordings").iterdir())}


def set_revision(engine: Engine, revision: str | None) -> None:
    """Put the database's schema revision (Alembic's table) at ``revision``; None: none."""
    with engine.begin() as connection:
        if inspect(connection).has_table("alembic_version"):
            connection.execute(text("DROP TABLE alembic_version"))
        if revision is not None:
            connection.execute(text("CREATE TABLE alembic_version (version_num VARCHAR(32))"))
            connection.execute(text("INSERT INTO alembic_version VALUES (:r)"), {"r": revision})


def members(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as archive:
        return {name: archive.read(name) for name in archive.namelist()}


def rewrite(path: Path, changed: dict[str, bytes | None]) -> Path:
    """A copy of the archive with members replaced (None: left out)."""
    contents = {**members(path), **changed}
    altered = path.with_name(f"altered-{path.name}")
    with zipfile.ZipFile(altered, "w") as archive:
        for name, content in contents.items():
            if content is not None:
                archive.writestr(name, content)
    return altered


def with_manifest(path: Path, change) -> Path:
    manifest = json.loads(members(path)["manifest.json"])
    change(manifest)
    return rewrite(path, {"manifest.json": json.dumps(manifest).encode()})


def with_table(path: Path, name: str, content: bytes) -> Path:
    """A copy of the archive with table ``name``'s CSV replaced and its checksum to match:
    an archive whose content, not its integrity, is wrong."""
    manifest = json.loads(members(path)["manifest.json"])
    manifest["tables"][name]["sha256"] = hashlib.sha256(content).hexdigest()
    return rewrite(
        path, {f"tables/{name}.csv": content, "manifest.json": json.dumps(manifest).encode()}
    )


def row_count(engine: Engine) -> int:
    with engine.connect() as connection:
        return sum(
            connection.scalar(select(func.count()).select_from(table))
            for table in Base.metadata.sorted_tables
        )


@pytest.fixture
def source(fresh_database_url, tmp_path) -> Iterator[Store]:
    """A filled store, on SQLite and on PostgreSQL."""
    with empty_store(fresh_database_url, tmp_path / "data") as store:
        fill(store)
        yield store


@pytest.fixture
def archive(source, tmp_path) -> Path:
    out = tmp_path / "out" / "study.zip"
    out.parent.mkdir()
    export_archive(source.engine, source.data_dir, out)
    return out


@pytest.fixture
def target(fresh_database_url, request, tmp_path) -> Iterator[Store]:
    """An empty store on the source's backend, with a database and data directory of its own."""
    data_dir = tmp_path / "target"
    data_dir.mkdir()
    if make_url(fresh_database_url).get_backend_name() == "sqlite":
        with empty_store(default_url(data_dir), data_dir) as store:
            yield store
        return
    with (
        request.getfixturevalue("postgres_cluster").new_database() as url,
        empty_store(url, data_dir) as store,
    ):
        yield store


# --- the data dictionary --------------------------------------------------------------


def test_every_column_is_described_and_every_description_names_a_column():
    columns = {(t.name, c.name) for t in Base.metadata.sorted_tables for c in t.columns}
    assert sorted(columns - COLUMN_DESCRIPTIONS.keys()) == [], "describe these in archive.py"
    assert sorted(COLUMN_DESCRIPTIONS.keys() - columns) == [], "these name no column"
    for (table, column), (unit, meaning) in COLUMN_DESCRIPTIONS.items():
        assert unit and meaning.strip(), f"{table}.{column}"


# --- the round trip -------------------------------------------------------------------


def test_round_trip_reproduces_every_row_and_recording(source, archive, target):
    before = snapshot(source.engine)
    assert all(before.values()), "fill() must put rows in every table"

    summary = import_archive(target.engine, target.data_dir, archive)

    assert snapshot(target.engine) == before
    assert recordings_of(target.data_dir) == recordings_of(source.data_dir)
    assert summary.rows == {name: len(rows) for name, rows in before.items()}
    assert summary.recordings == 3 and summary.schema_revision == REVISION
    # Every awkward value came back as the store reads it.
    awkward = target.list_subjects()[1]
    assert awkward.notes == AWKWARD_NOTES and target.list_subjects()[0].notes == "NULL"
    assert target.get_blind_session(1).seed == SEED_128_BITS
    assert target.get_calibration(1).result == CALIBRATION_RESULT
    # The ids the import inserted are taken: the next ones follow them.
    assert target.add_subject("S03", 70.0, 1.7).id == 3
    assert target.start_recording("next", 100.0).id == 3


def test_a_url_opens_the_database_as_the_store_does(source, tmp_path, target):
    url = source.engine.url.render_as_string(hide_password=False)
    out = tmp_path / "by-url.zip"
    exported = export_archive(url, source.data_dir, out)
    imported = import_archive(
        target.engine.url.render_as_string(hide_password=False), target.data_dir, out
    )
    assert snapshot(target.engine) == snapshot(source.engine)
    assert imported.rows == exported.rows


def test_the_summary_prints_every_table(archive, source):
    summary = export_archive(source.engine, source.data_dir, archive)
    printed = str(summary)
    assert str(archive) in printed and "3 recording files" in printed
    assert f"schema revision {REVISION}" in printed
    for table in Base.metadata.sorted_tables:
        assert f"{table.name} " in printed


# --- what the archive holds -----------------------------------------------------------


def test_manifest_lists_versions_revision_and_every_checksum(archive):
    contents = members(archive)
    manifest = json.loads(contents["manifest.json"])
    assert manifest["format_version"] == 1
    assert manifest["software_version"] == metadata.version("exoworlds")
    assert datetime.fromisoformat(manifest["created_at"]).utcoffset().total_seconds() == 0
    assert manifest["schema_revision"] == REVISION
    assert manifest["csv"] == CSV_CONVENTIONS
    names = [table.name for table in Base.metadata.sorted_tables]
    assert list(manifest["tables"]) == names  # dependency order
    for name, entry in manifest["tables"].items():
        content = contents[f"tables/{name}.csv"]
        assert entry["sha256"] == hashlib.sha256(content).hexdigest()
        assert entry["rows"] == len(list(csv.reader(io.StringIO(content.decode())))) - 1
    assert sorted(manifest["recordings"]) == [
        "recordings/1.csv",
        "recordings/1.sealed.csv",
        "recordings/2.csv",
    ]
    for member, entry in manifest["recordings"].items():
        assert entry["sha256"] == hashlib.sha256(contents[member]).hexdigest()
    dictionary = contents["data_dictionary.csv"]
    assert manifest["documents"]["data_dictionary.csv"]["sha256"] == (
        hashlib.sha256(dictionary).hexdigest()
    )
    assert "tables/alembic_version.csv" not in contents  # the revision is in the manifest


def test_a_database_without_a_revision_exports_null(source, tmp_path):
    set_revision(source.engine, None)
    out = tmp_path / "unversioned.zip"
    assert export_archive(source.engine, source.data_dir, out).schema_revision is None
    assert json.loads(members(out)["manifest.json"])["schema_revision"] is None


def test_csv_keeps_null_apart_from_the_empty_string_and_writes_values_in_full(archive):
    contents = members(archive)
    subjects = contents["tables/subjects.csv"].decode()
    header, quiet, *_ = subjects.split("\r\n")
    assert header == "id,code,body_mass_kg,height_m,notes,created_at"
    # The text "NULL" is text: only an empty field without quotes is NULL.
    assert quiet.startswith(f"1,S01,{70.0 + 0.1!r},1.7800000000000002,NULL,")
    assert quiet.endswith("+00:00")
    recordings = list(csv.DictReader(io.StringIO(contents["tables/recordings.csv"].decode())))
    running = contents["tables/recordings.csv"].decode().split("\r\n")[2]
    assert ",,," in running  # NULLs: empty fields without quotes
    assert recordings[0]["walking_speed_m_s"] == repr(1.7976931348623157e308)
    assert recordings[0]["world_sealed"] == "true" and recordings[1]["world_sealed"] == "false"
    assert recordings[1]["sample_rate_hz"] == "5e-324"
    changes = list(csv.DictReader(io.StringIO(contents["tables/subject_changes.csv"].decode())))
    assert {change["old_value"] for change in changes} == {"", "1.78"}
    assert ',"",' in contents["tables/subject_changes.csv"].decode()  # notes were ""
    sessions = list(csv.DictReader(io.StringIO(contents["tables/blind_sessions.csv"].decode())))
    assert sessions[0]["schedule_seed"] == str(SEED_128_BITS)
    assert sessions[1]["intensities_json"] == ""  # NULL, read by a plain reader as empty
    # Python's csv module, as a statistician's tool would, reads the awkward notes whole.
    read = list(csv.DictReader(io.StringIO(subjects, newline="")))
    assert read[1]["notes"] == AWKWARD_NOTES


def test_data_dictionary_describes_every_column(archive):
    dictionary = members(archive)["data_dictionary.csv"].decode()
    rows = list(csv.DictReader(io.StringIO(dictionary)))
    assert list(rows[0]) == [
        "table",
        "column",
        "sql_type",
        "nullable",
        "written_as",
        "unit",
        "meaning",
    ]
    described = {(row["table"], row["column"]): row for row in rows}
    assert described.keys() == COLUMN_DESCRIPTIONS.keys()
    mass = described[("subjects", "body_mass_kg")]
    assert (mass["unit"], mass["nullable"]) == ("kg", "no")
    assert described[("trials", "guess")]["nullable"] == "yes"
    assert "+00:00" in described[("trials", "started_at")]["written_as"]


# --- refusals -------------------------------------------------------------------------


def test_import_refuses_a_database_with_rows(source, archive, tmp_path):
    rows = row_count(source.engine)
    with pytest.raises(ConflictError, match=r"table \w+ has rows; import only into an empty"):
        import_archive(source.engine, tmp_path / "elsewhere", archive)
    assert row_count(source.engine) == rows
    assert not (tmp_path / "elsewhere" / "recordings").exists()


def test_import_refuses_another_schema_revision(archive, target):
    set_revision(target.engine, "9999_newer")
    with pytest.raises(ConflictError, match=rf"{REVISION}.*9999_newer.*upgrade"):
        import_archive(target.engine, target.data_dir, archive)
    assert row_count(target.engine) == 0


def test_import_takes_an_archive_of_unknown_revision(archive, target):
    unversioned = with_manifest(archive, lambda m: m.update(schema_revision=None))
    assert import_archive(target.engine, target.data_dir, unversioned).schema_revision is None
    assert row_count(target.engine) > 0


def test_import_refuses_an_altered_table_before_inserting_anything(archive, target):
    subjects = members(archive)["tables/subjects.csv"].replace(b"S01", b"S99")
    with pytest.raises(ArchiveError, match=r"tables/subjects.csv does not match its SHA-256"):
        import_archive(
            target.engine, target.data_dir, rewrite(archive, {"tables/subjects.csv": subjects})
        )
    assert row_count(target.engine) == 0
    assert recordings_of(target.data_dir) == {}


def test_import_refuses_an_altered_recording(archive, target):
    altered = rewrite(archive, {"recordings/1.sealed.csv": b"world\nwater"})
    with pytest.raises(ArchiveError, match=r"recordings/1.sealed.csv does not match"):
        import_archive(target.engine, target.data_dir, altered)
    assert row_count(target.engine) == 0
    assert recordings_of(target.data_dir) == {}


def test_import_refuses_to_overwrite_a_recording(archive, target):
    (target.data_dir / "recordings" / "2.csv").write_bytes(b"kept")
    with pytest.raises(
        ConflictError, match=r"recordings already holds 2.csv; import into a data directory without"
    ):
        import_archive(target.engine, target.data_dir, archive)
    assert row_count(target.engine) == 0
    assert recordings_of(target.data_dir) == {"2.csv": b"kept"}


def test_a_failed_import_leaves_no_rows_and_no_recordings(archive, target):
    # A trial whose session is not in the archive: the insert fails at its foreign key,
    # after the recordings were copied.
    trials = members(archive)["tables/trials.csv"].decode().split("\r\n")
    trials[1] = "99" + trials[1][trials[1].index(",") :]
    altered = with_table(archive, "trials", "\r\n".join(trials).encode())
    with pytest.raises(
        ArchiveError, match=r"(?i)tables/trials.csv does not fit the database's .*foreign key"
    ):
        import_archive(target.engine, target.data_dir, altered)
    assert row_count(target.engine) == 0
    assert recordings_of(target.data_dir) == {}


def test_import_refuses_what_is_not_an_archive(tmp_path, target, archive):
    text_file = tmp_path / "notes.zip"
    text_file.write_text("id,code\n1,S01\n")
    with pytest.raises(ArchiveError, match=r"notes.zip is not a ZIP file"):
        import_archive(target.engine, target.data_dir, text_file)
    with pytest.raises(ArchiveError, match=r"has no manifest.json"):
        import_archive(target.engine, target.data_dir, rewrite(archive, {"manifest.json": None}))
    newer = with_manifest(archive, lambda m: m.update(format_version=2))
    with pytest.raises(ArchiveError, match=r"archive format 2; this software reads format 1"):
        import_archive(target.engine, target.data_dir, newer)


@pytest.mark.parametrize(
    ("member", "message"),
    [
        ("tables/trials.csv", r"lacks the members \['tables/trials.csv'\]"),
        ("recordings/2.csv", r"lacks the members \['recordings/2.csv'\]"),
        ("data_dictionary.csv", r"lacks the members \['data_dictionary.csv'\]"),
    ],
)
def test_import_refuses_an_archive_missing_a_member(archive, target, member, message):
    with pytest.raises(ArchiveError, match=message):
        import_archive(target.engine, target.data_dir, rewrite(archive, {member: None}))


def test_import_refuses_members_and_tables_the_manifest_does_not_know(archive, target):
    with pytest.raises(ArchiveError, match=r"members \['extra.txt'\] that manifest.json omits"):
        import_archive(target.engine, target.data_dir, rewrite(archive, {"extra.txt": b"x"}))

    def add_table(manifest):
        manifest["tables"]["rigs"] = {"file": "tables/rigs.csv", "rows": 0, "sha256": ""}

    with pytest.raises(ArchiveError, match=r"tables \['rigs'\] that this software's schema"):
        import_archive(target.engine, target.data_dir, with_manifest(archive, add_table))

    def escape(manifest):
        manifest["recordings"]["recordings/../exoworlds.csv"] = {"sha256": ""}

    with pytest.raises(ArchiveError, match=r"are not recordings' file names"):
        import_archive(target.engine, target.data_dir, with_manifest(archive, escape))


def test_import_refuses_a_table_with_unknown_columns(archive, target):
    """An archive of a newer schema: a column this software does not have."""
    lines = members(archive)["tables/worlds.csv"].decode().split("\r\n")
    widened = "\r\n".join(
        [lines[0] + ",altitude_m", *(line + ",8848.0" for line in lines[1:-1]), ""]
    )
    altered = with_table(archive, "worlds", widened.encode())
    with pytest.raises(ArchiveError, match=r"columns \['altitude_m'\] that the table worlds"):
        import_archive(target.engine, target.data_dir, altered)


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (b"nine", r"row 1, column g_m_s2: 'nine' is not Python's repr"),
        (b"9,81", r"row 1 has \d+ fields, its header \d+"),
        (b'9.81"', r"""row 1 has '"' where a comma or the line's end \(CRLF\) belongs"""),
    ],
)
def test_import_refuses_a_value_it_cannot_read(archive, target, value, message):
    worlds = members(archive)["tables/worlds.csv"].replace(b"9.81", value)
    altered = with_table(archive, "worlds", worlds)
    with pytest.raises(ArchiveError, match=message):
        import_archive(target.engine, target.data_dir, altered)
    assert row_count(target.engine) == 0


def test_a_failed_export_leaves_no_archive(tmp_path):
    unmade = Store(data_dir=tmp_path / "unmade")  # no schema: upgrade() never ran
    out = tmp_path / "out.zip"
    with pytest.raises(ArchiveError, match=r"the database lacks .*subjects.*upgrade"):
        export_archive(unmade.engine, unmade.data_dir, out)
    unmade.close()
    assert sorted(path.name for path in tmp_path.iterdir()) == ["unmade"]


# --- the command line -----------------------------------------------------------------


def test_db_export_then_import_into_a_fresh_data_dir_reproduces_every_row(tmp_path):
    source_dir, target_dir = tmp_path / "clinic", tmp_path / "archive-check"
    with empty_store(None, source_dir) as store:
        fill(store)
        before, recordings = snapshot(store.engine), recordings_of(source_dir)
    out = tmp_path / "study.zip"
    exported = exoworlds("db", "export", "--data-dir", str(source_dir), "--out", str(out))
    assert exported.returncode == 0, exported.stderr
    assert "22 rows in 8 tables, 3 recording files" in exported.stdout
    again = exoworlds("db", "export", "--data-dir", str(source_dir), "--out", str(out))
    assert again.returncode == 2 and "exists" in again.stderr  # never over an archive
    imported = exoworlds("db", "import", str(out), "--data-dir", str(target_dir))
    assert imported.returncode == 0, imported.stderr
    with empty_store(None, target_dir) as store:
        assert snapshot(store.engine) == before
    assert recordings_of(target_dir) == recordings
    twice = exoworlds("db", "import", str(out), "--data-dir", str(target_dir))
    assert twice.returncode == 2 and "already holds" in twice.stderr  # never over data
