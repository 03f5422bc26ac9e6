"""The server's runtime: the rig process, and everything around it.

The rig and its 1 kHz loop run in their own process (:mod:`app.server.rig_process`), so nothing
in this process (requests, JSON, telemetry, the viewer, the database, the garbage
collector) can make a tick late. Here:

- request threads call the operator actions below; each crosses the command channel
  and is applied between two ticks, and its reply carries the rig's own errors; the
  e-stop needs no channel (a shared request the rig reads every tick);
- what the console shows is read from the shared ring: :attr:`snapshot` is the newest
  tick, built on demand; nothing waits on the rig;
- one housekeeping thread, every ``housekeeping_period_s``: reads the ticks published
  since its last pass (for the recorder and the virtual guesser), stores the safety
  events the rig sent, and ends blinded trials whose time is up;
- if the rig process dies, motion commands answer 503 (:class:`RigUnavailable`) until a
  reset starts a fresh rig; the last snapshot stays readable, marked not fresh.

Blind trials are their own service over this runtime (:attr:`Runtime.blind`,
:mod:`app.server.blind_trials`).
"""

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from typing import Any

from app.server.blind_trials import BlindTrials
from app.server.calibration import Calibrations
from app.server.dose import Dose, DoseCounter
from app.server.persistence import (
    STORAGE_ERRORS,
    CalibrationRecord,
    ConflictError,
    NotFoundError,
    SafetyEventRecord,
    Store,
    SubjectRecord,
)
from app.server.persistence.validation import SLUG_PATTERN, safety_event_values
from app.server.recorder import (
    NOT_SEALED,
    OPERATOR_SEALED,
    WORLD_SEALED,
    Recorder,
    finish_orphans,
)
from app.server.redaction import Redactor
from app.server.rig_process.host import (
    LoopStats,
    RigHost,
    RigUnavailable,
    TimingStatus,
    exit_text,
    snapshot_from,
)
from app.server.rig_process.realtime import Obtained, RealtimeOptions
from app.server.rig_process.shared import SLOT
from app.server.virtual_guesser import VirtualGuesser
from exo_core.calibration.identify import leg_from_values
from exo_core.errors import Collector, ParameterError
from exo_core.model.body import LegModel
from exo_core.model.environments import PRESETS, Environment, World
from exo_core.model.population import simulated_subject
from exo_core.rig.controller import FrictionEstimate
from exo_core.rig.feasibility import AUTO, Feasibility, Predictor, choose_intensity
from exo_core.rig.plant import ExoParameters
from exo_core.rig.rig import FAULT_KINDS, RigConfig, Snapshot, check_support, check_walking_speed
from exo_core.rig.safety import SafetyEvent

log = logging.getLogger("exoworlds")
# How long a soft-limit hit keeps render_limited on in the session view: longer than a
# stride, so that a world beyond the actuators reads as such and does not flicker.
RENDER_LIMITED_HOLD_S = 2.0
RAMP_DONE_NM = 0.02  # below this the drives' torque has ramped out


def _shown(text: str, limit: int = 40) -> str:
    """``text`` quoted for an error message, cut short: a request's junk is not echoed."""
    return repr(text) if len(text) <= limit else f"{text[:limit]!r}... ({len(text)} characters)"


__all__ = ["EstopResult", "LoopStats", "RigUnavailable", "Runtime"]

LOOP_STALL = "loop_stall"
STALL_RANGE_MS = (1.0, 2000.0)


@dataclass(frozen=True, slots=True)
class OnRig:
    """The subject on the rig, and the estimate of its leg the controller uses: its
    latest calibration (``calibration_id``), else the anthropometric one. No subject: the
    paper's mean subject, as the rig starts."""

    subject_id: int | None = None
    code: str | None = None
    calibration_id: int | None = None
    calibrated_at: datetime | None = None
    # Why a stored calibration is not used (the subject's mass or height was edited).
    stale: str | None = None


def _on_rig_of(
    subject: SubjectRecord, calibration: CalibrationRecord | None, stale: str | None = None
) -> OnRig:
    """The subject on the rig with ``calibration`` in force (None: anthropometric)."""
    if calibration is None:
        return OnRig(subject.id, subject.code, stale=stale)
    return OnRig(subject.id, subject.code, calibration.id, calibration.created_at, stale)


@dataclass(frozen=True, slots=True)
class EstopResult:
    """An e-stop as the operator's reply tells it: whether the rig has applied it yet,
    and if so after how many ticks and how long from the request (ms)."""

    applied: bool
    ticks: int | None
    latency_ms: float | None


class Runtime:
    """Owns the rig, its loop, the recorder and the blinded scope; see the module docstring."""

    def __init__(
        self,
        store: Store,
        redactor: Redactor,
        *,
        seed: int = 0,
        housekeeping_period_s: float = 0.02,
        realtime: RealtimeOptions = RealtimeOptions(),
        host_timeout_s: float = 0.1,
        drive_timeout_s: float = 0.050,
    ):
        self.store = store
        self.redactor = redactor
        self.recorder = Recorder(
            store,
            pull=self.read_ring,
            head=lambda: self._host.head,
            blinded=lambda: (
                OPERATOR_SEALED
                if redactor.operator_blind
                else WORLD_SEALED
                if redactor.blinded
                else NOT_SEALED
            ),
        )
        exo = dataclasses.replace(ExoParameters(), command_timeout_s=drive_timeout_s)
        self._config = RigConfig(seed=seed, exo=exo)
        self._dose = DoseCounter(self._config.dt_s)
        self._realtime = realtime
        self._host_timeout_s = host_timeout_s
        self._host: RigHost | None = None
        self._host_lock = threading.Lock()  # held while a fresh rig replaces a dead one
        self.rig_restarts = 0
        # The rig knows worlds by number: the server numbers each world it sends.
        self._worlds: list[World] = []
        self._world_ids: dict[World, int] = {}
        self._world: World = PRESETS[self._config.world]
        # The intensity the operator asked for: "auto" follows a_max as settings change.
        self._intensity_request: float | str = AUTO
        self._predictors: dict[tuple[float, float], Predictor] = {}
        self._feasible: dict[tuple[Environment, float, float], Feasibility] = {}
        self._snapshot: Snapshot | None = None
        self._snapshot_key: tuple[int, int] | None = None  # (tick, status generation)
        self._limited_at_s = -math.inf  # simulated time the rendering last hit the soft limit
        self._cursor = 0  # the next tick the housekeeper reads from the ring
        self._ring_lock = threading.Lock()
        self._period = housekeeping_period_s
        self._stop = threading.Event()
        self._housekeeper: threading.Thread | None = None
        self._last_event: SafetyEvent | None = None
        self._events_lock = threading.Lock()
        self._unstored: list[SafetyEvent] = []
        self._walking_speed = self._config.walking_speed_m_s
        self.recovered_trials = 0
        self._virtual = VirtualGuesser(RigConfig(seed=seed), seed)
        self.blind = BlindTrials(store, redactor, self, self._virtual)
        self.calibration = Calibrations(self)
        self._base_config = self._config
        self._on_rig = OnRig()

    # -- lifecycle ------------------------------------------------------------------

    def start(self) -> None:
        """Recover from an unclean stop, restore the blinded scope, start the threads."""
        self.recovered_trials = self.store.interrupt_running_trials()
        if self.recovered_trials:
            log.warning(
                "marked %d running trial(s) interrupted after an unclean stop",
                self.recovered_trials,
            )
        for recording_id in finish_orphans(self.store):
            log.warning("finished recording %d that an unclean stop left open", recording_id)
        self.blind.restore_scope()
        self._virtual.start()
        self._stop.clear()
        self._start_rig()
        self._restore_subject()
        self._housekeeper = threading.Thread(
            target=self._housekeep, name="exoworlds-housekeeping", daemon=True
        )
        self._housekeeper.start()

    def stop(self) -> None:
        """Stop recording, ticking and housekeeping; store the last safety events."""
        if self.recorder.current is not None:
            self.recorder.stop()
        if self.calibration.running and self._host is not None and self._host.alive:
            self._host.call("calibration_abort", "the server stopped")
            self.calibration.wait(2.0)
        self._stop.set()
        if self._housekeeper is not None:
            self._housekeeper.join(5.0)
            self._housekeeper = None
        if self._host is not None:
            self._host.stop()
        self._store_events()
        self._virtual.stop()

    def _start_rig(self) -> None:
        """A fresh rig process (Earth, standing, IDLE) in place of the current one."""
        host = RigHost(
            self._config,
            self._realtime,
            host_timeout_s=self._host_timeout_s,
            on_events=self._receive_events,
            on_exit=self._rig_exited,
        )
        host.start()
        # Swapped together once the new rig runs: a reader never pairs the new rig's
        # world numbers with the old one's slots.
        earth = PRESETS[self._config.world]
        self._host, self._worlds, self._world_ids = host, [earth], {earth: 0}
        self._world, self._cursor, self._snapshot_key = earth, 0, None
        self._intensity_request = AUTO
        self._walking_speed = self._config.walking_speed_m_s

    def _number(self, env: World) -> int:
        if env not in self._world_ids:
            self._world_ids[env] = len(self._worlds)
            self._worlds.append(env)
        return self._world_ids[env]

    def _rig_exited(self, code: int) -> None:
        # A rig that exits while it starts is not yet the runtime's (``_host`` is still
        # None, or the rig it replaces): its start raises, which reports it.
        if self._host is None or self._host.stopping:
            return
        log.error(
            "the rig process has stopped (%s): no torque reaches the leg; "
            "a reset (POST /api/estop/reset) starts a fresh rig",
            exit_text(code),
        )
        self.blind.interrupt()

    # -- what consumers read ----------------------------------------------------------

    @property
    def snapshot(self) -> Snapshot:
        """The newest tick's snapshot (immutable; raw, not redacted)."""
        host = self._host
        row = host.latest()
        key = (int(row[SLOT["tick"]]), int(row[SLOT["status_gen"]]))
        if key != self._snapshot_key:
            gen, cause = host.cause()
            world = self._worlds[int(row[SLOT["world_id"]])]
            snapshot = snapshot_from(row, self._config, world, cause if gen == key[1] else None)
            self._limited_at_s = row[SLOT["limited_at_s"]]
            self._snapshot, self._snapshot_key = snapshot, key
        return self._snapshot

    def frame_status(self) -> dict[str, bool]:
        """Whether the rig process is alive and the newest tick is fresh (within 5 ms)."""
        host = self._host
        return {"rig_alive": host.alive, "fresh": host.fresh(host.latest())}

    def view(self) -> dict[str, Any]:
        """The newest tick as every operator channel sends it: redacted, with its status
        and the loop's timing (whether it is degraded, a warning: never a stop)."""
        timing = self._host.timing()
        return {
            **self.redactor.snapshot(self.snapshot),
            **self.frame_status(),
            "timing": {
                "degraded": timing.degraded,
                "since_s": timing.since_s,
                "worst_stall_ms": timing.worst_stall_ms,
                "late_share": timing.late_share,
                "episodes": timing.episodes,
                "hint": timing.hint,
            },
        }

    def subject_view(self) -> dict[str, Any]:
        """The newest tick as the subject's display needs it (see Redactor.subject_view)."""
        return {**self.redactor.subject_view(self.snapshot), **self.frame_status()}

    def loop_stats(self) -> LoopStats:
        return self._host.stats()

    def timing(self) -> TimingStatus:
        return self._host.timing()

    def lateness(self) -> tuple[list[float], list[int]]:
        return self._host.lateness()

    def rig_status(self) -> dict[str, Any]:
        """The rig process: alive or how it ended, and the scheduling it obtained."""
        host = self._host
        obtained: Obtained | None = host.obtained
        return {
            "alive": host.alive,
            "pid": host.pid,
            "phase": host.phase,
            "exit": None if host.alive else exit_text(host.exit_code),
            "restarts": self.rig_restarts,
            "scheduler": None if obtained is None else obtained.scheduler,
            "priority": None if obtained is None else obtained.priority,
            "memory_locked": None if obtained is None else obtained.memory_locked,
            "cpus": None if obtained is None else list(obtained.cpus),
            "host_timeout_ms": self._host_timeout_s * 1e3,
        }

    @property
    def world(self) -> World:
        """The world rendered, at its intensity (the target of a blend in progress)."""
        return self._world

    @property
    def intensity_request(self) -> float | str:
        """What the operator asked for the world rendered: "auto" or a number."""
        return self._intensity_request

    def feasibility(
        self,
        env: Environment,
        walking_speed_m_s: float | None = None,
        body_weight_support: float | None = None,
    ) -> Feasibility:
        """How much of ``env`` this rig renders at a speed and support (default: now's)."""
        settings = self.settings()
        speed = settings["walking_speed_m_s"] if walking_speed_m_s is None else walking_speed_m_s
        support = (
            settings["body_weight_support"] if body_weight_support is None else body_weight_support
        )
        key = (float(speed), float(support))
        known = self._feasible.get((env, *key))
        if known is not None:  # every session view asks for the world on
            return known
        predictor = self._predictors.get(key)
        if predictor is None:
            if len(self._predictors) > 64:  # settings are few; a scripted sweep is not
                self._predictors.clear()
                self._feasible.clear()
            predictor = self._predictors[key] = Predictor(self._config, *key)
        if len(self._feasible) > 1024:
            self._feasible.clear()
        result = self._feasible[(env, *key)] = predictor.of(env)
        return result

    def safety_state(self) -> tuple[str, str | None]:
        """The supervisor's state name ("idle", "active", "fault", "estop") and cause, now.

        A dead rig reads as a fault whose cause says so: no torque reaches the leg.
        """
        if not self._host.alive:
            return "fault", str(self._host.unavailable())
        snap = self.snapshot
        return snap.safety_state.lower(), snap.safety_cause

    def tracking_error_rad(self) -> tuple[float | None, float | None]:
        """RMS of each joint's angle minus its target over the last strides walked."""
        return self._dose.tracking_error_rad()

    @property
    def ramping_down(self) -> bool:
        """Whether the drives, out of ACTIVE, still ramp their torque to zero."""
        if not self._host.alive:
            return False
        snap = self.snapshot
        return snap.safety_state != "ACTIVE" and max(map(abs, snap.tau_motor)) > RAMP_DONE_NM

    def dose(self) -> Dose:
        """What the subject has walked since the server started (see app.server.dose)."""
        return self._dose.now()

    def presenting(self) -> str | None:
        """None while the subject walks with the drives active (a world is felt), else
        why not, in words for the operator: the cause before its consequences (an e-stop
        or a fault stops the subject too), all read from one tick, so a tick that shows
        the consequence never hides the cause that came with it."""
        if not self._host.alive:
            return f"the rig is in a fault ({self._host.unavailable()})"
        snap = self.snapshot
        state = snap.safety_state.lower()
        if state == "fault":
            return f"the rig is in a fault ({snap.safety_cause})"
        if state == "estop":
            return "the e-stop is engaged"
        if state != "active":
            return "the drives are off"
        if not snap.walking:
            return "the subject is not walking"
        return None

    @property
    def render_limited(self) -> bool:
        """Whether the world's torque reached the soft limit within the last stride or
        so (it does a few times a stride in a world beyond the actuators)."""
        return self.snapshot.t_s - self._limited_at_s <= RENDER_LIMITED_HOLD_S

    @property
    def walking(self) -> bool:
        """Whether the subject walks (as of the newest tick; False once the rig is gone)."""
        return self._host.alive and self.snapshot.walking

    @property
    def last_safety_event(self) -> SafetyEvent | None:
        return self._last_event

    def settings(self) -> dict[str, float]:
        return {
            "walking_speed_m_s": self._walking_speed,
            "body_weight_support": float(self._host.latest()[SLOT["body_weight_support"]]),
        }

    # -- operator actions ----------------------------------------------------------------

    def resolve_world(self, slug: str) -> Environment:
        """A preset or a stored custom world; NotFoundError naming the known slugs."""
        if slug in PRESETS:
            return PRESETS[slug]
        # Only a well-formed slug reaches the database; anything else is simply unknown.
        record = self.store.get_world(slug) if SLUG_PATTERN.fullmatch(slug) else None
        if record is None:
            raise NotFoundError(
                f"no world has slug {_shown(slug)}; presets are {list(PRESETS)}, "
                "custom worlds are listed by GET /api/environments"
            )
        return record.to_environment()

    def set_environment(self, env: Environment, intensity: float | str = AUTO) -> None:
        """Blend to ``env`` at ``intensity`` ("auto": all of it, or as much as fits);
        refused (ConflictError) while a blind session owns the rig or a calibration runs,
        and (ParameterError naming a_max) for an intensity beyond what the actuators
        render."""
        self._refuse_while_calibrating("the world cannot be changed")
        with self.blind.lock:
            scope = self.redactor.scope
            if scope is not None:
                raise ConflictError(
                    f"blind session {scope.session_id} is running and hides the world; "
                    "the world cannot be changed until it is complete or aborted"
                )
            value = choose_intensity(intensity, self.feasibility(env))
            self._render(env.at(value))
            self._intensity_request = intensity
        log.info("rendering world %s at %.1f %%", env.slug, 100.0 * value)

    def _render(self, env: World) -> None:
        self._host.call("set_world", env, self._number(env))
        self._world = env

    def present(self, env: World) -> None:
        """Blend to ``env`` as a blind trial asks: its intensity is what was requested."""
        self._render(env)
        self._intensity_request = env.intensity

    def start_walking(self) -> None:
        """Start walking; a repeated start while walking changes nothing. Refused while
        a calibration runs."""
        self._refuse_while_calibrating("the subject cannot walk")
        self._host.call("start_walking")

    # -- subjects on the rig, calibration ----------------------------------------------

    @property
    def on_rig(self) -> OnRig:
        """The subject on the rig; ``stale`` says so as soon as the subject's record no
        longer matches the calibration in force (it stays in force until the subject is
        put on the rig again)."""
        on_rig = self._on_rig
        if on_rig.subject_id is None or on_rig.calibration_id is None or on_rig.stale:
            return on_rig
        subject = self.store.get_subject(on_rig.subject_id)
        calibration = self.store.get_calibration(on_rig.calibration_id)
        if subject is None or calibration is None:
            return on_rig
        if (calibration.body_mass_kg, calibration.height_m) != (
            subject.body_mass_kg,
            subject.height_m,
        ):
            return replace(
                on_rig,
                stale=f"calibration {calibration.id} was made at {calibration.body_mass_kg:g} "
                f"kg and {calibration.height_m:g} m and the subject's record has changed "
                "since: put the subject on the rig again (the table's estimate) and "
                "calibrate again",
            )
        return on_rig

    @property
    def rig_config(self) -> RigConfig:
        return self._config

    def rig_call(self, op: str, *args: Any) -> Any:
        """An operation of the rig process's (its errors raised here)."""
        return self._host.call(op, *args)

    def _refuse_while_calibrating(self, what: str) -> None:
        if self.calibration.running:
            raise ConflictError(
                f"{what} while subject {self.calibration.status()['subject_id']} is being "
                "calibrated; wait for it or abort it (POST /api/calibration/abort)"
            )

    def anthropometric_estimate(self, subject: SubjectRecord) -> LegModel:
        """The table's estimate of the subject's leg (at the frame's segment lengths)."""
        return self._person(subject).anthropometric_estimate()

    @staticmethod
    def _person(subject: SubjectRecord):
        # The simulator's stand-in for the person: a leg drawn for the subject's id at its
        # recorded mass and height (on hardware, the person in the frame).
        return simulated_subject(subject.id, subject.body_mass_kg, subject.height_m)

    def _usable(self, subject: SubjectRecord) -> tuple[CalibrationRecord | None, str | None]:
        """The subject's latest calibration if it still fits its record, and why not."""
        latest = self.store.latest_calibration(subject.id)
        if latest is None:
            return None, None
        if (latest.body_mass_kg, latest.height_m) != (subject.body_mass_kg, subject.height_m):
            return None, (
                f"calibration {latest.id} was made at {latest.body_mass_kg:g} kg and "
                f"{latest.height_m:g} m and the subject's record has changed since: the "
                "table's estimate is used; calibrate again"
            )
        return latest, None

    def _subject_config(self, subject: SubjectRecord, calibration: CalibrationRecord | None):
        base = self._base_config
        person = self._person(subject)
        if calibration is None:
            return replace(base, leg=person.leg, estimate=person.anthropometric_estimate())
        friction = FrictionEstimate.from_dict(calibration.friction)
        return replace(
            base,
            leg=person.leg,
            estimate=leg_from_values(calibration.estimate),
            controller=friction.applied_to(base.controller),
        )

    def check_calibration_allowed(self) -> None:
        """ConflictError unless a calibration may start now: no blind session pending or
        running, the subject not walking, no fault or e-stop."""
        scope = self.redactor.scope
        open_session = scope.session_id if scope is not None else self.store.open_blind_session()
        if open_session is not None:
            raise ConflictError(
                f"blind session {open_session} is pending or running, and it records the "
                "calibration in force: a calibration cannot start until it is complete or "
                "aborted"
            )
        if self.walking:
            raise ConflictError("the subject is walking: stop walking before calibrating")
        state, cause = self.safety_state()
        if state in ("fault", "estop"):
            raise ConflictError(
                f"the rig is in {'an e-stop' if state == 'estop' else 'a fault'} ({cause}): "
                "reset it before calibrating"
            )

    def load_subject(self, subject_id: int | None) -> OnRig:
        """Put the subject on the rig (None: the paper's mean subject): its leg, and the
        controller's estimate of it from its latest calibration, else anthropometric.
        The world goes back to Earth. ConflictError while a blind session runs, a
        calibration runs or the subject walks; the rig process also refuses unless its
        drives are off and the subject stands still."""
        with self.blind.lock:
            if subject_id is None:
                config, on_rig = self._base_config, OnRig()
            else:
                subject = self.store.get_subject(subject_id)
                if subject is None:
                    raise NotFoundError(f"no subject has id {subject_id}")
                calibration, stale = self._usable(subject)
                config = self._subject_config(subject, calibration)
                on_rig = _on_rig_of(subject, calibration, stale)
            if on_rig == self.on_rig and config == self._config:
                return on_rig  # already there, as it would be loaded
            self._refuse_while_calibrating("another subject cannot be put on the rig")
            scope = self.redactor.scope
            if scope is not None:
                raise ConflictError(
                    f"blind session {scope.session_id} is running; the subject on the rig "
                    "stays until it is complete or aborted"
                )
            if self.walking:
                raise ConflictError(
                    "the subject is walking; stop walking before another subject is put on the rig"
                )
            self._put_on_rig(config, on_rig)
        return on_rig

    def _put_on_rig(self, config: RigConfig, on_rig: OnRig) -> None:
        self._host.call("load_rig", config)
        self._adopt(config)
        self._on_rig = on_rig
        log.info("subject on the rig: %s", on_rig.code or "the paper's mean subject")

    def _restore_subject(self) -> None:
        """After a restart mid-session, the session's subject back on the (fresh) rig,
        with the calibration the session recorded: its trials go on as they began."""
        scope = self.redactor.scope
        session = None if scope is None else self.store.get_blind_session(scope.session_id)
        if session is None:
            return
        subject = self.store.get_subject(session.subject_id)
        calibration = None
        if session.calibration_id is not None:
            calibration = self.store.get_calibration(session.calibration_id)
        self._put_on_rig(
            self._subject_config(subject, calibration), _on_rig_of(subject, calibration)
        )

    def use_calibration(self, record: CalibrationRecord) -> None:
        """The subject on the rig was just calibrated: the controller uses it now."""
        subject = self.store.get_subject(record.subject_id)
        config = self._subject_config(subject, record)
        self._host.call("use_estimate", config.estimate, FrictionEstimate.of(config.controller))
        self._adopt(config, world_reset=False)
        self._on_rig = _on_rig_of(subject, record)

    def _adopt(self, config: RigConfig, world_reset: bool = True) -> None:
        """The rig now runs ``config``: a fresh rig after a crash is built from it, and
        the predictions of what it renders are remade; a fresh rig renders Earth."""
        self._config = config
        self._host.config = config
        self._predictors.clear()
        self._feasible.clear()
        if world_reset:
            self._world, self._intensity_request = PRESETS[config.world], AUTO
        self._snapshot_key = None

    def stop_walking(self) -> None:
        self._host.call("stop_walking")

    def estop(self, cause: str) -> int:
        """Request the e-stop; the rig applies it at its next tick, whatever the command
        channel holds. Returns the request's number for :meth:`estop_result`."""
        number = self._host.request_estop(cause)
        log.warning("e-stop: %s", cause)
        return number

    def estop_result(self, number: int) -> EstopResult:
        applied = self._host.estop_applied(number)
        if applied is None:
            return EstopResult(False, None, None)
        return EstopResult(True, applied.ticks, applied.latency_ms)

    def reset(self) -> None:
        """Leave FAULT or ESTOP; with the rig process gone, start a fresh one instead."""
        with self._host_lock:
            if self._host.alive:
                self._host.call("reset")
                return
            self._host.stop()
            self._start_rig()
            self.rig_restarts += 1
        log.warning("a fresh rig process started (%d since the server started)", self.rig_restarts)

    def update_settings(
        self, walking_speed_m_s: float | None, body_weight_support: float | None
    ) -> str | None:
        """Apply the given settings (both checked before either is applied), keeping the
        world within the actuators: "auto" follows the new a_max; a fixed intensity the
        new settings would put beyond it is lowered to it first (the blend done before
        the settings change), and the notice saying so is returned.

        Refused (ConflictError) while a blind session runs: its intensities were fixed
        at its speed and support; and while a calibration runs.
        """
        self._refuse_while_calibrating("the settings cannot be changed")
        with self.blind.lock:
            running = self.store.running_blind_session()
            if running is not None:
                raise ConflictError(
                    f"blind session {running} is running; its worlds' intensities were fixed "
                    "at its speed and support, which stay as they are until it is complete "
                    "or aborted"
                )
            settings = self.settings()
            speed = (
                settings["walking_speed_m_s"] if walking_speed_m_s is None else walking_speed_m_s
            )
            support = (
                settings["body_weight_support"]
                if body_weight_support is None
                else body_weight_support
            )
            # The rig's own checks, before a prediction is made for the values; both
            # reported if both are wrong.
            found = Collector()
            with found.check():
                check_walking_speed(speed)
            with found.check():
                check_support(support)
            found.done()
            world, request = self._world, self._intensity_request
            feasibility = self.feasibility(world.declared, speed, support)
            notice = None
            if request == AUTO:
                target = feasibility.auto_intensity
                if abs(target - world.intensity) > 5e-4:
                    notice = (
                        f"{world.name}: intensity auto, now {100 * target:.1f} % (was "
                        f"{100 * world.intensity:.1f} %) at {speed:.2f} m/s and "
                        f"{100 * support:.0f} % support"
                    )
            else:
                target = min(float(request), feasibility.a_max)
                if target < request:
                    notice = (
                        f"{world.name}: intensity lowered from {100 * request:.1f} % to "
                        f"{100 * target:.1f} %, the most the actuators render at "
                        f"{speed:.2f} m/s and {100 * support:.0f} % support"
                    )
                    self._intensity_request = target
            if target < world.intensity:
                # Down first, and wait for the blend: the new settings at the old
                # intensity could take the torque past the limits.
                self._render(world.declared.at(target))
                time.sleep(self._config.controller.blend_time_s + 0.05)
            self._host.call("update_settings", walking_speed_m_s, body_weight_support)
            if walking_speed_m_s is not None:
                self._walking_speed = float(walking_speed_m_s)
            if target > world.intensity:
                self._render(world.declared.at(target))
        if notice is not None:
            log.warning("%s", notice)
        return notice

    def inject_fault(self, kind: str, joint: str, value: float | None) -> float:
        """Break a part of the simulated robot; return the sim time it happened at (s).

        ``loop_stall`` is not the robot's: the loop itself sleeps ``value`` ms once, so
        the tick after it starts late, as a real stall would make it.
        """
        if kind == LOOP_STALL:
            if joint not in ("hip", "knee"):
                raise ParameterError("joint", f"must be 'hip' or 'knee', got {joint!r}")
            low, high = STALL_RANGE_MS
            if value is None or not low <= value <= high:
                raise ParameterError(
                    "value",
                    f"a loop stall needs its length in [{low:g}, {high:g}] ms, got {value!r}",
                )
        elif kind not in FAULT_KINDS:
            raise ParameterError("type", f"must be one of {list(FAULT_KINDS)}, got {kind!r}")

        # The rig logs the injection itself, after the events before it, so every break
        # has an audit entry in the order things happened.
        t_s = self._host.call("inject_fault", kind, joint, value)
        log.warning("fault injected: %s on the %s at t = %.3f s", kind, joint, t_s)
        return t_s

    def clear_faults(self) -> None:
        self._host.call("clear_faults")

    def safety_events(self, limit: int) -> list[SafetyEventRecord]:
        """The latest stored events (after storing the pending ones, so none is missed:
        the rig sends what it logged before it answers the flush)."""
        if self._host.alive:
            self._host.call("flush_events")
        try:
            self._store_events()
        except STORAGE_ERRORS as error:  # they stay queued; housekeeping retries
            log.warning("safety events not stored yet (%s); listed from memory", error)
        with self._events_lock:
            pending = list(self._unstored)
        stored = self.store.list_safety_events(limit)
        now = datetime.now(UTC)
        unstored = [
            SafetyEventRecord(id=0, **safety_event_values(event, n, now), rig_id=self.store.rig_id)
            for n, event in enumerate(reversed(pending))
        ]
        return (unstored + stored)[:limit]

    # -- threads ----------------------------------------------------------------------

    def read_ring(self) -> None:
        """Read the ticks published since the last read; offer the recorder its samples
        and the virtual guesser the running trial's muscle torque."""
        with self._ring_lock:
            host = self._host
            read = host.read_from(self._cursor)
            self._cursor = read.next_tick
            rows, recorder = read.rows, self.recorder
            if len(rows):
                self._dose.add(
                    rows[:, SLOT["walking"]],
                    rows[:, SLOT["safety_state"]],
                    rows[:, SLOT["gait_phase"]],
                    self._walking_speed,
                    rows[:, [SLOT["theta_hip"], SLOT["theta_knee"]]]
                    - rows[:, [SLOT["target_hip"], SLOT["target_knee"]]],
                )
            if recorder.current is not None:
                recorder.lose(read.lost)
                for row in rows[rows[:, SLOT["tick"]] % recorder.every == 0]:
                    world = self._worlds[int(row[SLOT["world_id"]])]
                    snapshot = snapshot_from(row, self._config, world, None)
                    recorder.offer(snapshot, int(row[SLOT["tick"]]))
            if self._virtual.collecting and len(rows):
                muscle = rows[:, [SLOT["tau_muscle_hip"], SLOT["tau_muscle_knee"]]]
                self._virtual.offer(
                    rows[:, SLOT["gait_phase"]],
                    muscle,
                    rows[:, [SLOT["theta_hip"], SLOT["theta_knee"]]],
                    rows[:, [SLOT["omega_hip"], SLOT["omega_knee"]]],
                )

    def _receive_events(self, events: list[SafetyEvent]) -> None:
        """The rig's reader thread: the supervisor's events, to be stored."""
        with self._events_lock:
            self._unstored += events

    def _housekeep(self) -> None:
        tasks: tuple[Callable[[], Any], ...] = (
            self.read_ring,
            self._store_events,
            self.recorder.flush,
            self.blind.end_due_trial,
        )
        while not self._stop.wait(self._period):
            for task in tasks:
                try:
                    task()
                except Exception:  # one failed write must not stop the others for good
                    log.exception(
                        "housekeeping task %s failed; retrying next period", task.__name__
                    )

    def _store_events(self) -> None:
        # Drained events stay in _unstored until a commit succeeds: a failed write is
        # retried next period, so the log never loses a fault.
        with self._events_lock:
            if not self._unstored:
                return
            self.store.add_safety_events(self._unstored)
            events, self._unstored = self._unstored, []
        self._last_event = events[-1]
        for event in events:
            if event.kind != "limit":
                log.warning(
                    "safety %s: %s -> %s (%s)%s",
                    event.kind,
                    event.from_state.value,
                    event.to_state.value,
                    event.cause,
                    f" [{event.joint}]" if event.joint else "",
                )
