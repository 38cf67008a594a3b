"""Shared pytree types and array aliases.

``Transition`` is the one row type of both replay partitions (real and HVAT). Leading
dimensions are added by batching: a batch of B transitions has ``obs`` of shape ``[B, obs]``.
"""

from __future__ import annotations

from typing import Any

import jax
from flax import struct

Array = jax.Array
PRNGKey = jax.Array
Params = Any
Metrics = dict[str, Array]


@struct.dataclass
class Transition:
    """One environment (or HVAT) transition.

    Attributes:
      obs: ``[obs]`` observation (model state ``s`` plus goal features) at time t.
      action: ``[act]`` action in [-1, 1].
      reward: ``[]`` reward ``-cost(s, a, goal)`` (unscaled).
      next_obs: ``[obs]`` observation at t+1 (the *final* observation when the episode ended;
        auto-reset never overwrites it).
      terminated: ``[]`` 1.0 where the episode ended in a terminal state (no bootstrap).
      truncated: ``[]`` 1.0 where the episode was cut by the time limit (bootstrap).
      s: ``[state]`` model state (the paper's state vector) at t.
      next_s: ``[state]`` model state at t+1.
      goal: ``[goal]`` goal features of the episode.
      conf: ``[]`` model confidence in [0, 1] (eq. 20); 1.0 for real transitions.
    """

    obs: Array
    action: Array
    reward: Array
    next_obs: Array
    terminated: Array
    truncated: Array
    s: Array
    next_s: Array
    goal: Array
    conf: Array
