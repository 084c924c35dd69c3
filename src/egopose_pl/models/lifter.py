"""Stage 2: the dual-branch auto-encoder lifter (heatmaps -> latent z -> 3D pose and reconstructed heatmaps).

Encoder: convolutions (kernel 4, stride 2, LeakyReLU 0.2) -> FC -> z. Each convolution maps n -> ceil(n/2)
(padding 1 for an even n, 2 for an odd n: 47 -> 24 -> 12 -> 6 as in the paper). The heatmap decoder mirrors
it with ConvT(k4, s2) layers of the same padding plus output_padding 1 for an odd n (6 -> 12 -> 24 -> 47), so
the reconstruction is exactly h x h for any heatmap size (47, 31, 23, 15, ...) without interpolation.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from ..skeleton import NUM_HEATMAP_JOINTS, NUM_JOINTS
from .heatmap_net import xavier_init


def conv_sizes(size: int, layers: int) -> list[int]:
    """Spatial sizes through the encoder: [size, ceil(size/2), ...] (layers + 1 entries)."""
    sizes = [size]
    for _ in range(layers):
        sizes.append((sizes[-1] + 1) // 2)
    if sizes[-1] < 1 or (layers and sizes[-2] < 2):
        raise ValueError(f"heatmap size {size} is too small for {layers} stride-2 convolutions")
    return sizes


def mlp(dims: Sequence[int]) -> nn.Sequential:
    """Linear layers with LeakyReLU(0.2) between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            layers.append(nn.LeakyReLU(0.2, inplace=True))
    return nn.Sequential(*layers)


class DualBranchLifter(nn.Module):
    """(B, C, h, h) heatmaps -> (B, J, 3) pose (metres, Neck-relative) and (B, C, h, h) reconstruction.

    C = num_heatmap_joints input maps: K, or V x K for V views stacked (models.stack_views). single_branch=True
    builds no heatmap decoder (the paper's ablation); `forward(..., reconstruct=False)` skips it at inference
    (the pose does not depend on it).
    """

    def __init__(self, heatmap_size: int = 47, latent_dim: int = 20, single_branch: bool = False,
                 channels: Sequence[int] = (64, 128, 256), hidden: int = 512, pose_hidden: int = 32,
                 num_heatmap_joints: int = NUM_HEATMAP_JOINTS, num_joints: int = NUM_JOINTS):
        super().__init__()
        self.heatmap_size, self.num_joints = heatmap_size, num_joints
        sizes = conv_sizes(heatmap_size, len(channels))
        chans = [num_heatmap_joints, *channels]
        enc: list[nn.Module] = []
        for cin, cout, n in zip(chans[:-1], chans[1:], sizes[:-1]):
            enc += [nn.Conv2d(cin, cout, 4, stride=2, padding=1 if n % 2 == 0 else 2),
                    nn.LeakyReLU(0.2, inplace=True)]
        self.bottom = (chans[-1], sizes[-1], sizes[-1])
        flat = chans[-1] * sizes[-1] ** 2
        self.encoder = nn.Sequential(*enc, nn.Flatten(), mlp([flat, hidden, latent_dim]))
        self.pose_decoder = mlp([latent_dim, pose_hidden, pose_hidden, num_joints * 3])
        self.heatmap_decoder: nn.Module | None = None
        if not single_branch:
            dec: list[nn.Module] = [mlp([latent_dim, hidden, flat]), nn.LeakyReLU(0.2, inplace=True),
                                    nn.Unflatten(1, self.bottom)]
            rev = list(zip(chans[:0:-1], chans[-2::-1], sizes[-2::-1]))
            for i, (cin, cout, n) in enumerate(rev):
                odd = n % 2
                dec.append(nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=2 if odd else 1, output_padding=odd))
                if i < len(rev) - 1:
                    dec.append(nn.LeakyReLU(0.2, inplace=True))
            self.heatmap_decoder = nn.Sequential(*dec)
        xavier_init(self)

    def encode(self, heatmaps: torch.Tensor) -> torch.Tensor:
        """(B, C, h, h) -> (B, latent_dim)."""
        return self.encoder(heatmaps)

    def decode_pose(self, z: torch.Tensor) -> torch.Tensor:
        """(B, latent_dim) -> (B, J, 3), in float32 also under autocast: at 1-2 m a bfloat16 coordinate is
        quantised to 7.8 mm (8 bits of mantissa), a float16 one to 1 mm."""
        if torch.is_autocast_enabled(z.device.type):
            with torch.autocast(z.device.type, enabled=False):
                return self.pose_decoder(z.float()).view(-1, self.num_joints, 3)
        return self.pose_decoder(z).view(-1, self.num_joints, 3)

    def forward(self, heatmaps: torch.Tensor, reconstruct: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Returns pose (B, J, 3) and the reconstruction (B, C, h, h), or None when not built / not asked."""
        z = self.encode(heatmaps)
        pose = self.decode_pose(z)
        recon = self.heatmap_decoder(z) if reconstruct and self.heatmap_decoder is not None else None
        return pose, recon
