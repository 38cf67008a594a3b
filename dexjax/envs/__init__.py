"""The MJX two-finger hand and its tasks (``reach``, ``pointer``).

``make(task, **overrides)`` builds an environment; overrides are ``EnvConfig`` field names, or
pass a whole ``cfg=EnvConfig(...)``. See ``dexjax.envs.env`` for the contract.
"""

from __future__ import annotations

import dataclasses

from dexjax.config import Config, EnvConfig
from dexjax.envs.env import EnvState, HandEnv

TASKS = ("reach", "pointer")

__all__ = ["make", "EnvState", "HandEnv", "TASKS"]


def make(task: str | None = None, *, cfg: EnvConfig | None = None, **overrides) -> HandEnv:
    """Builds the environment of ``task`` (``"reach"`` or ``"pointer"``).

    Args:
      task: task name; defaults to ``cfg.task``.
      cfg: a whole ``EnvConfig``; ``overrides`` (EnvConfig field names) are applied on top.
    Raises:
      ValueError: unknown task (listing the valid ones), unknown override or invalid value.
    """
    cfg = cfg if cfg is not None else EnvConfig()
    if task is not None:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; valid tasks: {list(TASKS)}")
        cfg = dataclasses.replace(cfg, task=task)
    if cfg.task not in TASKS:
        raise ValueError(f"unknown task {cfg.task!r}; valid tasks: {list(TASKS)}")
    fields = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown EnvConfig field(s) {unknown}; valid: {sorted(fields)}")
    cfg = dataclasses.replace(cfg, **overrides)
    Config(env=cfg).validate()
    return HandEnv(cfg)
