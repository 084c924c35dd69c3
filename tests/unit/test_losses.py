"""Loss normalisation: 2D-only samples give no pose gradient and do not rescale the 3D loss; perfect
predictions reach the minimum."""

import pytest
import torch

from egopose_pl.models import DualBranchLifter
from egopose_pl.models.losses import LossWeights, heatmap_mse, lifting_loss, pose_terms
from egopose_pl.skeleton import BONES

from helpers.stage_batches import make_batch


def _cat(a: dict, b: dict) -> dict:
    return {k: (a[k] + b[k]) if isinstance(a[k], list) else torch.cat([a[k], b[k]]) for k in a}


def test_2d_only_batch_gives_zero_pose_decoder_gradient():
    torch.manual_seed(0)
    batch = make_batch(4, 128, n_3d=0)
    lifter = DualBranchLifter(heatmap_size=15)
    pose, recon = lifter(batch["input_heatmaps"])
    # 2D-only samples carry zero-filled 3D; give them non-zero garbage to be sure it is ignored
    garbage = torch.randn_like(batch["pose3d"])
    loss, _ = lifting_loss(pose, garbage, torch.ones(4, 16), batch["has_3d"], recon, batch["input_heatmaps"])
    loss.backward()
    grads = [p.grad for p in lifter.pose_decoder.parameters()]
    assert all(g is not None and torch.count_nonzero(g) == 0 for g in grads)
    assert any(torch.count_nonzero(p.grad) > 0 for p in lifter.heatmap_decoder.parameters())


def test_2d_3d_mix_leaves_3d_loss_unchanged():
    torch.manual_seed(0)
    three_d = make_batch(3, 128, seed=1)
    two_d = make_batch(5, 128, n_3d=0, seed=2)
    pred_3d = three_d["pose3d"] + 0.05 * torch.randn(3, 16, 3)
    pred_2d = torch.randn(5, 16, 3)
    alone = pose_terms(pred_3d, three_d["pose3d"], three_d["pose3d_mask"], three_d["has_3d"])
    mixed_batch = _cat(three_d, two_d)
    mixed = pose_terms(torch.cat([pred_3d, pred_2d]), mixed_batch["pose3d"], mixed_batch["pose3d_mask"],
                       mixed_batch["has_3d"])
    for name in ("pose", "cos", "length"):
        torch.testing.assert_close(mixed[name], alone[name])
    assert alone["pose"] > 0
    # and the full lifting loss' pose part as well, for a different mix (1 of 3 carries 3D)
    fewer = pose_terms(torch.cat([pred_3d[:1], pred_2d[:2]]), torch.cat([three_d["pose3d"][:1], two_d["pose3d"][:2]]),
                       torch.cat([three_d["pose3d_mask"][:1], two_d["pose3d_mask"][:2]]),
                       torch.cat([three_d["has_3d"][:1], two_d["has_3d"][:2]]))
    one = pose_terms(pred_3d[:1], three_d["pose3d"][:1], three_d["pose3d_mask"][:1], three_d["has_3d"][:1])
    torch.testing.assert_close(fewer["pose"], one["pose"])


def test_pose_term_is_paper_norm_and_masked_joints_rescale():
    target = torch.zeros(1, 16, 3)
    pred = torch.zeros(1, 16, 3)
    pred[0, 3, 0] = 0.1  # one joint off by 10 cm
    full = pose_terms(pred, target, torch.ones(1, 16), torch.ones(1, dtype=torch.bool))
    torch.testing.assert_close(full["pose"], torch.tensor(0.01))  # ||P - P_hat||^2 summed over joints
    mask = torch.ones(1, 16)
    mask[0, 3] = 0  # the wrong joint is unknown: no error left
    assert pose_terms(pred, target, mask, torch.ones(1, dtype=torch.bool))["pose"] == 0
    mask = torch.ones(1, 16)
    mask[0, 8:] = 0  # half the joints unknown: sum over the known ones x 16 / 8
    half = pose_terms(pred, target, mask, torch.ones(1, dtype=torch.bool))
    torch.testing.assert_close(half["pose"], torch.tensor(0.02))


def test_perfect_prediction_is_the_minimum():
    torch.manual_seed(0)
    batch = make_batch(4, 128, n_3d=3)
    lam = dict(weights=LossWeights(lambda_hm=1e-3, lambda_p=1e-1, lambda_theta=-1e-2, lambda_L=0.5))
    args = (batch["pose3d"], batch["pose3d_mask"], batch["has_3d"])
    best, parts = lifting_loss(batch["pose3d"], *args, batch["heatmaps"], batch["heatmaps"], **lam)
    n_bones = len(BONES)
    # at the optimum only the (negative) cosine reward remains: lambda_p * lambda_theta * n_bones
    torch.testing.assert_close(best, torch.tensor(1e-1 * -1e-2 * n_bones), rtol=1e-5, atol=1e-7)
    assert parts["pose"] == 0 and parts["recon"] == 0 and parts["length"] < 1e-6
    for scale in (1e-3, 1e-2, 1e-1):
        noisy_pose = batch["pose3d"] + scale * torch.randn(4, 16, 3)
        noisy_hm = batch["heatmaps"] + scale * torch.randn_like(batch["heatmaps"])
        worse, _ = lifting_loss(noisy_pose, *args, noisy_hm, batch["heatmaps"], **lam)
        assert worse > best


def test_heatmap_mse_counts_only_labelled_joints():
    torch.manual_seed(0)
    pred, target = torch.rand(2, 15, 7, 7), torch.rand(2, 15, 7, 7)
    weight = torch.ones(2, 15)
    weight[1] = 0
    loss = heatmap_mse(pred, target, weight)
    torch.testing.assert_close(loss, ((pred[0] - target[0]) ** 2).mean())
    pred2 = pred.clone()
    pred2[1] += 5  # unlabelled sample: no effect
    assert heatmap_mse(pred2, target, weight) == loss
    assert heatmap_mse(target, target, weight) == 0
    assert heatmap_mse(pred, target, torch.zeros(2, 15)) == 0


@pytest.mark.parametrize("n_3d", [4, 3, 0])
def test_losses_stay_finite_with_zero_filled_3d(n_3d):
    batch = make_batch(4, 128, n_3d=n_3d)
    pred = torch.zeros(4, 16, 3, requires_grad=True)  # degenerate prediction: zero-length bones
    loss, _ = lifting_loss(pred, batch["pose3d"], batch["pose3d_mask"], batch["has_3d"])
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(pred.grad).all()


def test_heatmap_sse_is_the_per_sample_map_sum_over_labelled_joints():
    from egopose_pl.models.losses import heatmap_sse

    g = torch.Generator().manual_seed(0)
    pred, target = torch.rand(3, 15, 7, 7, generator=g), torch.rand(3, 15, 7, 7, generator=g)
    weight = torch.ones(3, 15)
    weight[0, 2] = 0  # unlabelled joint: not counted
    weight[2] = 0  # no 2D labels at all: the sample does not dilute the mean
    expected = (((pred - target) ** 2).sum((-2, -1)) * weight).sum(-1)[:2].mean()
    torch.testing.assert_close(heatmap_sse(pred, target, weight), expected)
    # per-pixel MSE and SSE relate through the pixel count for full weights
    full = torch.ones(3, 15)
    torch.testing.assert_close(heatmap_sse(pred, target, full) / (15 * 49), heatmap_mse(pred, target, full))
