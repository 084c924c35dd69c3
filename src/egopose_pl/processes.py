"""Child processes that end with their parent: recipe workers and DataLoader workers are killed by the kernel when
the process that started them dies, whatever ended it (SIGKILL included), so none lives on holding memory."""

from __future__ import annotations

import ctypes
import os
import signal

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def end_with_parent(parent: int) -> None:
    """In a child process: SIGKILL when `parent` dies (Linux prctl(PR_SET_PDEATHSIG); a no-op elsewhere); a
    child whose parent is already gone exits at once."""
    libc = ctypes.CDLL(None)
    if hasattr(libc, "prctl"):
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:
        os._exit(1)
