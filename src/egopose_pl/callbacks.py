"""Every callback a config can name, under one class path (`egopose_pl.callbacks.NAME`, as conf/*.yaml and the
config.yaml of earlier runs write them); each is defined where its concern lives."""

from .evaluation.callbacks import HeatmapReconstructionLogger, PoseFigureLogger, ResultsReport
from .inference.writer import PosePredictionWriter
from .training.callbacks import ChannelsLast, CompileNetworks, StepTimer, WarmupEMA

__all__ = ["ChannelsLast", "CompileNetworks", "HeatmapReconstructionLogger", "PoseFigureLogger", "PosePredictionWriter",
           "ResultsReport", "StepTimer", "WarmupEMA"]
