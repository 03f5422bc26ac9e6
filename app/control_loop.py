"""The 1 kHz soft real-time loop: simulated time locked to the wall clock.

Why a dedicated thread and not an asyncio task: one tick costs tens of microseconds, but
an event loop that serves HTTP runs callbacks of a millisecond or more (JSON encoding,
a slow client), and every one of them would delay the ticks behind it. A thread wakes
on its own deadline; the GIL still makes it wait for the running thread's switch
interval, which the server shortens (see :mod:`app.serve`).

Deadlines are absolute (ros2_control's ``sleep_until``): tick ``n`` is due at
``start + n * period``, so sleeping never accumulates drift. A late wake-up runs every
tick that is due, each told how late it started (the safety watchdog's input); a tick
that starts more than one period late is an *overrun*. Only if the loop falls more than
``max_behind_s`` behind are ticks dropped (counted), so a long stall cannot be followed
by seconds of replay.
"""

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

RATE_WINDOW_S = 1.0  # the achieved tick rate is measured over this much wall time


@dataclass(frozen=True, slots=True)
class LoopStats:
    """Timing of the loop: what ``GET /api/health`` reports.

    sim_lag_ms: wall time elapsed minus simulated time elapsed, now (a healthy loop stays
    within one period). worst_sim_lag_ms: the largest lag seen at any wake-up, before it
    caught up. overruns: ticks that started more than one period after their deadline.
    dropped_ticks: ticks skipped because the loop fell too far behind.
    """

    running: bool
    target_rate_hz: float
    rate_hz: float
    ticks: int
    sim_lag_ms: float
    worst_sim_lag_ms: float
    worst_tick_late_ms: float
    overruns: int
    dropped_ticks: int
    tick_cost_us: float


class ControlLoop:
    """Runs ``rig.tick`` at ``1 / period_s`` in its own thread.

    Parameters
    ----------
    rig : exo_core.rig.Rig
        What to tick. Other threads reach it only through :meth:`call`, under the same
        lock each tick holds, so a command lands between two ticks, never inside one.
    period_s : float
        Tick period (s); the rig's dt.
    on_tick : callable(snapshot, n)
        Called in the loop thread after each tick with its snapshot and the tick count.
        It must be cheap and must not block: it shares the tick's time budget.
    max_behind_s : float
        How far behind the loop may fall before it drops ticks instead of catching up.
    """

    def __init__(
        self,
        rig: Any,
        *,
        period_s: float,
        on_tick: Callable[[Any, int], None],
        max_behind_s: float = 1.0,
    ):
        self._rig = rig
        self._period = period_s
        self._on_tick = on_tick
        self._max_behind = max_behind_s
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._stall_s = 0.0
        self._start = 0.0
        self._ticks = 0
        self._overruns = 0
        self._dropped = 0
        self._worst_lag = 0.0
        self._worst_late = 0.0
        self._cost_sum = 0.0
        self._rate_hz = 0.0
        self._window = (0.0, 0)

    def call(self, fn: Callable[[Any], Any]) -> Any:
        """Run ``fn(rig)`` between two ticks and return its result (exceptions propagate)."""
        with self._lock:
            return fn(self._rig)

    def stall(self, seconds: float) -> None:
        """Make the loop sleep ``seconds`` once, between two ticks (fault injection).

        The next tick then starts that late, which is what the safety watchdog must catch.
        """
        self._stall_s = seconds

    def start(self) -> None:
        """Start ticking now; tick 0 is due immediately."""
        self._stop.clear()
        self._start = time.perf_counter()
        self._window = (self._start, 0)
        self._thread = threading.Thread(target=self._run, name="exoworlds-control", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop after the tick in progress; returns once the thread has ended."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    @property
    def running(self) -> bool:
        """True while the loop thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def stats(self) -> LoopStats:
        """Current timing figures (read without locking; each is one attribute)."""
        ticks = self._ticks
        now = time.perf_counter()
        elapsed = now - self._start
        lag = max(0.0, elapsed - ticks * self._period) if self.running else 0.0
        # Until the first rate window closes, the average since start is the best figure.
        rate = self._rate_hz or (ticks / elapsed if elapsed > 0.0 else 0.0)
        return LoopStats(
            running=self.running,
            target_rate_hz=1.0 / self._period,
            rate_hz=rate,
            ticks=ticks,
            sim_lag_ms=lag * 1e3,
            worst_sim_lag_ms=self._worst_lag * 1e3,
            worst_tick_late_ms=self._worst_late * 1e3,
            overruns=self._overruns,
            dropped_ticks=self._dropped,
            tick_cost_us=self._cost_sum / ticks * 1e6 if ticks else 0.0,
        )

    def _run(self) -> None:
        _raise_priority()
        period, clock, sleep = self._period, time.perf_counter, time.sleep
        lock, rig, on_tick, stop = self._lock, self._rig, self._on_tick, self._stop
        n = self._ticks
        while not stop.is_set():
            now = clock()
            lag = now - self._start - n * period
            if lag > self._max_behind:
                skipped = int(lag / period)
                # Rebase the clock rather than jump the simulation: sim time stays continuous.
                self._start += skipped * period
                self._dropped += skipped
                lag -= skipped * period
            if lag > self._worst_lag:
                self._worst_lag = lag
            while n * period + self._start <= now:
                began = clock()
                late = began - (self._start + n * period)
                with lock:
                    rig.tick(tick_late_s=late)
                    snapshot = rig.snapshot
                n += 1
                self._ticks = n
                self._cost_sum += clock() - began
                if late > period:
                    self._overruns += 1
                if late > self._worst_late:
                    self._worst_late = late
                on_tick(snapshot, n)
                now = clock()
            window_start, window_ticks = self._window
            if now - window_start >= RATE_WINDOW_S:
                self._rate_hz = (n - window_ticks) / (now - window_start)
                self._window = (now, n)
            if self._stall_s > 0.0:
                stall, self._stall_s = self._stall_s, 0.0
                sleep(stall)
                continue
            wait = self._start + n * period - clock()
            if wait > 0.0:
                sleep(wait)


CONTROL_NICENESS = -10


def _raise_priority() -> None:
    """Ask the OS to run this thread ahead of the rest of the machine (a browser
    rendering the 3D view on the CPU, say), so its deadlines survive a busy machine.

    Linux lets a thread's niceness be set through its thread id; lowering it needs
    privileges, and without them the loop runs at normal priority and says so.
    """
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), CONTROL_NICENESS)
    except (PermissionError, OSError) as error:
        logging.getLogger(__name__).info(
            "control loop at normal priority (%s); deadlines may slip on a busy machine", error
        )
