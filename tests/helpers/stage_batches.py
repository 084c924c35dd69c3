"""Hand-built Batch dicts (data/batch.py contract) for model / stage tests, until the datamodule is used."""

from __future__ import annotations

import torch
from torch.utils.data import DataLoader, Dataset

from egopose_pl.data.heatmaps import encode, heatmap_size_for
from egopose_pl.skeleton import HEATMAP_TO_POSE, NUM_JOINTS


def make_batch(batch_size: int = 4, image_size: int = 64, n_3d: int | None = None, seed: int = 0) -> dict:
    """A plausible batch: random normalised images, Gaussian heatmaps from random in-image 2D joints, a
    Neck-relative 3D pose (metres) whose heatmap joints project near those 2D joints, the first n_3d samples
    (default all) with has_3d, corrupted input_heatmaps = noisy clean heatmaps."""
    g = torch.Generator().manual_seed(seed)
    b, h = batch_size, heatmap_size_for(image_size)
    n_3d = b if n_3d is None else n_3d
    pose = torch.randn(b, NUM_JOINTS, 3, generator=g) * 0.3
    pose[:, 0] = 0.0
    pose[:, :, 2] += 1.0
    xy = (pose[:, HEATMAP_TO_POSE, :2] / pose[:, HEATMAP_TO_POSE, 2:]).clamp(-0.9, 0.9)
    kp2d = torch.cat([(xy + 1) / 2 * (image_size - 1), torch.full((b, 15, 1), 2.0)], -1)
    heatmaps, weight = encode(kp2d, image_size, h)
    has_3d = torch.arange(b) < n_3d
    pose = pose - pose[:, :1]
    return {
        "image": torch.randn(b, 3, image_size, image_size, generator=g),
        "heatmaps": heatmaps,
        "input_heatmaps": (heatmaps + 0.05 * torch.randn(heatmaps.shape, generator=g)).clamp_min(0),
        "joint_weight": weight,
        "kp2d": kp2d,
        "pose3d": pose * has_3d[:, None, None],
        "pose3d_mask": has_3d[:, None].float().expand(b, NUM_JOINTS).clone(),
        "root3d": torch.zeros(b, 3),
        "has_3d": has_3d,
        "camera_model": torch.zeros(b, dtype=torch.long),
        "camera": torch.zeros(b, 9),
        "action": torch.arange(b) % 9,
        "source": torch.zeros(b, dtype=torch.long),
        "key": [f"s{seed}_{i}" for i in range(b)],
    }


class BatchDataset(Dataset):
    """Yields pre-built batches one by one (use with DataLoader(batch_size=None))."""

    def __init__(self, batches: list[dict]):
        self.batches = batches

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, i: int) -> dict:
        return self.batches[i]


def loader(batches: list[dict]) -> DataLoader:
    return DataLoader(BatchDataset(batches), batch_size=None)


def save_stage(model, path, batch):
    """`model` after one real training step on `batch` on the CPU, saved (weights only) to `path`; returns path."""
    import lightning.pytorch as pl

    trainer = pl.Trainer(max_steps=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, accelerator="cpu", default_root_dir=path.parent)
    trainer.fit(model, loader([batch]))
    trainer.save_checkpoint(path, weights_only=True)
    return path


def losses_before_after(model, batch: dict, steps: int = 15) -> tuple[float, float]:
    """The stage's loss on `batch` before and after `steps` optimiser steps on it (the same dropout masks for
    both measurements)."""

    def fixed_loss() -> float:
        torch.manual_seed(0)
        with torch.no_grad():
            return model.loss(batch, model(batch))[0].item()

    opt = model.configure_optimizers()
    before = fixed_loss()
    for _ in range(steps):
        opt.zero_grad()
        loss, _ = model.loss(batch, model(batch))
        loss.backward()
        opt.step()
    return before, fixed_loss()
