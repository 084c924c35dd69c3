"""Child processes that end with their parent: recipe workers, DataLoader workers and the commands that stream
`pipe:` / http shards are ended by the kernel when the process that started them dies, whatever ended it (SIGKILL
included), so none lives on holding memory or a connection; at the interpreter's exit the daemonic ones still alive
are killed rather than joined (end_children_at_exit). And SIGTERM for the commands that train nothing."""

from __future__ import annotations

import atexit
import ctypes
import multiprocessing
import multiprocessing.util
import os
import signal
import sys

PR_SET_PDEATHSIG = 1  # linux/prctl.h
_PRCTL = getattr(ctypes.CDLL(None), "prctl", None)  # looked up before any fork: no dlopen in a forked child


def end_with_parent(parent: int, sig: int = signal.SIGKILL) -> None:
    """In a child process: `sig` when `parent` dies (Linux prctl(PR_SET_PDEATHSIG); a no-op elsewhere); a child
    whose parent is already gone exits at once. The kernel sends it when the *thread* that forked the child ends,
    so start such children from a thread that lives as long as they should (here: always the main thread)."""
    if _PRCTL is not None:
        _PRCTL(PR_SET_PDEATHSIG, sig)
    if os.getppid() != parent:
        os._exit(1)


# SIGTERM ends this command at once (stop_at_sigterm) rather than at a training step: its DataLoader workers then
# end on SIGTERM too (datamodule.init_loader_worker) instead of ignoring it for the step's sake (torch's own
# shutdown of a worker stuck in a read is a SIGTERM).
sigterm_ends_workers = False


def stop_at_sigterm() -> None:
    """SIGTERM ends the command at once, wherever it waits (a read of a stalled stream included): one line on
    stderr, exit 143, `finally` blocks run (a shard's command is ended with its group), and loader workers are ended
    at once.
    Lightning's own handler, installed during validate / test / predict, only flags SIGTERM for its next step; it
    calls this one after its own (its signal connector composes with a handler already installed)."""
    global sigterm_ends_workers

    def stop(signum, frame):
        print("egopose: stopped by SIGTERM", file=sys.stderr)
        # loader workers, maybe waiting in a read, ended rather than joined; torch's SIGCHLD handler would report
        # each as a worker failure (a traceback at exit)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        for child in multiprocessing.active_children():
            child.terminate()
        raise SystemExit(128 + signal.SIGTERM)

    sigterm_ends_workers = True
    signal.signal(signal.SIGTERM, stop)


def end_children_at_exit() -> None:
    """SIGKILL the daemonic child processes still alive (DataLoader workers) as the interpreter exits. multiprocessing's
    own exit handler sends them SIGTERM and then joins them, and a training command's loader workers ignore SIGTERM
    (datamodule.init_loader_worker): persistent workers are still there when a fit ends by an exception, and the join
    would wait forever. Registered after multiprocessing.util's handler, so it runs before it (atexit: last in, first
    out)."""
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)  # torch's handler would report each as a worker failure
    for child in multiprocessing.active_children():
        if child.daemon:
            child.kill()


atexit.register(end_children_at_exit)

