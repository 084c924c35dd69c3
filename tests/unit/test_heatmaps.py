"""Heatmap codec (data/heatmaps.py): sizes, targets, weights, sub-pixel decode, numpy/torch parity."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egopose_pl.data import heatmaps as hm


def random_kp(rng, n, image_size, margin=0.0):
    xy = rng.uniform(-0.5 + margin, image_size - 0.5 - margin, (n, 15, 2))
    return np.concatenate([xy, np.full((n, 15, 1), 2.0)], -1).astype(np.float32)


@pytest.mark.parametrize("image_size,heatmap_size,sigma", [(368, 47, 1.5), (368, 47, 2.5), (256, 31, 1.0),
                                                           (64, 7, 1.5)])
def test_encode_decode_round_trip_under_a_tenth_of_a_heatmap_pixel(image_size, heatmap_size, sigma):
    rng = np.random.default_rng(0)
    stride = image_size / heatmap_size
    kp = random_kp(rng, 40, image_size, margin=0.5 * stride)  # centres inside the grid's outer cells
    maps, weight = hm.encode(kp, image_size, heatmap_size, sigma)
    assert maps.shape == (40, 15, heatmap_size, heatmap_size) and maps.dtype == np.float32
    assert (weight == 1).all()
    coords, peak = hm.decode(maps)
    expected = hm.image_to_heatmap(kp[..., :2], image_size, heatmap_size)
    assert np.abs(coords - expected).max() < 0.1
    assert (peak > 0.6).all() and (peak <= 1.0).all()


def test_grid_convention_and_unit_peak():
    # a joint exactly on a cell centre: that cell is 1, neighbours exp(-1 / (2 sigma^2))
    image_size, h = 368, 47
    cell = np.array([10.0, 20.0])
    xy = hm.heatmap_to_image(cell, image_size, h)
    kp = np.zeros((15, 3), np.float32)
    kp[0] = [*xy, 2]
    maps, weight = hm.encode(kp, image_size, h, 1.5)
    assert maps[0, 20, 10] == pytest.approx(1.0, abs=1e-5)
    assert maps[0, 20, 11] == pytest.approx(np.exp(-1 / (2 * 1.5**2)), abs=1e-5)
    np.testing.assert_allclose(hm.image_to_heatmap(hm.heatmap_to_image(cell, 368, 47), 368, 47), cell, atol=1e-9)
    assert weight[0] == 1 and (weight[1:] == 0).all() and (maps[1:] == 0).all()


def test_out_of_view_joints_train_empty_maps_and_unlabelled_ones_are_ignored():
    """The out-of-crop weight rule: labelled (v > 0) but outside the grid -> weight 1, all-zero target;
    unlabelled (v = 0, e.g. COCO / MPII toes) -> weight 0."""
    kp = np.zeros((15, 3), np.float32)
    kp[:, :2] = 100.0
    kp[:, 2] = 2
    kp[1, 2] = 0  # unlabelled
    kp[2, :2] = [-10.0, 50.0]  # left of the crop
    kp[3, :2], kp[3, 2] = [50.0, 400.0], 1  # below, labelled not visible
    kp[4, 2] = 1  # labelled but occluded: still a target
    for codec_input in (kp, torch.from_numpy(kp)):
        maps, weight = hm.encode(codec_input, 368, 47)
        assert np.asarray(weight).tolist() == [1, 0, 1, 1] + [1] * 11
        assert (np.asarray(maps[1:4]) == 0).all() and float(maps[4].max()) > 0.5
    codec = hm.HeatmapCodec(368)
    assert codec.in_view(kp).tolist() == [True, True, False, False] + [True] * 11


def test_numpy_and_torch_agree_with_batch_dims_and_per_joint_sigma():
    rng = np.random.default_rng(1)
    kp = random_kp(rng, 6, 368).reshape(2, 3, 15, 3)
    sigma = rng.uniform(1.0, 3.0, (2, 3, 15)).astype(np.float32)
    maps_np, w_np = hm.encode(kp, 368, 47, sigma)
    maps_t, w_t = hm.encode(torch.from_numpy(kp), 368, 47, torch.from_numpy(sigma))
    assert isinstance(maps_t, torch.Tensor) and maps_t.shape == (2, 3, 15, 47, 47)
    np.testing.assert_allclose(maps_np, maps_t.numpy(), atol=1e-6)
    np.testing.assert_array_equal(w_np, w_t.numpy())
    c_np, _ = hm.decode(maps_np)
    c_t, _ = hm.decode(maps_t)
    np.testing.assert_allclose(c_np, c_t.numpy(), atol=1e-5)
    # the wider map of one joint really is wider
    wide = sigma.argmax()
    narrow = sigma.argmin()
    assert (maps_np.reshape(-1, 47 * 47)[wide] > 0.5).sum() > (maps_np.reshape(-1, 47 * 47)[narrow] > 0.5).sum()


def test_decode_border_cells():
    # centres on the first / last row and column still decode close to the truth
    image_size, h = 368, 47
    cells = np.array([[0.2, 23.0], [46.3, 10.0], [12.0, 0.1], [30.0, 46.2]])
    kp = np.zeros((15, 3), np.float32)
    kp[:4, :2] = hm.heatmap_to_image(cells, image_size, h)
    kp[:4, 2] = 2
    maps, _ = hm.encode(kp, image_size, h, 1.5)
    coords, _ = hm.decode(maps[:4])
    assert np.abs(coords - cells).max() < 0.1


def test_encode_writes_into_out_and_batches_equal_single_samples():
    rng = np.random.default_rng(5)
    kp = np.concatenate([rng.uniform(-20, 380, (4, 15, 2)), rng.integers(0, 3, (4, 15, 1))], -1).astype(np.float32)
    out = np.full((4, 15, 47, 47), np.nan, np.float32)
    maps, weight = hm.encode(kp, 368, 47, out=out)
    assert maps is out and not np.isnan(out).any()
    for i in range(4):
        single, w = hm.encode(kp[i], 368, 47)
        np.testing.assert_array_equal(out[i], single)
        np.testing.assert_array_equal(weight[i], w)
    far = hm.encode(np.array([[10.0, 10.0, 2.0]], np.float32), 368, 47)[0][0]
    assert far[0, 0] > 0.5 and far[-1, -1] == 0.0  # the tail below TAIL is exactly zero


def test_codec_derives_the_heatmap_side_and_wraps_the_functions():
    assert [hm.heatmap_size_for(s) for s in (368, 256, 128, 96, 64, 32)] == [47, 31, 15, 11, 7, 3]
    with pytest.raises(ValueError):
        hm.heatmap_size_for(0)
    codec = hm.HeatmapCodec(368, 2.0)
    assert (codec.heatmap_size, codec.stride) == (47, 368 / 47)
    kp = random_kp(np.random.default_rng(2), 3, 368, margin=codec.stride / 2)
    maps, weight = codec.encode(kp)
    np.testing.assert_array_equal(maps, hm.encode(kp, 368, 47, 2.0)[0])
    np.testing.assert_array_equal(weight, hm.encode(kp, 368, 47, 2.0)[1])
    np.testing.assert_array_equal(codec.encode(kp, sigma=1.0)[0], hm.encode(kp, 368, 47, 1.0)[0])
    coords, peak = codec.decode(maps)  # model-input pixels
    assert np.abs(coords - kp[..., :2]).max() < 0.1 * codec.stride and (peak > 0.6).all()
    np.testing.assert_allclose(codec.to_image(codec.to_heatmap(kp[..., :2])), kp[..., :2], atol=1e-4)
    with pytest.raises(ValueError, match="368px input has 47x47"):
        codec.decode(maps[..., :31, :31])
