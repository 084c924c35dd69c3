"""What every experiment runs on: `egopose` runs in this interpreter, a run's results cached by
its folder (a rerun skips it), the run ledger with per-run seconds and progress lines (RunLog), the size record that
refuses to mix runs of two sizes (same_size), generated data sets, and the parts an experiment splits into for a
job array (Part, job_lines). See docs/extending.md."""

from __future__ import annotations

import fcntl
import json
import os
import shlex
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ..configs import conf_path
from ..data.recipe_runner import write_json
from ..errors import InputError
from ..evaluation.report import normalize_results
from ..recipes.synthetic import generate

# the tiny size of every --quick run: 64 px, batches of 4, 2 steps an epoch, 2 validation batches
QUICK_EXTRA = ["--data.image_size", "64", "--data.batch_size", "4", "--data.batches_per_epoch", "2",
               "--data.num_workers", "0", "--trainer.limit_val_batches", "2"]


STOPPED = {128 + signal.SIGTERM: "SIGTERM", 128 + signal.SIGINT: "SIGINT"}  # exit status -> the signal behind it


@dataclass(frozen=True)
class Part:
    """The part of an experiment one invocation runs: all of it and its report (the default); `prepare`: what its
    seeds share (the data, a run common to every seed); `seed`: that seed's runs alone, beside other seeds' jobs.
    The report comes from a whole run after the parts, which finds every run finished (job_lines)."""

    prepare: bool = False
    seed: int | None = None

    @property
    def whole(self) -> bool:
        return not self.prepare and self.seed is None

    def seeds(self, seeds: int) -> list[int]:
        """The seeds (of 0..seeds-1) whose runs this part runs; InputError for a seed outside them."""
        if self.seed is not None and not 0 <= self.seed < seeds:
            raise InputError(f"--seed {self.seed} is outside the experiment's seeds 0..{seeds - 1} (--seeds {seeds})")
        return [] if self.prepare else list(range(seeds)) if self.seed is None else [self.seed]

    @property
    def shared(self) -> bool:
        """Whether this part makes what the seeds share (the data, common runs): every part but a seed's."""
        return self.seed is None


WHOLE = Part()


def job_lines(argv: list[str], seeds: int) -> list[str]:
    """The shell lines that run `egopose experiment ARGV` (its options, then `-- FIT/TEST ARGS`) as a job array: the
    prepare job, one job per seed (at once or in any order, after it), and the report job (after all of them)."""
    cut = argv.index("--") if "--" in argv else len(argv)
    options, extra = [a for a in argv[:cut] if a != "--jobs"], argv[cut:]

    def line(*part: str) -> str:
        return shlex.join(["egopose", "experiment", *options, *part, *extra])

    return [line("--prepare"), *(line("--seed", str(seed)) for seed in range(seeds)), line()]


def egopose(*args: str) -> None:
    """Run one `egopose` command through its entry point (egopose_pl.cli.main) in this interpreter, which saves each
    run the ~5-10 s of imports a new interpreter pays (the experiments' many short runs give the same numbers either
    way); raise with the command line when it fails."""
    print("\n$ egopose " + " ".join(map(str, args)), flush=True)
    from ..cli import main
    try:
        main(list(map(str, args)))
        code = 0
    except SystemExit as e:  # tool commands exit with their status, LightningCLI on a bad argument
        code = e.code or 0
    if code in STOPPED:  # the command was stopped, not failed: the experiment stops with the same status
        print(f"[experiment] stopped by {STOPPED[code]}: rerun the same command to resume (finished runs are kept)",
              file=sys.stderr, flush=True)
        raise SystemExit(code)
    if code != 0:
        raise RuntimeError(f"command failed (exit {code}): egopose {' '.join(map(str, args))}")


def fit_and_test(job: str, data: str, root: Path, shards_root: Path, *overrides: str) -> dict:
    """`egopose fit` then `egopose test` on the best checkpoint; returns the run's results.json."""
    egopose("fit", *job_args(job, data, root, shards_root, *overrides))
    return test_only(job, data, root, shards_root, root / "checkpoints" / "best.ckpt", *overrides)


def test_only(job: str, data: str, root: Path, shards_root: Path, checkpoint: Path, *overrides: str) -> dict:
    """`egopose test` of `checkpoint` on the test sources of `data`, writing into `root`; its results.json."""
    egopose("test", *job_args(job, data, root, shards_root, *overrides), "--ckpt_path", str(checkpoint))
    return json.loads((root / "results.json").read_text())


def job_args(job: str, data: str, root: Path, shards_root: Path, *overrides: str) -> list[str]:
    """The arguments of an `egopose fit` / `test` run: the job and data configs, shards root, run folder, overrides."""
    return ["--config", conf_path(job), "--config", conf_path(data), "--shards_root", str(shards_root),
            "--trainer.default_root_dir", str(root), *overrides]


def no_progress_bar(quiet: bool) -> list[str]:
    """The override that turns the progress bar off when `quiet`."""
    return ["--trainer.enable_progress_bar", "false"] if quiet else []


def cached(root: Path, run, *args) -> dict:
    """`root`/results.json when an earlier run of the experiment finished this step (a rerun skips it), else
    run(*args)'s results."""
    done = root / "results.json"
    if done.exists():
        try:
            results = json.loads(done.read_text())
            if not isinstance(results, dict):
                raise ValueError(f"a JSON {type(results).__name__}, not an object")
            return normalize_results(results)
        except ValueError as e:  # unparsable (a run killed while writing it) or not a run's results: not finished
            print(f"{done}: not a finished run's results ({e}), running the step again", flush=True)
    return run(*args)


def drop_resume_checkpoint(root: Path) -> None:
    """Delete `root`/checkpoints/last.ckpt of a finished run that has its best.ckpt: last.ckpt only resumes an
    unfinished run, and an experiment's tens of runs would otherwise hold twice the disk (GB at default sizes)."""
    checkpoints = root / "checkpoints"
    if (checkpoints / "best.ckpt").exists():
        (checkpoints / "last.ckpt").unlink(missing_ok=True)


class RunLog:
    """One progress line per run: `[name] i/total what: MPJPE mm or PCK (seconds)`; each run's seconds kept in
    the `ledger` JSON {run folder: seconds}, so a resumed experiment still reports what its runs cost."""

    def __init__(self, name: str, total: int, ledger: Path):
        self.name, self.total, self.done, self.ledger = name, total, 0, ledger
        self.seconds: dict[str, float] = read_json(ledger, dict) if ledger.exists() else {}

    def __call__(self, what: str, run, *args) -> dict:
        """run(*args) (fit_and_test or test_only, their third argument the run folder) unless cached."""
        start, ran = time.time(), []

        def timed(*a):
            ran.append(True)
            return run(*a)

        results = normalize_results(cached(args[2], timed, *args))
        elapsed = time.time() - start
        if ran:
            self.record(Path(args[2]), elapsed)
        self.done += 1
        value = results.get("mpjpe_mm") if results.get("mpjpe_mm") is not None else results.get("pck")
        print(f"[{self.name}] {self.done}/{self.total} {what}: {value:.3f} ({elapsed:.0f} s)", flush=True)
        return results

    def record(self, root: Path, seconds: float) -> None:
        """A run in folder `root` finished in `seconds`: into the ledger (read again and written under a lock: the
        seed jobs of one experiment share it); its resume checkpoint dropped."""
        drop_resume_checkpoint(root)
        self.ledger.parent.mkdir(parents=True, exist_ok=True)
        with open(self.ledger.with_name(self.ledger.name + ".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            self.seconds = {**(read_json(self.ledger, dict) if self.ledger.exists() else {}), str(root): seconds}
            write_json(self.ledger, self.seconds, indent=1)

    def timing(self, invocation_seconds: float) -> str:
        """A sentence for the report: the runs' minutes summed over every invocation, and this invocation's."""
        return (f"its {len(self.seconds)} training / test runs took {sum(self.seconds.values()) / 60:.1f} min in all "
                f"(`{self.ledger.name}`, summed over the invocations that ran them), this invocation "
                f"{invocation_seconds / 60:.1f} min with data generation")


_HELD: dict[Path, object] = {}  # lock file -> its open, locked file object: held until the process ends


def claim_folder(out: Path, name: str = ".lock") -> None:
    """Hold `out`/`name` (flock, released by the kernel when this process ends, SIGKILL included), or InputError
    naming the process that holds it: two experiments in one folder would train the same runs at once, each
    writing over the other's checkpoints and logs."""
    path = out.resolve() / name
    if path in _HELD:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = open(path, "a+")  # kept open: the lock lives as long as the file
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        holder = lock.read().strip() or "?"
        lock.close()
        raise InputError(f"{out} is in use by another experiment (pid {holder}, {path}): wait for it to end "
                         "or pass another --out") from None
    lock.seek(0)
    lock.truncate()
    lock.write(str(os.getpid()))
    lock.flush()
    _HELD[path] = lock


def same_size(out: Path, size: dict, part: Part = WHOLE, seeds: int = 0) -> None:
    """Claim `out` for `part` of an experiment of `seeds` seeds (claim_folder: `.lock` for what the seeds share,
    `.lock-seedS` for each seed's runs, so seed jobs run side by side and nothing else beside them), then record
    the experiment's `size` (its options but the seeds: more seeds only add runs) in `out`/experiment.json, or,
    resuming, refuse a different one: a rerun skips finished runs by folder, so runs of two sizes would otherwise
    be reported together. A seed's job finds the size its prepare job recorded."""
    shared = [".lock"] if part.shared else []
    for name in shared + [f".lock-seed{seed}" for seed in part.seeds(seeds)]:
        claim_folder(out, name)
    path = out / "experiment.json"
    if not path.exists() and not part.shared:
        raise InputError(f"{out} is not prepared (no {path.name}): run the experiment's --prepare job first")
    if path.exists():
        before = read_json(path, dict)
        if before != size:
            changed = ", ".join(f"{k} {before.get(k)!r} -> {size.get(k)!r}" for k in sorted(set(before) | set(size))
                                if before.get(k) != size.get(k))
            raise InputError(f"{out} holds runs of another size ({changed}; {path}): pass another --out, or delete it")
        return
    out.mkdir(parents=True, exist_ok=True)
    write_json(path, size, indent=1)


def read_json(path: Path, kind: type):
    """The JSON of one of an experiment's bookkeeping files (written atomically by write_json); InputError naming
    the file when it does not parse or is not a `kind` (e.g. a truncated copy)."""
    try:
        value = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: unreadable ({e}); delete it to rerun what it recorded") from None
    if not isinstance(value, kind):
        raise InputError(f"{path}: not a JSON {kind.__name__}; delete it to rerun what it recorded")
    return value


def generate_sets(experiment: str, shards: Path, workers: int, part: Part = WHOLE,
                  **sets: tuple[int, int, int]) -> Path:
    """Generate each named set {folder: (subjects, frames per subject, seed)} under `shards` (resumable); a
    folder named synthetic_pose is pose-only, the others are rendered with images. A seed's job only checks that
    they are there (made_by_prepare). Returns `shards`."""
    if not made_by_prepare(part, *(shards / folder for folder in sets)):
        return shards
    print(f"[{experiment}] generating synthetic data under {shards}", flush=True)
    for folder, (subjects, frames, seed) in sets.items():
        generate(shards / folder, subjects, frames, seed=seed, pose_only=folder == "synthetic_pose",
                 workers=workers)
    return shards


def made_by_prepare(part: Part, *folders: Path, marker: str = "summary.json") -> bool:
    """Whether `part` makes these shared folders (data and stored heatmaps, finished with a summary.json; a shared
    run, with its results.json): the parts but a seed's job, which reads what its prepare job made and writes
    nothing there (InputError naming the first one without its `marker`)."""
    if part.shared:
        return True
    missing = [f for f in folders if not (f / marker).is_file()]
    if missing:
        raise InputError(f"{missing[0]} is missing (no {marker}): run the experiment's --prepare job first")
    return False


def split_sources(name: str, root: Path, split: str, **kw) -> list[dict]:
    """A one-source list for --data.<split>_sources: `name` reading `root`/<split>-*.tar, with `kw` (weight, ...)."""
    return [{"name": name, "shards": [str(root / f"{split}-*.tar")], **kw}]
