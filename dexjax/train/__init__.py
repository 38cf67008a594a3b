"""The trainer: ``TrainState``, the jitted ``train_step`` and the host loop.

``dexjax.train`` is both this package and the public function ``dexjax.train(cfg)``: once a
submodule such as ``dexjax.train.step`` is imported, Python binds the package to the
attribute ``dexjax.train``, so the package itself is made callable and forwards to
``dexjax.train.loop.train``.
"""

import sys
import types

from dexjax.train.loop import TrainResult, train
from dexjax.train.state import SeedState, TrainState

__all__ = ["TrainResult", "TrainState", "SeedState", "train"]


class _CallablePackage(types.ModuleType):
    def __call__(self, cfg, resume=None):
        """``dexjax.train(cfg, resume=None) -> TrainResult`` (see ``dexjax.train.loop``)."""
        return train(cfg, resume=resume)


sys.modules[__name__].__class__ = _CallablePackage
