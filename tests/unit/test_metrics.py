import math

import numpy as np
import pytest
import torch

from egopose_pl.actions import CATEGORIES
from egopose_pl.evaluation import metrics
from egopose_pl.evaluation.metrics import PCK, LossMeans, PoseMetrics, to_python
from egopose_pl.skeleton import JOINTS, LOWER_IDX, UPPER_IDX

J, C = len(JOINTS), len(CATEGORIES)


def _poses(b, seed=0):
    g = np.random.default_rng(seed)
    target = g.normal(0, 0.3, (b, J, 3))
    target[:, 0] = 0  # Neck-relative
    pred = target + g.normal(0, 0.05, (b, J, 3))
    mask = g.random((b, J)) > 0.2
    action = g.integers(-1, C, b)
    return pred, target, mask, action


def _rotation(seed):
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _loop_umeyama(x, y, w):
    """Plain per-sample similarity Procrustes (weights w) for cross-checking."""
    sel = w > 0
    xs, ys = x[sel], y[sel]
    mx, my = xs.mean(0), ys.mean(0)
    x0, y0 = xs - mx, ys - my
    u, s, vt = np.linalg.svd(y0.T @ x0 / len(xs))
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    rot = u @ np.diag(d) @ vt
    scale = (s * d).sum() / (x0 ** 2).sum(1).mean()
    return scale * (x - mx) @ rot.T + my


def test_mpjpe_hand_computed():
    target = np.zeros((2, J, 3))
    pred = target.copy()
    pred[0, :, 0] = 0.03  # every joint 30 mm off
    pred[1, :, 1] = 0.04  # 40 mm; 3-4-5 below
    pred[1, 3] = [0.03, 0.04, 0.0]  # 50 mm
    assert metrics.mpjpe(pred, target) == pytest.approx((16 * 0.03 + 15 * 0.04 + 0.05) / 32)
    mask = np.zeros((2, J), bool)
    mask[1, 3] = mask[0, 0] = True
    assert metrics.mpjpe(pred, target, mask) == pytest.approx(0.04)
    t = metrics.mpjpe(torch.tensor(pred), torch.tensor(target), torch.tensor(mask))
    assert isinstance(t, torch.Tensor) and float(t) == pytest.approx(0.04)
    assert np.isnan(metrics.mpjpe(pred, target, np.zeros((2, J))))


def test_mpjpe_matches_plain_loop():
    pred, target, mask, _ = _poses(7)
    num = den = 0.0
    for b in range(len(pred)):
        for j in range(J):
            if mask[b, j]:
                num += math.dist(pred[b, j], target[b, j])
                den += 1
    assert metrics.mpjpe(pred, target, mask) == pytest.approx(num / den)


def test_procrustes_recovers_similarity_and_refuses_reflection():
    _, target, _, _ = _poses(4, seed=1)
    rot = _rotation(3)
    pred = 1.7 * target @ rot.T + np.array([0.1, -0.2, 0.5])
    assert metrics.pa_mpjpe(pred, target) == pytest.approx(0.0, abs=1e-9)
    assert metrics.mpjpe(pred, target) > 0.1
    mirrored = target * np.array([-1.0, 1.0, 1.0])  # a reflection cannot be undone by a rotation
    assert metrics.pa_mpjpe(mirrored, target) > 0.01
    aligned = metrics.procrustes_align(mirrored, target)
    for b in range(len(target)):
        np.testing.assert_allclose(aligned[b], _loop_umeyama(mirrored[b], target[b], np.ones(J)), atol=1e-9)


def test_procrustes_matches_loop_with_mask():
    pred, target, mask, _ = _poses(5, seed=2)
    pred = pred @ _rotation(4).T * 0.8
    aligned = metrics.procrustes_align(pred, target, mask)
    for b in range(len(pred)):
        np.testing.assert_allclose(aligned[b], _loop_umeyama(pred[b], target[b], mask[b]), atol=1e-9)
    # a masked-out joint's value does not affect the fit of the others
    moved = pred.copy()
    moved[~mask] += 5.0
    np.testing.assert_allclose(metrics.procrustes_align(moved, target, mask)[mask], aligned[mask], atol=1e-9)


def test_pck_hand_computed():
    kp = np.zeros((1, 15, 3))
    kp[..., 2] = 2
    pred = np.zeros((1, 15, 2))
    pred[0, :5, 0] = 10.0  # within 36.8
    pred[0, 5:10, 0] = 40.0  # outside
    kp[0, 10:, 2] = 0  # unlabelled
    assert metrics.pck(pred, kp) == pytest.approx(0.5)
    weight = np.ones((1, 15))
    weight[0, 5:] = 0
    assert metrics.pck(pred, kp, weight) == pytest.approx(1.0)
    m = PCK(threshold=0.1, image_size=368)
    m.update(torch.tensor(pred), torch.tensor(kp), torch.ones(1, 15))
    out = m.compute()
    assert float(out["pck"]) == pytest.approx(0.5)
    assert out["per_joint"][:5].tolist() == [1.0] * 5 and out["per_joint"][5:10].tolist() == [0.0] * 5
    assert torch.isnan(out["per_joint"][10:]).all() and int(out["samples_2d"]) == 1


def _loop_breakdown(pred, target, mask, action, official=False):
    """The released evaluator's bookkeeping as a plain loop over (sample, joint)."""
    all_num = np.zeros(J)
    all_den = np.zeros(J)
    act_num = np.zeros((C, J))
    act_den = np.zeros((C, J))
    for b in range(len(pred)):
        times = 2 if (official and action[b] < 0) else 1
        for j in range(J):
            if not mask[b, j]:
                continue
            e = math.dist(pred[b, j], target[b, j])
            all_num[j] += times * e
            all_den[j] += times
            if action[b] >= 0:
                act_num[action[b], j] += e
                act_den[action[b], j] += 1
    return all_num, all_den, act_num, act_den


@pytest.mark.parametrize("official", [False, True])
def test_pose_metrics_matches_loop(official):
    pred, target, mask, action = _poses(40, seed=3)
    action[:3] = -1
    action[action == 4] = 5  # category 4 has no samples -> NaN
    m = PoseMetrics(double_count_unmapped=official)
    for s in (slice(0, 13), slice(13, 40)):
        m.update(torch.tensor(pred[s]), torch.tensor(target[s]), torch.tensor(mask[s]), torch.tensor(action[s]))
    out = m.compute()
    num, den, anum, aden = _loop_breakdown(pred, target, mask, action, official)
    assert float(out["mpjpe_mm"]) == pytest.approx(1000 * num.sum() / den.sum())
    assert float(out["upper_mm"]) == pytest.approx(1000 * num[UPPER_IDX].sum() / den[UPPER_IDX].sum())
    assert float(out["lower_mm"]) == pytest.approx(1000 * num[LOWER_IDX].sum() / den[LOWER_IDX].sum())
    np.testing.assert_allclose(out["per_joint_mm"].numpy(), 1000 * num / den)
    with np.errstate(invalid="ignore"):
        per_action = 1000 * anum.sum(1) / aden.sum(1)
        per_action_lower = 1000 * anum[:, LOWER_IDX].sum(1) / aden[:, LOWER_IDX].sum(1)
    np.testing.assert_allclose(out["per_action_mm"].numpy(), per_action)
    np.testing.assert_allclose(out["per_action_lower_mm"].numpy(), per_action_lower)
    assert torch.isnan(out["per_action_mm"][4])
    assert int(out["samples"]) == 40


def test_official_mode_double_counts_unmapped():
    target = torch.zeros(2, J, 3)
    pred = target.clone()
    pred[0, :, 2] = 0.01  # action 0, 10 mm
    pred[1, :, 2] = 0.04  # no category, 40 mm
    mask, action = torch.ones(2, J), torch.tensor([0, -1])
    fixed, official = PoseMetrics(), PoseMetrics(double_count_unmapped=True)
    for m in (fixed, official):
        m.update(pred, target, mask, action)
    assert float(fixed.compute()["mpjpe_mm"]) == pytest.approx(25.0)
    assert float(official.compute()["mpjpe_mm"]) == pytest.approx(30.0)  # (10 + 40 + 40) / 3
    assert float(official.compute()["per_action_mm"][0]) == pytest.approx(10.0)


def test_pa_state_and_merge_like_ddp():
    """Summing two ranks' states (one of them empty) equals one metric over all data."""
    pred, target, mask, action = _poses(20, seed=5)
    args = [torch.tensor(a) for a in (pred, target, mask, action)]
    whole = PoseMetrics(pa=True)
    whole.update(*args)
    ranks = [PoseMetrics(pa=True) for _ in range(3)]
    ranks[0].update(*[a[:7] for a in args])
    ranks[1].update(*[a[7:] for a in args])  # ranks[2] saw zero samples
    merged = PoseMetrics(pa=True)
    for name in merged._defaults:
        setattr(merged, name, sum(getattr(r, name) for r in ranks))
    merged._update_count = 1
    a, b = whole.compute(), merged.compute()
    for k in a:
        torch.testing.assert_close(a[k], b[k], equal_nan=True)
    assert float(a["pa_mpjpe_mm"]) < float(a["mpjpe_mm"])
    ref = 1000 * metrics.pa_mpjpe(pred, target, mask)
    assert float(a["pa_mpjpe_mm"]) == pytest.approx(float(ref))
    # an empty metric computes NaN, not an error (a rank with nothing to report)
    empty = PoseMetrics(pa=True)
    empty._update_count = 1
    assert math.isnan(float(empty.compute()["mpjpe_mm"])) and int(empty.compute()["samples"]) == 0


def test_accumulators_equal_functional_on_the_concatenation():
    """Batched PoseMetrics / PCK equal mpjpe, pa_mpjpe, pck_hits and pck over all the data at once."""
    pred, target, mask, action = _poses(30, seed=7)
    pose = PoseMetrics(pa=True)
    for s in (slice(0, 4), slice(4, 5), slice(5, 30)):
        pose.update(*(torch.tensor(a[s]) for a in (pred, target, mask, action)))
    out = pose.compute()
    assert float(out["mpjpe_mm"]) == pytest.approx(1000 * metrics.mpjpe(pred, target, mask), rel=1e-12)
    assert float(out["pa_mpjpe_mm"]) == pytest.approx(1000 * metrics.pa_mpjpe(pred, target, mask), rel=1e-12)
    g = np.random.default_rng(8)
    kp = np.concatenate([g.uniform(0, 64, (30, 15, 2)), g.integers(0, 3, (30, 15, 1))], -1)
    xy = kp[..., :2] + g.normal(0, 6, (30, 15, 2))
    weight = (g.random((30, 15)) > 0.3).astype(np.float64)
    m = PCK(threshold=0.1, image_size=64)
    for s in (slice(0, 11), slice(11, 30)):
        m.update(torch.tensor(xy[s]), torch.tensor(kp[s]), torch.tensor(weight[s]))
    got = m.compute()
    hits, valid = metrics.pck_hits(xy, kp, weight, m.threshold_px)
    assert hits.dtype == valid.dtype == bool and not (hits & ~valid).any()
    assert float(got["pck"]) == pytest.approx(metrics.pck(xy, kp, weight, m.threshold_px), rel=1e-12)
    np.testing.assert_allclose(got["per_joint"].numpy(), hits.sum(0) / valid.sum(0))
    assert int(got["samples_2d"]) == int(valid.any(1).sum())


def test_pose_metrics_rejects_bad_shapes():
    m = PoseMetrics()
    with pytest.raises(ValueError, match="must both be"):
        m.update(torch.zeros(2, 15, 3), torch.zeros(2, 15, 3), torch.ones(2, 15), torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match="action ids"):
        m.update(torch.zeros(1, J, 3), torch.zeros(1, J, 3), torch.ones(1, J), torch.tensor([9]))


def test_to_python():
    m = PoseMetrics()
    m.update(torch.zeros(1, J, 3), torch.full((1, J, 3), 0.001), torch.ones(1, J), torch.tensor([2]))
    py = to_python(m.compute())
    assert py["samples"] == 1 and isinstance(py["mpjpe_mm"], float) and len(py["per_joint_mm"]) == J
    assert py["mpjpe_mm"] == pytest.approx(1000 * math.sqrt(3) * 0.001)


def test_loss_means_weight_batches_by_size():
    m = LossMeans(("loss", "recon", "pose"))
    m.update({"loss": torch.tensor(1.0), "recon": torch.tensor(4.0)}, batch_size=3)
    m.update({"loss": torch.tensor(2.0)}, batch_size=1)
    out = to_python(m.compute())
    assert out == {"loss": pytest.approx((3 * 1.0 + 2.0) / 4), "recon": pytest.approx(4.0)}  # "pose" never seen
    with pytest.raises(KeyError, match="'cos' is not one of"):
        m.update({"cos": torch.tensor(0.5)}, batch_size=2)
    m.reset()
    with pytest.warns(UserWarning, match="before the ``update``"):  # torchmetrics' own warning
        assert m.compute() == {}


def _ddp_worker(rank, world, port, data, queue):
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        pose, pck, losses = (PoseMetrics(pa=True, double_count_unmapped=True), PCK(image_size=64),
                             LossMeans(("loss", "recon")))
        losses.update({"loss": torch.tensor(float(rank + 1))}, batch_size=2 + rank)  # 1 x 2 and 2 x 3
        if rank == 0:  # rank 1 sees no samples at all
            losses.update({"recon": torch.tensor(5.0)}, batch_size=4)
            pred, target, mask, action = (torch.tensor(a) for a in data)
            pose.update(pred, target, mask, action)
            kp = torch.cat([target[:, 1:, :2] * 100, torch.full((len(target), 15, 1), 2.0, dtype=target.dtype)], -1)
            pck.update(pred[:, 1:, :2] * 100, kp, torch.ones(len(target), 15))
        queue.put((rank, to_python(pose.compute()), to_python(pck.compute()), to_python(losses.compute())))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_real_ddp_reduction_with_an_empty_rank():
    """Two gloo processes, one without samples: every rank computes the single-process numbers."""
    import socket

    import torch.multiprocessing as mp

    data = _poses(12, seed=9)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_ddp_worker, args=(r, 2, port, data, queue)) for r in range(2)]
    for p in procs:
        p.start()
    got = []
    import queue as queue_mod
    import time

    deadline = time.monotonic() + 120
    while len(got) < len(procs):
        if time.monotonic() > deadline:
            for p in procs:
                p.kill()
            pytest.fail("DDP workers timed out")
        try:
            got.append(queue.get(timeout=2))
        except queue_mod.Empty:
            dead = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
            assert not dead, f"a DDP worker failed (exit codes {dead})"
    for p in procs:
        p.join(timeout=30)
        if p.is_alive():
            p.kill()
    single = PoseMetrics(pa=True, double_count_unmapped=True)
    single.update(*(torch.tensor(a) for a in data))
    want = to_python(single.compute())
    for rank, pose, pck, losses in got:
        assert losses == {"loss": pytest.approx((1 * 2 + 2 * 3) / 5), "recon": pytest.approx(5.0)}, rank
        assert pose["samples"] == want["samples"] == 12
        for k in ("mpjpe_mm", "upper_mm", "lower_mm", "pa_mpjpe_mm"):
            assert pose[k] == pytest.approx(want[k]), (rank, k)
        np.testing.assert_allclose(pose["per_action_mm"], want["per_action_mm"])
        assert pck["samples_2d"] == 12
