"""Sizes of the end-to-end loss terms at the start of fine-tuning: the 2D heatmap term against the 3D terms.

    python benchmarks/loss_balance.py --heatmap-checkpoint H.ckpt --lifter-checkpoint L.ckpt \
        --shards 'runs/demo/data/synthetic/val-*.tar' [--batches 10] [--sigma 2.0]

Builds an EndToEnd from the two stage checkpoints (architecture and input size read from them), runs it in
eval mode over the shards (no augmentation) and prints one JSON object: the mean per-sample heatmap SSE
(`heatmap_sse`, the end-to-end 2D term before lambda_2d), the 3D part of the loss (`loss_3d` = lambda_p
pose terms + lambda_hm reconstruction), and `balanced_lambda_2d` = loss_3d / heatmap_sse, the lambda_2d at
which the two terms are equal. With `--gradients` also the norms of each term's gradient on the heatmap
network's weights (`grad_2d` for the unweighted SSE, `grad_3d` for the 3D part, which reaches stage 1 through
the lifter) and `gradient_balanced_lambda_2d` = grad_3d / grad_2d: Adam follows the summed gradient, so this
ratio says which term steers stage 1 during end-to-end training.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig  # noqa: E402
from egopose_pl.data.heatmaps import DEFAULT_SIGMA  # noqa: E402
from egopose_pl.inference.model import load_heatmap_net, load_lifter
from egopose_pl.models.losses import heatmap_sse  # noqa: E402
from egopose_pl.stages import EndToEnd  # noqa: E402


def measure(heatmap_checkpoint: str, lifter_checkpoint: str, shards: list[str], batches: int = 10,
            sigma: float = DEFAULT_SIGMA, batch_size: int = 8, gradients: bool = False) -> dict:
    heatmap, lifter = load_heatmap_net(heatmap_checkpoint), load_lifter(lifter_checkpoint)
    model = EndToEnd(image_size=heatmap.image_size, heatmap_net=heatmap.config, lifter=lifter.config,
                     heatmap_checkpoint=heatmap_checkpoint, lifter_checkpoint=lifter_checkpoint,
                     lambda_2d=1.0).eval()
    dm = EgoPoseDataModule(test_sources=[SourceConfig("measure", shards, augmentation="none")],
                           batch_size=batch_size, num_workers=0, image_size=heatmap.image_size, sigma=sigma)
    sums: dict[str, float] = {}
    n = 0
    weights = [p for p in model.heatmap_net.parameters() if p.requires_grad]
    for i, batch in enumerate(dm.test_dataloader()):
        if i >= batches:
            break
        batch = model.on_after_batch_transfer(batch, 0)
        with torch.set_grad_enabled(gradients):
            out = model(batch)
            total, parts = model.loss(batch, out)
            loss_2d = heatmap_sse(out.heatmaps, batch["heatmaps"], batch["joint_weight"])  # lambda_2d = 1
        loss_3d = total - loss_2d
        parts = {**parts, "loss_3d": loss_3d.detach()}
        if gradients:
            parts["grad_2d"], parts["grad_3d"] = (_grad_norm(term, weights) for term in (loss_2d, loss_3d))
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + float(v)
        n += 1
    if n == 0:
        raise SystemExit(f"no batches in {shards}")
    means = {k: v / n for k, v in sums.items()}
    recon = model.loss_weights.lambda_hm * means.get("recon", 0.0)
    return {"batches": n, "heatmap_sse": means["heatmap_sse"], "loss_3d": means["loss_3d"],
            "pose_total": means["pose_total"], "recon_term": recon,
            "balanced_lambda_2d": means["loss_3d"] / max(means["heatmap_sse"], 1e-12),
            "heatmap_size": model.heatmap_size, "sigma": sigma,
            **({"grad_2d": means["grad_2d"], "grad_3d": means["grad_3d"],
                "gradient_balanced_lambda_2d": means["grad_3d"] / max(means["grad_2d"], 1e-12)} if gradients else {})}


def _grad_norm(term: torch.Tensor, weights: list[torch.Tensor]) -> float:
    """L2 norm of d term / d weights over all the weights together."""
    grads = torch.autograd.grad(term, weights, retain_graph=True, allow_unused=True)
    return float(torch.sqrt(sum((g.float() ** 2).sum() for g in grads if g is not None)))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--heatmap-checkpoint", required=True)
    parser.add_argument("--lifter-checkpoint", required=True)
    parser.add_argument("--shards", nargs="+", required=True)
    parser.add_argument("--batches", type=int, default=10)
    parser.add_argument("--sigma", type=float, default=DEFAULT_SIGMA, help="heatmap target sigma (heatmap px)")
    parser.add_argument("--gradients", action="store_true",
                        help="also the gradient norm of each term on the heatmap network's weights")
    args = parser.parse_args(argv)
    print(json.dumps(measure(args.heatmap_checkpoint, args.lifter_checkpoint, args.shards, args.batches,
                             args.sigma, gradients=args.gradients)))


if __name__ == "__main__":
    main()
