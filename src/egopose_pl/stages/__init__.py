"""The three LightningModules: HeatmapStage (stage 1), LiftingStage (stage 2), EndToEnd (joint fine-tuning),
their registry (STAGES: the names checkpoints record) and `load_stage`, which rebuilds one from its own
checkpoint."""

from __future__ import annotations

import dataclasses
import inspect
import typing
from pathlib import Path

import torch

from ..errors import InputError
from ..training.checkpoints import STAGE_KEY, check_stage, load_checkpoint, saved_stage
from .base import EgoPoseStage, OptimConfig, StageOutput
from .end_to_end import EndToEnd
from .heatmap import HeatmapStage
from .lifting import LiftingStage

STAGES: dict[str, type[EgoPoseStage]] = {c.__name__: c for c in (HeatmapStage, LiftingStage, EndToEnd)}


# init arguments that size what a stage allocates: their sane range, checked before anything is built
SIZES = {"image_size": (16, 4096), "views": (1, 16)}


def _init_arguments(cls: type, saved: dict) -> dict:
    """Saved hyper-parameters -> init arguments of `cls`: argument groups (dicts) back into their dataclasses.
    ValueError naming the argument when one is unknown, a size is no integer in its SIZES range, or a group's
    fields are not the dataclass's."""
    hints = typing.get_type_hints(cls.__init__)
    parameters = inspect.signature(cls.__init__).parameters
    out = {}
    for name, value in saved.items():
        if name not in parameters:
            raise ValueError(f"{cls.__name__} has no init argument {name!r} (a checkpoint of another version?)")
        if name in SIZES:
            low, high = SIZES[name]
            if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
                raise ValueError(f"hyper-parameter {name} is {value!r}: an integer in [{low}, {high}] expected")
        group = next((t for t in typing.get_args(hints.get(name)) or (hints.get(name),)
                      if dataclasses.is_dataclass(t)), None)
        try:
            out[name] = group(**value) if group is not None and isinstance(value, dict) else value
        except TypeError as e:
            raise ValueError(f"hyper-parameter {name}: {e}") from None
    return out


def load_stage(path: str | Path, expected: type | tuple[type, ...] | None = None,
               map_location: str | torch.device = "cpu") -> EgoPoseStage:
    """Rebuild the stage that saved `path` from its hyper-parameters and load its weights (eval mode).

    expected: a stage class or tuple of classes the checkpoint must be (ValueError naming the file and both
    classes otherwise). The class' WEIGHT_SOURCES arguments (files whose weights this checkpoint already
    holds) are set to None, so no other file is read.
    """
    ckpt = load_checkpoint(path)
    name, hparams = saved_stage(ckpt)
    if name not in STAGES:
        raise InputError(f"{path}: not an egopose stage checkpoint (no '{STAGE_KEY}' entry naming one of "
                         f"{sorted(STAGES)}; found {name!r})")
    cls = STAGES[name]
    if expected is not None:
        wanted = expected if isinstance(expected, tuple) else (expected,)
        if not issubclass(cls, wanted):
            check_stage(path, name, [c.__name__ for c in wanted])
    hparams.update({k: None for k in cls.WEIGHT_SOURCES})
    try:
        model = cls(**_init_arguments(cls, hparams))
    except (TypeError, ValueError) as e:
        raise InputError(f"{path}: its hyper-parameters do not build a {name}: {e}") from None
    model.on_load_checkpoint(ckpt)
    try:
        model.load_state_dict(ckpt["state_dict"], strict=True)
    except RuntimeError as e:  # missing / unexpected keys or other shapes: the first line names the first
        reason = next((line.strip() for line in str(e).splitlines()[1:] if line.strip()), str(e))
        raise InputError(f"{path}: its weights do not fit the {name} its hyper-parameters describe: {reason}") from None
    return model.to(map_location).eval()


__all__ = ["STAGES", "EgoPoseStage", "EndToEnd", "HeatmapStage", "LiftingStage", "OptimConfig", "StageOutput",
           "load_stage"]
