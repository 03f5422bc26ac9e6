"""The server's heartbeat, which the rig watches to know its host is alive.

A heartbeat written by an ordinary Python thread is late whenever the thread waits for
the interpreter's lock or for a CPU: measured on this 2-core machine with two console
tabs rendering the 3D view in software, a plain 10 ms sleep loop at normal priority
missed its wake-up by up to 83 ms, and the server's heartbeat went 113 ms stale, past
the rig's 100 ms host timeout, with the server perfectly healthy. So the beat is
counted by a compiled loop that never holds the interpreter's lock, at real-time
priority where the process may have it: it stops only when the process dies or is
stopped (SIGSTOP), which is what the rig must detect within its timeout.

The Python side still counts: a Python thread advances ``alive`` every period, and the
compiled loop stops beating once ``alive`` has not moved for ``PYTHON_GRACE_S``, so a
server whose interpreter hangs is lost too, a second later.
"""

import contextlib
import os
import threading
import time

import numba
import numpy as np

PERIOD_S = 0.01
PYTHON_GRACE_S = 1.0
FIRST_BEAT_TIMEOUT_S = 10.0
PRIORITY_BELOW_RIG = 10  # the beat's FIFO priority sits this far below the rig's

# libc's usleep by its name, not a ctypes pointer: a function that calls a pointer is
# compiled anew by every process (numba cannot cache it), 3 s of each server's start.
_usleep = numba.types.ExternalFunction("usleep", numba.types.int32(numba.types.uint32))


@numba.njit(nogil=True, cache=True)
def _beat(beats, alive, stop, period_us, grace_periods):  # pragma: no cover - compiled
    """Until ``stop[0]``: every period, ``beats[0] += 1`` while ``alive[0]`` moved within
    ``grace_periods`` periods."""
    seen, still = alive[0], 0
    while stop[0] == 0:
        if alive[0] != seen:
            seen, still = alive[0], 0
        else:
            still += 1
        if still <= grace_periods:
            beats[0] += 1
        _usleep(period_us)


def compile_loop() -> None:
    """Compile (or load from numba's cache) the beating loop, without beating."""
    stop = np.ones(1, np.int64)
    _beat(np.zeros(1, np.int64), np.zeros(1, np.int64), stop, 0, 0)


class Heartbeat:
    """Beats into ``beats`` (a one-word view of the shared header) until :meth:`stop`."""

    def __init__(self, beats: np.ndarray, rig_priority: int):
        self._beats = beats
        self._alive = np.zeros(1, np.int64)
        self._stop = np.zeros(1, np.int64)
        self._priority = max(1, rig_priority - PRIORITY_BELOW_RIG)
        self._stopped = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        compile_loop()  # here, not in the thread: compiling holds the interpreter's lock
        first = self._beats[0]
        self._threads = [
            threading.Thread(target=self._native, name="exoworlds-heartbeat", daemon=True),
            threading.Thread(target=self._python, name="exoworlds-alive", daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        # Beating before the rig starts watching: entering the compiled loop takes the
        # interpreter's lock once, which a busy server may hold past the rig's timeout.
        deadline = time.monotonic() + FIRST_BEAT_TIMEOUT_S
        while self._beats[0] == first and time.monotonic() < deadline:
            time.sleep(0.001)
        if self._beats[0] == first:
            self.stop()
            raise RuntimeError(f"the heartbeat did not start within {FIRST_BEAT_TIMEOUT_S:g} s")

    def stop(self) -> None:
        self._stop[0] = 1
        self._stopped.set()
        for thread in self._threads:
            thread.join(1.0)

    def _native(self) -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._priority))
        except OSError:
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), -10)
        _beat(
            self._beats,
            self._alive,
            self._stop,
            round(PERIOD_S * 1e6),
            round(PYTHON_GRACE_S / PERIOD_S),
        )

    def _python(self) -> None:
        while not self._stopped.wait(PERIOD_S):
            self._alive[0] += 1
