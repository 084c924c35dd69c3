"""Pose metrics: MPJPE (per joint, per action, upper / lower body), PA-MPJPE and 2D PCK.

Functional versions (`joint_errors`, `mpjpe`, `procrustes_align`, `pa_mpjpe`, `pck_hits`, `pck`) take
numpy arrays or torch tensors and return the same kind. The torchmetrics accumulators (`PoseMetrics`,
`PCK`, `LossMeans`) are thin: `update` calls the functional versions and only adds to fixed-size
sum / count tensors, so DDP reduction (`dist_reduce_fx="sum"`) is exact, also for a rank that saw no
samples.

Averaging: every MPJPE figure is sum of per-joint Euclidean errors / number of valid (sample, joint)
pairs. With full masks this is the paper's "mean over frames of the mean over joints" (the released
evaluator's `compute_error`); with masks each labelled joint counts once.

`double_count_unmapped=True` reproduces the released xR-EgoPose evaluator's counting: a frame whose action maps to no
category (action == -1) is appended to "All" twice (once as its own unmapped action, which falls back to
"All", and once as every frame is), so it weighs double in every All figure (mpjpe, upper, lower,
per joint, PA). The default counts each frame once.
"""

from __future__ import annotations

import numpy as np
import torch
from torchmetrics import Metric

from ..actions import CATEGORIES
from ..skeleton import HEATMAP_JOINTS, JOINTS, LOWER_IDX, ROOT_IDX, UPPER_IDX

NUM_CATEGORIES = len(CATEGORIES)


def _to_torch(*arrays):
    is_np = isinstance(arrays[0], np.ndarray)
    out = [None if a is None else torch.as_tensor(np.asarray(a) if is_np else a) for a in arrays]
    return is_np, out


def _back(is_np: bool, value: torch.Tensor):
    return value.detach().cpu().numpy() if is_np else value


def _mask(mask, shape, device) -> torch.Tensor:
    if mask is None:
        return torch.ones(shape, dtype=torch.float64, device=device)
    return (torch.as_tensor(mask, device=device) > 0).to(torch.float64)


# -- functional ------------------------------------------------------------------------------------
def joint_errors(pred, target):
    """(B, J, 3) poses -> (B, J) Euclidean distances (same unit as the input)."""
    is_np, (p, t) = _to_torch(pred, target)
    return _back(is_np, torch.linalg.vector_norm(p.double() - t.double(), dim=-1))


def mpjpe(pred, target, mask=None):
    """Mean per-joint position error (no alignment) over the (sample, joint) pairs where mask is 1.

    pred, target: (B, J, 3); mask: (B, J) bool / float or None (all valid). Returns a scalar in the input
    unit (NaN when nothing is valid).
    """
    is_np, (p, t) = _to_torch(pred, target)
    err = joint_errors(p, t)
    m = _mask(mask, err.shape, err.device)
    return _back(is_np, (err * m).sum() / m.sum())


def procrustes_align(pred, target, mask=None, scale: bool = True):
    """Similarity-align each predicted pose to its target (Umeyama: scale, rotation, translation).

    pred, target: (B, J, 3); mask: (B, J) weights (joints with 0 are ignored in the fit). Rotations have
    det +1 (no reflection); scale=False fits rotation and translation only. Returns the aligned prediction
    (B, J, 3) in the input's dtype.
    """
    is_np, (p, t) = _to_torch(pred, target)
    x, y = p.double(), t.double()
    w = _mask(mask, x.shape[:-1], x.device)[..., None]  # (B, J, 1)
    n = w.sum(1, keepdim=True).clamp_min(1e-12)
    mu_x, mu_y = (w * x).sum(1, keepdim=True) / n, (w * y).sum(1, keepdim=True) / n
    x0, y0 = x - mu_x, y - mu_y
    cov = (w * y0).transpose(1, 2) @ x0 / n  # (B, 3, 3) target-source covariance
    u, s, vh = torch.linalg.svd(cov)
    d = torch.ones_like(s)
    d[:, -1] = torch.sign(torch.det(u) * torch.det(vh))
    d[:, -1] = torch.where(d[:, -1] == 0, torch.ones_like(d[:, -1]), d[:, -1])
    rot = u @ torch.diag_embed(d) @ vh  # (B, 3, 3)
    var_x = (w * x0 * x0).sum((1, 2)) / n[:, 0, 0]
    c = (s * d).sum(-1) / var_x.clamp_min(1e-12) if scale else torch.ones_like(var_x)
    aligned = c[:, None, None] * x0 @ rot.transpose(1, 2) + mu_y
    return _back(is_np, aligned.to(p.dtype))


def pa_mpjpe(pred, target, mask=None, scale: bool = True):
    """MPJPE after `procrustes_align` (Human3.6M protocol 2). Shapes and unit as `mpjpe`."""
    is_np, (p, t) = _to_torch(pred, target)
    aligned = procrustes_align(p.double(), t.double(), mask, scale)
    return _back(is_np, mpjpe(aligned, t.double(), mask))


def pck_hits(pred_xy, kp2d, weight=None, threshold_px: float = 36.8):
    """Per-joint 2D hit test: (hits, valid), both (B, K) bool.

    pred_xy: (B, K, 2) px; kp2d: (B, K, 3) x, y, visibility; weight: (B, K) or None. A joint is valid
    where visibility > 0 (and weight > 0), a hit where valid and within `threshold_px` px of the label.
    """
    is_np, (p, k, w) = _to_torch(pred_xy, kp2d, weight)
    valid = (k[..., 2] > 0) if w is None else (k[..., 2] > 0) & (w > 0)
    hit = torch.linalg.vector_norm(p.double() - k[..., :2].double(), dim=-1) <= threshold_px
    return _back(is_np, hit & valid), _back(is_np, valid)


def pck(pred_xy, kp2d, weight=None, threshold_px: float = 36.8):
    """Fraction of valid 2D joints that are hits (`pck_hits`). Returns a scalar in [0, 1] (NaN when
    nothing is labelled)."""
    is_np, (p, k, w) = _to_torch(pred_xy, kp2d, weight)
    hits, valid = pck_hits(p, k, w, threshold_px)
    return _back(is_np, hits.sum().double() / valid.sum().double())


# -- accumulators ----------------------------------------------------------------------------------
def _div(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a / b with NaN where b == 0."""
    return torch.where(b > 0, a / b.clamp_min(1e-30), torch.full_like(a, float("nan")))


class PoseMetrics(Metric):
    """MPJPE breakdowns in millimetres for Neck-relative 3D poses.

    update(pred (B, J, 3) m, target (B, J, 3) m, mask (B, J), action (B,) int64 category or -1; the range is
    checked on CPU tensors only: on a GPU the check would wait for the device at every batch, and the samples'
    categories are checked when they are read, data/sample.py).
    compute() -> dict of tensors: mpjpe_mm, upper_mm, lower_mm, per_joint_mm (J,), per_action_mm (9,)
    (NaN where a category has no samples), per_action_upper_mm / per_action_lower_mm (9,), samples, and with
    pa=True pa_mpjpe_mm, pa_per_joint_mm (J,), pa_per_action_mm (9,).
    The prediction is scored as given (its Neck's own error included, as in the paper's per-joint table);
    recenter=True first moves it onto its own Neck (Neck error 0, every other joint measured from it).
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = False

    def __init__(self, pa: bool = False, double_count_unmapped: bool = False, recenter: bool = False, **kwargs):
        super().__init__(**kwargs)
        self.pa, self.double_count_unmapped, self.recenter = pa, double_count_unmapped, recenter
        j, c = len(JOINTS), NUM_CATEGORIES
        f64 = torch.float64
        # "All" sums (double_count_unmapped: unmapped frames weigh 2) and per-category sums, per joint, metres.
        self.add_state("err", torch.zeros(j, dtype=f64), dist_reduce_fx="sum")
        self.add_state("cnt", torch.zeros(j, dtype=f64), dist_reduce_fx="sum")
        self.add_state("action_err", torch.zeros(c, j, dtype=f64), dist_reduce_fx="sum")
        self.add_state("action_cnt", torch.zeros(c, j, dtype=f64), dist_reduce_fx="sum")
        self.add_state("samples", torch.zeros((), dtype=torch.int64), dist_reduce_fx="sum")
        if pa:
            self.add_state("pa_err", torch.zeros(j, dtype=f64), dist_reduce_fx="sum")
            self.add_state("pa_action_err", torch.zeros(c, j, dtype=f64), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, action: torch.Tensor) -> None:
        if pred.shape != target.shape or pred.shape[1:] != (len(JOINTS), 3):
            raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} "
                             f"must both be (B, {len(JOINTS)}, 3)")
        m = (mask > 0).to(torch.float64)
        action = action.long().to(self.err.device)
        if m.shape != pred.shape[:2] or action.shape != pred.shape[:1]:
            raise ValueError(f"mask {tuple(mask.shape)} must be (B, J) and action {tuple(action.shape)} (B,)")
        if action.device.type == "cpu" and ((action < -1) | (action >= NUM_CATEGORIES)).any():
            raise ValueError(f"action ids must be -1 or 0..{NUM_CATEGORIES - 1}, got {action.unique().tolist()}")
        pred, target = pred.detach().double(), target.detach().double()
        if self.recenter:
            pred = pred - pred[:, ROOT_IDX][:, None]
        err = joint_errors(pred, target) * m  # (B, J)
        weight = 1.0 + float(self.double_count_unmapped) * (action < 0).double()
        onehot = torch.nn.functional.one_hot(action.clamp_min(0), NUM_CATEGORIES).double()
        onehot = onehot * (action >= 0).double()[:, None]  # (B, C)
        self.err += (weight[:, None] * err).sum(0)
        self.cnt += (weight[:, None] * m).sum(0)
        self.action_err += onehot.T @ err
        self.action_cnt += onehot.T @ m
        self.samples += (m.sum(1) > 0).sum()
        if self.pa:
            pa_err = joint_errors(procrustes_align(pred, target, m), target) * m
            self.pa_err += (weight[:, None] * pa_err).sum(0)
            self.pa_action_err += onehot.T @ pa_err

    def compute(self) -> dict[str, torch.Tensor]:
        up, lo = torch.as_tensor(UPPER_IDX), torch.as_tensor(LOWER_IDX)
        mm = 1000.0
        out = {
            "mpjpe_mm": mm * _div(self.err.sum(), self.cnt.sum()),
            "upper_mm": mm * _div(self.err[up].sum(), self.cnt[up].sum()),
            "lower_mm": mm * _div(self.err[lo].sum(), self.cnt[lo].sum()),
            "per_joint_mm": mm * _div(self.err, self.cnt),
            "per_action_mm": mm * _div(self.action_err.sum(1), self.action_cnt.sum(1)),
            "per_action_upper_mm": mm * _div(self.action_err[:, up].sum(1), self.action_cnt[:, up].sum(1)),
            "per_action_lower_mm": mm * _div(self.action_err[:, lo].sum(1), self.action_cnt[:, lo].sum(1)),
            "samples": self.samples.clone(),
        }
        if self.pa:
            out["pa_mpjpe_mm"] = mm * _div(self.pa_err.sum(), self.cnt.sum())
            out["pa_per_joint_mm"] = mm * _div(self.pa_err, self.cnt)
            out["pa_per_action_mm"] = mm * _div(self.pa_action_err.sum(1), self.action_cnt.sum(1))
        return out


class PCK(Metric):
    """2D PCK: a labelled heatmap joint is correct when within threshold * image_size pixels.

    Convention: the threshold is a fraction of the model-input image side (`image_size`, px; the
    default 0.1 of 368 px = 36.8 px).
    update(pred_xy (B, K, 2) px, kp2d (B, K, 3) px + visibility, weight (B, K)); a joint counts where
    weight > 0 and visibility > 0. compute() -> {"pck": scalar, "per_joint": (K,) (NaN where unlabelled),
    "samples_2d": samples with at least one labelled joint}.
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(self, threshold: float = 0.1, image_size: int = 368, **kwargs):
        super().__init__(**kwargs)
        self.threshold, self.image_size = float(threshold), int(image_size)
        k = len(HEATMAP_JOINTS)
        self.add_state("hits", torch.zeros(k, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("cnt", torch.zeros(k, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("samples_2d", torch.zeros((), dtype=torch.int64), dist_reduce_fx="sum")

    @property
    def threshold_px(self) -> float:
        return self.threshold * self.image_size

    def update(self, pred_xy: torch.Tensor, kp2d: torch.Tensor, weight: torch.Tensor) -> None:
        if pred_xy.shape[:-1] != kp2d.shape[:-1] or pred_xy.shape[-1] != 2 or kp2d.shape[-1] != 3:
            raise ValueError(f"pred_xy {tuple(pred_xy.shape)} must be (B, K, 2) and kp2d {tuple(kp2d.shape)} (B, K, 3)")
        hits, valid = pck_hits(pred_xy.detach(), kp2d, weight, self.threshold_px)
        self.hits += hits.double().sum(0)
        self.cnt += valid.double().sum(0)
        self.samples_2d += valid.any(1).sum()

    def compute(self) -> dict[str, torch.Tensor]:
        return {"pck": _div(self.hits.sum(), self.cnt.sum()), "per_joint": _div(self.hits, self.cnt),
                "samples_2d": self.samples_2d.clone()}


class LossMeans(Metric):
    """Epoch means of named scalar losses, each batch weighted by its size (what Lightning's on_epoch
    logging computes on one process), as fixed-size sum / weight states over a fixed list of names.

    update(losses {name: scalar tensor}, batch_size); a name outside `names` raises KeyError.
    compute() -> {name: mean} for the names updated on any rank.
    """

    full_state_update = False
    is_differentiable = False

    def __init__(self, names: tuple[str, ...], **kwargs):
        super().__init__(**kwargs)
        self.names = tuple(names)
        self.add_state("total", torch.zeros(len(self.names), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("weight", torch.zeros(len(self.names), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, losses: dict[str, torch.Tensor], batch_size: int) -> None:
        for name, value in losses.items():
            if name not in self.names:
                raise KeyError(f"loss {name!r} is not one of {self.names}")
            i = self.names.index(name)
            self.total[i] += value.detach().double() * batch_size
            self.weight[i] += batch_size

    def compute(self) -> dict[str, torch.Tensor]:
        seen = (self.weight > 0).tolist()
        return {name: self.total[i] / self.weight[i] for i, name in enumerate(self.names) if seen[i]}


def to_python(results: dict) -> dict:
    """compute() output -> plain floats / lists (NaN kept as float('nan')), e.g. for last_test_results."""
    out = {}
    for k, v in results.items():
        v = torch.as_tensor(v).detach().cpu()
        out[k] = v.item() if v.ndim == 0 else v.tolist()
        if k in ("samples", "samples_2d"):
            out[k] = int(out[k])
    return out
