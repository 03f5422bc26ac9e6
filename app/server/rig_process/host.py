"""The server's side of the rig process: start it, watch it, talk to it, stop it.

Three channels cross the process boundary (see :mod:`app.server.rig_process.shared` and
:mod:`app.server.rig_process.child`):

- the shared mapping: every tick's slot (read without blocking the rig), the loop's
  statistics, the server's heartbeat and the e-stop request, which the rig reads every
  tick and so acts on at its next tick whatever the command channel holds;
- a command pipe (server to rig): operator actions, each applied between two ticks;
- a reply pipe (rig to server): replies, carrying the same errors the rig raised, and
  the supervisor's safety events, in the order they happened.

One thread here reads the reply pipe and watches the process: when the rig dies, every
waiting call fails at once with :class:`RigUnavailable` (HTTP 503) and ``on_exit``
tells the runtime. The heartbeat (:mod:`app.server.rig_process.heartbeat`) beats without the
interpreter's lock. The rig is started with the ``forkserver`` method, whose server has
the rig's modules and compiled tick loaded, so a (re)start takes milliseconds and forks
no thread of the web server.
"""

import contextlib
import itertools
import logging
import multiprocessing
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import wait

from app.server.rig_process import child
from app.server.rig_process.heartbeat import Heartbeat
from app.server.rig_process.realtime import Obtained, RealtimeOptions
from app.server.rig_process.shared import (
    HEADER,
    PHASES,
    SAFETY_STATES,
    SLOT,
    RingRead,
    SharedRig,
    lateness_bin_edges_ms,
    lateness_quantile_ms,
)
from exo_core.errors import ParameterError
from exo_core.model.environments import World
from exo_core.rig.rig import PUBLISHED_FIELDS, RigConfig, Snapshot, snapshot_of
from exo_core.rig.safety import SafetyEvent, SafetyTransitionError
from exo_core.rig.safety.timing import DEGRADED_HINT

log = logging.getLogger("exoworlds")

START_TIMEOUT_S = 60.0  # a first start on a fresh machine compiles the tick kernel
CALL_TIMEOUT_S = 5.0
STOP_TIMEOUT_S = 5.0
FRESH_WITHIN_NS = 5_000_000  # a slot older than this is not fresh (the rig is stalled)

_context = multiprocessing.get_context("forkserver")
_context.set_forkserver_preload(["app.server.rig_process.preload"])
_PUBLISHED = slice(SLOT["t_s"], SLOT["t_s"] + len(PUBLISHED_FIELDS))


class RigUnavailable(RuntimeError):
    """No rig process answers (it died, or is stopping): HTTP 503, with what to do."""


@dataclass(frozen=True, slots=True)
class LoopStats:
    """Timing of the rig's loop, as ``GET /api/health`` reports it.

    sim_lag_ms: wall time elapsed minus simulated time elapsed, now. worst_sim_lag_ms:
    the largest lag at any wake-up. overruns: ticks that started more than 1 ms (the
    timing policy's ``late_s``) after their deadline. dropped_ticks: controller ticks
    skipped after a late wake-up (the robot coasted through them). p99/p999: quantiles
    of every tick's lateness.
    """

    running: bool
    target_rate_hz: float
    rate_hz: float
    ticks: int
    sim_lag_ms: float
    worst_sim_lag_ms: float
    worst_tick_late_ms: float
    p99_tick_late_ms: float
    p999_tick_late_ms: float
    overruns: int
    dropped_ticks: int
    tick_cost_us: float
    worst_heartbeat_age_ms: float


@dataclass(frozen=True, slots=True)
class TimingStatus:
    """The timing policy's view of the loop (:mod:`exo_core.rig.safety.timing`), as the
    health route and every telemetry frame carry it: whether an episode of degraded
    timing is running and since when (s ago), the worst stall and the share of late
    ticks in the policy's window, the episodes and time degraded so far, the stalls past
    the drives' timeout by who caused them, and the protective stops (entries into
    FAULT), those on waking from a host stall among them."""

    degraded: bool
    since_s: float | None
    worst_stall_ms: float
    late_share: float
    episodes: int
    degraded_s: float
    late_ticks: int
    host_stalls: int
    rig_stalls: int
    protective_stops: int
    host_stall_stops: int
    drive_timeout_ms: float
    hint: str | None


@dataclass(frozen=True, slots=True)
class EstopApplied:
    """When the rig applied an e-stop: ``ticks`` counts the ticks from the request to the
    one that applied it (1: the very next tick), ``latency_ms`` request to that tick."""

    ticks: int
    latency_ms: float


class _Call:
    __slots__ = ("done", "reply")

    def __init__(self) -> None:
        self.done = threading.Event()
        self.reply: tuple = ()


def _error(reply: tuple) -> Exception:
    kind = reply[0]
    if kind == "parameter":
        return ParameterError(reply[1], reply[2])
    if kind == "transition":
        return SafetyTransitionError(reply[1])
    if kind == "unavailable":
        return RigUnavailable(reply[1])
    return RuntimeError(f"the rig process failed: {reply[1]}")


def exit_text(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        return f"killed by {signal.Signals(-code).name}"
    return {child.EXIT_STOPPED: "stopped", child.EXIT_HOST_LOST: "stopped: host lost"}.get(
        code, f"exit code {code}"
    )


class RigHost:
    """One rig process; a fresh rig is a fresh :class:`RigHost`.

    Parameters
    ----------
    config : RigConfig
        The rig the process builds.
    options : RealtimeOptions
        The scheduling it asks for.
    host_timeout_s : float
        How stale the heartbeat may get before the rig stops itself ("host lost").
    on_events : callable(list[SafetyEvent])
        Called in the reader thread with the supervisor's events, oldest first.
    on_exit : callable(int)
        Called in the reader thread once the process has ended, with its exit code.
    """

    def __init__(
        self,
        config: RigConfig,
        options: RealtimeOptions,
        *,
        host_timeout_s: float,
        on_events: Callable[[list[SafetyEvent]], None],
        on_exit: Callable[[int], None],
    ):
        self.config = config
        self._options = options
        self._host_timeout_ns = round(host_timeout_s * 1e9)
        self._on_events = on_events
        self._on_exit = on_exit
        self._shared: SharedRig | None = None
        self._process = None
        self._commands = None
        self._replies = None
        self._send_lock = threading.Lock()
        self._calls: dict[int, _Call] = {}
        self._calls_lock = threading.Lock()
        self._ids = itertools.count()
        self._estop_lock = threading.Lock()
        self._ready = threading.Event()
        self._heartbeat: Heartbeat | None = None
        self._threads: list[threading.Thread] = []
        self.obtained: Obtained | None = None
        self.exit_code: int | None = None
        self.stopping = False

    # -- lifecycle --------------------------------------------------------------------

    def start(self) -> None:
        """Start the process and return once its loop runs (RuntimeError if it cannot)."""
        shared = self._shared = SharedRig.create()
        shared["host_timeout_ns"] = self._host_timeout_ns
        heartbeats = HEADER["heartbeats"]
        self._heartbeat = Heartbeat(
            shared.header[heartbeats : heartbeats + 1], self._options.priority
        )
        self._heartbeat.start()
        commands_in, commands_out = _context.Pipe(duplex=False)
        replies_in, replies_out = _context.Pipe(duplex=False)
        self._process = _context.Process(
            target=child.main,
            args=(self.config, str(shared.path), commands_in, replies_out, self._options),
            name="exoworlds-rig",
            # Daemonic: should this process exit without stopping it, multiprocessing
            # sends it SIGTERM, and it stops as a stop command does.
            daemon=True,
        )
        self._process.start()
        commands_in.close()
        replies_out.close()
        self._commands, self._replies = commands_out, replies_in
        reader = threading.Thread(target=self._read, name="exoworlds-rig-reader", daemon=True)
        reader.start()
        self._threads = [reader]
        if not self._ready.wait(START_TIMEOUT_S) or self.exit_code is not None:
            self.stop()
            raise RuntimeError(
                f"the rig process did not start ({exit_text(self.exit_code)}); see the log"
            )
        shared.unlink()  # both sides have it mapped; no name is left behind on a crash
        deadline = time.monotonic() + 1.0
        while shared["head"] == 0 and time.monotonic() < deadline:
            time.sleep(0.001)  # readers may then count on a first tick
        obtained = self.obtained
        if obtained.scheduler != "SCHED_FIFO":
            log.warning(
                "the rig runs without real-time scheduling (%s, niceness %d): its deadlines "
                "may slip on a busy machine. Run as root, or in a container with "
                "--cap-add SYS_NICE --ulimit rtprio=99 --ulimit memlock=-1",
                obtained.note,
                obtained.priority,
            )
        elif obtained.note:
            log.warning("rig process: %s", obtained.note)
        log.info(
            "rig process %d: %s priority %d, memory %slocked, CPUs %s",
            self._process.pid,
            obtained.scheduler,
            obtained.priority,
            "" if obtained.memory_locked else "not ",
            list(obtained.cpus),
        )

    def stop(self) -> None:
        """Ask the rig to ramp its torque to zero and exit; kill it if it does not."""
        self.stopping = True
        process = self._process
        if process is not None and process.is_alive():
            with contextlib.suppress(RigUnavailable, OSError):
                self.call("stop", "the server is stopping", timeout_s=1.0)
            process.join(STOP_TIMEOUT_S)
            if process.is_alive():
                log.error("rig process %d did not stop; killing it", process.pid)
                process.kill()
                process.join(STOP_TIMEOUT_S)
        if self._heartbeat is not None:
            self._heartbeat.stop()
            self._heartbeat = None  # it holds a view of the mapping, which must close
        for thread in self._threads:
            thread.join(STOP_TIMEOUT_S)
        for conn in (self._commands, self._replies):
            if conn is not None:
                conn.close()
        if self._shared is not None:
            # Unlinked, not closed: a reader may still hold this host's mapping (a
            # request that began before a fresh rig replaced this one); it goes with
            # the last reference.
            self._shared.unlink()

    @property
    def alive(self) -> bool:
        return self.exit_code is None and self._process is not None

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    def unavailable(self) -> RigUnavailable:
        return RigUnavailable(
            f"the rig process has stopped ({exit_text(self.exit_code)}); its drives are off, "
            "so no torque reaches the leg. POST /api/estop/reset starts a fresh rig"
        )

    # -- commands ---------------------------------------------------------------------

    def call(self, op: str, *args, timeout_s: float = CALL_TIMEOUT_S):
        """Apply ``op`` in the rig between two ticks; its result, or the error it raised."""
        if not self.alive:
            raise self.unavailable()
        pending = _Call()
        with self._calls_lock:
            call_id = next(self._ids)
            self._calls[call_id] = pending
        try:
            with self._send_lock:
                self._commands.send((call_id, op, args))
        except OSError:
            with self._calls_lock:
                self._calls.pop(call_id, None)
            raise self.unavailable() from None
        if not pending.done.wait(timeout_s):
            with self._calls_lock:
                self._calls.pop(call_id, None)
            raise RigUnavailable(f"the rig process did not answer {op!r} within {timeout_s:g} s")
        kind, *rest = pending.reply
        if kind == "ok":
            return rest[0]
        raise _error(pending.reply)

    def request_estop(self, cause: str) -> int:
        """Raise the shared e-stop request (the rig applies it at its next tick)."""
        if not self.alive:
            raise self.unavailable()
        with self._estop_lock:
            return self._shared.request_estop(cause, time.monotonic_ns())

    def estop_applied(self, number: int) -> EstopApplied | None:
        """How e-stop ``number`` was applied, or None if the rig has not applied it yet."""
        shared = self._shared
        if shared is None or shared["estop_applied"] < number:
            return None
        ticks = shared["estop_applied_ticks"] - shared["estop_request_ticks"]
        latency = max(0, shared["estop_applied_ns"] - shared["estop_request_ns"])
        return EstopApplied(ticks, latency / 1e6)

    # -- reading the shared state -----------------------------------------------------

    def latest(self):
        """The newest tick's slot (a float64 row of SLOT_FIELDS), or None."""
        return None if self._shared is None else self._shared.latest()

    @property
    def head(self) -> int:
        """Ticks published so far: the index of the next one."""
        return self._shared["head"]

    def read_from(self, first: int) -> RingRead:
        return self._shared.read_from(first)

    def cause(self) -> tuple[int, str | None]:
        return self._shared.cause()

    def fresh(self, row) -> bool:
        """Whether ``row`` is recent: the rig is alive and ticked within 5 ms."""
        return self.alive and bool(time.monotonic_ns() - row[SLOT["wall_ns"]] <= FRESH_WITHIN_NS)

    @property
    def phase(self) -> str:
        return PHASES[self._shared["phase"]]

    def stats(self) -> LoopStats:
        shared = self._shared
        if shared is None:
            return LoopStats(False, 1000.0, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0, 0.0, 0.0)
        period = shared["period_ns"] or 1_000_000
        ticks = shared["ticks"]
        now = time.monotonic_ns()
        running = self.alive and shared["phase"] == 1
        start, head = shared["start_ns"], shared["head"]
        lag = max(0, now - start - head * period) if running and start else 0
        elapsed = now - start if start else 0
        rate = shared["rate_mhz"] / 1e3 or (ticks * 1e9 / elapsed if elapsed > 0 else 0.0)
        histogram = shared.lateness.copy()
        return LoopStats(
            running=running,
            target_rate_hz=1e9 / period,
            rate_hz=rate if running else 0.0,
            ticks=ticks,
            sim_lag_ms=lag / 1e6,
            worst_sim_lag_ms=shared["worst_late_ns"] / 1e6,
            worst_tick_late_ms=shared["worst_late_ns"] / 1e6,
            p99_tick_late_ms=lateness_quantile_ms(histogram, 0.99),
            p999_tick_late_ms=lateness_quantile_ms(histogram, 0.999),
            overruns=shared["overruns"],
            dropped_ticks=shared["dropped"],
            tick_cost_us=shared["cost_sum_ns"] / ticks / 1e3 if ticks else 0.0,
            worst_heartbeat_age_ms=shared["worst_heartbeat_age_ns"] / 1e6,
        )

    def lateness(self) -> tuple[list[float], list[int]]:
        """The tick-lateness histogram since the rig started: each bin's upper edge (ms)
        and its count."""
        counts = [] if self._shared is None else self._shared.lateness.tolist()
        return lateness_bin_edges_ms()[: len(counts)], counts

    def timing(self) -> TimingStatus:
        shared = self._shared
        if shared is None:
            return TimingStatus(False, None, 0.0, 0.0, 0, 0.0, 0, 0, 0, 0, 0, 0.0, None)
        now = time.monotonic_ns()
        since = shared["degraded_since_ns"]
        degraded = since >= 0
        running = now - since if degraded else 0
        return TimingStatus(
            degraded=degraded,
            since_s=running / 1e9 if degraded else None,
            worst_stall_ms=shared["window_worst_stall_ns"] / 1e6,
            late_share=shared["window_late_ppm"] / 1e6,
            episodes=shared["degraded_episodes"],
            degraded_s=(shared["degraded_ns"] + running) / 1e9,
            late_ticks=shared["overruns"],
            host_stalls=shared["host_stalls"],
            rig_stalls=shared["rig_stalls"],
            protective_stops=shared["protective_stops"],
            host_stall_stops=shared["host_stall_stops"],
            drive_timeout_ms=shared["drive_timeout_ns"] / 1e6,
            hint=DEGRADED_HINT if degraded else None,
        )

    # -- threads ----------------------------------------------------------------------

    def _read(self) -> None:
        process, replies = self._process, self._replies
        while True:
            ready = wait([replies, process.sentinel])
            if replies not in ready:
                break  # the process ended; what it sent before is read below
            try:
                self._dispatch(replies.recv())
            except (EOFError, OSError):
                break
        try:
            while replies.poll():
                self._dispatch(replies.recv())
        except (EOFError, OSError):
            pass
        process.join()
        self.exit_code = process.exitcode
        self._ready.set()
        with self._calls_lock:
            calls, self._calls = self._calls, {}
        for pending in calls.values():
            pending.reply = ("unavailable", str(self.unavailable()))
            pending.done.set()
        self._on_exit(self.exit_code)

    def _dispatch(self, message: tuple) -> None:
        kind = message[0]
        if kind == "reply":
            with self._calls_lock:
                pending = self._calls.pop(message[1], None)
            if pending is not None:
                pending.reply = message[2:]
                pending.done.set()
        elif kind == "events":
            self._on_events(message[1])
        elif kind == "ready":
            self.obtained = message[1]
            self._ready.set()


def snapshot_from(row, config: RigConfig, world: World, cause: str | None) -> Snapshot:
    """The :class:`Snapshot` a slot holds (the world and the cause come apart)."""
    return snapshot_of(
        row[_PUBLISHED].tolist(),
        config.leg,
        walking=bool(row[SLOT["walking"]]),
        environment=world.slug,
        intensity=world.intensity,
        safety_state=SAFETY_STATES[int(row[SLOT["safety_state"]])],
        safety_cause=cause,
    )
