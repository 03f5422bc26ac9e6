"""A child process of the server ends when the server does, however it ends.

A child the server started must not outlive it: after a SIGKILL (a crash, a service
manager's restart) no shutdown code of the server runs, and a worker blocked on its
queue would wait forever. The kernel can signal a child when its parent dies
(``prctl(PR_SET_PDEATHSIG)``). It fires when the parent *thread* that created the child
ends, so a child must be started from a thread that lives as long as the server (the
virtual guesser's launcher thread); and the parent may already have died before the
child asked, which :func:`end_with_parent` checks too.
"""

import ctypes
import os
import signal
import sys

_PR_SET_PDEATHSIG = 1


def end_with_parent(parent_pid: int, sig: int = signal.SIGKILL) -> None:
    """In a child: ask for ``sig`` when the parent ``parent_pid`` dies (Linux), and exit
    at once if it has died already."""
    if sys.platform == "linux":
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent_pid:
        os._exit(0)
