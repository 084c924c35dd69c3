"""Reading checkpoints safely (torch.load(weights_only=True)) and rebuilding a stage from its own checkpoint.

Stages record their class name in `checkpoint["egopose_stage"]` (stages/base.py) and their init arguments,
plain values only, through `save_hyperparameters`, so `load_stage` needs no pickled classes.
"""

from __future__ import annotations

import collections
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.core.mixins.hparams_mixin import _given_hyperparameters

STAGE_KEY = "egopose_stage"


def _safe_types() -> list:
    """Types beyond torch's default weights-only allowlist that a Lightning checkpoint may hold: Lightning's
    AttributeDict (hyper-parameters saved by older versions / other paths) and defaultdict (loop state)."""
    from lightning.fabric.utilities.data import AttributeDict

    return [AttributeDict, collections.defaultdict]


def load_checkpoint(path: str | Path) -> dict:
    """torch.load(path, weights_only=True) on CPU with Lightning's AttributeDict allow-listed.

    Raises FileNotFoundError / ValueError naming the file when it is missing or not a checkpoint dict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        with torch.serialization.safe_globals(_safe_types()):
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unpickling errors name the refused global; keep the file in the message
        raise ValueError(f"{path}: cannot read as a weights-only checkpoint: {e}") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise ValueError(f"{path}: not a Lightning checkpoint (no 'state_dict' entry)")
    return ckpt


def stage_classes() -> dict[str, type]:
    """Name -> class of every egopose stage."""
    from .stages import EndToEnd, HeatmapStage, LiftingStage

    return {c.__name__: c for c in (HeatmapStage, LiftingStage, EndToEnd)}


def load_stage(path: str | Path, expected: type | tuple[type, ...] | None = None,
               overrides: dict[str, Any] | None = None, map_location: str | torch.device = "cpu"):
    """Rebuild the stage that saved `path` from its hyper-parameters and load its weights (eval mode).

    expected: a stage class or tuple of classes the checkpoint must be (ValueError naming the file and both
    classes otherwise). overrides: init arguments replaced before building (e.g. to drop the frozen stage-1
    net of a LiftingStage); with overrides, weights the rebuilt module does not have are ignored, while
    weights it has but the file lacks are still an error. Init arguments listed in the class'
    `FROM_STATE_DICT` (paths of other checkpoints whose weights are already in this one) are set to None.
    """
    ckpt = load_checkpoint(path)
    name = ckpt.get(STAGE_KEY)
    classes = stage_classes()
    if name not in classes:
        raise ValueError(f"{path}: not an egopose stage checkpoint (no '{STAGE_KEY}' entry naming one of "
                         f"{sorted(classes)}; found {name!r})")
    cls = classes[name]
    if expected is not None:
        wanted = expected if isinstance(expected, tuple) else (expected,)
        if not issubclass(cls, wanted):
            raise ValueError(f"{path}: checkpoint of {name}, expected {' or '.join(c.__name__ for c in wanted)}")
    # LightningCLI adds `_class_path` / `_instantiator` to saved hparams; they are not init arguments
    hparams = {k: v for k, v in ckpt.get("hyper_parameters", {}).items() if not k.startswith("_")}
    hparams.update({k: None for k in getattr(cls, "FROM_STATE_DICT", ())})
    hparams.update(overrides or {})
    # Under LightningCLI every LightningModule built while the CLI instantiates the outer model would
    # take the outer model's hyper-parameters (a context variable); build this one outside it.
    token = _given_hyperparameters.set(None)
    try:
        model = cls(**hparams)
    finally:
        _given_hyperparameters.reset(token)
    model.on_load_checkpoint(ckpt)
    state = ckpt["state_dict"]
    if overrides:
        own = model.state_dict()
        missing = [k for k in own if k not in state]
        if missing:
            raise ValueError(f"{path}: {name} checkpoint lacks weights {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        state = {k: v for k, v in state.items() if k in own}
    model.load_state_dict(state, strict=True)
    return model.to(map_location).eval()
