"""`egopose fit | validate | test | predict` end to end through the real CLI (subprocesses) on tiny
synthetic shards: run directory contents, interpolation, resume (SIGTERM mid-training; exact weights at
an epoch boundary), DDP on CPU (gloo, 2 processes), clear errors, and the SLURM script."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers.cli import CONF, REPO, egopose, free_port, lifting_args, ok
from helpers.stored import stored_checkpoint

DDP_TIMEOUT = 150  # s; a hung rank is killed (SIGKILL) and the test fails


# -- helpers -------------------------------------------------------------------------------------------
def read_metrics(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def last_value(rows: list[dict[str, str]], name: str) -> float:
    values = [float(r[name]) for r in rows if r.get(name) not in (None, "")]
    assert values, f"no {name} in metrics.csv"
    return values[-1]


def ckpt(path: Path) -> dict:
    from egopose_pl.training.checkpoints import load_checkpoint

    return load_checkpoint(path)


def shard_keys(pattern: str) -> list[str]:
    from egopose_pl.data.shards import expand_paths, iter_raw_samples

    return [raw["__key__"] for url in expand_paths([pattern]) for raw in iter_raw_samples(url)]


# -- 1. fit -> test, config ---------------------------------------------------------------------------
@pytest.mark.slow
def test_fit_then_test_writes_run_dir(shards, tmp_path):
    run = tmp_path / "run"
    args = lifting_args(shards, run, "--data.batches_per_epoch", "3", "--trainer.max_epochs", "2",
                        "--checkpoint_every_n_steps", "2", "--trainer.log_every_n_steps", "2")
    fit = ok(egopose("fit", *args, cwd=tmp_path))
    for name in ("config.yaml", "metrics.csv", "checkpoints/best.ckpt", "checkpoints/last.ckpt"):
        assert (run / name).is_file(), name
    with (run / "metrics.csv").open() as f:  # the effective learning rate is logged (LearningRateMonitor)
        lrs = [float(row["lr-Adam"]) for row in csv.DictReader(f) if row.get("lr-Adam")]
    assert lrs and all(lr == pytest.approx(1e-3) for lr in lrs), lrs
    assert list((run / "figures").rglob("*.png")), "no figures"
    assert ckpt(run / "checkpoints/last.ckpt")["global_step"] == 6
    # the last lines name the outputs
    saved, logs = fit.stdout.strip().splitlines()[-2:]
    assert saved.startswith(f"checkpoints: {run}/checkpoints/best.ckpt (val/mpjpe_mm ") and \
        saved.endswith(f"), {run}/checkpoints/last.ckpt"), saved
    assert logs == f"logs: {run}/metrics.csv, {run}/config.yaml, tensorboard --logdir {run}"
    test = ok(egopose("test", *args, "--ckpt_path", str(run / "checkpoints/best.ckpt"), cwd=tmp_path))
    assert test.stdout.strip().splitlines()[-1] == f"results: {run}/results.json, {run}/results.md, {run}/results.csv"
    results = json.loads((run / "results.json").read_text())
    assert math.isfinite(results["mpjpe_mm"]) and results["mpjpe_mm"] > 0
    rows = read_metrics(run / "metrics.csv")  # the test run appended; the fit rows are still there
    assert last_value(rows, "val/mpjpe_mm") > 0 and last_value(rows, "test/mpjpe_mm") > 0
    assert last_value(rows, "test/samples") == 41
    predict = ok(egopose("predict", *args, "--ckpt_path", str(run / "checkpoints/best.ckpt"),
                         "--trainer.callbacks+=egopose_pl.callbacks.PosePredictionWriter", cwd=tmp_path))
    assert predict.stdout.strip().splitlines()[-1] == f"predictions: {run}/predictions.npz (41 samples)"
    with np.load(run / "predictions.npz") as z:  # the test split, once
        assert sorted(z["keys"]) == sorted(shard_keys(f"{shards}/synthetic_pose/test-*.tar"))


def test_print_config_resolves_interpolation(shards, tmp_path):
    proc = ok(egopose("fit", *lifting_args(shards, tmp_path / "r", "--data.image_size", "96"), "--print_config",
                      cwd=tmp_path, timeout=120))
    import yaml

    cfg = yaml.safe_load(proc.stdout)
    assert cfg["data"]["image_size"] == 96  # the later override wins
    assert cfg["model"]["init_args"]["image_size"] == 96 and "heatmap_size" not in cfg["data"]
    assert cfg["model"]["init_args"]["lifter"]["kind"] == "dual" and cfg["model"]["init_args"]["optim"]["lr"] == 1e-3
    assert cfg["data"]["train_sources"][0]["shards"] == [f"{shards}/synthetic_pose/train-*.tar"]
    assert "${" not in proc.stdout


@pytest.mark.slow
def test_no_arguments_prints_usage(tmp_path):
    proc = egopose(cwd=tmp_path, timeout=120)
    assert proc.returncode != 0
    assert "usage: egopose" in proc.stderr and "fit" in proc.stderr and "Traceback" not in proc.stderr
    proc = ok(egopose("fit", "--help", cwd=tmp_path, timeout=120))
    assert "--checkpoint_every_n_steps" in proc.stdout and "--shards_root" in proc.stdout


# -- 2. resume -----------------------------------------------------------------------------------------
@pytest.mark.slow
def test_sigterm_then_resume_reaches_same_step(shards, tmp_path):
    """SIGTERM inside the first epoch (after step 3 of 2 x 8): the fit stops with 143 and a checkpoint inside the
    epoch; resumed from it, it ends at a straight run's step, weights and batch count. (SIGTERM and SIGINT from
    another process: tests/cli/test_bad_input.py.)"""
    steps_per_epoch, epochs = 8, 2
    common = ["--data.batches_per_epoch", str(steps_per_epoch), "--trainer.max_epochs", str(epochs),
              "--checkpoint_every_n_steps", "2"]
    run, last = tmp_path / "stopped", tmp_path / "stopped/checkpoints/last.ckpt"
    stopped = egopose("fit", *lifting_args(shards, run, *common), *signal_at(3, "SIGTERM"), cwd=tmp_path,
                      env=with_test_helpers())
    assert stopped.returncode == 143, stopped.stderr[-3000:]
    assert 2 <= ckpt(last)["global_step"] < steps_per_epoch
    ok(egopose("fit", *lifting_args(shards, run, *common), "--ckpt_path", "last", cwd=tmp_path))
    resumed = ckpt(last)
    straight = tmp_path / "straight"
    ok(egopose("fit", *lifting_args(shards, straight, *common), cwd=tmp_path))
    reference = ckpt(straight / "checkpoints/last.ckpt")
    assert resumed["global_step"] == reference["global_step"] == steps_per_epoch * epochs
    assert resumed["epoch"] == epochs - 1
    assert weights_equal(resumed["state_dict"], reference["state_dict"])  # stopped inside an epoch, resumed exactly
    # the resumed epoch did not run longer: the datamodule drew exactly one epoch's batches per epoch
    assert resumed["EgoPoseDataModule"]["batches_drawn"] == steps_per_epoch * epochs


def with_test_helpers() -> dict:
    """The environment that lets a config name a callback of tests/helpers (helpers.cluster_signal...)."""
    return {"PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")])}


def signal_at(step: int, name: str, **options: str) -> list[str]:
    """The options adding a helpers.cluster_signal.SignalAtStep that sends signal `name` after step `step`;
    `options`: its other arguments (group, mid_step) as option values."""
    args = ["--trainer.callbacks+=helpers.cluster_signal.SignalAtStep", "--trainer.callbacks.step", str(step),
            "--trainer.callbacks.signal_name", name]
    for option, value in options.items():
        args += [f"--trainer.callbacks.{option}", value]
    return args


@pytest.mark.slow
def test_sigterm_stops_an_experiment_with_143_and_one_line(tmp_path):
    """SIGTERM inside one of an experiment's runs (in process): the run stops, so does the experiment, with 143
    (it exited 1 with a traceback), saying how to resume."""
    proc = egopose("experiment", "mixing", "--quick", "--out", str(tmp_path / "m"), "--", *signal_at(1, "SIGTERM"),
                   cwd=tmp_path, env=with_test_helpers(), timeout=300)
    assert proc.returncode == 143, proc.stderr[-3000:]
    assert "[experiment] stopped by SIGTERM: rerun the same command to resume" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.slow
def test_resume_at_epoch_boundary_is_exact(shards, tmp_path):
    common = ["--data.batches_per_epoch", "3", "--checkpoint_every_n_steps", "100", "--trainer.deterministic", "true"]
    a, b = tmp_path / "a", tmp_path / "b"
    ok(egopose("fit", *lifting_args(shards, a, *common, "--trainer.max_epochs", "2"), cwd=tmp_path))
    ok(egopose("fit", *lifting_args(shards, b, *common, "--trainer.max_epochs", "1"), cwd=tmp_path))
    assert ckpt(b / "checkpoints/last.ckpt")["global_step"] == 3
    ok(egopose("fit", *lifting_args(shards, b, *common, "--trainer.max_epochs", "2"), "--ckpt_path", "last",
               cwd=tmp_path))
    ca, cb = ckpt(a / "checkpoints/last.ckpt"), ckpt(b / "checkpoints/last.ckpt")
    assert ca["global_step"] == cb["global_step"] == 6
    assert ca["state_dict"].keys() == cb["state_dict"].keys()
    different = [k for k in ca["state_dict"] if not torch.equal(ca["state_dict"][k], cb["state_dict"][k])]
    assert not different, f"weights differ after resume: {different[:5]}"
    sa, sb = ca["optimizer_states"][0]["state"], cb["optimizer_states"][0]["state"]
    assert all(torch.equal(sa[i]["exp_avg"], sb[i]["exp_avg"]) for i in sa)


# -- 3. DDP on CPU (gloo, 2 processes) -----------------------------------------------------------------
def ddp_args(devices: int) -> list[str]:
    args = ["--trainer.accelerator", "cpu", "--trainer.devices", str(devices)]
    if devices > 1:
        args += ["--config", str(CONF / "trainer/ddp.yaml"),
                 "--trainer.strategy.init_args.process_group_backend", "gloo"]
    return args


@pytest.mark.slow
def test_ddp_cpu_two_processes(shards, tmp_path):
    """fit (unequal validation batches: 21 / 20 samples in batches of 10 -> 3 / 2 batches), then validate
    and predict with 2 ranks vs 1 on the same checkpoint."""
    val = ["--data.eval_batch_size", "10"]
    fit_dir = tmp_path / "ddp_fit"
    ok(egopose("fit", *lifting_args(shards, fit_dir, "--data.batches_per_epoch", "4", "--trainer.max_epochs", "1",
                                    "--trainer.log_every_n_steps", "1", *val), *ddp_args(2), cwd=tmp_path,
               timeout=DDP_TIMEOUT))
    best = fit_dir / "checkpoints/best.ckpt"
    saved = ckpt(best)
    assert saved["global_step"] == 2  # 4 batches per epoch split over 2 ranks, stepping together (not drifting)
    assert saved["optimizer_states"][0]["param_groups"][0]["lr"] == pytest.approx(1e-3 * math.sqrt(2))
    fit_rows = read_metrics(fit_dir / "metrics.csv")
    assert last_value(fit_rows, "lr-Adam") == pytest.approx(1e-3 * math.sqrt(2))  # logged: the sqrt rule at N = 2
    assert last_value(fit_rows, "val/samples") == 41  # 21 + 20, reduced over ranks at epoch end

    results = {}
    for devices in (1, 2):
        out = tmp_path / f"val{devices}"
        ok(egopose("validate", *lifting_args(shards, out, *val), *ddp_args(devices), "--ckpt_path", str(best),
                   cwd=tmp_path, timeout=DDP_TIMEOUT))
        rows = read_metrics(out / "metrics.csv")
        results[devices] = {k: last_value(rows, f"val/{k}") for k in ("mpjpe_mm", "samples", "loss", "recon")}
    assert results[2]["samples"] == results[1]["samples"] == 41
    for k in ("mpjpe_mm", "loss", "recon"):  # exact over ranks (3 + 2 batches), not rank 0's 3 batches only
        assert results[2][k] == pytest.approx(results[1][k], rel=1e-5), k

    pred = tmp_path / "pred"
    ok(egopose("predict", *lifting_args(shards, pred, *val), *ddp_args(2), "--ckpt_path", str(best),
               "--trainer.callbacks+=egopose_pl.callbacks.PosePredictionWriter", cwd=tmp_path, timeout=DDP_TIMEOUT))
    keys = []
    for rank in (0, 1):
        with np.load(pred / f"predictions_rank{rank}.npz", allow_pickle=False) as z:
            assert z["pose3d"].shape == (len(z["keys"]), 16, 3) and len(z["keys"]) in (20, 21)
            keys += list(z["keys"])
    expected = shard_keys(f"{shards}/synthetic_pose/test-*.tar")
    assert len(keys) == len(set(keys)) == 41 and sorted(keys) == sorted(expected)


# -- heatmap / end to end at tiny sizes -------------------------------------------------------------------
@pytest.mark.slow
def test_heatmap_then_end_to_end(shards, tmp_path):
    tiny = ["--shards_root", str(shards), "--data.image_size", "64",
            "--data.batch_size", "2", "--data.num_workers", "0", "--data.batches_per_epoch", "2",
            "--data.shuffle_buffer", "4", "--trainer.max_epochs", "1", "--trainer.enable_progress_bar", "false",
            "--trainer.limit_val_batches", "2", "--config", str(CONF / "data/synthetic.yaml")]
    hm = tmp_path / "hm"
    ok(egopose("fit", "--config", str(CONF / "heatmap_cpu.yaml"), *tiny, "--trainer.default_root_dir", str(hm),
               cwd=tmp_path))
    assert (hm / "checkpoints/best.ckpt").is_file()
    e2e = tmp_path / "e2e"
    e2e_args = ["--config", str(CONF / "end_to_end_cpu.yaml"), *tiny, "--trainer.default_root_dir", str(e2e),
                "--model.init_args.heatmap_checkpoint", str(hm / "checkpoints/best.ckpt"),
                "--model.init_args.lifter_checkpoint", "null"]
    ok(egopose("fit", *e2e_args, cwd=tmp_path))
    ok(egopose("test", *e2e_args, "--ckpt_path", str(e2e / "checkpoints/best.ckpt"), cwd=tmp_path))
    assert math.isfinite(json.loads((e2e / "results.json").read_text())["mpjpe_mm"])


@pytest.mark.slow
def test_heatmap_stage_decoding_on_the_device(shards, tmp_path):
    """`fit` with the JPEGs decoded on the device (1 loader worker: the bytes cross to the training process), then
    `test` of its checkpoint with the decode on the device and in the workers: the same results (the same pixels)."""
    tiny = ["--config", str(CONF / "heatmap_cpu.yaml"), "--config", str(CONF / "data/synthetic.yaml"), "--shards_root",
            str(shards), "--data.image_size", "64", "--data.batch_size", "2", "--data.num_workers", "1",
            "--data.batches_per_epoch", "2", "--data.shuffle_buffer", "4", "--trainer.max_epochs", "1",
            "--trainer.enable_progress_bar", "false", "--trainer.limit_val_batches", "2", "--data.augment_on", "device"]
    run = tmp_path / "hm"
    ok(egopose("fit", *tiny, "--data.decode_on", "device", "--trainer.default_root_dir", str(run), cwd=tmp_path))
    results = {}
    for decode_on in ("device", "worker"):
        ok(egopose("test", *tiny, "--data.decode_on", decode_on, "--trainer.default_root_dir", str(run),
                   "--ckpt_path", str(run / "checkpoints/best.ckpt"), cwd=tmp_path))
        results[decode_on] = json.loads((run / "results.json").read_text())
    assert math.isfinite(results["device"]["pck"]) and results["device"] == results["worker"]


# -- 4. clear errors -----------------------------------------------------------------------------------
def failed(proc: subprocess.CompletedProcess, *needles: str) -> str:
    assert proc.returncode != 0, proc.stdout[-2000:]
    for needle in needles:
        assert needle in proc.stderr, f"{needle!r} not in:\n{proc.stderr[-4000:]}"
    return proc.stderr


@pytest.mark.slow
def test_error_wrong_config_key(shards, tmp_path):
    """One line naming the key, then the hint; no usage listing, no traceback."""
    hint = "egopose fit --help lists every option"
    bad = tmp_path / "bad.yaml"
    bad.write_text("data:\n  batch_sizee: 4\n")
    for extra, line in ((["--model.init_args.no_such_arg", "1"], "egopose fit: error: Parser key \"model\": class_path "
                         "'egopose_pl.stages.LiftingStage': Option 'no_such_arg' is not accepted"),
                        (["--config", str(bad)], "egopose fit: error: Subcommand 'fit' does not accept option "
                         "'data.batch_sizee'"),
                        (["--data.batch_sizee", "4"],
                         "egopose fit: error: unrecognized arguments: --data.batch_sizee 4")):
        err = failed(egopose("fit", *lifting_args(shards, tmp_path / "r", *extra), cwd=tmp_path))
        assert err.strip().splitlines()[-2:] == [line, hint], err
        assert "usage:" not in err and "Traceback" not in err


def test_error_missing_shard_pattern(shards, tmp_path):
    err = failed(egopose("fit", *lifting_args(tmp_path / "nowhere", tmp_path / "r", "--trainer.max_steps", "1"),
                         cwd=tmp_path), "synthetic_pose", str(tmp_path / "nowhere/synthetic_pose/train-*.tar"))
    assert "Traceback" not in err


def test_error_missing_ckpt_path(shards, tmp_path):
    err = failed(egopose("validate", *lifting_args(shards, tmp_path / "r"), "--ckpt_path", str(tmp_path / "no.ckpt"),
                         cwd=tmp_path), str(tmp_path / "no.ckpt"))
    assert "Traceback" not in err


def test_error_wrong_or_missing_stage_checkpoint(tmp_path):
    """A lifter's checkpoint given as the heatmap stage's, or a stage checkpoint not trained yet (README's step 4
    before step 3): one line naming the file (and the init argument), exit 2."""
    lifting_ckpt = stored_checkpoint("lifting", tmp_path)
    e2e = ["fit", "--config", str(CONF / "end_to_end_cpu.yaml"), "--config", str(CONF / "data/synthetic.yaml"),
           "--shards_root", str(tmp_path), "--data.image_size", "64", "--trainer.default_root_dir",
           str(tmp_path / "e2e")]
    wrong = egopose(*e2e, "--model.init_args.heatmap_checkpoint", str(lifting_ckpt),
                    "--model.init_args.lifter_checkpoint", "null", cwd=tmp_path)
    err = failed(wrong, f"egopose: error: {lifting_ckpt}: this LiftingStage holds no heatmap_net")
    assert wrong.returncode == 2 and "Traceback" not in err and "Union subtypes" not in err
    missing = tmp_path / "runs/heatmap_cpu/checkpoints/best.ckpt"
    untrained = egopose(*e2e, "--model.init_args.heatmap_checkpoint", str(missing), cwd=tmp_path)
    err = failed(untrained, f"egopose: error: model.init_args.heatmap_checkpoint: checkpoint not found: {missing} "
                 "(train that stage first, or give its checkpoint)")
    assert untrained.returncode == 2 and "Traceback" not in err


# -- 5. SLURM script -----------------------------------------------------------------------------------
SBATCH = REPO / "launch/slurm/train.sbatch"


def test_the_experiment_sbatch_runs_its_line_of_the_jobs_file(tmp_path):
    """launch/slurm/experiment.sbatch runs line LINE (else the array task id) of a `--jobs` file in the submit
    folder, with the checkout's .venv/bin first on PATH; a missing line is one error line, exit 2."""
    import subprocess

    script = REPO / "launch/slurm/experiment.sbatch"
    (tmp_path / ".venv/bin").mkdir(parents=True)
    (tmp_path / ".venv/bin/egopose").write_text('#!/bin/bash\necho "$@" > "ran-$1"\n')
    (tmp_path / ".venv/bin/egopose").chmod(0o755)
    (tmp_path / "jobs.txt").write_text("egopose first --prepare\negopose second --seed 0\negopose third\n")

    def submit(**env):
        return subprocess.run(["bash", str(script), "jobs.txt"], capture_output=True, text=True,
                              env={"PATH": os.environ["PATH"], "SLURM_SUBMIT_DIR": str(tmp_path), **env})

    assert submit(SLURM_ARRAY_TASK_ID="2").returncode == 0
    assert submit(LINE="3", SLURM_ARRAY_TASK_ID="2").returncode == 0
    assert sorted(p.name for p in tmp_path.glob("ran-*")) == ["ran-second", "ran-third"]
    assert (tmp_path / "ran-second").read_text() == "second --seed 0\n"
    missing = submit(LINE="4")
    assert missing.returncode == 2 and missing.stderr == "experiment.sbatch: jobs.txt has no line 4\n"


@pytest.mark.slow
def test_slurm_signal_saves_hpc_checkpoint_requeues_and_resumes(shards, tmp_path):
    """Under SLURM variables, SIGUSR1 after step 5 (what `--signal=SIGUSR1@90` sends), the flag read every step:
    SlurmRequeue saves hpc_ckpt_1.ckpt at step 5 and calls `scontrol requeue <job id>`; a fake scontrol records
    that and kills the job (as SLURM does). The same command run again (the requeued job) resumes from the hpc
    checkpoint by itself and finishes the run with one stream of batches."""
    bin_dir, calls = tmp_path / "bin", tmp_path / "scontrol.args"
    bin_dir.mkdir()
    (bin_dir / "scontrol").write_text(f'#!/bin/bash\necho "$@" > {calls}\nkill -9 $PPID\n')
    (bin_dir / "scontrol").chmod(0o755)
    slurm = {"PATH": f"{bin_dir}:{os.environ['PATH']}", "SLURM_JOB_ID": "4242", "SLURM_JOB_NAME": "egopose",
             "SLURM_NTASKS": "1", "SLURM_NTASKS_PER_NODE": "1", "SLURM_PROCID": "0", "SLURM_LOCALID": "0",
             "SLURM_NODEID": "0", "SLURM_NODELIST": "127.0.0.1"}
    run = tmp_path / "run"
    args = lifting_args(shards, run, "--data.batches_per_epoch", "8", "--trainer.max_epochs", "2",
                        "--checkpoint_every_n_steps", "100", "--requeue_check_every_n_steps", "1")
    first = egopose("fit", *args, *signal_at(5, "SIGUSR1"), cwd=tmp_path, env={**slurm, **with_test_helpers()})
    assert first.returncode == -signal.SIGKILL, first.stderr[-3000:]
    assert calls.read_text().split() == ["requeue", "4242"]
    hpc = run / "hpc_ckpt_1.ckpt"
    saved = ckpt(hpc)
    assert saved["global_step"] == 5 and saved["egopose_stage"] == "LiftingStage"
    second = ok(egopose("fit", *args, cwd=tmp_path, env=slurm))
    assert f"SLURM job 4242 (restart 0): resuming from {hpc} (step 5)" in second.stderr
    assert f"Restored all states from the checkpoint at {hpc}" in second.stdout + second.stderr
    final = ckpt(run / "checkpoints/last.ckpt")
    assert final["global_step"] == 16 and final["EgoPoseDataModule"]["batches_drawn"] == 16


def srun_like(args: list[str], cwd: Path, env: dict, tasks: int = 2, timeout: float = DDP_TIMEOUT) -> list:
    """`args` run as `srun` starts one task per rank: SLURM_PROCID / SLURM_LOCALID 0..tasks-1, all in one process
    group (so a signal to the group reaches every rank and every DataLoader worker, as SLURM's does). After
    `timeout` s the group is killed with SIGKILL (a hang fails the test). Returns each task's CompletedProcess."""
    cmd = [sys.executable, "-m", "egopose_pl", *args]
    common = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1", "SLURM_NTASKS": str(tasks),
              "SLURM_NTASKS_PER_NODE": str(tasks), "SLURM_NNODES": "1", "SLURM_NODEID": "0",
              "SLURM_NODELIST": "127.0.0.1", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(free_port()), **env}
    procs: list[subprocess.Popen] = []
    for rank in range(tasks):
        task = {**common, "SLURM_PROCID": str(rank), "SLURM_LOCALID": str(rank)}
        procs.append(subprocess.Popen(cmd, cwd=cwd, env=task, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                      process_group=procs[0].pid if procs else 0))
    deadline, done = time.time() + timeout, []
    for proc in procs:
        try:
            out, err = proc.communicate(timeout=max(1.0, deadline - time.time()))
        except subprocess.TimeoutExpired:
            os.killpg(procs[0].pid, signal.SIGKILL)
            out, err = proc.communicate()
            err += f"\n[killed after {timeout} s: hung]"
        done.append(subprocess.CompletedProcess(cmd, proc.returncode, out, err))
    return done


def weights_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_slurm_requeue_and_preemption_under_ddp_with_workers(shards, tmp_path):
    """2 ranks started as srun starts them (gloo), 2 DataLoader workers each, the flag read every 2 steps.
    1. After step 3 rank 0 sends SIGUSR1 to the job's whole process group, ranks and workers (what
       `--signal=SIGUSR1@90` does): at step 4 the ranks save hpc_ckpt_1.ckpt and stop together (exit 0, no
       hang); the fake scontrol records one `requeue <job id>` from rank 0.
    2. The same two tasks again (the requeued job) resume from it by themselves; after step 7 the group gets
       SIGTERM (preemption): hpc_ckpt_2.ckpt at step 8 (newer than the epoch end's last.ckpt at step 6), exit
       143 on both ranks, no requeue call (SLURM requeues a preempted job itself).
    3. Requeued again: resumes from hpc_ckpt_2 (the newest), not last.ckpt, and ends at the uninterrupted run's
       step (2 epochs x 12 / 2 batches per rank) and weights, to the bit: both resumes were inside an epoch, and
       each rank's workers finished it with the batches the uninterrupted run drew (data/streams.py)."""
    bin_dir, calls = tmp_path / "bin", tmp_path / "scontrol.calls"
    bin_dir.mkdir()
    (bin_dir / "scontrol").write_text(f'#!/bin/bash\necho "$@" >> {calls}\n')
    (bin_dir / "scontrol").chmod(0o755)
    env = {"PATH": f"{bin_dir}:{os.environ['PATH']}", "SLURM_JOB_ID": "4243", "SLURM_JOB_NAME": "egopose",
           **with_test_helpers()}
    run = tmp_path / "run"

    def args(root: Path) -> list[str]:
        return ["fit", *lifting_args(shards, root, "--data.batches_per_epoch", "12", "--trainer.max_epochs", "2",
                                     "--data.num_workers", "2", "--data.eval_batch_size", "41",
                                     "--checkpoint_every_n_steps", "100", "--requeue_check_every_n_steps", "2"),
                *ddp_args(2)]

    def all_exit(procs, code: int) -> None:
        for rank, proc in enumerate(procs):
            assert proc.returncode == code, f"rank {rank}: rc={proc.returncode}\n{proc.stderr[-4000:]}"

    first = srun_like([*args(run), *signal_at(3, "SIGUSR1", group="true")], tmp_path, env, timeout=2 * DDP_TIMEOUT)
    all_exit(first, 0)
    hpc1 = run / "hpc_ckpt_1.ckpt"
    for proc in first:
        assert f"egopose: SIGUSR1 (time limit): saved {hpc1} at step 4; job 4243 requeued" in proc.stderr
    assert calls.read_text().splitlines() == ["requeue 4243"]
    saved = ckpt(hpc1)
    assert saved["global_step"] == 4 and saved["EgoPoseDataModule"]["batches_drawn"] == 4
    assert not (run / "checkpoints/last.ckpt").exists()  # stopped before any epoch end or validation

    second = srun_like([*args(run), *signal_at(7, "SIGTERM", group="true")], tmp_path, env, timeout=2 * DDP_TIMEOUT)
    all_exit(second, 143)
    assert f"resuming from {hpc1} (step 4)" in second[0].stderr
    hpc2 = run / "hpc_ckpt_2.ckpt"
    assert f"egopose: SIGTERM: saved {hpc2} at step 8" in second[1].stderr
    assert not hpc1.exists() and ckpt(hpc2)["global_step"] == 8
    assert ckpt(run / "checkpoints/last.ckpt")["global_step"] == 6
    assert calls.read_text().splitlines() == ["requeue 4243"]

    third = srun_like(args(run), tmp_path, env, timeout=2 * DDP_TIMEOUT)
    all_exit(third, 0)
    assert f"resuming from {hpc2} (step 8)" in third[0].stderr
    assert f"Restored all states from the checkpoint at {hpc2}" in third[0].stdout + third[0].stderr
    final = ckpt(run / "checkpoints/last.ckpt")
    assert final["global_step"] == 12 and final["EgoPoseDataModule"]["batches_drawn"] == 12

    all_exit(srun_like(args(tmp_path / "straight"), tmp_path, env, timeout=2 * DDP_TIMEOUT), 0)
    reference = ckpt(tmp_path / "straight/checkpoints/last.ckpt")
    assert reference["global_step"] == 12 and weights_equal(final["state_dict"], reference["state_dict"])


@pytest.mark.slow
def test_slurm_job_killed_mid_step_resumes_from_the_last_complete_checkpoint(shards, tmp_path):
    """SIGKILL inside step 11 (a node failure: nothing can be saved); last.ckpt was saved every 3 steps and at the
    end of the first epoch, last at step 9, one batch into the second epoch. The requeued job, with no --ckpt_path,
    resumes from it, says so, and ends with the uninterrupted run's step and weights, to the bit: the data stream
    finishes the interrupted epoch with the uninterrupted run's batches and the lifter's dropout masks come from the
    saved random state (the coordinate lifter: dropout 0.5)."""
    slurm = {"SLURM_JOB_ID": "4245", "SLURM_JOB_NAME": "egopose", "SLURM_NTASKS": "1", "SLURM_NTASKS_PER_NODE": "1",
             "SLURM_PROCID": "0", "SLURM_LOCALID": "0", "SLURM_NODEID": "0", "SLURM_NODELIST": "127.0.0.1",
             "SLURM_RESTART_COUNT": "1", **with_test_helpers()}

    def args(root: Path) -> list[str]:
        return lifting_args(shards, root, "--data.batches_per_epoch", "8", "--trainer.max_epochs", "2",
                            "--checkpoint_every_n_steps", "3", "--trainer.deterministic", "true",
                            "--model.lifter.kind", "coordinate")

    run = tmp_path / "run"
    killed = egopose("fit", *args(run), *signal_at(10, "SIGKILL", mid_step="true"), cwd=tmp_path, env=slurm)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    last = run / "checkpoints/last.ckpt"
    assert ckpt(last)["global_step"] == 9 and ckpt(last)["EgoPoseDataModule"] == {"batches_drawn": 9, "pass_start": 8}
    resumed = ok(egopose("fit", *args(run), cwd=tmp_path, env=slurm))
    assert f"SLURM job 4245 (restart 1): resuming from {last} (step 9)" in resumed.stderr
    straight = tmp_path / "straight"
    ok(egopose("fit", *args(straight), cwd=tmp_path, env=slurm))
    final, reference = ckpt(last), ckpt(straight / "checkpoints/last.ckpt")
    assert final["global_step"] == reference["global_step"] == 16
    assert final["EgoPoseDataModule"]["batches_drawn"] == 16
    assert weights_equal(final["state_dict"], reference["state_dict"])


def test_sbatch_syntax_and_directives():
    """bash -n (and shellcheck where it is on PATH); the directives a requeued multi-GPU job needs: a log in the
    submit directory (SLURM opens it before the script runs, so no folder the script would create), the requeue
    signal, requeue, appending to the log, and CPUs per task for the workers plus the rank."""
    import shutil

    subprocess.run(["bash", "-n", str(SBATCH)], check=True)
    if shutil.which("shellcheck"):
        subprocess.run(["shellcheck", "-s", "bash", str(SBATCH)], check=True)
    lines = SBATCH.read_text().splitlines()
    flags = [line.removeprefix("#SBATCH --") for line in lines if line.startswith("#SBATCH --")]
    directives = dict(flag.split("=", 1) for flag in flags if "=" in flag)
    assert "/" not in directives["output"] and "%j" in directives["output"]
    assert directives["signal"].startswith("SIGUSR1@") and int(directives["signal"].split("@")[1]) >= 60
    assert "requeue" in flags and directives["open-mode"] == "append"
    assert int(directives["cpus-per-task"]) >= 2
    assert any(line.startswith("export SRUN_CPUS_PER_TASK=") for line in lines)


def fake_srun(tmp_path: Path) -> tuple[dict, Path, Path]:
    """A fake `srun` that records its arguments and SRUN_CPUS_PER_TASK; (env, args file, submit dir)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log = tmp_path / "srun.args"
    srun = bin_dir / "srun"
    srun.write_text(f'#!/bin/bash\necho "$SRUN_CPUS_PER_TASK" > {log}.cpus\nprintf "%s\\n" "$@" > {log}\n')
    srun.chmod(0o755)
    submit = tmp_path / "submit"
    (submit / ".venv/bin").mkdir(parents=True)
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "SLURM_SUBMIT_DIR": str(submit),
           "SLURM_JOB_ID": "4242", "SLURM_NNODES": "2", "SLURM_NTASKS_PER_NODE": "4", "SLURM_CPUS_PER_TASK": "9"}
    for name in ("RUN_DIR", "HEATMAP_CKPT", "LIFTER_CKPT"):
        env.pop(name, None)
    return env, log, submit


def test_sbatch_command_line(tmp_path):
    """Run the script with a fake `srun`: one srun per job step with the CPUs exported, workers = CPUs - 1."""
    env, log, submit = fake_srun(tmp_path)
    subprocess.run(["bash", str(SBATCH), "conf/heatmap.yaml", "--trainer.max_epochs", "5"], env=env, check=True,
                   cwd=tmp_path, timeout=30)
    args = log.read_text().splitlines()
    assert args[:3] == ["--kill-on-bad-exit=1", ".venv/bin/egopose", "fit"]
    pairs = dict(zip(args[3::2], args[4::2]))
    assert args.count("--config") == 2 and "conf/heatmap.yaml" in args and "conf/trainer/ddp.yaml" in args
    assert pairs["--trainer.num_nodes"] == "2" and pairs["--trainer.devices"] == "4"
    assert pairs["--trainer.default_root_dir"] == "runs/heatmap-4242" and pairs["--data.num_workers"] == "8"
    assert args[-2:] == ["--trainer.max_epochs", "5"] and "--ckpt_path" not in args
    assert Path(f"{log}.cpus").read_text().strip() == "9"
    missing = subprocess.run(["bash", str(SBATCH)], env=env, cwd=tmp_path, capture_output=True, text=True)
    assert missing.returncode != 0 and "usage" in missing.stderr


def test_sbatch_end_to_end_needs_both_stage_checkpoints(tmp_path):
    """conf/end_to_end.yaml's default stage paths are not where sbatch runs write: without HEATMAP_CKPT /
    LIFTER_CKPT (or the init args) the script stops before srun, naming what is missing; given, they are passed."""
    env, log, submit = fake_srun(tmp_path)
    for name in ("hm.ckpt", "lift.ckpt"):
        (submit / name).write_bytes(b"x")
    no = subprocess.run(["bash", str(SBATCH), "conf/end_to_end.yaml"], env={**env, "HEATMAP_CKPT": "hm.ckpt"},
                        cwd=tmp_path, capture_output=True, text=True, timeout=30)
    assert no.returncode == 2 and "LIFTER_CKPT" in no.stderr and not log.exists()
    subprocess.run(["bash", str(SBATCH), "conf/end_to_end.yaml", "--model.init_args.lifter_checkpoint", "lift.ckpt"],
                   env={**env, "HEATMAP_CKPT": "hm.ckpt"}, cwd=tmp_path, check=True, timeout=30)
    args = log.read_text().splitlines()
    pairs = dict(zip(args[3::2], args[4::2]))
    assert pairs["--model.init_args.heatmap_checkpoint"] == "hm.ckpt"
    assert pairs["--model.init_args.lifter_checkpoint"] == "lift.ckpt"
    assert args.count("--model.init_args.lifter_checkpoint") == 1


# -- 6. the demo ----------------------------------------------------------------------------------------
@pytest.mark.slow
def test_demo_runs_the_chain_and_writes_the_report(tmp_path):
    """`egopose demo` at a tiny size (the arguments after -- go to every fit / test): the lifter pose-only,
    the heatmap stage, its heatmaps written as shards, the lifter fine-tuned on them, end to end; the report
    with the four 3D figures on the same test frames, PCK before / after, its figures and the final results.
    A mistyped demo option is an error before any data is made."""
    out = tmp_path / "demo"
    typo = egopose("demo", "--out", str(out), "--frams", "2", cwd=tmp_path)
    assert typo.returncode == 2 and "unrecognized arguments: --frams 2" in typo.stderr and not out.exists()
    epochs = ["--lifting-epochs", "1", "--heatmap-epochs", "1", "--finetune-epochs", "1", "--e2e-epochs", "1"]
    proc = ok(egopose("demo", "--out", str(out), "--subjects", "3", "--frames", "2", "--pose-subjects", "3",
                      "--pose-frames", "8", *epochs, "--workers", "1", "--quiet", "--", "--data.image_size", "64",
                      "--data.batch_size", "2", "--data.batches_per_epoch", "2", "--data.num_workers", "0",
                      cwd=tmp_path, timeout=600))
    assert "[demo]   end to end (image -> 3D):" in proc.stdout and "[demo] PCK@0.1: heatmap stage" in proc.stdout
    for stage in ("lifting", "heatmap", "lifting_finetuned", "end_to_end"):
        assert (out / stage / "checkpoints/best.ckpt").is_file() and (out / stage / "results.json").is_file()
    for tested in ("lifting_on_labels", "lifting_on_stage1"):
        assert json.loads((out / tested / "results.json").read_text())["samples"] == 2
    for folder in ("synthetic", "synthetic_heldout"):
        assert sorted(p.name for p in (out / "data" / f"{folder}_stage1").glob("*.tar")) == \
            sorted(p.name for p in (out / "data" / folder).glob("*.tar"))
    # the lifter fine-tunes on the stage-1 maps of subjects stage 1 never trained on; end to end sees them too
    assert "synthetic_heldout_stage1/train-" in (out / "lifting_finetuned" / "config.yaml").read_text()
    assert "synthetic_heldout/train-" in (out / "end_to_end" / "config.yaml").read_text()
    results = json.loads((out / "results.json").read_text())
    assert results["samples"] == 2 and math.isfinite(results["mpjpe_mm"])  # the test subject's 2 frames
    chain = json.loads((out / "chain.json").read_text())
    assert len(chain["mpjpe_mm"]) == 4 and all(math.isfinite(v) for v in chain["mpjpe_mm"].values())
    assert set(chain["pck"]) == {"heatmap stage", "end to end"}
    report = (out / "report.md").read_text()
    figures = [line for line in report.splitlines() if line.startswith("![")]
    assert "end to end (image -> 3D)" in report and "lifter fine-tuned on stage-1 heatmaps" in report and figures
    assert all((out / line.split("(")[1].rstrip(")")).is_file() for line in figures)
    again = ok(egopose("demo", "--out", str(out), "--subjects", "3", "--frames", "2", "--pose-subjects", "3",
                       "--pose-frames", "8", "--workers", "1", "--quiet", cwd=tmp_path, timeout=300))
    assert "$ egopose fit" not in again.stdout and "$ egopose test" not in again.stdout  # every step was done
    assert json.loads((out / "chain.json").read_text()) == chain


# -- 7. what a newcomer meets: help, the documented DDP command, resume after max_steps, quiet logs ---------------
def test_help_lists_every_command(tmp_path):
    from lightning.pytorch.cli import LightningCLI

    from egopose_pl.cli import LIGHTNING_COMMANDS, TOOL_COMMANDS

    assert set(LIGHTNING_COMMANDS) == set(LightningCLI.subcommands())
    assert set(TOOL_COMMANDS) == {"data", "evaluate", "infer", "export", "heatmaps", "demo", "experiment"}
    listing = ok(egopose("--help", cwd=tmp_path, timeout=60)).stdout
    bare = egopose(cwd=tmp_path, timeout=60)
    assert bare.returncode == 2 and bare.stderr == listing
    for name in [*LIGHTNING_COMMANDS, *TOOL_COMMANDS]:
        line = next((x for x in listing.splitlines() if x.split()[:1] == [name]), None)
        assert line is not None and len(line.split()) > 3, f"{name} not listed with a description:\n{listing}"


def test_demo_help_shows_each_option_with_default():
    from egopose_pl import experiments

    parser = experiments.demo_parser()
    text = " ".join(parser.format_help().split())
    options = [a for a in parser._actions if a.option_strings and a.dest != "help"]
    assert len(options) >= 5
    for action in options:
        assert action.help and f"{' '.join(action.help.split())} (default: {action.default})" in text, action.dest


@pytest.mark.parametrize("name", ["table2", "mixing", "motion", "stereo"])
def test_each_experiment_help_lists_its_own_options_with_defaults(name, capsys):
    """`egopose experiment --help` lists the experiments; `egopose experiment NAME --help` that experiment's
    options alone, each with its default (the experiment's run() defaults)."""
    from egopose_pl import experiments

    with pytest.raises(SystemExit):
        experiments.experiment_parser().parse_args(["--help"])
    listing = capsys.readouterr().out
    assert all(n in listing for n in experiments.EXPERIMENTS)
    with pytest.raises(SystemExit):
        experiments.experiment_parser().parse_args([name, "--help"])
    text = capsys.readouterr().out
    packed = "".join(text.split())  # argparse wraps lines, at hyphens too
    module, sizes = experiments.EXPERIMENTS[name], experiments.defaults(experiments.EXPERIMENTS[name])
    for option, (_, help_text) in module.OPTIONS.items():
        assert f"--{option.replace('_', '-')}" in text, option
        assert "".join(f"{help_text} (default: {sizes[option]})".split()) in packed, option
    others = {o for m in experiments.EXPERIMENTS.values() for o in m.OPTIONS} - set(module.OPTIONS)
    assert not any(f"--{o.replace('_', '-')} " in text for o in others)


def readme_command(marker: str) -> list[str]:
    """The documented `egopose ...` command (README.md or docs/*.md, continuation lines joined) that contains
    `marker`, as argv."""
    import shlex

    pages = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    text = "\n".join(p.read_text() for p in pages).replace("\\\n", " ")
    found = [line for line in text.splitlines() if line.startswith("egopose ") and marker in line]
    assert len(found) == 1, found
    return shlex.split(found[0])[1:]


@pytest.mark.slow
def test_readme_ddp_command_writes_only_its_own_run_dir(shards, tmp_path):
    """The documented DDP-on-CPU command (docs/cluster.md) as written (2 processes, gloo), scaled down only by
    appended options, in a checkout-like folder where the stage-2 run `runs/lifting_cpu` exists: it writes
    `runs/lifting_ddp` alone, ends by naming its checkpoints, and prints none of the filtered library warnings
    (Python's default filters)."""
    (tmp_path / "conf").symlink_to(CONF)
    (tmp_path / "data").symlink_to(shards)
    other = tmp_path / "runs/lifting_cpu/checkpoints"
    other.mkdir(parents=True)
    (other / "best.ckpt").write_bytes(b"stage 2")
    args = readme_command("conf/trainer/ddp.yaml")
    assert args[args.index("--trainer.devices") + 1] == "2"
    scale = ["--data.image_size", "64", "--data.batch_size", "8", "--data.num_workers", "0",
             "--data.batches_per_epoch", "4", "--trainer.max_epochs", "1", "--data.eval_batch_size", "10",
             "--trainer.enable_progress_bar", "false"]
    proc = ok(egopose(*args, *scale, cwd=tmp_path, timeout=DDP_TIMEOUT, env={"PYTHONWARNINGS": ""}))
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["lifting_cpu", "lifting_ddp"]
    assert [p.name for p in other.parent.rglob("*")] == ["checkpoints", "best.ckpt"]
    assert (other / "best.ckpt").read_bytes() == b"stage 2"
    assert ckpt(tmp_path / "runs/lifting_ddp/checkpoints/last.ckpt")["global_step"] == 2
    assert proc.stdout.strip().splitlines()[-2].startswith("checkpoints: runs/lifting_ddp/checkpoints/best.ckpt (")
    for noise in ("sync_dist=True", "broadcast_buffers", "LeafSpec", "litlogger", "IterableDataset",
                  "on_after_batch_transfer"):
        assert noise not in proc.stderr, f"{noise!r} in:\n{proc.stderr[-3000:]}"


@pytest.mark.slow
def test_resume_after_max_steps_stop_is_exact(shards, tmp_path):
    """5 batches per epoch. A run stopped by max_steps=10 (on an epoch's last batch) and resumed with
    max_steps=20 ends at step 20 with the weights of a straight 20-step run (plain Lightning: step 15,
    Lightning-AI/pytorch-lightning#19617). A run stopped by max_steps=8 (mid-epoch) ends at step 20 resumed with
    max_steps=20 or with max_epochs=4 alone (plain Lightning: 15 and 18)."""
    common = ["--data.batches_per_epoch", "5", "--checkpoint_every_n_steps", "100", "--trainer.deterministic", "true"]

    def fit(run: Path, *extra: str) -> dict:
        ok(egopose("fit", *lifting_args(shards, run, *common, *extra), cwd=tmp_path))
        return ckpt(run / "checkpoints/last.ckpt")

    straight = fit(tmp_path / "straight", "--trainer.max_steps", "20")
    assert fit(tmp_path / "at_epoch_end", "--trainer.max_steps", "10")["global_step"] == 10
    resumed = fit(tmp_path / "at_epoch_end", "--trainer.max_steps", "20", "--ckpt_path", "last")
    assert fit(tmp_path / "mid_epoch", "--trainer.max_steps", "8")["global_step"] == 8
    import shutil

    shutil.copytree(tmp_path / "mid_epoch", tmp_path / "mid_epoch_epochs")
    mid = fit(tmp_path / "mid_epoch", "--trainer.max_steps", "20", "--ckpt_path", "last")
    mid_epochs = fit(tmp_path / "mid_epoch_epochs", "--ckpt_path", "last")  # max_epochs 4 from the job config
    for state in (straight, resumed, mid, mid_epochs):
        assert (state["global_step"], state["epoch"], state["EgoPoseDataModule"]["batches_drawn"]) == (20, 3, 20)
    different = [k for k in straight["state_dict"] if not torch.equal(straight["state_dict"][k],
                                                                     resumed["state_dict"][k])]
    assert not different, f"weights differ after resume: {different[:5]}"
