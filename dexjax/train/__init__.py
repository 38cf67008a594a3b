"""The trainer: ``TrainState``, the jitted ``train_step`` and the host loop."""

from dexjax.train.loop import TrainResult, train
from dexjax.train.state import SeedState, TrainState

__all__ = ["TrainResult", "TrainState", "SeedState", "train"]
