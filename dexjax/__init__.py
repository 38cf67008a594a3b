"""dexjax: HVAT-SAC for dexterous manipulation, end to end in JAX.

Public names only; importing dexjax has no side effects (no env vars set, nothing compiled).
``dexjax.train(cfg)`` trains; ``dexjax.envs.make(task)`` builds an environment.
"""

from dexjax.config import Config

__version__ = "0.1.0"
__all__ = ["Config", "train", "envs"]


def __getattr__(name):
    # Lazy: importing dexjax must not import MJX or build anything.
    if name in ("train", "envs", "dynamics", "planner", "agents", "replay"):
        import importlib

        return importlib.import_module(f"dexjax.{name}")
    raise AttributeError(f"module 'dexjax' has no attribute {name!r}")
