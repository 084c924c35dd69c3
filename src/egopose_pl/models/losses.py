"""Losses, each normalised by the samples / joints that carry it (xR-EgoPose, Tome et al. 2019, section 3).

L_2D   = mean over labelled joints (joint_weight; out-of-view ones have an all-zero target) of the per-pixel MSE
         of a heatmap (the paper's MSE).
L_AE   = lambda_p * (||P - P_hat||^2 + lambda_theta * sum_bones cos(b, b_hat) + lambda_L * sum_bones | |b| - |b_hat| |)
         + lambda_hm * ||HM_rec - HM_in||^2.
The pose terms are sums over the joints / bones of one sample (as in the paper's norms); a sample's sum over its
known joints (bones) is rescaled by J / known (n_bones / known) and the terms are averaged over the samples with
has_3d (lambda_p = 0 for the others), so 2D-only samples in a batch neither add to nor dilute the 3D loss.
The reconstruction term is a per-sample sum over the K x h x w cells, averaged over the batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..constants import device_constant
from ..skeleton import BONES

_EPS = 1e-12
_BONES = tuple(map(tuple, BONES.tolist()))  # (parent, child) joint indices, hashable for device_constant


@dataclass(frozen=True)
class LossWeights:
    """The paper's L_AE weights: lambda_p on the pose terms, lambda_theta on the bone cosines, lambda_L on the
    bone lengths (both inside the lambda_p term), lambda_hm on the heatmap reconstruction."""

    lambda_hm: float = 1e-3
    lambda_p: float = 1e-1
    lambda_theta: float = -1e-2
    lambda_L: float = 0.5  # noqa: N815 (the paper's symbol)


def _map_sse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """pred, target (B, K, h, w) -> (B, K) sum of squared errors over each map."""
    return ((pred - target) ** 2).sum(dim=(-2, -1))


def heatmap_mse(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """pred, target (B, K, h, w); weight (B, K) -> scalar: per-pixel MSE averaged over weighted joints
    (the paper's stage-1 loss)."""
    pixels = pred.shape[-1] * pred.shape[-2]
    return (_map_sse(pred, target) * weight).sum() / (pixels * weight.sum().clamp_min(_EPS))


def heatmap_sse(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """pred, target (B, K, h, w); weight (B, K) -> scalar: per-sample sum of squared errors over the weighted
    maps, averaged over the samples with a weighted joint. Normalised like the reconstruction term, and
    independent of the grid size for Gaussian peaks of a fixed sigma in heatmap pixels (end-to-end 2D term)."""
    per_sample = (_map_sse(pred, target) * weight).sum(-1)
    carry = (weight.sum(-1) > 0).to(per_sample.dtype)
    return (per_sample * carry).sum() / carry.sum().clamp_min(_EPS)


def _masked_sample_mean(values: torch.Tensor, mask: torch.Tensor, sample_weight: torch.Tensor) -> torch.Tensor:
    """values, mask (B, N) -> scalar: sum over the N items of each sample rescaled by N / known,
    averaged over samples with sample_weight (B,) > 0 and at least one known item."""
    known = mask.sum(-1)
    per_sample = (values * mask).sum(-1) * (mask.shape[-1] / known.clamp_min(1.0))
    carry = sample_weight * (known > 0)
    return (per_sample * carry).sum() / carry.sum().clamp_min(_EPS)


def bone_vectors(pose: torch.Tensor) -> torch.Tensor:
    """(B, J, 3) -> (B, n_bones, 3) child - parent over the skeleton's bones."""
    bones = device_constant(_BONES, torch.long, pose.device)
    return pose[:, bones[:, 1]] - pose[:, bones[:, 0]]


def pose_terms(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, has_3d: torch.Tensor) -> dict:
    """pred, target (B, J, 3) metres; mask (B, J) known joints; has_3d (B,) -> dict of scalar terms:
    "pose" (sum of squared joint errors, m^2), "cos" (sum of bone cosines), "length" (sum of |bone length
    error|, m), each per 3D-carrying sample."""
    mask = mask.to(pred.dtype)
    w = has_3d.to(pred.dtype)
    sq = ((pred - target) ** 2).sum(-1)
    bones = device_constant(_BONES, torch.long, pred.device)
    bone_mask = mask[:, bones[:, 0]] * mask[:, bones[:, 1]]
    bp, bt = bone_vectors(pred), bone_vectors(target)
    cos = F.cosine_similarity(bp, bt, dim=-1, eps=1e-8)
    length = (torch.sqrt((bp ** 2).sum(-1) + _EPS) - torch.sqrt((bt ** 2).sum(-1) + _EPS)).abs()
    return {"pose": _masked_sample_mean(sq, mask, w),
            "cos": _masked_sample_mean(cos, bone_mask, w),
            "length": _masked_sample_mean(length, bone_mask, w)}


LOSS_NAMES = ("loss", "heatmap_sse", "pose", "cos", "length", "recon", "pose_total")  # what the stages log


def reconstruction_loss(recon: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(B, K, h, w) -> scalar: per-sample sum of squared errors, averaged over the batch."""
    return ((recon - target) ** 2).flatten(1).sum(-1).mean()


def lifting_loss(pred_pose: torch.Tensor, target_pose: torch.Tensor, pose_mask: torch.Tensor,
                 has_3d: torch.Tensor, recon: torch.Tensor | None = None, recon_target: torch.Tensor | None = None,
                 weights: LossWeights = LossWeights()) -> tuple[torch.Tensor, dict]:
    """The paper's L_AE. Returns (total, parts) with parts "pose", "cos", "length", "recon" (unweighted,
    detached) and "pose_total" = the lambda_p term. recon=None (single branch / coordinate lifter) drops
    the reconstruction term."""
    terms = pose_terms(pred_pose, target_pose, pose_mask, has_3d)
    w = weights
    pose_total = w.lambda_p * (terms["pose"] + w.lambda_theta * terms["cos"] + w.lambda_L * terms["length"])
    total = pose_total
    parts = dict(terms)
    if recon is not None:
        if recon_target is None:
            raise ValueError("lifting_loss: recon given without recon_target")
        rec = reconstruction_loss(recon, recon_target)
        total = total + w.lambda_hm * rec
        parts["recon"] = rec
    parts["pose_total"] = pose_total
    return total, {k: v.detach() for k, v in parts.items()}
