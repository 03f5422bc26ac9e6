"""Blind trials on the rig: presenting a session's worlds unseen, and the blinded scope.

``next`` stores the trial as running (committed) and only then blends the world in, with
the blinded scope raised before the world changes, so no snapshot of the new world
leaves unredacted. After ``trial_duration_s`` the trial awaits its guess. One blind
session owns the rig at a time; the next session's ``next`` waits until it is complete
or aborted. The scope is re-derived from the database at startup, so a restart
mid-session stays blinded.

A presentation is protected: answers unlock when it ends (or after the session's
minimum exposure, checked by the store), and a presentation the subject stops feeling (a
fault, an e-stop, walking stopped) is interrupted: left out of scoring, its world queued
again at the end of its block, the rig blended back to Earth, and the blinded scope held
until that blend is over, so the operator never sees the hidden world fade out.

The rig itself is the runtime's (:class:`app.server.runtime.Runtime`); this service asks
it for what it needs through :class:`Rendering`, and holds :attr:`lock`, which the
runtime's own world and settings changes take too, so a blind decision and an operator's
change never interleave.
"""

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Protocol

from app.server.dose import Dose
from app.server.persistence import (
    STORAGE_ERRORS,
    BlindSessionRecord,
    ConflictError,
    NotFoundError,
    Store,
    TrialRecord,
)
from app.server.persistence.records import (
    SESSION_FINISHED,
    SESSION_RUNNING,
    TRIAL_ACTIVE,
    TRIAL_AWAITING_GUESS,
    TRIAL_PENDING,
)
from app.server.persistence.sessions import BLEND_TIME_S, another_rigs_session
from app.server.redaction import BlindScope, Redactor
from app.server.virtual_guesser import VirtualGuesser
from exo_core.errors import ParameterError
from exo_core.model.environments import PRESETS, Environment, World

log = logging.getLogger("exoworlds")

SETTINGS_TOLERANCE = 0.005  # m/s and support fraction: half the console's last digit


class Rendering(Protocol):
    """What the blind trials need of the runtime that owns the rig."""

    def settings(self) -> dict[str, float]: ...
    def safety_state(self) -> tuple[str, str | None]: ...
    def presenting(self) -> str | None: ...  # None, or why the subject feels no world now
    def dose(self) -> Dose: ...
    def resolve_world(self, slug: str) -> Environment: ...
    def present(self, env: World) -> None: ...  # blend to ``env``, as requested
    def read_ring(self) -> None: ...  # the ticks so far, under the scope they had
    @property
    def on_rig(self) -> Any: ...  # the subject on the rig and its calibration
    @property
    def rig_config(self) -> Any: ...  # the rig's configuration (that subject's leg)


@dataclass(frozen=True, slots=True)
class _TrialClock:
    session_id: int
    n: int
    ends_at: float  # time.monotonic() when the presentation is over
    started_at: float
    unlocks_at: float  # when answers are let in (the store checks it again)


NEUTRAL = PRESETS["earth"].at(1.0)  # what the rig blends back to after an interruption
# The blend back takes the controller's blend time; the scope stays a little longer.
SETTLE_S = BLEND_TIME_S + 0.5


class BlindTrials:
    """The blind-trial flow over one rig; see the module docstring."""

    def __init__(
        self,
        store: Store,
        redactor: Redactor,
        rendering: Rendering,
        virtual: VirtualGuesser,
    ):
        self.store = store
        self.redactor = redactor
        self._rig = rendering
        self._virtual = virtual
        self._virtual_trial: tuple[int, int] | None = None
        # Serialises blind-flow decisions (check, store, rig) against each other, against
        # the housekeeper ending a trial and against the operator's changes.
        self.lock = threading.RLock()
        self._active_session: int | None = None
        self._clock: _TrialClock | None = None
        # After an interruption: (session id, monotonic time the blend back is over).
        self._settling: tuple[int, float] | None = None
        self._dose_at_start: dict[int, Dose] = {}  # per session, at its first trial

    def prepare_virtual_subject(self) -> None:
        """A session the virtual subject answers was made: start its worker now, so
        that its first trial waits the least."""
        self._virtual.prepare()

    @property
    def active_session_id(self) -> int | None:
        return self._active_session

    @property
    def trial_ends_in_s(self) -> float | None:
        """Seconds left in the running trial's presentation, or None."""
        clock = self._clock
        return None if clock is None else max(0.0, clock.ends_at - time.monotonic())

    @property
    def trial_elapsed_s(self) -> float | None:
        """Seconds the running trial's world has been presented, or None."""
        clock = self._clock
        return None if clock is None else time.monotonic() - clock.started_at

    @property
    def blending_out_s(self) -> float | None:
        """Seconds until an interrupted trial's world has blended out (the next trial
        waits for it), or None."""
        settling = self._settling
        return None if settling is None else max(0.0, settling[1] - time.monotonic())

    @property
    def answers_unlock_in_s(self) -> float | None:
        """Seconds until the running trial takes answers (0: now), or None."""
        clock = self._clock
        return None if clock is None else max(0.0, clock.unlocks_at - time.monotonic())

    # -- the flow ---------------------------------------------------------------------

    def next_trial(self, session_id: int) -> tuple[BlindSessionRecord, TrialRecord]:
        """Start the session's next trial: stored first, then the world blends in."""
        with self.lock:
            session = self._session(session_id)
            if session.rig_id != self.store.rig_id:
                raise another_rigs_session(session_id, session.rig_id, self.store.rig_id)
            owner = self._active_session
            if owner is not None and owner != session_id:
                other = self.store.get_blind_session(owner)
                if other is not None and other.status not in SESSION_FINISHED:
                    raise ConflictError(
                        f"blind session {owner} owns the rig until it is complete or aborted; "
                        f"finish or abort it before running session {session_id}"
                    )
            settings = self._rig.settings()
            fixed_for = (session.walking_speed_m_s, session.body_weight_support)
            now = (settings["walking_speed_m_s"], settings["body_weight_support"])
            # Within what the console shows (two decimals): a speed typed back as 0.56
            # is the session's 0.5556.
            if fixed_for[0] is not None and any(
                abs(a - b) > SETTINGS_TOLERANCE for a, b in zip(fixed_for, now, strict=True)
            ):
                raise ConflictError(
                    f"session {session_id}'s worlds were set for {fixed_for[0]:.2f} m/s and "
                    f"{100 * fixed_for[1]:.0f} % support, and the rig is now at {now[0]:.2f} "
                    f"m/s and {100 * now[1]:.0f} %: set the speed and support back to run it"
                )
            on_rig = self._rig.on_rig
            if on_rig.subject_id != session.subject_id:
                there = (
                    "no subject" if on_rig.subject_id is None else f"subject {on_rig.subject_id}"
                )
                raise ConflictError(
                    f"session {session_id} is subject {session.subject_id}'s, and {there} is "
                    f"on the rig: put subject {session.subject_id} on the rig first "
                    "(PUT /api/rig/subject, with the subject standing)"
                )
            absent = self._rig.presenting()
            if absent is not None:
                raise ConflictError(
                    f"{absent}; a trial can only be presented to a walking subject: reset "
                    "any fault or e-stop and start walking first"
                )
            if self._settling is not None:
                raise ConflictError(
                    "the interrupted trial's world is still blending out; run the next "
                    "trial in a second"
                )
            worlds = tuple(self._rig.resolve_world(slug) for slug in session.worlds)
            if session.guesser == "virtual":
                # The virtual subject's unblinded familiarization, before its first trial.
                self._virtual.familiarize(
                    session_id,
                    tuple(w.at(session.intensity(w.slug)) for w in worlds),
                    self._rig.rig_config,
                )
            previous = self.redactor.scope
            upcoming = next((t for t in session.trials if t.status == TRIAL_PENDING), None)
            # Blind before anything can change: a snapshot published between the store's
            # commit and the blend must already be redacted. The ticks before that are
            # read first, so the recorder seals only what came after.
            self._rig.read_ring()
            self.redactor.set_scope(
                BlindScope(
                    session_id,
                    None if upcoming is None else upcoming.n,
                    worlds,
                    operator_blind=session.operator_blind,
                )
            )
            try:
                trial = self.store.start_trial(session_id, on_rig.calibration_id)
            except (ConflictError, NotFoundError):
                self.redactor.set_scope(previous)
                self._refresh_scope(session_id)
                raise
            env = worlds[session.worlds.index(trial.world)].at(trial.intensity)
            if session.guesser == "virtual":
                self._virtual_trial = (session_id, trial.n)
                self._virtual.start_trial()
            self._rig.present(env)
            self._active_session = session_id
            self._dose_at_start.setdefault(session_id, self._rig.dose())
            started = time.monotonic()
            exposure = session.min_exposure_s or session.trial_duration_s
            self._clock = _TrialClock(
                session_id,
                trial.n,
                started + session.trial_duration_s,
                started,
                started + min(exposure, session.trial_duration_s),
            )
            log.info(
                "session %d trial %d started: rendering %s for %.1f s",
                session_id,
                trial.n,
                env.slug,
                session.trial_duration_s,
            )
            return self._session(session_id), trial

    def guess(self, session_id: int, n: int, slug: str) -> tuple[BlindSessionRecord, TrialRecord]:
        """Record the guess (durable when this returns) and apply the reveal policy."""
        with self.lock:
            try:
                trial = self.store.record_guess(session_id, n, slug)
            except ParameterError as error:
                # The store names its own field; the request's field is "environment".
                raise ParameterError("environment", error.reason) from None
            clock = self._clock
            if clock is not None and (clock.session_id, clock.n) == (session_id, n):
                self._clock = None
            self._refresh_scope(session_id)
            log.info("session %d trial %d guessed", session_id, n)
            session = self._session(session_id)
            self._keep_dose(session)
            return session, trial

    def correct(self, session_id: int, n: int, slug: str) -> tuple[BlindSessionRecord, TrialRecord]:
        """Correct trial ``n``'s answer, once (the store says when that is allowed)."""
        with self.lock:
            try:
                trial = self.store.correct_guess(session_id, n, slug)
            except ParameterError as error:
                raise ParameterError("environment", error.reason) from None
            log.info("session %d trial %d answer corrected", session_id, n)
            return self._session(session_id), trial

    def abort(self, session_id: int) -> BlindSessionRecord:
        with self.lock:
            session = self.store.abort_session(session_id)
            clock = self._clock
            if clock is not None and clock.session_id == session_id:
                self._clock = None
            self._refresh_scope(session_id)
            log.info("session %d aborted", session_id)
            self._keep_dose(session)
            return self._session(session_id)

    def end_due_trial(self) -> None:
        """The housekeeper's pass: a presentation the subject stopped feeling is
        interrupted; one whose time is up awaits its guess; after an interruption, the
        scope follows the store once the blend back is over."""
        settling = self._settling
        if settling is not None and time.monotonic() >= settling[1]:
            with self.lock:
                self._settling = None
                self._refresh_scope(settling[0])
        clock = self._clock
        if clock is None:
            return
        absent = self._rig.presenting()
        if absent is not None:
            self._interrupt_presentation(clock, absent)
            return
        if time.monotonic() < clock.ends_at:
            return
        with self.lock:
            if self._clock is not clock:
                return  # guessed or aborted meanwhile
            try:
                self.store.end_trial(clock.session_id, clock.n)
            except ConflictError:
                self._clock = None
                return  # answered early or the session closed: nothing left to end
            # Forgotten only once stored: a failed write raises, and the housekeeping
            # thread tries again next period until the end is kept.
            self._clock = None
            log.info("session %d trial %d presented; awaiting the guess", clock.session_id, clock.n)
            self._refresh_scope(clock.session_id)
            if self._virtual_trial == (clock.session_id, clock.n):
                self._virtual_trial = None
                named = self._virtual.judge()
                if named is not None:
                    self.guess(clock.session_id, clock.n, named)

    def _interrupt_presentation(self, clock: _TrialClock, why: str) -> None:
        """Trial ``clock.n`` lost its presentation (``why``): interrupted, queued again."""
        with self.lock:
            if self._clock is not clock:
                return  # guessed or aborted meanwhile
            requeued = self.store.interrupt_trial(clock.session_id, clock.n, why)
            # Forgotten only once stored: a failed write raises and is retried next period.
            self._clock = None
            if self._virtual_trial == (clock.session_id, clock.n):
                self._virtual_trial = None
            if requeued is None:
                self._refresh_scope(clock.session_id)
                return
            # No trial is on any more (the console must not invite its answer), but the
            # scope stays raised while the hidden world blends out.
            scope = self.redactor.scope
            if scope is not None:
                self.redactor.set_scope(dataclasses.replace(scope, trial_n=None))
            log.warning(
                "session %d trial %d interrupted (%s); its world comes again as trial %d",
                clock.session_id,
                clock.n,
                why,
                requeued.n,
            )
            self._rig.present(NEUTRAL)
            self._settling = (clock.session_id, time.monotonic() + SETTLE_S)

    def interrupt(self) -> None:
        """A trial running when the rig stopped lost its presentation (a fresh rig starts
        on Earth): interrupted, left out of scoring, as after an unclean stop."""
        with self.lock:
            clock = self._clock
            if clock is None:
                return
            try:
                self.store.interrupt_running_trials("the rig process stopped")
            except STORAGE_ERRORS as error:
                log.error("trial %d could not be marked interrupted: %s", clock.n, error)
                return
            self._clock = None
            log.warning(
                "session %d trial %d interrupted: the rig stopped", clock.session_id, clock.n
            )
            self._refresh_scope(clock.session_id)

    def restore_scope(self) -> None:
        """At startup: this rig's newest running session that implies a scope owns it."""
        own = self.store.list_blind_sessions(rig_id=self.store.rig_id)
        running = [s for s in own if s.status == SESSION_RUNNING]
        for session in running:  # newest first
            scope = self._scope_for(session)
            if scope is not None:
                self.redactor.set_scope(scope)
                self._active_session = session.id
                awaiting = [t.n for t in session.trials if t.status == TRIAL_AWAITING_GUESS]
                log.info(
                    "blind session %d resumed blinded; trials awaiting a guess: %s",
                    session.id,
                    awaiting,
                )
                return

    def _keep_dose(self, session: BlindSessionRecord) -> None:
        """A session that has just finished keeps what the subject walked during it."""
        if session.status not in SESSION_FINISHED or session.dose is not None:
            return
        start = self._dose_at_start.pop(session.id, None)
        if start is None and not any(t.started_at for t in session.trials):
            return  # never presented: nothing walked for it
        dose = self._rig.dose()
        # A restart mid-session lost the count before it: what is left is partial.
        walked = dose.minus(start if start is not None else Dose(0.0, 0, 0.0, dose.since))
        self.store.set_session_dose(session.id, {**walked, "partial": start is None})

    # -- the scope ----------------------------------------------------------------------

    def _session(self, session_id: int) -> BlindSessionRecord:
        session = self.store.get_blind_session(session_id)
        if session is None:
            raise NotFoundError(f"no blind session has id {session_id!r}")
        return session

    def _refresh_scope(self, session_id: int) -> None:
        """Re-derive the blinded scope from the stored session, if it owns the rig."""
        if self._active_session not in (None, session_id):
            return
        session = self.store.get_blind_session(session_id)
        scope = self._scope_for(session) if session is not None else None
        self._rig.read_ring()  # the recorder's samples so far, under the scope they had
        self.redactor.set_scope(scope)
        self._active_session = session_id if scope is not None else None

    def _scope_for(self, session: BlindSessionRecord) -> BlindScope | None:
        """The blinded scope a stored session implies now (see :mod:`app.server.redaction`)."""
        if session.status != SESSION_RUNNING:
            return None
        active = next((t for t in session.trials if t.status in TRIAL_ACTIVE), None)
        presented = any(t.status != TRIAL_PENDING for t in session.trials)
        held = session.operator_blind or (session.reveal == "at_end" and presented)
        if active is None and not held:
            return None
        worlds = tuple(self._world_or_placeholder(slug) for slug in session.worlds)
        trial = None if active is None else active.n
        return BlindScope(session.id, trial, worlds, operator_blind=session.operator_blind)

    def _world_or_placeholder(self, slug: str) -> Environment:
        try:
            return self._rig.resolve_world(slug)
        except NotFoundError:
            # A running session's custom worlds cannot be deleted; this only guards a
            # database edited by hand, where blinding the slug alone is still right.
            return Environment(slug, slug, 0.0, 0.0, 1.0)
