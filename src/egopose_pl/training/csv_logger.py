"""RunCSVLogger: one metrics.csv per run directory, appended to by a resumed run or a later validate / test.

See docs/training.md.
"""

from __future__ import annotations

import csv
from pathlib import Path

import torch
from lightning.pytorch.loggers import Logger
from lightning.pytorch.utilities import rank_zero_only


class RunCSVLogger(Logger):
    """`<root>/metrics.csv`: a row per logged step (its metrics and `step`), appended to across runs in the same
    directory (a resumed or requeued run, a later validate / test; Lightning's CSVLogger deletes the file), the
    header (sorted names) rewritten when new names appear. Rows are written every `flush_every_n_steps` steps and
    at the end. Hyper-parameters are left to the TensorBoardLogger beside it (hparams.yaml in the same folder)."""

    def __init__(self, root: str | Path, flush_every_n_steps: int = 100):
        super().__init__()
        self.root, self.flush_every_n_steps = Path(root), flush_every_n_steps
        self.rows: list[dict] = []

    @property
    def name(self) -> str:
        return ""

    @property
    def version(self) -> str:
        return ""

    @property
    def save_dir(self) -> str:
        return str(self.root)

    @property
    def log_dir(self) -> str:
        return str(self.root)

    @rank_zero_only
    def log_hyperparams(self, params, *args, **kwargs) -> None:
        pass

    @rank_zero_only
    def log_metrics(self, metrics: dict, step: int | None = None) -> None:
        step = len(self.rows) if step is None else step
        self.rows.append({**{k: v.item() if isinstance(v, torch.Tensor) else v for k, v in metrics.items()},
                          "step": step})
        if (step + 1) % self.flush_every_n_steps == 0:
            self.save()

    @rank_zero_only
    def save(self) -> None:
        if not self.rows:
            return
        path = self.root / "metrics.csv"
        old_names: list[str] = []
        if path.is_file():
            with path.open(newline="") as f:
                old_names = list(csv.DictReader(f).fieldnames or [])
        names = sorted(set(old_names).union(*self.rows))
        rewrite, old_rows = not path.is_file() or names != old_names, []
        if rewrite and path.is_file():  # new names: the header grows, the rows so far are written again under it
            with path.open(newline="") as f:
                old_rows = list(csv.DictReader(f))
        self.root.mkdir(parents=True, exist_ok=True)
        with path.open("w" if rewrite else "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=names)
            if rewrite:
                writer.writeheader()
                writer.writerows(old_rows)
            writer.writerows(self.rows)
        self.rows = []

    @rank_zero_only
    def finalize(self, status: str) -> None:
        self.save()
