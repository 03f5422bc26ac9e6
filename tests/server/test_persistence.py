"""Tests for app.server.persistence: real databases, no mocks.

Every test that takes the ``store`` fixture runs on SQLite and on PostgreSQL (an empty
database of its own each time, tests/conftest.py). Those on ``sqlite_store`` are about
SQLite itself: its pragmas, its file and what it keeps in it.
"""

import dataclasses
import math
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from sqlalchemy import event, insert, text
from sqlalchemy.exc import IntegrityError

from app.server.persistence import (
    BlindSessionRecord,
    ConflictError,
    NotFoundError,
    Store,
    TrialRecord,
    default_url,
)
from app.server.persistence.models import Base, Trial
from exo_core.errors import ParameterError, ParameterErrors
from exo_core.model.environments import Environment
from exo_core.rig.safety import SafetyEvent, SafetyState
from exo_core.study.blind import DEFAULT_WORLDS, make_schedule, score
from tests.server.schema_support import before_migrations

REPO = Path(__file__).resolve().parents[2]


def url_of(store: Store) -> str:
    return store.engine.url.render_as_string(hide_password=False)


@pytest.fixture
def store(fresh_database_url, tmp_path):
    opened = Store(fresh_database_url, data_dir=tmp_path / "data")
    opened.upgrade()
    yield opened
    opened.close()


@pytest.fixture
def sqlite_store(tmp_path):
    opened = Store(data_dir=tmp_path / "data")
    opened.upgrade()
    yield opened
    opened.close()


@pytest.fixture
def subject(store):
    return store.add_subject("S01", 72.5, 1.78, "right leg")


def new_session(store, subject_id, worlds=DEFAULT_WORLDS, **overrides):
    options = {"repeats": 1, "seed": 7, "reveal": "at_end", "trial_duration_s": 30.0}
    options.update(overrides)
    return store.create_blind_session(subject_id, worlds, **options)


def is_utc(moment):
    return moment.tzinfo is not None and moment.utcoffset() == timedelta(0)


# --- engine and connection settings -----------------------------------------------


def test_sqlite_connections_use_wal_foreign_keys_and_full_sync(sqlite_store):
    with sqlite_store.engine.connect() as connection:
        assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert connection.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL


def test_sqlite_enforces_foreign_keys(sqlite_store):
    with pytest.raises(IntegrityError), sqlite_store.engine.begin() as connection:
        connection.execute(
            insert(Trial.__table__).values(session_id=999, n=0, world="water", status="pending")
        )


def test_default_database_is_a_file_in_the_data_dir(tmp_path):
    data_dir = tmp_path / "nested" / "data"
    opened = Store(data_dir=data_dir)
    opened.upgrade()
    opened.add_subject("S01", 70, 1.7)
    opened.close()
    assert (data_dir / "exoworlds.db").is_file()
    assert (data_dir / "recordings").is_dir()
    assert Store(data_dir=data_dir).list_subjects()[0].code == "S01"


def test_upgrade_keeps_existing_rows(store, subject):
    store.upgrade()
    assert store.list_subjects() == [subject]


# --- subjects ---------------------------------------------------------------------


def test_subject_round_trip(store):
    first = store.add_subject("S01", 72.5, 1.78, "  right leg  ")
    second = store.add_subject("p-2_b", 20, 2.3)

    assert (first.code, first.body_mass_kg, first.height_m, first.notes) == (
        "S01",
        72.5,
        1.78,
        "right leg",
    )
    assert is_utc(first.created_at)
    assert isinstance(second.body_mass_kg, float) and second.notes == ""
    # Equality after a fresh read also checks that times come back aware, to the microsecond.
    assert store.get_subject(first.id) == first
    assert store.list_subjects() == [first, second]
    assert store.get_subject(first.id + 100) is None


def test_subject_bounds_are_inclusive(store):
    store.add_subject("a" * 32, 250, 1.0, "n" * 2000)
    store.add_subject("b", 20.0, 2.3)
    assert len(store.list_subjects()) == 2


@pytest.mark.parametrize(
    ("changes", "field", "fragment"),
    [
        ({"code": ""}, "code", "1 to 32 characters"),
        ({"code": "has space"}, "code", "1 to 32 characters"),
        ({"code": "x" * 33}, "code", "1 to 32 characters"),
        ({"code": 17}, "code", "1 to 32 characters"),
        ({"body_mass_kg": 19.9}, "body_mass_kg", "[20, 250] kg"),
        ({"body_mass_kg": 250.01}, "body_mass_kg", "[20, 250] kg"),
        ({"body_mass_kg": float("nan")}, "body_mass_kg", "[20, 250] kg"),
        ({"body_mass_kg": True}, "body_mass_kg", "[20, 250] kg"),
        ({"body_mass_kg": "70"}, "body_mass_kg", "[20, 250] kg"),
        ({"height_m": 0.99}, "height_m", "[1, 2.3] m"),
        ({"height_m": 2.31}, "height_m", "[1, 2.3] m"),
        ({"notes": "n" * 2001}, "notes", "0 to 2000 characters"),
        ({"notes": None}, "notes", "string"),
    ],
)
def test_invalid_subject_names_the_field_and_range(store, changes, field, fragment):
    arguments = {"code": "S01", "body_mass_kg": 70.0, "height_m": 1.75, "notes": ""}
    arguments.update(changes)
    with pytest.raises(ParameterError) as caught:
        store.add_subject(**arguments)
    assert caught.value.field == field
    assert fragment in str(caught.value) and str(caught.value).startswith(f"{field}: ")
    assert store.list_subjects() == []


def test_duplicate_subject_code_is_a_conflict(store, subject):
    with pytest.raises(ConflictError, match="'S01' is already taken"):
        store.add_subject("S01", 60, 1.6)
    assert store.list_subjects() == [subject]
    store.add_subject("s01", 60, 1.6)  # codes are compared exactly


# --- custom worlds ----------------------------------------------------------------


def test_world_round_trip_and_slug(store):
    world = store.add_world("  Thick Honey (40 °C)  ", 9.81, 1400.0, 2.5)
    explicit = store.add_world("Crème", 3.0, 1000, 1e-3, slug="my_world")

    assert world.slug == "thick_honey_40_c" and world.name == "Thick Honey (40 °C)"
    assert (world.g_m_s2, world.rho_kg_m3, world.mu_pa_s) == (9.81, 1400.0, 2.5)
    assert is_utc(world.created_at)
    assert world.to_environment() == Environment("thick_honey_40_c", world.name, 9.81, 1400, 2.5)
    assert explicit.slug == "my_world"
    assert store.add_world("Crème brûlée", 3, 1000, 1e-3).slug == "creme_brulee"
    assert store.get_world("thick_honey_40_c") == world
    assert [w.slug for w in store.list_worlds()] == ["thick_honey_40_c", "my_world", "creme_brulee"]
    assert store.get_world("water") is None  # presets are not stored
    assert store.get_world("nowhere") is None


@pytest.mark.parametrize(
    ("arguments", "field"),
    [
        (("Heavy", -1.0, 1000.0, 1.0), "g"),
        (("Heavy", 51.0, 1000.0, 1.0), "g"),
        (("Dense", 9.81, 3001.0, 1.0), "rho"),
        (("Inviscid", 9.81, 1000.0, 0.0), "mu"),
        (("Inviscid", 9.81, 1000.0, float("inf")), "mu"),
        (("", 9.81, 1000.0, 1.0), "name"),
        (("   ", 9.81, 1000.0, 1.0), "name"),
        (("!!!", 9.81, 1000.0, 1.0), "name"),
        (("x" * 61, 9.81, 1000.0, 1.0), "name"),
    ],
)
def test_invalid_world_names_the_field(store, arguments, field):
    with pytest.raises(ParameterError) as caught:
        store.add_world(*arguments)
    assert caught.value.field == field
    assert store.list_worlds() == []


@pytest.mark.parametrize("slug", ["Bad", "with space", "", "x" * 41, "dash-ed"])
def test_invalid_explicit_slug_is_refused(store, slug):
    with pytest.raises(ParameterError) as caught:
        store.add_world("Fine name", 9.81, 1000.0, 1.0, slug=slug)
    assert caught.value.field == "slug"


@pytest.mark.parametrize("name", ["Water", "olive oil", "The Earth", "MARS"])
def test_world_confused_with_a_preset_is_a_conflict(store, name):
    with pytest.raises(ConflictError, match="preset"):
        store.add_world(name, 9.81, 1000.0, 1.0)


def test_duplicate_world_slug_is_a_conflict(store):
    store.add_world("Thick honey", 9.81, 1400.0, 2.5)
    with pytest.raises(ConflictError, match="'thick_honey' is already taken"):
        store.add_world("thick   HONEY", 3.0, 900.0, 1.0)
    assert len(store.list_worlds()) == 1


def test_unused_world_is_deleted_and_its_slug_freed(store):
    store.add_world("Thick honey", 9.81, 1400.0, 2.5)
    assert store.delete_world("thick_honey") is True
    assert store.get_world("thick_honey") is None
    assert store.delete_world("thick_honey") is False
    assert store.add_world("Thick honey", 3.0, 1400.0, 2.5).g_m_s2 == 3.0


def test_preset_world_cannot_be_deleted(store):
    with pytest.raises(ConflictError, match="preset"):
        store.delete_world("water")


def test_world_in_an_unfinished_session_cannot_be_deleted(store, subject):
    store.add_world("Thick honey", 9.81, 1400.0, 2.5)
    # A session merely mentioning a longer slug that contains this one must not count.
    store.add_world("Thick honey two", 9.81, 1400.0, 2.5)
    other = new_session(store, subject.id, ["water", "thick_honey_two"])
    session = new_session(store, subject.id, ["water", "thick_honey"])

    with pytest.raises(ConflictError, match=rf"unfinished blind sessions \[{session.id}\]"):
        store.delete_world("thick_honey")
    store.start_trial(session.id)
    with pytest.raises(ConflictError):
        store.delete_world("thick_honey")
    assert store.get_world("thick_honey") is not None

    store.abort_session(session.id)
    assert store.delete_world("thick_honey") is True
    assert store.get_world("thick_honey") is None
    assert [w.slug for w in store.list_worlds()] == ["thick_honey_two"]
    # The finished session keeps its label, and the slug cannot be given a new meaning.
    assert store.get_blind_session(session.id).worlds == ("water", "thick_honey")
    with pytest.raises(ConflictError, match="stays reserved"):
        store.add_world("Thick honey", 3.0, 900.0, 1.0)
    with pytest.raises(ParameterError) as caught:
        new_session(store, subject.id, ["water", "thick_honey"])
    assert caught.value.field == "worlds"
    assert store.get_blind_session(other.id).status == "pending"


# --- blind sessions: creation -----------------------------------------------------


def test_create_session_stores_the_schedule_in_one_transaction(store, subject):
    store.add_world("Thick honey", 9.81, 1400.0, 2.5)
    worlds = ["water", "honey", "thick_honey", "moon"]
    commits = []

    def count(connection):
        commits.append(connection)

    event.listen(store.engine, "commit", count)
    try:
        session = new_session(store, subject.id, worlds, repeats=3, seed=11, guesser="virtual")
    finally:
        event.remove(store.engine, "commit", count)

    assert len(commits) == 1
    assert isinstance(session, BlindSessionRecord)
    assert session.worlds == tuple(worlds)
    assert (session.repeats, session.seed, session.reveal) == (3, 11, "at_end")
    assert (session.guesser, session.status, session.finished_at) == ("virtual", "pending", None)
    assert is_utc(session.created_at)
    assert [t.world for t in session.trials] == make_schedule(worlds, 3, 11)
    assert [t.n for t in session.trials] == list(range(12))
    assert {t.status for t in session.trials} == {"pending"}
    assert store.get_blind_session(session.id) == session


def test_session_defaults_to_a_human_guesser_and_keeps_a_128_bit_seed(store, subject):
    session = new_session(store, subject.id, seed=2**128 - 1, reveal="after_each")
    assert session.guesser == "human" and session.reveal == "after_each"
    assert store.get_blind_session(session.id).seed == 2**128 - 1
    assert session.reproducible is False
    assert new_session(store, subject.id, seed=5, reproducible=True).reproducible is True


def test_a_database_of_64_bit_seeds_is_moved_to_text_seeds_marked_reproducible(
    sqlite_store, tmp_path
):
    """Sessions stored before the seeds had 128 bits: their seeds carry over, and since
    a caller could have chosen any of them, each is marked reproducible (not blind)."""
    subject = sqlite_store.add_subject("S01", 70.0, 1.75, "")
    session = new_session(sqlite_store, subject.id, seed=2**63 - 1)
    database = tmp_path / "data" / "exoworlds.db"
    sqlite_store.close()
    before_migrations(default_url(tmp_path / "data"))
    with sqlite3.connect(database) as old:  # back to the earlier layout
        old.executescript(
            "ALTER TABLE blind_sessions ADD COLUMN seed BIGINT;"
            "UPDATE blind_sessions SET seed = CAST(schedule_seed AS INTEGER);"
            "ALTER TABLE blind_sessions DROP COLUMN schedule_seed;"
            "ALTER TABLE blind_sessions DROP COLUMN reproducible;"
        )
    reopened = Store(data_dir=tmp_path / "data")
    reopened.upgrade()
    moved = reopened.get_blind_session(session.id)
    assert moved.seed == 2**63 - 1 and moved.reproducible is True
    assert [t.world for t in moved.trials] == make_schedule(DEFAULT_WORLDS, 1, moved.seed)
    assert new_session(reopened, subject.id, seed=9).reproducible is False
    reopened.close()


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"subject_id": 999}, "subject_id"),
        ({"subject_id": "1"}, "subject_id"),
        ({"worlds": ["water"]}, "worlds"),
        ({"worlds": "water"}, "worlds"),
        ({"worlds": ["water", "water"]}, "worlds"),
        ({"worlds": ["water", "atlantis"]}, "worlds"),
        ({"repeats": 0}, "repeats"),
        ({"repeats": 51}, "repeats"),
        ({"seed": -1}, "seed"),
        ({"seed": 2**128}, "seed"),
        ({"reveal": "never"}, "reveal"),
        ({"trial_duration_s": 0.5}, "trial_duration_s"),
        ({"trial_duration_s": 601}, "trial_duration_s"),
        ({"guesser": "robot"}, "guesser"),
    ],
)
def test_invalid_session_names_the_field(store, subject, changes, field):
    arguments = {
        "subject_id": subject.id,
        "worlds": DEFAULT_WORLDS,
        "repeats": 1,
        "seed": 0,
        "reveal": "at_end",
        "trial_duration_s": 30.0,
    }
    arguments.update(changes)
    with pytest.raises(ParameterError) as caught:
        store.create_blind_session(**arguments)
    assert caught.value.field == field
    assert store.list_blind_sessions() == []


def test_list_sessions_newest_first_and_by_subject(store, subject):
    other = store.add_subject("S02", 60, 1.6)
    first = new_session(store, subject.id)
    second = new_session(store, other.id)
    third = new_session(store, subject.id, seed=8)

    assert [s.id for s in store.list_blind_sessions()] == [third.id, second.id, first.id]
    assert [s.id for s in store.list_blind_sessions(subject.id)] == [third.id, first.id]
    assert store.list_blind_sessions(other.id) == [second]
    assert store.get_blind_session(third.id + 1) is None


# --- blind sessions: the protocol -------------------------------------------------


def test_full_blinded_session_lifecycle(store, subject):
    session = new_session(store, subject.id, seed=3)
    schedule = make_schedule(DEFAULT_WORLDS, 1, 3)

    for n, true_world in enumerate(schedule):
        started = store.start_trial(session.id)
        assert isinstance(started, TrialRecord)
        assert (started.n, started.world, started.status) == (n, true_world, "running")
        assert is_utc(started.started_at) and started.guess is None
        with pytest.raises(ConflictError, match=f"trial {n} of session {session.id} is running"):
            store.start_trial(session.id)
        # Answers unlock when the presentation ends (no minimum exposure was set).
        with pytest.raises(ConflictError, match="answers unlock when it ends"):
            store.record_guess(session.id, n, true_world)
        ended = store.end_trial(session.id, n)
        assert (ended.status, ended.guess) == ("awaiting_guess", None)
        assert ended.exposure_s == (ended.ended_at - ended.started_at).total_seconds()
        assert ended.events == ()
        with pytest.raises(ConflictError, match="awaits its guess"):
            store.start_trial(session.id)
        with pytest.raises(ParameterError) as caught:
            store.record_guess(session.id, n, "atlantis")
        assert caught.value.field == "guess"

        guess = true_world if n < 6 else "jupiter"
        guessed = store.record_guess(session.id, n, guess)
        assert (guessed.status, guessed.guess, guessed.world) == ("guessed", guess, true_world)
        assert guessed.correct == (guess == true_world)
        assert guessed.started_at <= guessed.ended_at <= guessed.guessed_at
        with pytest.raises(ConflictError, match="already has a guess; it can be corrected once"):
            store.record_guess(session.id, n, guess)
        expected_status = "complete" if n == len(schedule) - 1 else "running"
        assert store.get_blind_session(session.id).status == expected_status

    finished = store.get_blind_session(session.id)
    assert finished.finished_at is not None and is_utc(finished.finished_at)
    assert [t.world for t in finished.trials] == schedule
    assert all(t.status == "guessed" for t in finished.trials)
    assert finished.active_trial is None
    with pytest.raises(ConflictError, match="complete"):
        store.start_trial(session.id)
    with pytest.raises(ConflictError, match="complete"):
        store.abort_session(session.id)


def test_trials_refuse_out_of_order_steps(store, subject):
    session = new_session(store, subject.id)
    with pytest.raises(ConflictError, match="is pending"):
        store.record_guess(session.id, 0, "water")
    with pytest.raises(ConflictError, match="only a running trial can be ended"):
        store.end_trial(session.id, 0)
    store.start_trial(session.id)
    store.end_trial(session.id, 0)
    with pytest.raises(ConflictError, match="is awaiting_guess"):
        store.end_trial(session.id, 0)
    with pytest.raises(ConflictError, match="is pending"):
        store.record_guess(session.id, 1, "water")
    assert store.get_blind_session(session.id).active_trial.n == 0


@pytest.mark.parametrize("n", [-1, 8, True, "0"])
def test_unknown_trial_is_not_found(store, subject, n):
    session = new_session(store, subject.id)
    with pytest.raises(NotFoundError, match="trials are 0 to 7"):
        store.record_guess(session.id, n, "water")


def test_unknown_session_is_not_found(store):
    for call in (
        lambda: store.start_trial(42),
        lambda: store.end_trial(42, 0),
        lambda: store.record_guess(42, 0, "water"),
        lambda: store.abort_session(42),
    ):
        with pytest.raises(NotFoundError, match="no blind session has id 42"):
            call()


def test_abort_interrupts_the_active_trial_and_closes_the_session(store, subject):
    session = new_session(store, subject.id)
    store.start_trial(session.id)
    store.end_trial(session.id, 0)
    store.record_guess(session.id, 0, "water")
    store.start_trial(session.id)

    aborted = store.abort_session(session.id)
    assert (aborted.status, aborted.trials[0].status) == ("aborted", "guessed")
    assert aborted.trials[1].status == "interrupted" and aborted.trials[1].ended_at is not None
    assert {t.status for t in aborted.trials[2:]} == {"pending"}
    assert store.abort_session(session.id) == aborted  # repeating it changes nothing
    with pytest.raises(ConflictError, match="aborted"):
        store.start_trial(session.id)
    with pytest.raises(ConflictError, match="aborted"):
        store.record_guess(session.id, 1, "water")


def test_concurrent_starts_start_exactly_one_trial(store, subject):
    session = new_session(store, subject.id)
    threads = 8
    barrier = threading.Barrier(threads)

    def attempt(_):
        barrier.wait()
        try:
            return store.start_trial(session.id)
        except ConflictError as error:
            return error

    with ThreadPoolExecutor(threads) as pool:
        results = list(pool.map(attempt, range(threads)))

    started = [r for r in results if isinstance(r, TrialRecord)]
    assert len(started) == 1 and started[0].n == 0
    assert sum(isinstance(r, ConflictError) for r in results) == threads - 1
    assert [t.status for t in store.get_blind_session(session.id).trials].count("running") == 1


def test_concurrent_guesses_record_exactly_one(store, subject):
    session = new_session(store, subject.id)
    store.start_trial(session.id)
    store.end_trial(session.id, 0)
    threads = 8
    barrier = threading.Barrier(threads)
    worlds = list(DEFAULT_WORLDS)

    def attempt(i):
        barrier.wait()
        try:
            return store.record_guess(session.id, 0, worlds[i])
        except ConflictError as error:
            return error

    with ThreadPoolExecutor(threads) as pool:
        results = list(pool.map(attempt, range(threads)))

    recorded = [r for r in results if isinstance(r, TrialRecord)]
    assert len(recorded) == 1
    assert store.get_blind_session(session.id).trials[0].guess == recorded[0].guess


# --- durability and crash recovery ------------------------------------------------


def test_guess_is_visible_to_a_second_store(store, subject):
    session = new_session(store, subject.id)
    store.start_trial(session.id)
    store.end_trial(session.id, 0)
    guessed = store.record_guess(session.id, 0, "honey")

    # The first store stays open: the guess must be committed, not merely cached by it.
    restarted = Store(url_of(store), data_dir=store.data_dir)
    try:
        assert restarted.get_blind_session(session.id).trials[0] == guessed
    finally:
        restarted.close()


_GUESS_THEN_DIE = """
import os, signal, sys
from app.server.persistence import Store
store = Store(sys.argv[1], data_dir=sys.argv[2])
store.record_guess(int(sys.argv[3]), 0, "honey")
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_guess_survives_the_process_being_killed_right_after(store, subject):
    session = new_session(store, subject.id)
    store.start_trial(session.id)
    store.end_trial(session.id, 0)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))

    arguments = [url_of(store), str(store.data_dir), str(session.id)]
    child = subprocess.run(
        [sys.executable, "-c", _GUESS_THEN_DIE, *arguments],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )

    assert child.returncode == -signal.SIGKILL, child.stderr
    restarted = Store(url_of(store), data_dir=store.data_dir)
    try:
        trial = restarted.get_blind_session(session.id).trials[0]
        assert (trial.status, trial.guess) == ("guessed", "honey")
    finally:
        restarted.close()


def test_recovery_interrupts_only_the_running_trial(store, subject):
    session = new_session(store, subject.id, seed=5)
    store.start_trial(session.id)
    store.end_trial(session.id, 0)
    store.record_guess(session.id, 0, "water")
    store.start_trial(session.id)
    store.end_trial(session.id, 1)
    store.record_guess(session.id, 1, "honey")
    store.start_trial(session.id)  # trial 2 is on the leg when the process dies
    other_subject = store.add_subject("S02", 60, 1.6)
    waiting = new_session(store, other_subject.id, ["water", "moon"])
    store.start_trial(waiting.id)
    store.end_trial(waiting.id, 0)  # presented in full, answer still to come
    before = store.get_blind_session(session.id)

    restarted = Store(url_of(store), data_dir=store.data_dir)
    try:
        assert restarted.interrupt_running_trials() == 1
        assert restarted.interrupt_running_trials() == 0
        after = restarted.get_blind_session(session.id)
        assert after.trials[:2] == before.trials[:2]
        assert after.trials[2] == dataclasses.replace(
            before.trials[2],
            status="interrupted",
            events=("interrupted: the server stopped uncleanly",),
        )
        assert after.trials[2].ended_at is None and after.trials[2].exposure_s is None
        assert after.trials[3:8] == before.trials[3:]
        # Its world comes again, at the end of its block (the only block here).
        again = after.trials[8]
        assert (again.n, again.world, again.status) == (8, before.trials[2].world, "pending")
        assert (again.block, again.requeued_from) == (0, 2)
        assert dataclasses.replace(after, trials=()) == dataclasses.replace(before, trials=())

        with pytest.raises(ConflictError, match="is interrupted"):
            restarted.record_guess(session.id, 2, "water")
        assert restarted.start_trial(session.id).n == 3  # interrupted trials are not re-run
        assert restarted.get_blind_session(waiting.id).trials[0].status == "awaiting_guess"
        assert restarted.record_guess(waiting.id, 0, "moon").status == "guessed"

        scoring = restarted.session_trials_for_scoring([session.id])
        assert scoring == [  # the interrupted trial is not scored
            (before.trials[0].world, "water", 8),
            (before.trials[1].world, "honey", 8),
            (before.trials[3].world, None, 8),  # running now, not yet answered
        ]
    finally:
        restarted.close()


def test_a_last_trial_interrupted_is_presented_again(store, subject):
    session = new_session(store, subject.id, ["water", "moon"])
    store.start_trial(session.id)
    store.end_trial(session.id, 0)
    store.record_guess(session.id, 0, "moon")
    store.start_trial(session.id)
    assert store.interrupt_running_trials() == 1

    again = store.start_trial(session.id)
    assert (again.n, again.requeued_from, again.world) == (2, 1, session.trials[1].world)
    store.end_trial(session.id, 2)
    store.record_guess(session.id, 2, "water")
    finished = store.get_blind_session(session.id)
    assert finished.status == "complete" and finished.finished_at is not None
    assert [t.status for t in finished.trials] == ["guessed", "interrupted", "guessed"]
    with pytest.raises(ConflictError, match="is complete"):
        store.start_trial(session.id)


def test_an_interrupted_world_comes_again_at_the_end_of_its_block(store, subject):
    session = new_session(store, subject.id, ["water", "moon", "mars"], repeats=2, seed=4)
    first = store.start_trial(session.id)
    requeued = store.interrupt_trial(session.id, 0, "the e-stop is engaged")
    assert (requeued.n, requeued.world, requeued.block) == (6, first.world, 0)
    trial = store.get_blind_session(session.id).trials[0]
    assert trial.status == "interrupted" and trial.exposure_s >= 0
    assert trial.events == ("interrupted: the e-stop is engaged",)
    assert store.interrupt_trial(session.id, 0, "again") is None  # no longer running
    order = []
    while (session := store.get_blind_session(session.id)).status != "complete":
        started = store.start_trial(session.id)
        order.append(started.n)
        store.end_trial(session.id, started.n)
        store.record_guess(session.id, started.n, "water")
    # Block 0's other trials, then the re-queued one, then block 1.
    assert order == [1, 2, 6, 3, 4, 5]
    scored = store.session_trials_for_scoring([session.id])
    assert len(scored) == 6 and all(guess == "water" for _, guess, _ in scored)


def test_answers_unlock_after_the_minimum_exposure(store, subject):
    session = store.create_blind_session(
        subject.id, ["water", "moon"], 1, 7, "at_end", 30.0, min_exposure_s=1.5
    )
    store.start_trial(session.id)
    with pytest.raises(ConflictError, match=r"presented 0\.\d s; answers unlock after 1\.5 s"):
        store.record_guess(session.id, 0, "moon")
    time.sleep(1.6)
    guessed = store.record_guess(session.id, 0, "moon")  # early, and it ends the presentation
    assert guessed.status == "guessed" and 1.5 <= guessed.exposure_s < 30.0


@pytest.mark.parametrize("value", [1.0, 31.0, math.nan])
def test_a_minimum_exposure_lies_between_the_blend_and_the_duration(store, subject, value):
    with pytest.raises(ParameterError, match="min_exposure_s: must be a finite number in "):
        store.create_blind_session(
            subject.id, ["water", "moon"], 1, 7, "at_end", 30.0, min_exposure_s=value
        )


def test_an_answer_is_corrected_once_before_the_next_trial(store, subject):
    session = new_session(store, subject.id, ["water", "moon", "mars"])
    store.start_trial(session.id)
    store.end_trial(session.id, 0)
    store.record_guess(session.id, 0, "water")
    with pytest.raises(ParameterError, match="must be one of"):
        store.correct_guess(session.id, 0, "atlantis")
    corrected = store.correct_guess(session.id, 0, "moon")
    assert (corrected.guess, corrected.first_guess) == ("moon", "water")
    assert corrected.corrected_at >= corrected.guessed_at
    with pytest.raises(ConflictError, match="corrected already"):
        store.correct_guess(session.id, 0, "mars")
    store.start_trial(session.id)
    store.end_trial(session.id, 1)
    store.record_guess(session.id, 1, "water")
    store.start_trial(session.id)
    with pytest.raises(ConflictError, match="trial 2 has started since"):
        store.correct_guess(session.id, 1, "moon")
    store.end_trial(session.id, 2)
    store.record_guess(session.id, 2, "water")  # the last answer completes the session
    with pytest.raises(ConflictError, match="its answers are final"):
        store.correct_guess(session.id, 2, "moon")
    after_each = new_session(store, subject.id, ["water", "moon"], reveal="after_each")
    store.start_trial(after_each.id)
    store.end_trial(after_each.id, 0)
    store.record_guess(after_each.id, 0, "water")
    with pytest.raises(ConflictError, match="the subject has seen it"):
        store.correct_guess(after_each.id, 0, "moon")


def test_a_session_form_reports_every_wrong_field(store, subject):
    with pytest.raises(ParameterErrors) as caught:
        store.create_blind_session(subject.id, ["water", "moon"], 0, 7, "later", 0.1)
    assert {error.field for error in caught.value.errors} == {
        "reveal",
        "trial_duration_s",
        "repeats",
    }


# --- scoring ----------------------------------------------------------------------


def _answer(world):
    """A subject who tells the fluids apart but calls every planet the Earth."""
    return world if world in ("water", "olive_oil", "honey", "peanut_butter") else "earth"


def _run(store, session):
    for trial in session.trials:
        store.start_trial(session.id)
        store.end_trial(session.id, trial.n)
        store.record_guess(session.id, trial.n, _answer(trial.world))


def test_trials_for_scoring_feed_blind_score(store, subject):
    session = new_session(store, subject.id, repeats=2, seed=21)
    _run(store, session)
    schedule = make_schedule(DEFAULT_WORLDS, 2, 21)

    trials = [(w, g) for w, g, _ in store.session_trials_for_scoring([session.id])]
    assert trials == [(world, _answer(world)) for world in schedule]

    result = score(trials, DEFAULT_WORLDS)
    assert (result.n_trials, result.n_unanswered) == (16, 0)
    assert result.accuracy == 10 / 16  # 8 fluid trials and the 2 Earth trials
    assert result.success_rate["honey"] == 1.0 and result.success_rate["earth"] == 1.0
    assert result.success_rate["moon"] == 0.0
    moon, earth = DEFAULT_WORLDS.index("moon"), DEFAULT_WORLDS.index("earth")
    assert result.confusion[moon][earth] == 2


def test_trials_for_scoring_by_subject(store, subject):
    other = store.add_subject("S02", 60, 1.6)
    first = new_session(store, subject.id, seed=1)
    _run(store, first)
    second = new_session(store, subject.id, seed=2)
    store.start_trial(second.id)
    store.abort_session(second.id)  # one interrupted trial (not scored), seven never presented
    third = new_session(store, subject.id, seed=4)
    store.start_trial(third.id)
    store.end_trial(third.id, 0)  # presented, still to be answered
    elsewhere = new_session(store, other.id, seed=3)
    _run(store, elsewhere)

    mine = [(w, g) for w, g, _ in store.session_trials_for_scoring(subject_id=subject.id)]
    assert len(mine) == 9
    assert mine[-1] == (make_schedule(DEFAULT_WORLDS, 1, 4)[0], None)
    result = score(mine, DEFAULT_WORLDS)
    assert (result.n_trials, result.n_unanswered) == (8, 1)

    assert store.session_trials_for_scoring([second.id], subject_id=other.id) == []
    assert len(store.session_trials_for_scoring()) == 17
    assert store.session_trials_for_scoring([]) == []
    with pytest.raises(NotFoundError, match=rf"\[{elsewhere.id + 1}\]"):
        store.session_trials_for_scoring([first.id, elsewhere.id + 1])


# --- recordings -------------------------------------------------------------------


def test_recording_lifecycle(store):
    started = store.start_recording("  walk at 2 km/h  ", 100.0)
    assert (started.label, started.sample_rate_hz) == ("walk at 2 km/h", 100.0)
    assert (started.stopped_at, started.n_samples) == (None, None)
    assert started.csv_path == f"recordings/{started.id}.csv"
    path = store.recording_path(started.id)
    assert path == store.data_dir / started.csv_path and path.parent.is_dir()

    finished = store.finish_recording(started.id, 6000)
    assert finished.n_samples == 6000 and is_utc(finished.stopped_at)
    assert finished.started_at <= finished.stopped_at
    assert store.get_recording(started.id) == finished
    with pytest.raises(ConflictError, match="already finished"):
        store.finish_recording(started.id, 1)
    with pytest.raises(NotFoundError):
        store.finish_recording(started.id + 1, 1)
    assert store.get_recording(started.id + 1) is None

    later = store.start_recording("second", 1000)
    assert store.list_recordings() == [later, finished]


@pytest.mark.parametrize(
    ("arguments", "field"),
    [
        (("", 100.0), "label"),
        (("x" * 101, 100.0), "label"),
        (("ok", 0.0), "sample_rate_hz"),
        (("ok", 1000.5), "sample_rate_hz"),
        (("ok", float("nan")), "sample_rate_hz"),
    ],
)
def test_invalid_recording_names_the_field(store, arguments, field):
    with pytest.raises(ParameterError) as caught:
        store.start_recording(*arguments)
    assert caught.value.field == field
    assert store.list_recordings() == []


def test_finish_recording_checks_the_sample_count(store):
    started = store.start_recording("walk", 100)
    with pytest.raises(ParameterError) as caught:
        store.finish_recording(started.id, -1)
    assert caught.value.field == "n_samples"
    assert store.get_recording(started.id).stopped_at is None


# --- safety log -------------------------------------------------------------------


def test_safety_events_batch_and_newest_first(store):
    at = datetime(2026, 5, 1, 12, 0, 0, 123456, tzinfo=UTC)
    before = datetime.now(UTC)
    count = store.add_safety_events(
        [
            SafetyEvent(1.5, "transition", SafetyState.IDLE, SafetyState.ACTIVE, None, "activate"),
            SafetyEvent(2.0, "limit", SafetyState.ACTIVE, SafetyState.ACTIVE, "knee", "ROM"),
            (2.5, at, "fault", "active", "fault", "hip", "encoder jump"),
        ]
    )
    after = datetime.now(UTC)

    assert count == 3
    newest, middle, oldest = store.list_safety_events()
    assert (newest.t_s, newest.wall_time, newest.kind, newest.joint) == (2.5, at, "fault", "hip")
    assert (oldest.from_state, oldest.to_state, oldest.joint) == ("idle", "active", None)
    assert (middle.kind, middle.joint, middle.cause) == ("limit", "knee", "ROM")
    assert before <= oldest.wall_time <= after  # no wall time given: stored now
    assert store.list_safety_events(limit=1) == [newest]
    assert store.add_safety_events([]) == 0


@pytest.mark.parametrize(
    ("bad", "field"),
    [
        ((float("nan"), None, "fault", "active", "fault", None, "x"), "events[1].t_s"),
        ((1.0, datetime(2026, 5, 1), "fault", "active", "fault", None, "x"), "events[1].wall_time"),
        ((1.0, None, "", "active", "fault", None, "x"), "events[1].kind"),
        ((1.0, None, "fault", None, "fault", None, "x"), "events[1].from_state"),
        ((1.0, None, "fault", "active", "fault", "left ankle joint name", "x"), "events[1].joint"),
        ((1.0, None, "fault", "active", "fault", None, 3), "events[1].cause"),
        ((1.0, "fault"), "events"),
    ],
)
def test_invalid_safety_event_rejects_the_whole_batch(store, bad, field):
    good = SafetyEvent(0.5, "transition", SafetyState.IDLE, SafetyState.ACTIVE, None, "activate")
    with pytest.raises(ParameterError) as caught:
        store.add_safety_events([good, bad])
    assert caught.value.field == field
    assert store.list_safety_events() == []


@pytest.mark.parametrize("limit", [0, 10_001, 2.5])
def test_safety_event_limit_is_checked(store, limit):
    with pytest.raises(ParameterError) as caught:
        store.list_safety_events(limit=limit)
    assert caught.value.field == "limit"


def test_naive_datetimes_never_reach_the_database(store):
    with pytest.raises(Exception, match="naive datetime"), store.engine.begin() as conn:
        conn.execute(
            insert(Base.metadata.tables["recordings"]).values(
                label="x", sample_rate_hz=1.0, started_at=datetime(2026, 1, 1)
            )
        )


def test_times_are_stored_as_utc(sqlite_store):
    # SQLite has no time type: the text it keeps must be the UTC time.
    recording = sqlite_store.start_recording("walk", 100)
    with sqlite_store.engine.connect() as connection:
        stored = connection.execute(
            text("SELECT started_at FROM recordings WHERE id = :id"), {"id": recording.id}
        ).scalar()
    assert stored.startswith(recording.started_at.strftime("%Y-%m-%d %H:%M:%S"))
