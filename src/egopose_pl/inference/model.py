"""Networks rebuilt from stage checkpoints, and the inference model (image -> pose) built from them.

The one place that reads a heatmap network or a lifter out of a checkpoint: EndToEnd and
LiftingStage(heatmap_source="stage1") initialise from it, `egopose infer` and `egopose export` build their
InferenceModel with it. Every stage keeps its networks under the same names: a heatmap network as the
attribute `heatmap_net` with its architecture in the init argument `heatmap_net` (a HeatmapNetConfig), a
lifter as `lifter` with the init argument `lifter` (a LifterConfig); `image_size` is the model input side,
from which the heatmap side follows (data.heatmaps.heatmap_size_for).
"""

from __future__ import annotations

import copy
import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from ..data.heatmaps import HeatmapCodec
from ..models import HeatmapNetConfig, LifterConfig, check_views, lift_views
from ..training.checkpoints import load_checkpoint, saved_stage


@dataclass
class SavedNetwork:
    """A network read from a checkpoint (eval mode, CPU), its architecture and the model input side (px)."""

    net: nn.Module
    config: HeatmapNetConfig | LifterConfig
    image_size: int
    path: Path

    def check(self, config, image_size: int) -> None:
        """ValueError naming the file when its architecture or input size differs from the ones given, each
        differing config field with both values (e.g. "views: checkpoint 2 vs 1", a stereo lifter asked for
        as a mono one)."""
        saved, wanted = {"image_size": self.image_size}, {"image_size": image_size}
        if type(config) is type(self.config):
            saved.update(dataclasses.asdict(self.config))
            wanted.update(dataclasses.asdict(config))
        else:
            saved["config"], wanted["config"] = self.config, config
        diff = [f"{k}: checkpoint {saved[k]!r} vs {wanted[k]!r}" for k in saved if saved[k] != wanted[k]]
        if diff:
            raise ValueError(f"{self.path}: architecture differs from the one asked for ({'; '.join(diff)})")


def _load(path: str | Path, attribute: str, config_type: type) -> SavedNetwork:
    path = Path(path)
    ckpt = load_checkpoint(path)
    stage, hparams = saved_stage(ckpt)
    config = hparams.get(attribute)
    if config is None:
        raise ValueError(f"{path}: this {stage or 'checkpoint'} holds no {attribute} (stages with one: "
                         f"HeatmapStage, EndToEnd and LiftingStage(heatmap_source='stage1') for heatmap_net, "
                         "LiftingStage and EndToEnd for lifter)")
    config = config if isinstance(config, config_type) else config_type(**config)
    codec = HeatmapCodec(int(hparams["image_size"]))
    net = config.build() if attribute == "heatmap_net" else config.build(codec.heatmap_size)
    prefix = attribute + "."
    state = {k[len(prefix):]: v for k, v in ckpt["state_dict"].items() if k.startswith(prefix)}
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(f"{path}: the {attribute} weights do not fit its recorded architecture: {e}") from None
    return SavedNetwork(net.eval(), config, codec.image_size, path)


def load_heatmap_net(path: str | Path) -> SavedNetwork:
    """The HeatmapNet of a HeatmapStage, EndToEnd or stage-1-input LiftingStage checkpoint."""
    return _load(path, "heatmap_net", HeatmapNetConfig)


def load_lifter(path: str | Path) -> SavedNetwork:
    """The lifter of a LiftingStage or EndToEnd checkpoint."""
    return _load(path, "lifter", LifterConfig)


class InferenceModel(nn.Module):
    """(B, 3, S, S) normalised image -> (B, 16, 3) pose (m, Neck-relative, camera frame); with views V > 1 (a
    lifter of V views) (B, V, 3, S, S), the heatmap net run on each view -> (B, 16, 3) in the device frame.

    Holds the heatmap net, the lifter's encoder and pose decoder only (the heatmap decoder is dropped: it
    does not affect the pose). `predict` also returns the (B, 15, h, h) (per view (B, V, 15, h, h)) heatmaps
    the pose was lifted from.
    """

    def __init__(self, heatmap_net: nn.Module, lifter: nn.Module, image_size: int, views: int = 1):
        super().__init__()
        self.heatmap_net = heatmap_net
        self.lifter = copy.deepcopy(lifter)
        self.lifter.heatmap_decoder = None
        self.codec = HeatmapCodec(image_size)
        self.views = views
        self.eval()

    @property
    def image_size(self) -> int:
        return self.codec.image_size

    def predict(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, S, S) -> heatmaps (B, 15, h, h), pose (B, 16, 3); views > 1: (B, V, 3, S, S) -> heatmaps
        (B, V, 15, h, h), pose (B, 16, 3). InputError naming the shapes for an image of another layout."""
        heatmaps = self.heatmap_net(check_views(image, self.views, f"InferenceModel(views={self.views}) image"))
        pose, _ = lift_views(self.lifter, heatmaps, self.views, reconstruct=False)
        return heatmaps, pose

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.predict(image)[1]


def inference_model(checkpoint: str | Path, heatmap_checkpoint: str | Path | None = None) -> InferenceModel:
    """The lifter of `checkpoint` behind the heatmap net of `heatmap_checkpoint`, or of `checkpoint` itself
    when it holds one (EndToEnd, stage-1-input LiftingStage); it reads as many views as the lifter (any
    heatmap net runs on each). Eval mode, on CPU."""
    lifter = load_lifter(checkpoint)
    try:
        heatmap = load_heatmap_net(heatmap_checkpoint or checkpoint)
    except ValueError:
        if heatmap_checkpoint is not None:
            raise
        raise ValueError(f"{checkpoint}: a pose-only LiftingStage cannot read images (it holds no heatmap "
                         "network); pair it with a HeatmapStage checkpoint") from None
    lifter_heatmaps, net_heatmaps = (HeatmapCodec(s.image_size).heatmap_size for s in (lifter, heatmap))
    if lifter_heatmaps != net_heatmaps:
        raise ValueError(f"{heatmap.path} makes {net_heatmaps}px heatmaps but {lifter.path} reads "
                         f"{lifter_heatmaps}px ones")
    return InferenceModel(heatmap.net, lifter.net, heatmap.image_size, lifter.config.views)


MODELS_ENV = "EGOPOSE_MODELS"  # the folder of released checkpoints that from_pretrained names (NAME.ckpt)


def models_dir() -> Path:
    """Where released checkpoints are looked up by name: $EGOPOSE_MODELS, else ~/.cache/egopose_pl/models."""
    return Path(os.environ.get(MODELS_ENV) or Path.home() / ".cache" / "egopose_pl" / "models")


def resolve_checkpoint(name_or_path: str | Path) -> Path:
    """A checkpoint file as given, or a released checkpoint's name: NAME.ckpt in models_dir() (nothing is
    downloaded: a release is a file put there). FileNotFoundError naming the folder and the names it holds."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    named = models_dir() / f"{name_or_path}.ckpt"
    if path.suffix != ".ckpt" and path.name == str(name_or_path) and named.is_file():
        return named
    names = sorted(p.stem for p in models_dir().glob("*.ckpt"))
    raise FileNotFoundError(f"checkpoint not found: {name_or_path} (neither a file nor a name in {models_dir()}, "
                            f"${MODELS_ENV}: {', '.join(names) or 'none there'})")


def from_pretrained(name_or_path: str | Path, heatmap: str | Path | None = None,
                    device: str | torch.device = "cpu") -> InferenceModel:
    """The inference model (image -> 3D pose, eval mode, on `device`) of a checkpoint given by path or by the name
    of a released one (resolve_checkpoint): an EndToEnd or stage-1-input LiftingStage checkpoint alone, or a
    lifter's behind the HeatmapStage `heatmap`. Weights only, never unpickled code.

        model = egopose_pl.from_pretrained("xr_egopose_r101")  # ~/.cache/egopose_pl/models/xr_egopose_r101.ckpt
        pose = model(images)  # (B, 3, S, S) normalised (data.batch.normalise_images) -> (B, 16, 3) m"""
    heatmap = None if heatmap is None else resolve_checkpoint(heatmap)
    return inference_model(resolve_checkpoint(name_or_path), heatmap).to(device)
