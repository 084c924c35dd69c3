"""`egopose experiment table2 / mixing / stereo --quick` end to end through the real CLI: every arm over every seed in
results.json, the report with its paired claims and figures, and a rerun that skips every finished run."""

import csv
import json
import math
from pathlib import Path

import pytest
import torch

from egopose_pl.experiments.mixing import MIXING_ARMS
from egopose_pl.experiments.stereo import BODY_PARTS, STEREO_ARMS
from egopose_pl.experiments.table2 import LAMBDA_HM_SWEEP, LIFTER_NAMES

from helpers.cli import egopose, ok


def fitted_steps(run: Path) -> int:
    """Optimizer steps of a finished fit in folder `run`, from its metrics.csv (its last checkpoint is gone: an
    experiment keeps best.ckpt only): Lightning logs the epoch-end validation at step global_step - 1."""
    with (run / "metrics.csv").open() as f:
        return 1 + max(int(row["step"]) for row in csv.DictReader(f) if row.get("val/loss"))


@pytest.mark.slow
def test_table2_quick_writes_every_arm_and_seed_and_resumes(tmp_path):
    out = tmp_path / "table2"
    proc = ok(egopose("experiment", "table2", "--quick", "--seeds", "1", "--out", str(out), cwd=tmp_path,
                      timeout=1200))  # one seed: the seed loop is the stereo test's (two seeds)
    runs = 1 + 4 * len(LIFTER_NAMES) + len(LAMBDA_HM_SWEEP)
    assert f"[table2] {runs}/{runs} " in proc.stdout
    results = json.loads((out / "results.json").read_text())
    assert results["seeds"] == 1 and 0 <= results["detector_pck"] <= 1
    arms = results["arms"]
    assert len(arms) == 4 * len(LIFTER_NAMES) + len(LAMBDA_HM_SWEEP)
    for arm, per_seed in arms.items():
        assert sorted(per_seed) == ["0"], arm
        assert all(math.isfinite(r["mpjpe_mm"]) and r["samples"] > 0 for r in per_seed.values()), arm
    # the fine-tuned and the pose-only-on-stage-1 arms are tested on the same stage-1 test frames
    dual = LIFTER_NAMES["dual"]
    assert arms[f"{dual}: fine-tuned on stage-1 heatmaps"]["0"]["samples"] == \
        arms[f"{dual}: pose-only, on stage-1 heatmaps"]["0"]["samples"]
    claims = results["claims"]
    assert {c["verdict"] for c in claims} <= {"lower", "higher", "no difference"}
    assert {(c["a"], c["b"]) for c in claims} >= {(f"{dual}: fine-tuned on stage-1 heatmaps",
                                                  f"{LIFTER_NAMES['single']}: fine-tuned on stage-1 heatmaps")}
    report = (out / "report.md").read_text()
    assert "## Paired differences" in report and "The paper (xR-EgoPose test set)" in report
    assert (out / "figures" / "table2.png").is_file() and "![table2](figures/table2.png)" in report
    assert f"egopose experiment table2 --quick --seeds 1 --out {out}`: its {runs} training / test runs took" in report
    fitted = runs - len(LIFTER_NAMES)  # the pose-only lifters' tests on stage-1 maps fit nothing
    assert not list(out.rglob("last.ckpt")) and len(list(out.rglob("best.ckpt"))) == fitted
    ledger = json.loads((out / "run_seconds.json").read_text())
    assert len(ledger) == runs and abs(sum(ledger.values()) / 60 - results["run_minutes"]) < 1e-9
    again = ok(egopose("experiment", "table2", "--quick", "--seeds", "1", "--out", str(out), cwd=tmp_path,
                       timeout=600))
    assert "$ egopose fit" not in again.stdout and "$ egopose test" not in again.stdout
    rerun = json.loads((out / "results.json").read_text())
    assert rerun["arms"] == arms and rerun["run_minutes"] == results["run_minutes"]  # skipped runs keep their cost
    other = egopose("experiment", "table2", "--quick", "--seeds", "1", "--out", str(out), "--",
                    "--trainer.max_steps", "3", cwd=tmp_path)  # another size into the same folder: refused first
    assert other.returncode == 2 and "holds runs of another size" in other.stderr, other.stderr[-2000:]
    assert "Traceback" not in other.stderr and "$ egopose" not in other.stdout


@pytest.mark.slow
def test_mixing_quick_as_a_job_array_writes_every_arm_and_seed(tmp_path):
    """`--jobs` prints the prepare job, one job per seed and the report job; a seed's job refuses to start before the
    prepare job, the two seed jobs run side by side in one folder, and the report job finds every run finished."""
    import shlex
    from concurrent.futures import ThreadPoolExecutor

    out = tmp_path / "mixing"
    lines = ok(egopose("experiment", "mixing", "--quick", "--seeds", "2", "--out", str(out), "--jobs",
                       cwd=tmp_path)).stdout.strip().splitlines()
    base = f"egopose experiment mixing --quick --seeds 2 --out {out}"
    assert lines == [f"{base} --prepare", f"{base} --seed 0", f"{base} --seed 1", base]
    jobs = [shlex.split(line)[1:] for line in lines]
    early = egopose(*jobs[1], cwd=tmp_path)
    assert early.returncode == 2 and early.stderr.strip().splitlines()[-1] == (
        f"egopose experiment mixing: {out} is not prepared (no experiment.json): run the experiment's --prepare job "
        "first")
    ok(egopose(*jobs[0], cwd=tmp_path, timeout=600))
    with ThreadPoolExecutor(2) as pool:
        seeds = list(pool.map(lambda job: ok(egopose(*job, cwd=tmp_path, timeout=1200)), jobs[1:3]))
    per_seed = 1 + 2 * len(MIXING_ARMS)
    for seed, proc in enumerate(seeds):
        assert f"[mixing] {per_seed}/{per_seed} " in proc.stdout and f"seed {seed} done" in proc.stdout
        assert "generating synthetic data" not in proc.stdout and not (out / "report.md").exists()
    proc = ok(egopose(*jobs[3], cwd=tmp_path, timeout=600))
    assert f"[mixing] {2 * per_seed}/{2 * per_seed} " in proc.stdout and "$ egopose fit" not in proc.stdout
    assert len(json.loads((out / "run_seconds.json").read_text())) == 2 * per_seed  # both jobs' runs in the ledger
    results = json.loads((out / "results.json").read_text())
    assert set(results["arms"]) == set(MIXING_ARMS) and results["seeds"] == 2
    for arm, per_seed in results["arms"].items():
        assert sorted(per_seed) == ["0", "1"], arm
        for seed in per_seed.values():
            assert 0 <= seed["heatmap stage"]["pck"] <= 1 and math.isfinite(seed["end to end"]["mpjpe_mm"])
    # the doubled budget of the mixed arm and of its control: twice the heatmap-stage steps of the base arm
    steps = {folder: fitted_steps(out / "seed0" / folder / "heatmap") for folder, _ in MIXING_ARMS.values()}
    assert steps["mixed"] == steps["3d_half_long"] == 2 * steps["3d_half"] > 0
    claims = {(c["metric"], c["a"], c["b"]) for c in results["claims"]}
    assert ("MPJPE", "3D half + 2D-only half", "3D half") in claims
    assert ("MPJPE", "3D half + 2D-only half", "3D half, the mixed arm's steps") in claims
    report = (out / "report.md").read_text()
    assert "## Paired differences" in report
    assert (out / "figures" / "mixing_mpjpe.png").is_file() and (out / "figures" / "mixing_pck.png").is_file()


@pytest.mark.slow
def test_stereo_quick_writes_every_arm_seed_and_body_part(tmp_path):
    out = tmp_path / "stereo"
    proc = ok(egopose("experiment", "stereo", "--quick", "--out", str(out), cwd=tmp_path, timeout=900,
                      env={"PYTHONWARNINGS": ""}))  # Python's default filters: the project's own hide the known noise
    runs = 2 * len(STEREO_ARMS)
    assert f"[stereo] {runs}/{runs} " in proc.stdout
    assert "LightningCLI's args parameter" not in proc.stderr, proc.stderr[-3000:]  # in-process fits, on purpose
    results = json.loads((out / "results.json").read_text())
    assert set(results["arms"]) == set(STEREO_ARMS) and set(results["body_parts_mm"]) == set(BODY_PARTS)
    for arm, per_seed in results["arms"].items():
        assert sorted(per_seed) == ["0", "1"], arm
        assert all(math.isfinite(r["mpjpe_mm"]) and r["samples"] > 0 for r in per_seed.values()), arm
    samples = {arm: per_seed["0"]["samples"] for arm, per_seed in results["arms"].items()}
    assert len(set(samples.values())) == 1, samples  # every arm tested on the same frames
    # the two-view arm's lifter reads both views' maps, the mono arms' one view's
    lifters = {folder: torch.load(out / "seed0" / folder / "checkpoints" / "best.ckpt", weights_only=True)
               for folder in ("left", "right", "stereo")}
    first = {k: v["state_dict"]["lifter.encoder.0.weight"].shape[1] for k, v in lifters.items()}
    assert first == {"left": 15, "right": 15, "stereo": 30}
    assert len({fitted_steps(out / "seed0" / folder) for folder in lifters}) == 1  # equal steps
    claims = {(c["metric"], c["a"], c["b"]) for c in results["claims"]}
    assert ("MPJPE", "stereo, both views", "mono, left view") in claims
    assert ("MPJPE, hands", "stereo, both views", "mono, right view") in claims
    assert ("MPJPE", "stereo, lambda_hm halved", "mono, left view, lambda_hm halved") in claims  # the 2 x 2
    assert ("MPJPE change", "stereo, both views, halving lambda_hm", "mono, left view, halving lambda_hm") in claims
    report = (out / "report.md").read_text()
    assert "## Paired differences" in report and (out / "figures" / "stereo.png").is_file()


def test_job_lines_keep_the_options_and_the_run_arguments_quoted():
    from egopose_pl.experiments.runner import Part, job_lines

    lines = job_lines(["table2", "--jobs", "--out", "runs/a b", "--", "--trainer.callbacks+={a: 1}"], 2)
    assert lines == ["egopose experiment table2 --out 'runs/a b' --prepare -- '--trainer.callbacks+={a: 1}'",
                     "egopose experiment table2 --out 'runs/a b' --seed 0 -- '--trainer.callbacks+={a: 1}'",
                     "egopose experiment table2 --out 'runs/a b' --seed 1 -- '--trainer.callbacks+={a: 1}'",
                     "egopose experiment table2 --out 'runs/a b' -- '--trainer.callbacks+={a: 1}'"]
    assert (Part().seeds(3), Part(prepare=True).seeds(3), Part(seed=2).seeds(3)) == ([0, 1, 2], [], [2])


def test_a_seed_job_reads_only_what_the_prepare_job_made(tmp_path):
    from egopose_pl.errors import InputError
    from egopose_pl.experiments.runner import Part, made_by_prepare

    detector = tmp_path / "detector"
    assert made_by_prepare(Part(prepare=True), detector) and made_by_prepare(Part(), detector)
    with pytest.raises(InputError, match=r"detector is missing \(no results.json\): run the experiment's --prepare"):
        made_by_prepare(Part(seed=0), detector, marker="results.json")
    detector.mkdir()
    (detector / "results.json").write_text("{}")
    assert not made_by_prepare(Part(seed=0), detector, marker="results.json")  # there: the seed job makes nothing
    with pytest.raises(InputError, match="seeds 0..1"):
        Part(seed=2).seeds(2)


def test_same_size_refuses_to_resume_another_size(tmp_path):
    from egopose_pl.errors import InputError
    from egopose_pl.experiments.runner import same_size

    same_size(tmp_path / "x", {"steps": 1, "subjects": 2})
    same_size(tmp_path / "x", {"steps": 1, "subjects": 2})  # the same size resumes
    with pytest.raises(InputError, match=r"holds runs of another size \(subjects 2 -> 3, width None -> 4; .*json\)"):
        same_size(tmp_path / "x", {"steps": 1, "subjects": 3, "width": 4})


def test_one_experiment_at_a_time_in_a_folder(tmp_path):
    """A second experiment on a folder that another one holds stops at once with one line naming the holder (two
    would train the same runs together, each overwriting the other's checkpoints); the lock goes with its process,
    SIGKILL included."""
    import subprocess
    import sys

    out = tmp_path / "mixing"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from pathlib import Path; "
                               "from egopose_pl.experiments.runner import claim_folder; "
                               f"claim_folder(Path({str(out)!r})); print('held', flush=True); time.sleep(600)"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        second = egopose("experiment", "mixing", "--quick", "--out", str(out), cwd=tmp_path)
        assert second.returncode == 2
        assert second.stderr.strip().splitlines()[-1] == (
            f"egopose experiment mixing: {out} is in use by another experiment (pid {holder.pid}, {out / '.lock'}): "
            "wait for it to end or pass another --out")
    finally:
        holder.kill()
        holder.wait()
    from egopose_pl.experiments.runner import claim_folder

    claim_folder(out)  # free again once the holder is gone
    assert (out / ".lock").read_text() == str(__import__("os").getpid())


@pytest.mark.parametrize("content", ["{\"mpjpe_mm\": 5.0, \"upper", "[1, 2]", "{\"loss\": 1.0}"],
                         ids=["truncated", "a list", "no metric"])
def test_a_cached_step_whose_results_are_damaged_runs_again(content, tmp_path, capsys):
    """An arm's results.json that is cut short or of another shape is no finished step: it runs again, said in one
    line naming the file (a resumed experiment must not stop on it with a traceback, nor report it)."""
    from egopose_pl.experiments.runner import cached

    root = tmp_path / "arm"
    root.mkdir()
    (root / "results.json").write_text(content)
    fresh = {"mpjpe_mm": 1.0, "upper_mm": 1.0, "lower_mm": 1.0, "samples": 2}
    assert cached(root, lambda: fresh) == fresh
    assert f"{root / 'results.json'}: not a finished run's results (" in capsys.readouterr().out
    (root / "results.json").write_text(json.dumps(fresh))
    assert cached(root, lambda: pytest.fail("a finished step ran again"))["mpjpe_mm"] == 1.0


def test_run_log_keeps_each_runs_seconds_across_resumes(tmp_path, capsys):
    from egopose_pl.experiments.runner import RunLog

    RESULTS = {"mpjpe_mm": 5.0, "upper_mm": 4.0, "lower_mm": 6.0, "pa_mpjpe_mm": 3.0}  # a test run's results.json

    def run(job, data, root):
        (root / "checkpoints").mkdir(parents=True, exist_ok=True)
        for name in ("best.ckpt", "last.ckpt"):
            (root / "checkpoints" / name).write_bytes(b"weights")
        (root / "results.json").write_text(json.dumps(RESULTS))
        return RESULTS

    ledger = tmp_path / "run_seconds.json"
    RunLog("t", 1, ledger)("a run", run, "job", "data", tmp_path / "a")
    first = json.loads(ledger.read_text())
    assert list(first) == [str(tmp_path / "a")] and "[t] 1/1 a run: 5.000" in capsys.readouterr().out
    # a finished run keeps the best checkpoint the later steps read, not the one that only resumes it
    assert sorted(p.name for p in (tmp_path / "a" / "checkpoints").iterdir()) == ["best.ckpt"]
    resumed = RunLog("t", 2, ledger)
    resumed("a run", run, "job", "data", tmp_path / "a")  # finished: skipped, its seconds kept
    resumed("b run", run, "job", "data", tmp_path / "b")
    assert resumed.seconds[str(tmp_path / "a")] == first[str(tmp_path / "a")]
    assert json.loads(ledger.read_text()) == resumed.seconds and len(resumed.seconds) == 2
    assert resumed.timing(90.0).endswith("this invocation 1.5 min with data generation")
    assert resumed.timing(90.0).startswith("its 2 training / test runs took 0.0 min in all")


def test_cached_reads_a_finished_step_and_reruns_an_unreadable_one(tmp_path, capsys):
    from egopose_pl.experiments.runner import cached

    def run(value):
        results = {"mpjpe_mm": value, "upper_mm": value, "lower_mm": value, "samples": 2}
        (tmp_path / "results.json").write_text(json.dumps(results))
        return results

    assert cached(tmp_path, run, 1.0)["mpjpe_mm"] == 1.0
    assert cached(tmp_path, run, 2.0)["mpjpe_mm"] == 1.0  # finished: not run again
    (tmp_path / "results.json").write_text('{"mpjpe_mm": 1')  # truncated by a kill
    assert cached(tmp_path, run, 3.0)["mpjpe_mm"] == 3.0
    assert f"{tmp_path / 'results.json'}: not a finished run's results" in capsys.readouterr().out


def test_demo_command_defaults_are_the_demo_functions():
    """`egopose demo` runs the sizes README's demo numbers came from: its options default to demo()'s."""
    import inspect

    from egopose_pl.experiments import demo, demo_parser

    params = inspect.signature(demo).parameters
    options = {k: v for k, v in vars(demo_parser().parse_args([])).items()
               if k in params and params[k].default is not inspect.Parameter.empty}
    assert options and options == {k: params[k].default for k in options}
