"""Running `egopose` as a user does, in a process of its own with a hang limit; the CPU lifting config's
arguments."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from helpers.launcher import launcher

REPO = Path(__file__).resolve().parents[2]


CONF = REPO / "conf"


def egopose(*args: str, cwd: Path, timeout: float = 180, env: dict | None = None,
            fresh: bool = False) -> subprocess.CompletedProcess:
    """`python -m egopose_pl ARGS` in `cwd`, in its own process group: after `timeout` s the whole group
    (DDP ranks included) is killed with SIGKILL and the returned returncode is -9 (a hang fails the test).
    Run by this test process's launcher (helpers.launcher: the imports paid once), or with `fresh`, or where
    PYTHONWARNINGS is not "ignore", as a new interpreter."""
    full_env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1", **(env or {})}
    if not fresh and full_env["PYTHONWARNINGS"] == "ignore":
        with launcher(full_env) as runner:
            return runner.run(list(args), cwd, full_env, timeout)
    cmd = [sys.executable, "-m", "egopose_pl", *args]
    proc = subprocess.Popen(cmd, cwd=cwd, env=full_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        err += f"\n[killed after {timeout} s: hung]"
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def ok(proc: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert proc.returncode == 0, f"rc={proc.returncode}\nSTDOUT:\n{proc.stdout[-3000:]}\nSTDERR:\n{proc.stderr[-5000:]}"
    return proc


def lifting_args(shards_root: Path, run_dir: Path, *extra: str) -> list[str]:
    """CPU lifting config on 64 px / 7x7 heatmaps, batch 8, no workers."""
    return ["--config", str(CONF / "lifting_cpu.yaml"), "--config", str(CONF / "data/synthetic_pose.yaml"),
            "--shards_root", str(shards_root), "--trainer.default_root_dir", str(run_dir),
            "--data.image_size", "64", "--data.batch_size", "8",
            "--data.num_workers", "0", "--data.shuffle_buffer", "20", "--trainer.enable_progress_bar", "false",
            "--trainer.enable_model_summary", "false", *extra]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (MASTER_PORT of a DDP test)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
