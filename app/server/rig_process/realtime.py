"""Real-time scheduling for the rig process: what it asks the OS for, and what it got.

As real exoskeleton stacks run their control loop (CORC, ros2_control's real-time
executor): SCHED_FIFO at a configurable priority where the process may use it (root, or
``--cap-add SYS_NICE --ulimit rtprio=99`` in a container), else niceness -10, else
normal priority; all memory locked (``mlockall``, so no page fault stalls a tick) where
the memlock limit allows; optionally pinned to chosen CPUs.
"""

import ctypes
import ctypes.util
import os
from dataclasses import dataclass

FALLBACK_NICENESS = -10
_MCL_CURRENT, _MCL_FUTURE = 1, 2


@dataclass(frozen=True, slots=True)
class RealtimeOptions:
    """What the rig process asks for (``exoworlds serve`` flags and EXOWORLDS_RT_*)."""

    priority: int = 80  # SCHED_FIFO priority, 1-99
    lock_memory: bool = True
    cpus: tuple[int, ...] | None = None  # CPU affinity; None leaves it to the OS


@dataclass(frozen=True, slots=True)
class Obtained:
    """What the OS granted: ``scheduler`` "SCHED_FIFO" or "SCHED_OTHER"; ``priority`` the
    FIFO priority, or the niceness under SCHED_OTHER; ``cpus`` the affinity now."""

    scheduler: str
    priority: int
    memory_locked: bool
    cpus: tuple[int, ...]
    note: str  # why something asked for was not granted ("" if all was)


def obtain(options: RealtimeOptions) -> Obtained:
    """Ask for everything in ``options`` for the calling thread and its later threads."""
    notes = []
    if options.cpus is not None:
        try:
            os.sched_setaffinity(0, options.cpus)
        except OSError as error:
            notes.append(f"CPU affinity {list(options.cpus)} refused ({error.strerror})")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(options.priority))
        scheduler, priority = "SCHED_FIFO", options.priority
    except OSError as error:
        notes.append(f"SCHED_FIFO refused ({error.strerror})")
        scheduler = "SCHED_OTHER"
        try:
            os.setpriority(os.PRIO_PROCESS, 0, FALLBACK_NICENESS)
        except OSError as nice_error:
            notes.append(f"niceness {FALLBACK_NICENESS} refused ({nice_error.strerror})")
        priority = os.getpriority(os.PRIO_PROCESS, 0)
    locked = False
    if options.lock_memory:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        locked = libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0
        if not locked:
            notes.append(f"mlockall refused ({os.strerror(ctypes.get_errno())})")
    return Obtained(
        scheduler, priority, locked, tuple(sorted(os.sched_getaffinity(0))), "; ".join(notes)
    )
