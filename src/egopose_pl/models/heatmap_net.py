"""Stage 1: ResNet backbone (avgpool and fc removed) + two-deconvolution head -> K heatmaps.

For an S x S input the backbone gives ceil(S/32) cells; ConvT(k3, s2, p1) maps n -> 2n - 1 and
ConvT(k3, s2, p0) maps n -> 2n + 1, so h = 4 * ceil(S / 32) - 1 (368 -> 47, 256 -> 31, 128 -> 15): the
rule `data.heatmaps.heatmap_size_for` states once for the whole package.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from torch import nn
from torchvision.models import resnet

from ..skeleton import NUM_HEATMAP_JOINTS

RESNETS = {18: "resnet18", 34: "resnet34", 50: "resnet50", 101: "resnet101"}


@dataclass(frozen=True)
class HeatmapNetConfig:
    """The heatmap network's architecture: ResNet depth (18 / 34 / 50 / 101) and deconvolution channels."""

    backbone_depth: Literal[18, 34, 50, 101] = 101
    head_channels: int = 256

    def build(self, pretrained: str | None = None) -> HeatmapNet:
        return HeatmapNet(self.backbone_depth, pretrained=pretrained, head_channels=self.head_channels)


def xavier_init(module: nn.Module) -> None:
    """Xavier-uniform conv / linear weights, zero biases, unit BN (the paper trains from scratch)."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm1d)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


class HeatmapNet(nn.Module):
    """(B, 3, S, S) normalised image -> (B, K, h, h) heatmaps, h = 4 * ceil(S / 32) - 1 (per view: see forward).

    depth: ResNet 18 / 34 / 50 / 101. pretrained: None (Xavier init, the paper), "torchvision"
    (torchvision's ImageNet weights, from its cache or downloaded by torchvision), or a path to a local
    file holding a torchvision-style ResNet state dict (fc.* keys ignored), loaded with weights_only.
    """

    def __init__(self, depth: int = 101, num_joints: int = NUM_HEATMAP_JOINTS, pretrained: str | None = None,
                 head_channels: int = 256):
        super().__init__()
        if depth not in RESNETS:
            raise ValueError(f"backbone depth must be one of {sorted(RESNETS)}, got {depth}")
        net = getattr(resnet, RESNETS[depth])(weights=None)
        self.backbone = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool,
                                      net.layer1, net.layer2, net.layer3, net.layer4)
        channels = net.fc.in_features
        self.head = nn.Sequential(
            nn.ConvTranspose2d(channels, head_channels, 3, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(head_channels),
            nn.ReLU(inplace=True),
            nn.ConvTranspose2d(head_channels, num_joints, 3, stride=2, padding=0),
        )
        xavier_init(self)
        if pretrained is not None:
            self.backbone.load_state_dict(_resnet_state(depth, pretrained))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) -> (B, K, h, h); (B, V, 3, S, S) views -> (B, V, K, h, h), the V views folded into the
        batch (one network, shared weights; BatchNorm statistics over all B x V images)."""
        lead = image.shape[:-3]
        heatmaps = self.head(self.backbone(image.reshape(-1, *image.shape[-3:])))
        return heatmaps.reshape(*lead, *heatmaps.shape[-3:])


def _resnet_state(depth: int, pretrained: str) -> dict[str, torch.Tensor]:
    """torchvision ResNet weights re-keyed for `HeatmapNet.backbone` (a Sequential without avgpool/fc)."""
    if pretrained == "torchvision":
        weights = resnet.get_model_weights(RESNETS[depth]).DEFAULT
        state = weights.get_state_dict(progress=False)
    else:
        path = Path(pretrained)
        if not path.is_file():
            raise FileNotFoundError(f"pretrained backbone weights not found: {path}")
        state = torch.load(path, map_location="cpu", weights_only=True)
        state = state.get("state_dict", state)
    names = ["conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"]
    out = {}
    for key, value in state.items():
        top, _, rest = key.partition(".")
        if top in names:
            out[f"{names.index(top)}.{rest}"] = value
    if not out:
        raise ValueError(f"{pretrained}: no ResNet backbone keys (conv1.*, layer1.* ...) in the weights file")
    return out
