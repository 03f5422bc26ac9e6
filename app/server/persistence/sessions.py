"""Blind sessions and their trials: the blinded perception protocol's durable state."""

import json
from collections.abc import Iterable, Mapping

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.server.persistence import validation as check
from app.server.persistence.base import StoreBase, utc_now
from app.server.persistence.models import BlindSession, Subject, Trial, World
from app.server.persistence.records import (
    GUESSERS,
    REVEAL_MODES,
    SEED_MAX,
    SESSION_ABORTED,
    SESSION_COMPLETE,
    SESSION_FINISHED,
    SESSION_PENDING,
    SESSION_RUNNING,
    TRIAL_ACTIVE,
    TRIAL_AWAITING_GUESS,
    TRIAL_GUESSED,
    TRIAL_INTERRUPTED,
    TRIAL_PENDING,
    TRIAL_RUNNING,
    BlindSessionRecord,
    ConflictError,
    NotFoundError,
    TrialRecord,
)
from exo_core.errors import ParameterError, check_number
from exo_core.model.environments import PRESETS
from exo_core.study.blind import make_schedule

# A presentation shorter than a stride or two cannot be felt while walking; one longer
# than ten minutes is a walking session, not a trial.
TRIAL_DURATION_RANGE_S = (1.0, 600.0)
UNKNOWN_SHOWN = 5


class BlindSessionsMixin(StoreBase):
    """Blind sessions, their trials, crash recovery and the data for scoring."""

    def create_blind_session(
        self,
        subject_id: int,
        worlds: Iterable[str],
        repeats: int,
        seed: int,
        reveal: str,
        trial_duration_s: float,
        guesser: str = "human",
        *,
        reproducible: bool = False,
        operator_blind: bool = False,
        intensities: Mapping[str, float] | None = None,
        walking_speed_m_s: float | None = None,
        body_weight_support: float | None = None,
    ) -> BlindSessionRecord:
        """Create a pending session and all its trials, in one transaction.

        The schedule is :func:`exo_core.study.blind.make_schedule` of ``worlds``, ``repeats``
        and ``seed``, so the session can be re-derived from its record; ``reproducible``
        marks a seed the caller chose (the session is then not blind); ``operator_blind``
        withholds torques and angles from the operator while it runs; ``intensities``
        fixes each offered world's intensity, for the speed and support given. Each world
        is a preset or a custom world slug. ParameterError names the offending field.
        """
        reveal = check.check_choice("reveal", reveal, REVEAL_MODES)
        guesser = check.check_choice("guesser", guesser, GUESSERS)
        duration = check_number("trial_duration_s", trial_duration_s, *TRIAL_DURATION_RANGE_S, "s")
        if isinstance(seed, int) and not isinstance(seed, bool) and seed > SEED_MAX:
            raise ParameterError("seed", f"must be an integer from 0 to {SEED_MAX}, got {seed}")
        if isinstance(subject_id, bool) or not isinstance(subject_id, int):
            raise ParameterError("subject_id", f"must be an integer id, got {subject_id!r}")
        # make_schedule rejects a bare string with a clear message; tuple() would split it.
        offered = worlds if isinstance(worlds, str | bytes) else tuple(worlds)
        schedule = make_schedule(offered, repeats, seed)
        offered = tuple(offered)
        now = utc_now()
        with self._writing() as db:
            if db.get(Subject, subject_id) is None:
                raise ParameterError("subject_id", f"no subject has id {subject_id!r}")
            custom = [slug for slug in offered if slug not in PRESETS]
            # FOR SHARE keeps a concurrent delete_world from removing them before commit.
            found = set(
                db.scalars(
                    select(World.slug)
                    .where(World.slug.in_(custom), World.deleted_at.is_(None))
                    .with_for_update(read=True)
                )
            )
            unknown = [slug for slug in custom if slug not in found]
            if unknown:
                shown = unknown[:UNKNOWN_SHOWN]  # a request's junk is not echoed whole
                more = f" and {len(unknown) - len(shown)} more" if len(unknown) > len(shown) else ""
                raise ParameterError(
                    "worlds",
                    f"unknown worlds {shown}{more}; use preset slugs {list(PRESETS)} "
                    "or the slug of a custom world",
                )
            if intensities is not None:
                if set(intensities) != set(offered):
                    raise ParameterError("intensities", "must give one intensity per offered world")
                for slug, value in intensities.items():
                    check_number(f"intensities.{slug}", value, 0.0, 1.0, "")
            row = BlindSession(
                subject_id=subject_id,
                worlds_json=json.dumps(list(offered)),
                repeats=int(repeats),
                seed=str(seed),
                reproducible=bool(reproducible),
                operator_blind=bool(operator_blind),
                intensities_json=None if intensities is None else json.dumps(dict(intensities)),
                walking_speed_m_s=walking_speed_m_s,
                body_weight_support=body_weight_support,
                reveal=reveal,
                trial_duration_s=duration,
                guesser=guesser,
                status=SESSION_PENDING,
                created_at=now,
                trials=[Trial(n=n, world=w, status=TRIAL_PENDING) for n, w in enumerate(schedule)],
            )
            db.add(row)
            db.flush()
            return _session_record(row)

    def running_blind_session(self) -> int | None:
        """The id of a session that is running (presented a trial, not yet finished)."""
        with self._reading() as db:
            return db.scalars(
                select(BlindSession.id).where(BlindSession.status == SESSION_RUNNING).limit(1)
            ).first()

    def get_blind_session(self, session_id: int) -> BlindSessionRecord | None:
        """The session with all its trials, TRUE worlds included, or None."""
        with self._reading() as db:
            row = db.get(BlindSession, session_id)
            return None if row is None else _session_record(row)

    def list_blind_sessions(self, subject_id: int | None = None) -> list[BlindSessionRecord]:
        """All sessions, or one subject's, newest first, each with its trials."""
        query = select(BlindSession).order_by(BlindSession.id.desc())
        if subject_id is not None:
            query = query.where(BlindSession.subject_id == subject_id)
        with self._reading() as db:
            return [_session_record(row) for row in db.scalars(query)]

    def start_trial(self, session_id: int) -> TrialRecord:
        """Start the session's next pending trial (lowest ``n``) and return it.

        ConflictError while a trial is running or awaiting its guess, or once the session
        is complete or aborted. Interrupted trials are skipped, not re-run. If nothing is
        left to present (the last trials were interrupted), the session is marked
        complete and ConflictError says so.
        """
        now = utc_now()
        with self._writing() as db:
            row = _lock_session(db, session_id)
            _require_open(row)
            active = next((t for t in row.trials if t.status in TRIAL_ACTIVE), None)
            if active is not None:
                what = "is running" if active.status == TRIAL_RUNNING else "awaits its guess"
                raise ConflictError(
                    f"trial {active.n} of session {session_id} {what}; "
                    "end it and record its guess before starting the next"
                )
            trial = next((t for t in row.trials if t.status == TRIAL_PENDING), None)
            if trial is not None:
                trial.status = TRIAL_RUNNING
                trial.started_at = now
                intensities = json.loads(row.intensities_json or "{}")
                trial.intensity = intensities.get(trial.world, 1.0)
                row.status = SESSION_RUNNING
                return _trial_record(trial)
            row.status = SESSION_COMPLETE
            row.finished_at = now
        raise ConflictError(f"session {session_id} has no trials left to present; it is complete")

    def end_trial(self, session_id: int, n: int) -> TrialRecord:
        """The presentation of trial ``n`` is over: running -> awaiting_guess."""
        with self._writing() as db:
            row = _lock_session(db, session_id)
            _require_open(row)
            trial = _trial(row, n)
            if trial.status != TRIAL_RUNNING:
                raise ConflictError(
                    f"trial {n} of session {session_id} is {trial.status}; only a running "
                    "trial can be ended"
                )
            trial.status = TRIAL_AWAITING_GUESS
            trial.ended_at = utc_now()
            return _trial_record(trial)

    def record_guess(self, session_id: int, n: int, slug: str) -> TrialRecord:
        """Record the subject's answer for trial ``n``; committed before this returns.

        Allowed while the trial runs (the subject may answer early, which ends it) or
        awaits its guess. ConflictError for a second guess, any other trial state, or a
        finished session; ParameterError (field "guess") if ``slug`` is not one of the
        session's worlds. The guess that answers the last open trial completes the
        session in the same transaction.
        """
        now = utc_now()
        with self._writing() as db:
            row = _lock_session(db, session_id)
            trial = _trial(row, n)
            # Checked before the session's state: a repeated last guess should say so,
            # not that the session (which that guess completed) is closed.
            if trial.status == TRIAL_GUESSED:
                raise ConflictError(
                    f"trial {n} of session {session_id} already has a guess; "
                    "a guess cannot be changed"
                )
            _require_open(row)
            if trial.status not in TRIAL_ACTIVE:
                raise ConflictError(
                    f"trial {n} of session {session_id} is {trial.status}; only a running "
                    "trial or one awaiting its guess can take a guess"
                )
            offered = json.loads(row.worlds_json)
            if slug not in offered:
                raise ParameterError("guess", f"must be one of {offered}, got {slug!r}")
            trial.guess = slug
            trial.guessed_at = now
            trial.ended_at = trial.ended_at or now
            trial.status = TRIAL_GUESSED
            if all(t.status in (TRIAL_GUESSED, TRIAL_INTERRUPTED) for t in row.trials):
                row.status = SESSION_COMPLETE
                row.finished_at = now
            return _trial_record(trial)

    def abort_session(self, session_id: int) -> BlindSessionRecord:
        """Stop a session for good; repeating it on an aborted session changes nothing.

        A trial that is running or awaiting its guess becomes interrupted (a running one
        ends now); pending trials stay pending, never presented. ConflictError if the
        session is already complete.
        """
        now = utc_now()
        with self._writing() as db:
            row = _lock_session(db, session_id)
            if row.status == SESSION_COMPLETE:
                raise ConflictError(f"session {session_id} is complete; it cannot be aborted")
            if row.status != SESSION_ABORTED:
                for trial in row.trials:
                    if trial.status in TRIAL_ACTIVE:
                        trial.ended_at = trial.ended_at or now
                        trial.status = TRIAL_INTERRUPTED
                row.status = SESSION_ABORTED
                row.finished_at = now
            return _session_record(row)

    def interrupt_running_trials(self) -> int:
        """Mark every running trial interrupted (after an unclean stop, or when the rig
        process stopped during one); return how many.

        A running trial lost part of its presentation, so a guess about it would not be
        about what the subject was meant to feel; it is excluded from scoring, and its
        ``ended_at`` stays empty since when the rendering stopped is unknown. A trial
        awaiting its guess was presented in full and keeps that state, so the subject can
        still answer it. Nothing else changes; sessions stay open and :meth:`start_trial`
        goes on with the next pending trial.

        It assumes no other process is running trials on this database, as holds for the
        one console that owns the robot.
        """
        with self._writing() as db:
            result = db.execute(
                update(Trial)
                .where(Trial.status == TRIAL_RUNNING)
                .values(status=TRIAL_INTERRUPTED)
                .execution_options(synchronize_session=False)
            )
            return result.rowcount

    def session_trials_for_scoring(
        self, session_ids: Iterable[int] | None = None, *, subject_id: int | None = None
    ) -> list[tuple[str, str | None]]:
        """``(true_world, guess or None)`` per presented trial, for exo_core.study.blind.score.

        Selects the given sessions, those of ``subject_id``, both filters together, or
        every session when neither is given; in session then trial order. Trials never
        started are left out (they were not presented); interrupted or unanswered ones
        come with guess None, which score counts as unanswered. NotFoundError if a given
        session id does not exist, since silently scoring fewer sessions would mislead.
        """
        query = (
            select(Trial.session_id, Trial.world, Trial.guess)
            .join(BlindSession, BlindSession.id == Trial.session_id)
            .where(Trial.status != TRIAL_PENDING)
            .order_by(Trial.session_id, Trial.n)
        )
        wanted: set[int] | None = None
        if session_ids is not None:
            wanted = set(session_ids)
            query = query.where(Trial.session_id.in_(wanted))
        if subject_id is not None:
            query = query.where(BlindSession.subject_id == subject_id)
        with self._reading() as db:
            if wanted is not None:
                known = set(db.scalars(select(BlindSession.id).where(BlindSession.id.in_(wanted))))
                if missing := sorted(wanted - known):
                    raise NotFoundError(f"no blind sessions with ids {missing}")
            return [(world, guess) for _, world, guess in db.execute(query)]


def _lock_session(db: Session, session_id: int) -> BlindSession:
    row = db.scalar(select(BlindSession).where(BlindSession.id == session_id).with_for_update())
    if row is None:
        raise NotFoundError(f"no blind session has id {session_id!r}")
    return row


def _require_open(row: BlindSession) -> None:
    if row.status in SESSION_FINISHED:
        raise ConflictError(f"session {row.id} is {row.status}; its trials cannot change")


def _trial(row: BlindSession, n: int) -> Trial:
    # trials are loaded in order with n = 0..len-1, so n indexes the list directly.
    if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n < len(row.trials):
        raise NotFoundError(
            f"session {row.id} has no trial {n!r}; its trials are 0 to {len(row.trials) - 1}"
        )
    return row.trials[n]


def _trial_record(row: Trial) -> TrialRecord:
    return TrialRecord(
        row.session_id,
        row.n,
        row.world,
        row.intensity,
        row.status,
        row.started_at,
        row.ended_at,
        row.guess,
        row.guessed_at,
    )


def _session_record(row: BlindSession) -> BlindSessionRecord:
    return BlindSessionRecord(
        id=row.id,
        subject_id=row.subject_id,
        worlds=tuple(json.loads(row.worlds_json)),
        repeats=row.repeats,
        seed=int(row.seed),
        reproducible=row.reproducible,
        operator_blind=row.operator_blind,
        intensities=json.loads(row.intensities_json or "{}"),
        walking_speed_m_s=row.walking_speed_m_s,
        body_weight_support=row.body_weight_support,
        reveal=row.reveal,
        trial_duration_s=row.trial_duration_s,
        guesser=row.guesser,
        status=row.status,
        created_at=row.created_at,
        finished_at=row.finished_at,
        trials=tuple(_trial_record(trial) for trial in row.trials),
    )
