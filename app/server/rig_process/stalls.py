"""Who caused a stall of the rig's loop: the host that did not schedule it, or the rig.

A stall long enough to time the drives out is a protective stop either way, and the
right one; but the cause differs. The rig's thread keeps its own CPU time
(``CLOCK_THREAD_CPUTIME_ID``, read once a tick after the tick): over a stall in which
it was on a CPU for under ``HOST_STALL_CPU_SHARE`` of the time, it was not scheduled
(another process, or the hypervisor, had the core) and the machine caused the stop; a
stall in which it was busy is the rig's own work (a command, a collection) and a bug.
The machine's steal time (``/proc/stat``, sampled about once a second) goes with the
figures: on a virtual machine it is the time the hypervisor gave the core to others.
"""

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

HOST_STALL_CPU_SHARE = 0.10
_PROC_STAT = Path("/proc/stat")
_STEAL_FIELD = 8  # "cpu  user nice system idle iowait irq softirq steal ..."


def steal_ns() -> int | None:
    """The machine's steal time so far, summed over its CPUs (ns); None where the kernel
    does not say (not Linux, or a kernel without steal accounting)."""
    try:
        with _PROC_STAT.open() as stat:
            fields = stat.readline().split()
        return int(fields[_STEAL_FIELD]) * 1_000_000_000 // os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


@dataclass(frozen=True, slots=True)
class Stall:
    """One stall: how long the loop ran no tick, the rig's CPU time over it, the steal
    since the last sample (and over how long), and whether the host caused it."""

    stalled_s: float
    cpu_s: float
    steal_s: float | None
    steal_span_s: float

    @property
    def cpu_share(self) -> float:
        return self.cpu_s / self.stalled_s if self.stalled_s > 0 else 0.0

    @property
    def host(self) -> bool:
        return self.cpu_share < HOST_STALL_CPU_SHARE

    @property
    def cause(self) -> str:
        steal = (
            "steal not reported"
            if self.steal_s is None
            else f"the machine's steal {self.steal_s * 1e3:.0f} ms in the last "
            f"{self.steal_span_s:.1f} s"
        )
        figures = (
            f"no tick for {self.stalled_s * 1e3:.0f} ms, the rig on a CPU for "
            f"{self.cpu_s * 1e3:.1f} ms of it ({100 * self.cpu_share:.1f} %), {steal}"
        )
        if self.host:
            return f"host stall: {figures}: the machine did not schedule the rig"
        return f"rig stall: {figures}: the rig itself was busy"


class StallMeter:
    """The rig's CPU clock at the end of each tick and the steal samples; see the module
    docstring. ``cpu_clock`` and ``steal`` are the thread's CPU time and the machine's
    steal (ns), replaceable for a test."""

    def __init__(
        self,
        cpu_clock: Callable[[], int] = time.thread_time_ns,
        steal: Callable[[], int | None] = steal_ns,
    ):
        self._cpu_clock, self._steal = cpu_clock, steal
        self._cpu_at = cpu_clock()
        self._steal_at = steal()
        self._steal_sampled_ns = time.monotonic_ns()

    def ran(self) -> None:
        """A tick ended."""
        self._cpu_at = self._cpu_clock()

    def sample_steal(self) -> None:
        """In the loop's slack, about once a second: the baseline of the next stall's steal."""
        self._steal_at = self._steal()
        self._steal_sampled_ns = time.monotonic_ns()

    def measure(self, stalled_ns: int) -> Stall:
        """The stall that ended now, ``stalled_ns`` after the last tick ended."""
        cpu = self._cpu_clock() - self._cpu_at
        steal = self._steal()
        stolen = None if steal is None or self._steal_at is None else steal - self._steal_at
        span = time.monotonic_ns() - self._steal_sampled_ns
        stolen_s = None if stolen is None else stolen / 1e9
        return Stall(stalled_ns / 1e9, cpu / 1e9, stolen_s, span / 1e9)
