"""The rig process: the simulated robot, subject, controller and supervisor at 1 kHz.

Started by :class:`app.server.rig_process.host.RigHost`; nothing else of the server runs here,
so no request, JSON encoding, viewer frame or garbage collection of the server can make
a tick late. The process has one thread, so its GIL is never contended: a helper thread
at normal priority, preempted while holding the GIL, would make the real-time loop wait
for it (a priority inversion, measured at 12 ms). What the loop sends (replies, safety
events) goes out through :class:`Outbox`, non-blocking, so a slow reader never blocks a
tick either.

The loop, each period:

1. sleep until the tick's absolute deadline (``start + n * period``, ros2_control's
   ``sleep_until``: no drift). If it wakes one or more whole periods late, the ticks
   it missed are *dropped* (counted): the controller did not run for them, so the robot
   and the subject coast through them with the drives holding their last command, which
   they disable after their command timeout (50 ms by default): then the tick's
   supervisor latches the loss of control. Beyond ``MAX_COAST_S`` the rest is dropped
   without simulating it (the clock is rebased), so a process stopped for minutes does
   not replay them;
2. apply a requested e-stop (a shared counter the server raises; it needs no channel);
3. check the server's heartbeat (a counter it advances every 10 ms): unchanged for
   longer than the host timeout, or the command pipe closed, and the rig stops as an
   e-stop does (cause "host lost"), then exits;
4. tick, publish the tick into the shared ring, update the statistics and the timing
   policy (:mod:`exo_core.rig.safety.timing`: late ticks counted, degraded episodes
   logged, a loop below half its rate a protective stop); a stall past the drives'
   timeout is measured (the rig's own CPU time over it, the machine's steal) and logged,
   so a stop the host caused is told from one the rig's own work caused;
5. send the replies to the commands applied before this tick (so a reply is seen only
   once a published tick shows its effect), then apply the commands waiting, a few per
   tick, between two ticks.

The garbage collector is off (everything from start-up frozen); a young-generation
collection runs once a second in a tick's slack, where it cannot delay a deadline.
"""

import gc
import logging
import math
import os
import pickle
import select
import signal
import struct
import sys
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from app.server.rig_process import realtime
from app.server.rig_process.shared import HEADER, SAFETY_STATES, SharedRig, lateness_bin
from app.server.rig_process.stalls import Stall, StallMeter
from exo_core.calibration import CalibrationRun, Phase
from exo_core.calibration.protocol import Collected
from exo_core.errors import ParameterError
from exo_core.model.body import LegModel
from exo_core.model.environments import World
from exo_core.rig.controller import FrictionEstimate
from exo_core.rig.layout import S
from exo_core.rig.rig import PUBLISHED_FIELDS, Rig, RigConfig
from exo_core.rig.safety import SafetyEvent, SafetyState, SafetyTransitionError
from exo_core.rig.safety.timing import LoopTiming

log = logging.getLogger("exoworlds.rig")

MAX_COMMANDS_PER_TICK = 8
COMMAND_SLACK_NS = 200_000  # commands stop this long before the next deadline
MAX_COAST_S = 1.0
GC_EVERY_NS = 1_000_000_000
GC_SLACK_NS = 500_000  # a collection runs only with this much time to the next deadline
RATE_WINDOW_NS = 1_000_000_000
STOP_TIMEOUT_S = 2.0  # the longest a stop waits for the torque to reach zero
ZERO_TORQUE_NM = 1e-3

EXIT_STOPPED = 0  # asked to stop by the server
EXIT_HOST_LOST = 3  # the server died or stopped its heartbeat

_ESTOP_REQUESTS = HEADER["estop_requests"]
_LIMITED = PUBLISHED_FIELDS.index("render_limited")
_STATE_CODE = {SafetyState[name]: code for code, name in enumerate(SAFETY_STATES)}


def main(
    config: RigConfig,
    shm_path: str,
    commands: Connection,
    replies: Connection,
    options: realtime.RealtimeOptions,
) -> None:
    """The process's entry point (see :class:`app.server.rig_process.host.RigHost`)."""
    # Ctrl-C reaches the whole process group; the server decides when the rig stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stop_asked = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop_asked.set())
    shared = SharedRig.attach(Path(shm_path))
    rig = Rig(config)
    obtained = realtime.obtain(options)
    shared["pid"] = os.getpid()
    shared["scheduler"] = int(obtained.scheduler == "SCHED_FIFO")
    shared["priority"] = obtained.priority
    shared["memory_locked"] = int(obtained.memory_locked)
    outbox = Outbox(replies)
    outbox.put(("ready", obtained))
    loop = RigLoop(rig, shared, commands, outbox, stop_asked)
    try:
        code = loop.run()
    finally:
        outbox.drain(1.0)
        shared.close()
    sys.exit(code)


class Outbox:
    """Messages to the server, written without ever blocking the loop.

    Each message is framed as :class:`multiprocessing.connection.Connection` frames it
    (a 4-byte big-endian length, then the pickle), so the server reads it with
    ``recv()``; the pipe is non-blocking, and what does not fit now is written at a
    later tick, in order.
    """

    def __init__(self, conn: Connection):
        self._fd = conn.fileno()
        self._conn = conn  # kept open for the fd's sake
        os.set_blocking(self._fd, False)
        self._pending = bytearray()

    def put(self, message: tuple) -> None:
        data = pickle.dumps(message, pickle.HIGHEST_PROTOCOL)
        self._pending += struct.pack("!i", len(data)) + data
        self.flush()

    def flush(self) -> None:
        pending = self._pending
        if not pending:
            return
        try:
            written = os.write(self._fd, pending)
        except BlockingIOError:
            return
        except OSError:  # the server has gone: nobody will read it
            pending.clear()
            return
        del pending[:written]

    def drain(self, timeout_s: float) -> None:
        """Before exiting: what is left, for up to ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while self._pending and time.monotonic() < deadline:
            self.flush()
            time.sleep(0.001)


class RigLoop:
    """The loop of the module docstring, over one rig and one shared mapping."""

    def __init__(
        self,
        rig: Rig,
        shared: SharedRig,
        commands: Connection,
        outbox: Outbox,
        stop_asked: threading.Event,
        *,
        clock: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
        stalls: StallMeter | None = None,
    ):
        self._clock, self._sleep = clock, sleep
        self._rig = rig
        self._shared = shared
        self._commands = commands
        # Connection.poll goes through selectors (~45 us a call); one poll object, ~1 us.
        self._poller = select.poll()
        self._poller.register(commands.fileno(), select.POLLIN)
        self._outbox = outbox
        self._stop_asked = stop_asked
        self._period_ns = round(rig.dt_s * 1e9)
        self._world_id = 0
        self._limited_at = -math.inf
        self._cause: str | None = None
        self._status_gen = shared.write_cause(None)
        self._estop_seen = shared["estop_requests"]
        self._estop_unacked = False
        self._stall_s = 0.0
        self._worst_heartbeat_age = 0
        self._beats, self._beat_at = shared["heartbeats"], clock()
        self._stalls = StallMeter() if stalls is None else stalls
        self._injected_stall = False
        self._host_stall = False  # the stall measured before this tick was the host's
        self._faulted = False  # the last published tick was in FAULT
        self.timing: LoopTiming | None = None  # made when the loop starts, on its clock
        self._replies: list[tuple] = []
        # (why, exit code, since when: the loop's clock in ns and the robot's in s)
        self._stopping: tuple[str, int, int, float] | None = None
        self._calibration: CalibrationRun | None = None
        self._ops: dict[str, Callable[..., Any]] = {
            "set_world": self._set_world,
            "start_walking": self._start_walking,
            "stop_walking": self._stop_walking,
            "reset": self._reset,
            "update_settings": self._update_settings,
            "inject_fault": self._inject_fault,
            "clear_faults": lambda: self._rig.clear_faults(),
            "flush_events": self._flush_events,
            "stop": self._stop_command,
            "load_rig": self._load_rig,
            "use_estimate": self._use_estimate,
            "calibration_start": self._calibration_start,
            "calibration_status": self._calibration_status,
            "calibration_collected": self._calibration_collected,
            "calibration_abort": self._calibration_abort,
        }

    # -- the loop ---------------------------------------------------------------------

    def run(self) -> int:
        shared, clock, sleep = self._shared, self._clock, self._sleep
        header, lateness = shared.header, shared.lateness
        period = self._period_ns
        max_coast = round(MAX_COAST_S * 1e9) // period
        stall_limit = round(self._rig.config.exo.command_timeout_s * 1e9)
        stalls = self._stalls
        self._rig.published()  # the first of each path's calls is not on the clock
        gc.collect()
        gc.freeze()
        gc.disable()
        start = clock()
        timing = self.timing = LoopTiming(period, start)
        shared["start_ns"] = start
        shared["period_ns"] = period
        shared["drive_timeout_ns"] = stall_limit
        shared["phase"] = 1  # running
        n = 0  # the next deadline's index, and the next slot (coasted ticks have theirs)
        ticks = dropped = cost_sum = worst_late = 0
        window_start, window_ticks = start, 0
        last_gc = finished = start
        stalls.ran()
        while True:
            rig = self._rig  # a command may have loaded another subject's rig
            deadline = start + n * period
            now = clock()
            if now < deadline:
                sleep((deadline - now) / 1e9)
                now = clock()
            late = now - deadline
            # Measured at once: the coasting below is the rig's own CPU time.
            stall = self._measure_stall(now - finished) if late > stall_limit else None
            missed = late // period
            if missed:
                coasted = min(missed, max_coast)
                for _ in range(coasted):
                    rig.coast(1)
                    self._publish(n, now)
                    n += 1
                if missed > coasted:  # beyond MAX_COAST_S: the clock is rebased
                    start += (missed - coasted) * period
                    shared["start_ns"] = start
                dropped += missed
            if header[_ESTOP_REQUESTS] != self._estop_seen:
                self._apply_estop()
            if self._stopping is None:
                self._check_host(now)
            rig.tick()
            if self._calibration is not None:
                self._calibration.step()
            if timing.tick(now, late):
                self._timing_changed(timing)
            if stall is not None:
                self._log_stall(stall)
                self._host_stall = stall.host
            if (lost := timing.control_lost(now)) is not None:
                rig.lose_control(lost)
            self._publish(n, now)
            self._host_stall = False
            if self._estop_unacked:  # once a published slot shows it
                shared["estop_applied"] = self._estop_seen
                self._estop_unacked = False
            n += 1
            ticks += 1
            finished = clock()
            stalls.ran()
            cost_sum += finished - now
            if late > worst_late:
                worst_late = late
                shared["worst_late_ns"] = late
            lateness[lateness_bin(late)] += 1
            if finished - window_start >= RATE_WINDOW_NS:
                shared["rate_mhz"] = (ticks - window_ticks) * 10**12 // (finished - window_start)
                window_start, window_ticks = finished, ticks
                self._publish_timing(timing)
            shared["ticks"] = ticks
            shared["overruns"] = timing.late_ticks
            shared["dropped"] = dropped
            shared["cost_sum_ns"] = cost_sum
            self._after_tick(start + n * period)
            if self._stopping is not None and self._stopped(clock()):
                return self._stopping[1]
            if self._stall_s:
                stall, self._stall_s = self._stall_s, 0.0
                self._injected_stall = True
                sleep(stall)
            elif finished - last_gc > GC_EVERY_NS and start + n * period - clock() > GC_SLACK_NS:
                gc.collect(1)
                stalls.sample_steal()
                last_gc = finished

    # -- timing -----------------------------------------------------------------------

    def _timing_changed(self, timing: LoopTiming) -> None:
        """An episode of degraded timing began or ended: logged once each way."""
        self._log_after_the_supervisor("timing", None, timing.change.cause)
        self._publish_timing(timing)

    def _publish_timing(self, timing: LoopTiming) -> None:
        shared = self._shared
        since = timing.degraded_since_ns
        shared["degraded_since_ns"] = -1 if since is None else since
        shared["degraded_episodes"] = timing.episodes
        shared["degraded_ns"] = timing.degraded_ns
        shared["window_worst_stall_ns"] = timing.window_worst_stall_ns
        shared["window_late_ppm"] = round(timing.window_late_share * 1e6)

    def _measure_stall(self, stalled_ns: int) -> Stall | None:
        """A stall past the drives' command timeout: who caused it, with the figures (None
        for the operator's loop_stall, logged when it was injected)."""
        injected, self._injected_stall = self._injected_stall, False
        return None if injected else self._stalls.measure(stalled_ns)

    def _log_stall(self, stall: Stall) -> None:
        shared = self._shared
        key = "host_stalls" if stall.host else "rig_stalls"
        shared[key] = shared[key] + 1
        self._log_after_the_supervisor("timing", None, stall.cause)

    def _log_after_the_supervisor(self, kind: str, joint: str | None, cause: str) -> None:
        """An event of the loop's own, sent after what the supervisor logged before it, so
        the log keeps the order things happened in; it changes no state."""
        rig = self._rig
        state = rig.safety_state[0]
        event = SafetyEvent(rig.t_s, kind, state, state, joint, cause)
        self._outbox.put(("events", [*rig.drain_safety_events(), event]))

    def _publish(self, tick: int, now: int) -> None:
        rig = self._rig
        values = rig.published()
        if values[_LIMITED]:
            self._limited_at = values[0]
        state, cause = rig.safety_state
        faulted = state is SafetyState.FAULT
        if faulted and not self._faulted:
            shared = self._shared
            shared["protective_stops"] += 1
            if self._host_stall:
                shared["host_stall_stops"] += 1
        self._faulted = faulted
        if cause is not self._cause:
            self._cause = cause
            self._status_gen = self._shared.write_cause(cause)
        self._shared.publish(
            tick,
            (
                tick,
                now,
                *values,
                rig.walking,
                self._world_id,
                _STATE_CODE[state],
                self._status_gen,
                self._limited_at,
                rig.body_weight_support,
                rig.drives_on,
                rig.drives_timed_out,
            ),
        )

    def _after_tick(self, next_deadline: int) -> None:
        """Events and replies out, then the waiting commands in (a few, with slack)."""
        outbox = self._outbox
        events = self._rig.drain_safety_events()
        if events:
            outbox.put(("events", events))
        if self._replies:
            for reply in self._replies:
                outbox.put(reply)
            self._replies = []
        outbox.flush()
        if self._stop_asked.is_set() and self._stopping is None:
            self._begin_stop("stopped by SIGTERM", EXIT_STOPPED)
        commands = self._commands
        clock = self._clock
        for _ in range(MAX_COMMANDS_PER_TICK):
            if next_deadline - clock() < COMMAND_SLACK_NS:
                return
            try:
                if not self._poller.poll(0):
                    return
                call_id, op, args = commands.recv()
            except (EOFError, OSError):
                if self._stopping is None:
                    self._host_lost("the server closed the command channel")
                return
            self._replies.append(("reply", call_id, *self._apply(op, args)))

    def _apply(self, op: str, args: tuple) -> tuple:
        try:
            return ("ok", self._ops[op](*args))
        except ParameterError as error:
            return ("parameter", error.field, error.reason)
        except SafetyTransitionError as error:
            return ("transition", str(error))
        except Exception as error:  # a bug must reach the server's log, not end the loop
            return ("internal", f"{op}: {type(error).__name__}: {error}")

    # -- e-stop, host watch, stopping -------------------------------------------------

    def _apply_estop(self) -> None:
        shared = self._shared
        number = shared["estop_requests"]
        self._rig.estop(shared.estop_cause())
        self._estop_seen = number
        self._estop_unacked = True
        shared["estop_applied_ns"] = self._clock()
        # Controller ticks, not slots: ticks the robot coasted through ran no controller.
        shared["estop_applied_ticks"] = shared["ticks"] + 1

    def _check_host(self, now: int) -> None:
        """The heartbeat is a counter: its age is the time since it last moved."""
        shared = self._shared
        beats = shared["heartbeats"]
        if beats != self._beats:
            self._beats, self._beat_at = beats, now
        age = now - self._beat_at
        if age > self._worst_heartbeat_age:
            self._worst_heartbeat_age = age
            shared["worst_heartbeat_age_ns"] = age
        if age > shared["host_timeout_ns"]:
            self._host_lost(f"no heartbeat from the server for {age / 1e6:.0f} ms")

    def _host_lost(self, why: str) -> None:
        self._begin_stop(f"host lost: {why}", EXIT_HOST_LOST)
        self._shared["phase"] = 2  # host_lost

    def _begin_stop(self, why: str, code: int) -> None:
        """Stop as an e-stop does: the supervisor ramps the torque to zero."""
        self._rig.estop(why)
        self._stopping = (why, code, self._clock(), self._rig.t_s)
        if code == EXIT_STOPPED:
            self._shared["phase"] = 3  # stopping

    def _stopped(self, now: int) -> bool:
        """Once the torque is zero (or the stop took too long), power the drives off."""
        rig = self._rig
        why, code, since, since_t = self._stopping
        truth = rig.truth
        zero = (
            not rig.safety.ramping
            and abs(truth.tau_motor1) < ZERO_TORQUE_NM
            and abs(truth.tau_motor2) < ZERO_TORQUE_NM
        )
        if not zero and now - since < STOP_TIMEOUT_S * 1e9:
            return False
        rig.robot.deactivate()
        self._shared["phase"] = 4  # stopped
        print(
            f"exoworlds rig: {why}; torque {truth.tau_motor1:.6f} / {truth.tau_motor2:.6f} Nm "
            f"after {(now - since) / 1e6:.0f} ms ({(rig.t_s - since_t) * 1e3:.0f} ms of robot "
            f"time), drives off; rig process exits ({code})",
            file=sys.stderr,
            flush=True,
        )
        return True

    # -- commands ---------------------------------------------------------------------

    def _set_world(self, env: World, world_id: int) -> None:
        if self._calibrating():
            raise SafetyTransitionError("a calibration is running")
        self._rig.set_world(env)
        self._world_id = world_id

    def _start_walking(self) -> None:
        rig = self._rig
        if self._calibrating():
            raise SafetyTransitionError("a calibration is running; abort it to walk")
        if not (rig.walking and rig.safety_state[0] is SafetyState.ACTIVE):
            rig.start_walking()  # a repeated start while walking changes nothing

    def _stop_walking(self) -> None:
        """Stop means stop: a calibration running ends too."""
        self._calibration_abort("stopped by the operator")
        self._rig.stop_walking()

    def _reset(self) -> None:
        self._rig.reset()

    def _calibrating(self) -> bool:
        run = self._calibration
        return run is not None and run.phase is Phase.RUNNING

    def _load_rig(self, config: RigConfig) -> None:
        """Another subject on the robot (its leg, the controller's estimate of it): a
        fresh rig between two ticks (about a millisecond), on the same clock, standing.
        Only with the drives off and the subject not walking."""
        old = self._rig
        if self._calibrating():
            raise SafetyTransitionError("a calibration is running")
        state = old.safety_state[0]
        if state is not SafetyState.IDLE or old.walking:
            raise SafetyTransitionError(
                f"another subject can be put on the rig only with the drives off and the "
                f"subject not walking (the rig is {state.name.lower()}"
                f"{', walking' if old.walking else ''})"
            )
        events = old.drain_safety_events()
        if events:
            self._outbox.put(("events", events))
        rig = Rig(config)
        rig.state[S.T] = rig.state[S.F_T] = old.t_s
        self._rig, self._world_id, self._calibration = rig, 0, None

    def _use_estimate(self, leg: LegModel, friction: FrictionEstimate | None) -> None:
        if self._calibrating():
            raise SafetyTransitionError("a calibration is running")
        self._rig.use_estimate(leg, friction)

    def _calibration_start(self) -> None:
        if self._calibrating():
            raise SafetyTransitionError("a calibration is already running")
        run = CalibrationRun(self._rig)
        run.start()  # refused while walking, or from FAULT or ESTOP
        self._calibration = run

    def _calibration_status(self) -> dict | None:
        run = self._calibration
        if run is None:
            return None
        return {
            "phase": run.phase.value,
            "progress": run.progress,
            "step": run.step_name,
            "elapsed_s": run.elapsed_s,
            "duration_s": run.duration_s,
            "why": run.why,
        }

    def _calibration_collected(self) -> Collected:
        """A finished run's measurements (and the run is forgotten)."""
        run = self._calibration
        if run is None or run.phase is not Phase.DONE:
            raise SafetyTransitionError("no calibration has finished")
        self._calibration = None
        return run.collected()

    def _calibration_abort(self, why: str) -> None:
        if self._calibrating():
            self._calibration.abort(why)

    def _update_settings(self, speed: float | None, support: float | None) -> None:
        """Both checked before either stays applied."""
        rig = self._rig
        previous = rig.body_weight_support
        if support is not None:
            rig.set_body_weight_support(support)
        if speed is not None:
            try:
                rig.set_walking_speed(speed)
            except ParameterError:
                rig.set_body_weight_support(previous)
                raise

    def _inject_fault(self, kind: str, joint: str, value: float | None) -> float:
        """Break a part of the robot; the injection is logged after what came before it."""
        rig = self._rig
        if kind == "loop_stall":
            self._stall_s = value / 1e3
        else:
            rig.inject_fault(kind, joint, value)
        amount = "" if value is None else f" ({value:g})"
        self._log_after_the_supervisor("fault", joint, f"injected by the operator: {kind}{amount}")
        return rig.t_s

    def _flush_events(self) -> None:
        events = self._rig.drain_safety_events()
        if events:
            self._outbox.put(("events", events))

    def _stop_command(self, why: str) -> None:
        if self._stopping is None:
            self._begin_stop(why, EXIT_STOPPED)
