"""Calibrating a subject on the robot: the routine in the rig process, the fit here.

``POST /api/subjects/{id}/calibration`` puts the subject on the rig (its simulated leg,
:meth:`app.server.runtime.Runtime.load_subject`) and starts the routine
(:mod:`exo_core.calibration.protocol`) in the rig process, where every tick of it passes
the safety supervisor. A monitor thread follows its progress; once it has collected
everything, the fit (:mod:`exo_core.calibration.identify`, a few tenths of a second of
least squares) runs in that thread, never in the rig's loop. An accepted fit is stored
(with the estimate it replaces) and the controller uses it at once; a refused fit is
reported with its reason and what to do, and stored nowhere; an aborted routine (the
operator, a stop, an e-stop, a fault) stores nothing either.
"""

import logging
import threading
import time
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

from app.server.persistence import ConflictError, NotFoundError
from exo_core.calibration.identify import CalibrationRefused, identify, leg_values
from exo_core.rig.rig import controller_estimates
from exo_core.rig.safety import SafetyTransitionError

if TYPE_CHECKING:
    from app.server.runtime import Runtime

log = logging.getLogger("exoworlds")

POLL_S = 0.1  # how often the monitor asks the rig process how far it is
STANDSTILL_WAIT_S = 2.0

IDLE, RUNNING, IDENTIFYING, DONE, REFUSED, ABORTED = (
    "idle",
    "running",
    "identifying",
    "done",
    "refused",
    "aborted",
)


@dataclass
class CalibrationStatus:
    """The latest routine: where it is, and how it ended."""

    state: str = IDLE
    subject_id: int | None = None
    progress: float = 0.0  # 0..1 of the routine's robot time
    step: str = ""
    elapsed_s: float = 0.0
    duration_s: float = 0.0
    started_at: datetime | None = None
    reason: str | None = None  # refused or aborted: why
    advice: str | None = None  # refused: what to do
    calibration_id: int | None = None  # done: the stored calibration
    result: dict[str, Any] | None = None  # done: Identification.to_dict()

    def to_dict(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "subject_id": self.subject_id,
            "progress": self.progress,
            "step": self.step,
            "elapsed_s": self.elapsed_s,
            "duration_s": self.duration_s,
            "started_at": self.started_at,
            "reason": self.reason,
            "advice": self.advice,
            "calibration_id": self.calibration_id,
            "result": self.result,
        }


class Calibrations:
    """The calibration routine as a service over the runtime; see the module docstring."""

    def __init__(self, runtime: "Runtime"):
        self._runtime = runtime
        self._lock = threading.Lock()
        self._status = CalibrationStatus()
        self._monitor: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self._status.state in (RUNNING, IDENTIFYING)

    def status(self) -> dict[str, Any]:
        with self._lock:
            return self._status.to_dict()

    def start(self, subject_id: int) -> dict[str, Any]:
        """Start calibrating the subject (see the module docstring). ConflictError while
        walking, blinded, in a fault or an e-stop, or while a calibration runs."""
        runtime = self._runtime
        with self._lock:
            if self.running:
                raise ConflictError(
                    f"a calibration of subject {self._status.subject_id} is running; "
                    "wait for it or abort it (POST /api/calibration/abort)"
                )
            subject = runtime.store.get_subject(subject_id)
            if subject is None:
                raise NotFoundError(f"no subject has id {subject_id}")
            runtime.check_calibration_allowed()
            runtime.load_subject(subject_id)
            self._start_when_still()
            now = runtime.rig_call("calibration_status") or {}
            self._status = CalibrationStatus(
                state=RUNNING,
                subject_id=subject_id,
                step=now.get("step", "starting"),
                duration_s=now.get("duration_s", 0.0),
                started_at=datetime.now(UTC),
            )
            # The fit is against the record as it is now: an edit meanwhile (mass,
            # height) must not change what this routine is compared with.
            self._monitor = threading.Thread(
                target=self._follow, args=(subject,), name="exoworlds-calibration", daemon=True
            )
            self._monitor.start()
            log.info("calibration of subject %d started", subject_id)
            return self._status.to_dict()

    def _start_when_still(self) -> None:
        """Start the routine once the subject has come to a stop (a second after
        walking, its cadence fades out): refused after STANDSTILL_WAIT_S."""
        deadline = time.monotonic() + STANDSTILL_WAIT_S
        while True:
            try:
                self._runtime.rig_call("calibration_start")
                return
            except SafetyTransitionError as error:
                if "standing still" not in str(error) or time.monotonic() > deadline:
                    raise
            time.sleep(POLL_S)

    def abort(self, why: str = "aborted by the operator") -> dict[str, Any]:
        """Abort the running routine (ConflictError if none runs)."""
        if self._status.state != RUNNING:
            raise ConflictError("no calibration is running")
        self._runtime.rig_call("calibration_abort", why)
        self.wait(2.0)
        return self.status()

    def wait(self, timeout_s: float) -> None:
        """Until the monitor has finished (for tests and for a stopping server)."""
        monitor = self._monitor
        if monitor is not None:
            monitor.join(timeout_s)

    def _set(self, **changes: Any) -> None:
        with self._lock:
            self._status = replace(self._status, **changes)

    def _follow(self, subject) -> None:
        runtime = self._runtime
        subject_id = subject.id
        try:
            while True:
                time.sleep(POLL_S)
                now = runtime.rig_call("calibration_status")
                if now is None:
                    self._set(state=ABORTED, reason="the rig was replaced", step="aborted")
                    return
                self._set(
                    progress=now["progress"],
                    step=now["step"],
                    elapsed_s=now["elapsed_s"],
                    duration_s=now["duration_s"],
                )
                if now["phase"] == "aborted":
                    self._set(state=ABORTED, reason=now["why"], step="aborted")
                    log.warning("calibration of subject %d aborted: %s", subject_id, now["why"])
                    return
                if now["phase"] == "done":
                    break
            self._set(state=IDENTIFYING, step="fitting the leg's model")
            collected = runtime.rig_call("calibration_collected")
            self._identify(subject, collected)
        except Exception as error:  # the rig died, the database failed: say so, store nothing
            log.exception("calibration of subject %d failed", subject_id)
            self._set(state=ABORTED, reason=f"{type(error).__name__}: {error}", step="aborted")

    def _identify(self, subject, collected) -> None:
        runtime = self._runtime
        subject_id = subject.id
        config = runtime.rig_config
        anthropometric = runtime.anthropometric_estimate(subject)
        controller = config.controller
        _, links = controller_estimates(config)
        try:
            found = identify(
                collected,
                anthropometric,
                (controller.cuff_stiffness_hip_nm_rad, controller.cuff_stiffness_knee_nm_rad),
                links,
            )
        except CalibrationRefused as refusal:
            self._set(state=REFUSED, reason=refusal.reason, advice=refusal.advice, step="refused")
            log.warning("calibration of subject %d refused: %s", subject_id, refusal.reason)
            return
        replaced = config.estimate or anthropometric
        record = runtime.store.add_calibration(
            subject_id,
            body_mass_kg=subject.body_mass_kg,
            height_m=subject.height_m,
            residual_nm=found.residual_nm,
            duration_s=found.duration_s,
            result=found.to_dict(),
            estimate=leg_values(found.leg),
            friction=found.friction.to_dict(),
            replaced=leg_values(replaced),
        )
        runtime.use_calibration(record)
        self._set(
            state=DONE,
            step="done",
            progress=1.0,
            calibration_id=record.id,
            result=record.result,
        )
        log.info(
            "calibration %d of subject %d stored and in use (residual %.3f / %.3f Nm)",
            record.id,
            subject_id,
            *found.residual_nm,
        )
