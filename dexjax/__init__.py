"""dexjax: HVAT-SAC for dexterous manipulation, end to end in JAX.

Public names only; importing dexjax has no side effects (no env vars set, nothing compiled).
"""

from dexjax.config import Config

__all__ = ["Config", "train"]
__version__ = "0.1.0"


def train(cfg: Config, resume: str | None = None):
    """Trains with ``cfg`` (see ``dexjax.train.loop.train``); returns a ``TrainResult``."""
    from dexjax.train.loop import train as _train

    return _train(cfg, resume=resume)
