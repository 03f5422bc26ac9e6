"""The shared memory between the rig process and the server: one file mapped by both.

Layout (all little-endian, 8-byte aligned)::

    header   int64[HEADER_WORDS]    counters, heartbeat, e-stop request, loop statistics
    lateness int64[LATENESS_BINS]   histogram of how late each tick started
    cause    bytes[CAUSE_BYTES]     the supervisor's cause, under the status seqlock
    estop    bytes[ESTOP_BYTES]     the cause of the e-stop requested by the server
    seqs     int64[RING]            one sequence number per slot (the slot seqlocks)
    ring     float64[RING, SLOT]    one slot per tick: SLOT_FIELDS

Writers. The rig process alone writes the ring, the status, the histogram and the
statistics; the server alone writes the heartbeat and the e-stop request. Each word has
one writer, so no lock is shared between the processes.

The ring is read without ever blocking the writer: slot ``i`` of tick ``n`` carries
``seqs[i] = 2n + 1`` while it is written and ``2n + 2`` once complete (a seqlock). A
reader copies the slot and accepts the copy only if the sequence number was ``2n + 2``
before and after; a reader that fell more than ``RING`` ticks behind finds its ticks
overwritten and counts them as lost. Nothing is pickled per tick. The seqlocks rely on
x86-64's memory model (stores are seen in the order they were made), which the product
is built for; a weaker one would need explicit fences, which numpy cannot express.
"""

import math
import mmap
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from exo_core.rig.rig import PUBLISHED_FIELDS

RING = 8192  # ticks kept: 8 s at 1 kHz, so a reader that stalls for seconds loses nothing

# One slot: the tick's index and start time, Rig.published's numbers, then the state the
# server cannot get from those numbers.
SLOT_FIELDS: tuple[str, ...] = (
    "tick",
    "wall_ns",  # time.monotonic_ns() when the tick started (exact in float64 for 100 days)
    *PUBLISHED_FIELDS,
    "walking",
    "world_id",  # the server's number for the world rendered (the target of a blend)
    "safety_state",  # index into SAFETY_STATES
    "status_gen",  # the status generation (safety cause) this tick saw
    "limited_at_s",  # simulated time the rendering last reached the soft limit
    "body_weight_support",
    "drives_on",
    "drives_timed_out",
)
SLOT = {name: i for i, name in enumerate(SLOT_FIELDS)}
SLOT_WIDTH = len(SLOT_FIELDS)
SAFETY_STATES = ("IDLE", "ACTIVE", "FAULT", "ESTOP")  # SafetyState names, by code

HEADER_FIELDS: tuple[str, ...] = (
    "head",  # ticks published so far (the newest complete slot is head - 1)
    "heartbeats",  # server: beats so far, one every 10 ms (app.server.rig_process.heartbeat)
    "estop_requests",  # server: e-stops requested so far
    "estop_request_ns",  # server: when the latest was requested
    "estop_request_ticks",  # server: controller ticks run when it was requested
    "estop_applied",  # rig: e-stop requests applied so far
    "estop_applied_ns",  # rig: start of the tick that applied the latest
    "estop_applied_ticks",  # rig: controller ticks run, the applying one included
    "ticks",  # rig: controller ticks run
    "overruns",  # rig: ticks started more than the timing policy's late_s late
    "dropped",  # rig: controller ticks skipped (the plant coasted through them)
    "worst_late_ns",  # also the worst lag at a wake-up: the loop wakes for every tick
    "cost_sum_ns",  # rig: time spent in ticks, for the mean cost
    "rate_mhz",  # rig: controller ticks per second over the last second, in mHz
    "start_ns",
    "period_ns",
    "scheduler",  # rig: 1 SCHED_FIFO, 0 SCHED_OTHER
    "priority",  # rig: its FIFO priority, or its niceness under SCHED_OTHER
    "memory_locked",
    "pid",
    "phase",  # rig: one of PHASES
    "status_seq",  # rig: seqlock of the cause
    "cause_len",  # rig: bytes of the cause, -1 for none
    "estop_cause_len",  # server: bytes of the requested e-stop's cause
    "host_timeout_ns",  # server: how stale a heartbeat the rig tolerates
    "worst_heartbeat_age_ns",  # rig: the stalest heartbeat it has seen
    "degraded_since_ns",  # rig: start of the degraded-timing episode running, -1 for none
    "degraded_episodes",  # rig: degraded-timing episodes so far
    "degraded_ns",  # rig: time degraded in the episodes that ended
    "window_worst_stall_ns",  # rig: the worst stall in the policy's window
    "window_late_ppm",  # rig: late ticks in the window, per million ticks
    "host_stalls",  # rig: stalls past the drive timeout in which the host did not run it
    "rig_stalls",  # rig: stalls past the drive timeout in which the rig was busy
    "drive_timeout_ns",  # rig: its drives' command timeout
    "protective_stops",  # rig: entries into FAULT
    "host_stall_stops",  # rig: of them, on waking from a host stall
)
HEADER = {name: i for i, name in enumerate(HEADER_FIELDS)}
HEADER_WORDS = 48
PHASES = ("starting", "running", "host_lost", "stopping", "stopped")

# Lateness histogram: 10 us bins up to 5 ms, 1 ms bins up to 100 ms, one bin beyond.
_FINE_NS, _FINE_BINS = 10_000, 500
_COARSE_NS, _COARSE_BINS = 1_000_000, 95
LATENESS_BINS = _FINE_BINS + _COARSE_BINS + 1
_FINE_END_NS = _FINE_NS * _FINE_BINS
CAUSE_BYTES = 1024
ESTOP_BYTES = 256

_LATENESS_OFFSET = HEADER_WORDS * 8
_CAUSE_OFFSET = _LATENESS_OFFSET + LATENESS_BINS * 8
_ESTOP_OFFSET = _CAUSE_OFFSET + CAUSE_BYTES
_SEQS_OFFSET = _ESTOP_OFFSET + ESTOP_BYTES
_RING_OFFSET = _SEQS_OFFSET + RING * 8
SIZE = _RING_OFFSET + RING * SLOT_WIDTH * 8


def lateness_bin(late_ns: int) -> int:
    """The histogram bin of a tick that started ``late_ns`` after its deadline."""
    if late_ns < _FINE_END_NS:
        return max(0, late_ns) // _FINE_NS
    return min(_FINE_BINS + (late_ns - _FINE_END_NS) // _COARSE_NS, LATENESS_BINS - 1)


def _bin_upper_ms(b: int) -> float:
    if b < _FINE_BINS:
        return (b + 1) * _FINE_NS / 1e6
    if b < LATENESS_BINS - 1:
        return (_FINE_END_NS + (b - _FINE_BINS + 1) * _COARSE_NS) / 1e6
    return math.inf


def lateness_bin_edges_ms() -> list[float]:
    """The upper edge of every histogram bin (ms), the last one infinite."""
    return [_bin_upper_ms(b) for b in range(LATENESS_BINS)]


def lateness_quantile_ms(histogram: np.ndarray, q: float) -> float:
    """The ``q`` quantile of tick lateness (ms), as the upper edge of its bin (so an
    over-estimate by at most one bin: 10 us below 5 ms)."""
    total = int(histogram.sum())
    if total == 0:
        return 0.0
    rank = math.ceil(q * total)
    b = int(np.searchsorted(np.cumsum(histogram), rank))
    return _bin_upper_ms(b)


def shm_dir() -> Path:
    """Where the mapped file lives: RAM-backed /dev/shm where the system has one."""
    shm = Path("/dev/shm")
    return shm if shm.is_dir() and os.access(shm, os.W_OK) else Path(tempfile.gettempdir())


@dataclass(frozen=True, slots=True)
class RingRead:
    """Ticks read from the ring: ``rows[k]`` is SLOT_FIELDS of tick ``first + k``
    (rows whose slot was overwritten before it was read are left out and counted)."""

    rows: np.ndarray
    lost: int
    next_tick: int


class SharedRig:
    """One mapping of the shared file; :meth:`create` (server) or :meth:`attach` (rig)."""

    def __init__(self, path: Path, fd: int):
        self.path = path
        self._mmap = mmap.mmap(fd, SIZE)
        os.close(fd)
        buf = self._mmap
        self.header = np.frombuffer(buf, np.int64, HEADER_WORDS, 0)
        self.lateness = np.frombuffer(buf, np.int64, LATENESS_BINS, _LATENESS_OFFSET)
        self._cause = np.frombuffer(buf, np.uint8, CAUSE_BYTES, _CAUSE_OFFSET)
        self._estop = np.frombuffer(buf, np.uint8, ESTOP_BYTES, _ESTOP_OFFSET)
        self.seqs = np.frombuffer(buf, np.int64, RING, _SEQS_OFFSET)
        self.ring = np.frombuffer(buf, np.float64, RING * SLOT_WIDTH, _RING_OFFSET).reshape(
            RING, SLOT_WIDTH
        )

    @classmethod
    def create(cls) -> "SharedRig":
        """A new zeroed file, private to this user (0600), and its mapping."""
        fd, name = tempfile.mkstemp(prefix="exoworlds-rig-", dir=shm_dir())
        os.ftruncate(fd, SIZE)
        shared = cls(Path(name), fd)
        shared.header[HEADER["cause_len"]] = -1
        shared.header[HEADER["degraded_since_ns"]] = -1
        return shared

    @classmethod
    def attach(cls, path: Path) -> "SharedRig":
        return cls(path, os.open(path, os.O_RDWR))

    def unlink(self) -> None:
        """Remove the file's name (both mappings stay valid); done once the rig mapped it."""
        self.path.unlink(missing_ok=True)

    def close(self) -> None:
        # The arrays export the mapping's buffer: they go first, or close() refuses.
        del self.header, self.lateness, self._cause, self._estop, self.seqs, self.ring
        self._mmap.close()

    def __getitem__(self, name: str) -> int:
        return int(self.header[HEADER[name]])

    def __setitem__(self, name: str, value: int) -> None:
        self.header[HEADER[name]] = value

    # -- the rig's side -------------------------------------------------------------

    def publish(self, tick: int, row: Sequence[float]) -> None:
        """Write tick ``tick``'s slot under its seqlock, then advance the head."""
        i = tick % RING
        seqs = self.seqs
        seqs[i] = 2 * tick + 1
        self.ring[i] = row
        seqs[i] = 2 * tick + 2
        self.header[0] = tick + 1  # HEADER["head"]

    def write_cause(self, cause: str | None) -> int:
        """Publish the supervisor's cause; returns the new status generation."""
        seq = self["status_seq"] + 1  # odd: being written
        self["status_seq"] = seq
        if cause is None:
            self["cause_len"] = -1
        else:
            data = cause.encode()[:CAUSE_BYTES]
            self._cause[: len(data)] = np.frombuffer(data, np.uint8)
            self["cause_len"] = len(data)
        self["status_seq"] = seq + 1
        return (seq + 1) // 2

    def estop_cause(self) -> str:
        n = self["estop_cause_len"]
        return bytes(self._estop[:n]).decode(errors="replace") or "operator"

    # -- the server's side ----------------------------------------------------------

    def request_estop(self, cause: str, now_ns: int) -> int:
        """Ask for an e-stop (acted on at the rig's next tick); returns its number."""
        data = cause.encode()[:ESTOP_BYTES]
        self._estop[: len(data)] = np.frombuffer(data, np.uint8)
        self["estop_cause_len"] = len(data)
        self["estop_request_ns"] = now_ns
        self["estop_request_ticks"] = self["ticks"]
        number = self["estop_requests"] + 1
        self["estop_requests"] = number  # last: the rig acts once it sees the number
        return number

    def cause(self) -> tuple[int, str | None]:
        """(status generation, the supervisor's cause), read under the seqlock."""
        while True:
            seq = self["status_seq"]
            if seq % 2:
                continue  # being written: a few stores, so retry at once
            n = self["cause_len"]
            text = None if n < 0 else bytes(self._cause[:n]).decode(errors="replace")
            if self["status_seq"] == seq:
                return seq // 2, text

    def latest(self) -> np.ndarray | None:
        """A copy of the newest complete slot, or None before the first tick."""
        while True:
            head = self["head"]
            if head == 0:
                return None
            tick = head - 1
            i = tick % RING
            expected = 2 * tick + 2
            if self.seqs[i] != expected:
                continue  # overwritten since the head was read: read the new head
            row = self.ring[i].copy()
            if self.seqs[i] == expected:
                return row

    def read_from(self, first: int) -> RingRead:
        """Every complete slot from tick ``first`` to the head, copied, in order."""
        head = self["head"]
        first = max(first, 0)
        lost = max(0, head - RING - first)
        start = first + lost
        ticks = np.arange(start, head)
        if ticks.size == 0:
            return RingRead(np.empty((0, SLOT_WIDTH)), lost, head)
        slots = ticks % RING
        expected = 2 * ticks + 2
        before = self.seqs[slots]
        rows = self.ring[slots]  # fancy indexing copies
        after = self.seqs[slots]
        good = (before == expected) & (after == expected)
        return RingRead(rows[good], lost + int((~good).sum()), head)
