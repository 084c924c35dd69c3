"""`python -m egopose_pl ARGS` without paying its imports each time: a launcher process per test process imports
the command line once (torch, Lightning: ~5 s of CPU a run on 2 cores) and forks a child for each run, which sets
the run's working directory, environment, argv and `__main__` as a fresh `python -m egopose_pl` has them. It ends
as the interpreter's exit would end it, in the same order: an uncaught exception printed (exit 1), SystemExit's
code, the non-daemon threads joined, the atexit handlers run (multiprocessing's, processes.end_children_at_exit,
logging's), the standard streams flushed; then os._exit, leaving out the teardown of every module and object,
which in a fork writes to (and so copies) most of the launcher's inherited heap: about 1.5 s a run. The import-time
state is the only thing a run shares with the others; what needs more than that (another PYTHONWARNINGS) or
tests the interpreter's own teardown runs in a fresh interpreter (helpers.cli.egopose).

Protocol, one JSON line per run on the launcher's stdin: {"args", "cwd", "env", "stdout", "stderr"} (the last two
file paths); it answers the child's pid, then its exit code (negative: killed by that signal), a line each."""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

SERVE = r"""
import atexit, importlib.util, json, os, signal, sys, threading
import egopose_pl.cli.lightning  # the imports every run would repeat
from egopose_pl.cli import main


def run_main(args):
    # the interpreter's end of `python -m egopose_pl ARGS` without its teardown (module docstring)
    code, interrupted = 0, False
    try:
        main(args)
    except SystemExit as e:  # a code that is not a number is printed, exit 1
        if e.code is None or isinstance(e.code, int):
            code = e.code or 0
        else:
            print(e.code, file=sys.stderr)
            code = 1
    except BaseException as e:
        sys.excepthook(type(e), e, e.__traceback__)
        code, interrupted = 1, isinstance(e, KeyboardInterrupt)
    for thread in threading.enumerate():
        if thread is not threading.current_thread() and not thread.daemon:
            thread.join()
    atexit._run_exitfuncs()  # the stdlib's own call at exit (no public one runs the handlers)
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    if interrupted:  # as Python ends on an uncaught KeyboardInterrupt: killed by SIGINT
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)
    os._exit(code)


for line in sys.stdin:
    run = json.loads(line)
    pid = os.fork()
    if pid == 0:  # the run: its own session (a timeout kills its group), files for fds 0-2, then main
        os.setsid()
        for fd, path, flags in ((0, os.devnull, os.O_RDONLY), (1, run["stdout"], os.O_WRONLY),
                                (2, run["stderr"], os.O_WRONLY)):
            opened = os.open(path, flags)
            os.dup2(opened, fd)
            os.close(opened)
        os.chdir(run["cwd"])
        os.environ.clear()
        os.environ.update(run["env"])
        sys.path[:0] = [p for p in run["env"].get("PYTHONPATH", "").split(os.pathsep) if p]
        spec = importlib.util.find_spec("egopose_pl.__main__")  # Lightning's DDP relaunch reads it: python -m
        sys.modules["__main__"].__spec__, sys.modules["__main__"].__file__ = spec, spec.origin
        sys.argv = [spec.origin, *run["args"]]
        run_main(run["args"])
    print(pid, flush=True)
    print(os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]), flush=True)
"""


class Launcher:
    """A launcher process of this test process (it ends when this process does: its stdin closes); one run at a
    time."""

    def __init__(self, env: dict[str, str]):
        self.env = env
        # unbuffered: readline then stops at the pid's newline, so the exit code is left in the pipe for select
        self.proc = subprocess.Popen([sys.executable, "-c", SERVE], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     bufsize=0, env=env, cwd=tempfile.gettempdir())

    def run(self, args: list[str], cwd: Path, env: dict[str, str], timeout: float) -> subprocess.CompletedProcess:
        """One run as subprocess.run would give it: returncode, stdout, stderr (after `timeout` s its process group
        is killed with SIGKILL, returncode -9, a note appended to stderr)."""
        with tempfile.TemporaryDirectory() as tmp:
            out, err = Path(tmp, "stdout"), Path(tmp, "stderr")
            out.touch(), err.touch()
            request = {"args": list(args), "cwd": str(cwd), "env": env, "stdout": str(out), "stderr": str(err)}
            self.proc.stdin.write(json.dumps(request).encode() + b"\n")
            pid = int(self.proc.stdout.readline())
            with selectors.DefaultSelector() as sel:
                sel.register(self.proc.stdout, selectors.EVENT_READ)
                hung = not sel.select(timeout)
            if hung:
                with contextlib.suppress(ProcessLookupError):  # it may end on its own meanwhile
                    os.killpg(pid, signal.SIGKILL)
            code = int(self.proc.stdout.readline())
            stderr = err.read_text() + (f"\n[killed after {timeout} s: hung]" if hung else "")
            return subprocess.CompletedProcess([sys.executable, "-m", "egopose_pl", *args], code, out.read_text(),
                                               stderr)


_idle: list[Launcher] = []  # launchers not running a run now (runs from threads at once each take their own)
_idle_lock = threading.Lock()


@contextlib.contextmanager
def launcher(env: dict[str, str]) -> Iterator[Launcher]:
    """A launcher of this process for one run: an idle one whose import-time variables (PYTHONWARNINGS,
    OMP_NUM_THREADS) match `env`'s and that has not ended, else a new one; idle again afterwards."""
    keys = ("PYTHONWARNINGS", "OMP_NUM_THREADS")
    with _idle_lock:
        fits = [run for run in _idle if run.proc.poll() is None and all(run.env.get(k) == env.get(k) for k in keys)]
        if fits:
            _idle.remove(fits[0])
    chosen = fits[0] if fits else Launcher(env)
    try:
        yield chosen
    finally:
        with _idle_lock:
            _idle.append(chosen)
