"""Blind sessions and their trials: the blinded perception protocol's durable state."""

import json
import math
from collections.abc import Iterable, Mapping
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.server.persistence import validation as check
from app.server.persistence.base import StoreBase, utc_now
from app.server.persistence.models import BlindSession, SafetyEventRow, Subject, Trial, World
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
from exo_core.errors import Collector, ParameterError, check_number
from exo_core.model.environments import PRESETS
from exo_core.rig.controller import ControllerParameters
from exo_core.study.blind import make_schedule

# A presentation shorter than a stride or two cannot be felt while walking; one longer
# than ten minutes is a walking session, not a trial.
TRIAL_DURATION_RANGE_S = (1.0, 600.0)
UNKNOWN_SHOWN = 5
# An answer before the world has fully blended in is about a mix of two worlds.
BLEND_TIME_S = ControllerParameters().blend_time_s
EVENTS_KEPT = 20  # per trial: a fault that repeats every tick is not a list of thousands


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
        min_exposure_s: float | None = None,
        calibration_id: int | None = None,
    ) -> BlindSessionRecord:
        """Create a pending session and all its trials, in one transaction.

        The schedule is :func:`exo_core.study.blind.make_schedule` of ``worlds``, ``repeats``
        and ``seed``, so the session can be re-derived from its record; ``reproducible``
        marks a seed the caller chose (the session is then not blind); ``operator_blind``
        withholds torques and angles from the operator while it runs; ``intensities``
        fixes each offered world's intensity, for the speed and support given;
        ``min_exposure_s`` lets answers in that long into a presentation (from the blend's
        end to the presentation's; None: only once it ends). Each world is a preset or a
        custom world slug; ``calibration_id`` is the subject's calibration the controller
        uses (None: the anthropometric estimate). ParameterError names the offending field.
        """
        errors = Collector()  # every wrong field of the form is reported, not the first
        with errors.check():
            reveal = check.check_choice("reveal", reveal, REVEAL_MODES)
        with errors.check():
            guesser = check.check_choice("guesser", guesser, GUESSERS)
        duration = math.nan
        with errors.check():
            duration = check_number(
                "trial_duration_s", trial_duration_s, *TRIAL_DURATION_RANGE_S, "s"
            )
        if min_exposure_s is not None:
            with errors.check():
                check_number(
                    "min_exposure_s",
                    min_exposure_s,
                    BLEND_TIME_S,
                    duration if duration >= BLEND_TIME_S else TRIAL_DURATION_RANGE_S[1],
                    "s",
                    why=f": answers unlock once the world has blended in ({BLEND_TIME_S:g} s) "
                    "and at the latest when the presentation ends",
                )
        if isinstance(seed, int) and not isinstance(seed, bool) and seed > SEED_MAX:
            errors.add("seed", f"must be an integer from 0 to {SEED_MAX}, got {seed}")
        if isinstance(subject_id, bool) or not isinstance(subject_id, int):
            errors.add("subject_id", f"must be an integer id, got {subject_id!r}")
        # make_schedule rejects a bare string with a clear message; tuple() would split it.
        offered = worlds if isinstance(worlds, str | bytes) else tuple(worlds)
        with errors.check():
            schedule = make_schedule(offered, repeats, seed)
        errors.done()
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
                min_exposure_s=None if min_exposure_s is None else float(min_exposure_s),
                calibration_id=calibration_id,
                guesser=guesser,
                rig_id=self._rig_id,
                status=SESSION_PENDING,
                created_at=now,
                trials=[
                    Trial(n=n, world=w, status=TRIAL_PENDING, block=n // len(offered))
                    for n, w in enumerate(schedule)
                ],
            )
            db.add(row)
            db.flush()
            return _session_record(row)

    def running_blind_session(self) -> int | None:
        """The id of this rig's session that is running (presented a trial, not yet
        finished)."""
        with self._reading() as db:
            return db.scalars(
                select(BlindSession.id)
                .where(BlindSession.status == SESSION_RUNNING, BlindSession.rig_id == self._rig_id)
                .limit(1)
            ).first()

    def open_blind_session(self) -> int | None:
        """The id of this rig's session pending or running (not yet finished), the oldest."""
        with self._reading() as db:
            return db.scalars(
                select(BlindSession.id)
                .where(
                    BlindSession.status.in_((SESSION_PENDING, SESSION_RUNNING)),
                    BlindSession.rig_id == self._rig_id,
                )
                .order_by(BlindSession.id)
                .limit(1)
            ).first()

    def get_blind_session(self, session_id: int) -> BlindSessionRecord | None:
        """The session with all its trials, TRUE worlds included, or None."""
        with self._reading() as db:
            row = db.get(BlindSession, session_id)
            return None if row is None else _session_record(row)

    def list_blind_sessions(
        self, subject_id: int | None = None, rig_id: str | None = None
    ) -> list[BlindSessionRecord]:
        """All sessions, or one subject's, or one rig's, newest first, with their trials."""
        query = select(BlindSession).order_by(BlindSession.id.desc())
        if subject_id is not None:
            query = query.where(BlindSession.subject_id == subject_id)
        if rig_id is not None:
            query = query.where(BlindSession.rig_id == rig_id)
        with self._reading() as db:
            return [_session_record(row) for row in db.scalars(query)]

    def start_trial(self, session_id: int, calibration_id: int | None = None) -> TrialRecord:
        """Start the session's next pending trial (lowest ``(block, n)``) and return it.

        ConflictError while a trial is running or awaiting its guess, or once the session
        is complete or aborted. An interrupted trial is not re-run: its world was queued
        again at the end of its block when it was interrupted. If nothing is left to
        present, the session is marked complete and ConflictError says so.
        ``calibration_id``: the calibration in force for it (None: anthropometric).
        """
        now = utc_now()
        with self._writing() as db:
            row = _lock_session(db, session_id, self._rig_id)
            _require_open(row)
            active = next((t for t in row.trials if t.status in TRIAL_ACTIVE), None)
            if active is not None:
                what = "is running" if active.status == TRIAL_RUNNING else "awaits its guess"
                raise ConflictError(
                    f"trial {active.n} of session {session_id} {what}; "
                    "end it and record its guess before starting the next"
                )
            pending = [t for t in row.trials if t.status == TRIAL_PENDING]
            trial = min(pending, key=lambda t: (t.block, t.n), default=None)
            if trial is not None:
                trial.status = TRIAL_RUNNING
                trial.started_at = now
                intensities = json.loads(row.intensities_json or "{}")
                trial.intensity = intensities.get(trial.world, 1.0)
                trial.calibration_id = calibration_id
                row.status = SESSION_RUNNING
                return _trial_record(trial)
            row.status = SESSION_COMPLETE
            row.finished_at = now
        raise ConflictError(f"session {session_id} has no trials left to present; it is complete")

    def end_trial(self, session_id: int, n: int) -> TrialRecord:
        """The presentation of trial ``n`` is over: running -> awaiting_guess."""
        with self._writing() as db:
            row = _lock_session(db, session_id, self._rig_id)
            _require_open(row)
            trial = _trial(row, n)
            if trial.status != TRIAL_RUNNING:
                raise ConflictError(
                    f"trial {n} of session {session_id} is {trial.status}; only a running "
                    "trial can be ended"
                )
            trial.status = TRIAL_AWAITING_GUESS
            _close_presentation(db, trial, utc_now(), row.rig_id)
            return _trial_record(trial)

    def interrupt_trial(self, session_id: int, n: int, why: str) -> TrialRecord | None:
        """Trial ``n``'s presentation was cut (a fault, an e-stop): running -> interrupted.

        Its exposure and the safety events so far are kept, it is left out of scoring,
        and its world is queued again at the end of its block (a new pending trial, the
        last ``n``). The new trial is returned; None if ``n`` was no longer running (it
        ended, was answered, or the session closed meanwhile).
        """
        with self._writing() as db:
            row = _lock_session(db, session_id, self._rig_id)
            trial = _trial(row, n)
            if row.status in SESSION_FINISHED or trial.status != TRIAL_RUNNING:
                return None
            requeued = _interrupt(db, row, trial, utc_now(), why)
            db.flush()
            return _trial_record(requeued)

    def record_guess(self, session_id: int, n: int, slug: str) -> TrialRecord:
        """Record the subject's answer for trial ``n``; committed before this returns.

        Allowed once the trial awaits its guess, or while it runs if the session lets
        answers in after ``min_exposure_s`` of it (an answer then ends the presentation).
        ConflictError before that, for a second guess (see :meth:`correct_guess`), any
        other trial state, or a finished session; ParameterError (field "guess") if
        ``slug`` is not one of the session's worlds. The guess that answers the last open
        trial completes the session in the same transaction.
        """
        now = utc_now()
        with self._writing() as db:
            row = _lock_session(db, session_id, self._rig_id)
            trial = _trial(row, n)
            # Checked before the session's state: a repeated last guess should say so,
            # not that the session (which that guess completed) is closed.
            if trial.status == TRIAL_GUESSED:
                raise ConflictError(
                    f"trial {n} of session {session_id} already has a guess; "
                    "it can be corrected once (POST .../correction) before the next trial"
                )
            _require_open(row)
            if trial.status not in TRIAL_ACTIVE:
                raise ConflictError(
                    f"trial {n} of session {session_id} is {trial.status}; only a running "
                    "trial or one awaiting its guess can take a guess"
                )
            _require_offered(row, slug)
            if trial.status == TRIAL_RUNNING:
                _require_exposed(row, trial, now)
            if trial.status == TRIAL_RUNNING:
                _close_presentation(db, trial, now, row.rig_id)
            trial.guess = slug
            trial.guessed_at = now
            trial.status = TRIAL_GUESSED
            if all(t.status in (TRIAL_GUESSED, TRIAL_INTERRUPTED) for t in row.trials):
                row.status = SESSION_COMPLETE
                row.finished_at = now
            return _trial_record(trial)

    def correct_guess(self, session_id: int, n: int, slug: str) -> TrialRecord:
        """Replace trial ``n``'s answer, once; the first answer is kept beside it.

        Only for the latest answer of a running session that reveals at its end, and only
        before the next trial starts: once a world has been shown to the subject, or the
        next one felt, a changed answer is no longer the first impression the test asks
        for. ConflictError says which rule refused it.
        """
        now = utc_now()
        with self._writing() as db:
            row = _lock_session(db, session_id, self._rig_id)
            trial = _trial(row, n)
            where = f"trial {n} of session {session_id}"
            if trial.status != TRIAL_GUESSED:
                raise ConflictError(f"{where} is {trial.status}; only an answer can be corrected")
            if trial.first_guess is not None:
                raise ConflictError(f"{where} was corrected already; an answer is corrected once")
            if row.status in SESSION_FINISHED:
                raise ConflictError(
                    f"session {session_id} is {row.status} and its worlds are revealed; "
                    "its answers are final"
                )
            if row.reveal != "at_end":
                raise ConflictError(
                    f"session {session_id} reveals each world after its answer, so the "
                    "subject has seen it; answers cannot be corrected"
                )
            later = [t.n for t in row.trials if t.started_at and t.started_at > trial.started_at]
            if later:
                raise ConflictError(
                    f"trial {later[0]} has started since; only the latest answer can be "
                    "corrected, before the next trial"
                )
            _require_offered(row, slug)
            trial.first_guess = trial.guess
            trial.guess = slug
            trial.corrected_at = now
            return _trial_record(trial)

    def set_session_dose(self, session_id: int, dose: Mapping[str, float]) -> None:
        """Store what the subject walked during the session (when it finishes)."""
        with self._writing() as db:
            _lock_session(db, session_id, self._rig_id).dose_json = json.dumps(dict(dose))

    def abort_session(self, session_id: int) -> BlindSessionRecord:
        """Stop a session for good; repeating it on an aborted session changes nothing.

        A trial that is running or awaiting its guess becomes interrupted (a running one
        ends now); pending trials stay pending, never presented. ConflictError if the
        session is already complete.
        """
        now = utc_now()
        with self._writing() as db:
            row = _lock_session(db, session_id, self._rig_id)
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

    def interrupt_running_trials(self, why: str = "the server stopped uncleanly") -> int:
        """Mark every running trial interrupted (after an unclean stop, or when the rig
        process stopped during one) and queue its world again; return how many.

        A running trial lost part of its presentation, so a guess about it would not be
        about what the subject was meant to feel; it is excluded from scoring and its
        world comes again at the end of its block. Its ``ended_at`` and exposure stay
        empty since when the rendering stopped is unknown. A trial awaiting its guess was
        presented in full and keeps that state, so the subject can still answer it.

        Only this rig's trials: another rig's running trial is its own console's.
        """
        with self._writing() as db:
            running = db.scalars(
                select(Trial)
                .join(BlindSession)
                .where(Trial.status == TRIAL_RUNNING, BlindSession.rig_id == self._rig_id)
            ).all()
            for trial in running:
                row = _lock_session(db, trial.session_id, self._rig_id)
                _interrupt(db, row, trial, None, why)
            return len(running)

    def session_trials_for_scoring(
        self, session_ids: Iterable[int] | None = None, *, subject_id: int | None = None
    ) -> list[tuple[str, str | None, int]]:
        """``(true_world, guess or None, worlds offered)`` per presented trial, for
        exo_core.study.blind.score (its trials, and its choices when sessions pool).

        Selects the given sessions, those of ``subject_id``, both filters together, or
        every session when neither is given; in session then trial order. Trials never
        started are left out (they were not presented), and so are interrupted ones (their
        world was presented again); unanswered ones come with guess None, which score
        counts as unanswered. NotFoundError if a given
        session id does not exist, since silently scoring fewer sessions would mislead.
        """
        query = (
            select(Trial.session_id, Trial.world, Trial.guess, BlindSession.worlds_json)
            .join(BlindSession, BlindSession.id == Trial.session_id)
            .where(Trial.status.not_in((TRIAL_PENDING, TRIAL_INTERRUPTED)))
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
            return [
                (world, guess, len(json.loads(worlds)))
                for _, world, guess, worlds in db.execute(query)
            ]


def _lock_session(db: Session, session_id: int, rig_id: str) -> BlindSession:
    """The session's row, locked for the change to come; ConflictError if another rig
    runs it."""
    row = db.scalar(select(BlindSession).where(BlindSession.id == session_id).with_for_update())
    if row is None:
        raise NotFoundError(f"no blind session has id {session_id!r}")
    if row.rig_id != rig_id:
        raise another_rigs_session(session_id, row.rig_id, rig_id)
    return row


def another_rigs_session(session_id: int, owner: str, rig_id: str) -> ConflictError:
    """The refusal to change a session another rig runs (each rig's console drives its
    own sessions and lists the others' read-only)."""
    return ConflictError(
        f"blind session {session_id} runs on rig {owner!r}; this is rig {rig_id!r}: only the "
        "console of the rig that runs a session can change it"
    )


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


def _require_offered(row: BlindSession, slug: str) -> None:
    offered = json.loads(row.worlds_json)
    if slug not in offered:
        raise ParameterError("guess", f"must be one of {offered}, got {slug!r}")


def _require_exposed(row: BlindSession, trial: Trial, now: datetime) -> None:
    """An answer during a presentation only after the session's minimum exposure."""
    presented = (now - trial.started_at).total_seconds()
    if row.min_exposure_s is None:
        raise ConflictError(
            f"trial {trial.n} is still being presented ({presented:.1f} of "
            f"{row.trial_duration_s:g} s); answers unlock when it ends"
        )
    if presented < row.min_exposure_s:
        raise ConflictError(
            f"trial {trial.n} has been presented {presented:.1f} s; answers unlock after "
            f"{row.min_exposure_s:g} s"
        )


def _close_presentation(db: Session, trial: Trial, now: datetime, rig_id: str) -> None:
    """The presentation is over: its real exposure and the safety events during it (on
    its rig)."""
    trial.ended_at = now
    trial.exposure_s = (now - trial.started_at).total_seconds()
    rows = db.scalars(
        select(SafetyEventRow)
        .where(
            SafetyEventRow.rig_id == rig_id,
            SafetyEventRow.wall_time >= trial.started_at,
            SafetyEventRow.wall_time <= now,
        )
        .order_by(SafetyEventRow.id)
        .limit(EVENTS_KEPT)
    )
    trial.events_json = json.dumps([f"{e.kind}: {e.cause}" for e in rows])


def _interrupt(
    db: Session, row: BlindSession, trial: Trial, now: datetime | None, why: str
) -> Trial:
    """``trial`` interrupted (``now`` None: when is unknown), its world queued again."""
    if now is not None:
        _close_presentation(db, trial, now, row.rig_id)
    events = json.loads(trial.events_json or "[]")
    trial.events_json = json.dumps([*events, f"interrupted: {why}"])
    trial.status = TRIAL_INTERRUPTED
    again = Trial(
        n=len(row.trials),
        world=trial.world,
        status=TRIAL_PENDING,
        block=trial.block,
        requeued_from=trial.n,
    )
    row.trials.append(again)
    return again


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
        block=row.block,
        requeued_from=row.requeued_from,
        exposure_s=row.exposure_s,
        events=tuple(json.loads(row.events_json or "[]")),
        first_guess=row.first_guess,
        corrected_at=row.corrected_at,
        calibration_id=row.calibration_id,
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
        min_exposure_s=row.min_exposure_s,
        dose=None if row.dose_json is None else json.loads(row.dose_json),
        calibration_id=row.calibration_id,
        guesser=row.guesser,
        status=row.status,
        created_at=row.created_at,
        finished_at=row.finished_at,
        trials=tuple(_trial_record(trial) for trial in row.trials),
        rig_id=row.rig_id,
    )
