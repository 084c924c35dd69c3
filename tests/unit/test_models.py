"""Network shapes, the single-branch ablation, the coordinate baseline and backbone weight loading."""

import pytest
import torch
from torchvision.models import resnet18

from egopose_pl.data.heatmaps import encode
from egopose_pl.data.heatmaps import heatmap_size_for as heatmap_size
from egopose_pl.models import CoordinateLifter, DualBranchLifter, HeatmapNet


def test_heatmap_size_formula():
    assert [heatmap_size(s) for s in (368, 256, 128, 64)] == [47, 31, 15, 7]


def test_paper_resnet101_368_gives_47():
    net = HeatmapNet(101).eval()
    with torch.no_grad():
        out = net(torch.randn(1, 3, 368, 368))
    assert out.shape == (1, 15, 47, 47)


@pytest.mark.parametrize("size", [64, 96, 100, 128])
def test_cpu_sized_inputs_match_formula(size):
    net = HeatmapNet(18).eval()
    with torch.no_grad():
        out = net(torch.randn(2, 3, size, size))
    assert out.shape == (2, 15, heatmap_size(size), heatmap_size(size))


@pytest.mark.parametrize("h", [47, 31, 23, 15, 11, 7])
def test_dual_lifter_reconstructs_exact_size(h):
    lifter = DualBranchLifter(heatmap_size=h)
    pose, recon = lifter(torch.rand(3, 15, h, h))
    assert pose.shape == (3, 16, 3)
    assert recon.shape == (3, 15, h, h)


def test_paper_encoder_sizes():
    """47 -> 24 -> 12 -> 6 (the paper's padding-2 first convolution)."""
    lifter = DualBranchLifter(heatmap_size=47)
    assert lifter.bottom == (256, 6, 6)
    convs = [m for m in lifter.encoder if isinstance(m, torch.nn.Conv2d)]
    assert [c.padding[0] for c in convs] == [2, 1, 1]


def test_single_branch_has_no_heatmap_decoder():
    dual = DualBranchLifter(heatmap_size=15)
    single = DualBranchLifter(heatmap_size=15, single_branch=True)
    n_dual = sum(p.numel() for p in dual.parameters())
    n_single = sum(p.numel() for p in single.parameters())
    n_decoder = sum(p.numel() for p in dual.heatmap_decoder.parameters())
    assert n_decoder > 0 and n_single == n_dual - n_decoder
    assert not any(name.startswith("heatmap_decoder") for name, _ in single.named_parameters())
    x = torch.rand(2, 15, 15, 15)
    assert single(x)[1] is None
    # the pose does not depend on the heatmap decoder: the same weights without it give the same pose
    missing, unexpected = single.load_state_dict(dual.state_dict(), strict=False)
    assert not missing and all(k.startswith("heatmap_decoder") for k in unexpected)
    torch.testing.assert_close(single(x)[0], dual(x)[0])
    assert dual(x, reconstruct=False)[1] is None


def test_coordinate_lifter_reads_argmax_coordinates():
    h = 15
    kp = torch.tensor([[[3.0, 11.0, 2.0]] * 15])  # heatmap pixels (image_size == heatmap_size)
    heatmaps, _ = encode(kp, h, h)
    lifter = CoordinateLifter(heatmap_size=h).eval()
    coords = lifter.coordinates(heatmaps).view(1, 15, 2)
    torch.testing.assert_close(coords[0, 0], torch.tensor([3 / 14 * 2 - 1, 11 / 14 * 2 - 1]), atol=1e-4, rtol=0)
    pose, recon = lifter(heatmaps)
    assert pose.shape == (1, 16, 3) and recon is None


def test_coordinate_lifter_starts_at_body_scale():
    """In training mode (dropout 0.5) the untrained lifter's poses stay within body scale (Neck-relative joints
    lie within ~1.5 m); predicting metres directly put them at a std of ~2.8 m, which 200 steps did not undo."""
    torch.manual_seed(0)
    lifter = CoordinateLifter(heatmap_size=31).train()
    pose, _ = lifter(torch.rand(64, 15, 31, 31))
    assert pose.std() < 0.5


def test_backbone_weights_from_local_file(tmp_path):
    ref = resnet18(weights=None)
    path = tmp_path / "r18.pth"
    torch.save(ref.state_dict(), path)
    net = HeatmapNet(18, pretrained=str(path))
    torch.testing.assert_close(net.backbone[0].weight, ref.conv1.weight)
    torch.testing.assert_close(net.backbone[7][1].conv2.weight, ref.layer4[1].conv2.weight)
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        HeatmapNet(18, pretrained=str(tmp_path / "missing.pth"))
    torch.save({"foo": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="bad.pth"):
        HeatmapNet(18, pretrained=str(tmp_path / "bad.pth"))


def test_bad_depth_is_rejected():
    with pytest.raises(ValueError, match="depth"):
        HeatmapNet(20)
