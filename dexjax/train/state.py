"""The train state of Table 4: everything one run carries, as one pytree.

Layout: the step counters are scalars shared by every seed, so the periodic pieces of the
train step (model fit, planning) can sit under a real ``lax.cond`` on them; everything else
lives in ``SeedState`` with a leading ``[S]`` seed axis (``cfg.train.num_seeds``), vmapped
inside each piece. A 5-seed figure then costs one jitted run and ``lax.cond`` never turns
into ``select`` (which would run the planner on every step).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from flax import struct

from dexjax import replay
from dexjax.config import Config
from dexjax.types import Transition


@struct.dataclass
class SeedState:
    """Per-seed state (every leaf has a leading ``[S]`` axis once stacked).

    Attributes:
      env: batched ``EnvState`` ``[N]`` of the auto-reset training envs.
      real: replay buffer of real transitions.
      hvat: replay buffer of HVAT transitions (with ``conf``); tiny when HVAT is off.
      agent: the agent state (``SACState`` or ``DDPGState``).
      dynamics: ``DynamicsState`` of the GAN ensemble, or ``None`` when HVAT is off.
      key: this seed's PRNG key.
      episode_return: ``[N]`` running (unscaled) return of each env's current episode.
    """

    env: Any
    real: replay.ReplayBuffer
    hvat: replay.ReplayBuffer
    agent: Any
    dynamics: Any
    key: jax.Array
    episode_return: jax.Array


@struct.dataclass
class TrainState:
    """The whole run state: what a checkpoint holds.

    Attributes:
      step: ``[]`` int32, train steps taken (one train step = ``num_envs`` env steps per seed).
      seeds: ``SeedState`` stacked over seeds.
    """

    step: jax.Array
    seeds: SeedState

    @property
    def env_steps(self) -> jax.Array:
        """Env steps taken per seed (int32 scalar)."""
        return self.step * self.seeds.episode_return.shape[-1]


def example_transition(env) -> Transition:
    """A zero ``Transition`` row with the env's sizes (the replay buffers' example), as host
    (numpy) arrays: only its shapes and dtypes are read, and no eager device op runs."""
    z = lambda n: np.zeros((n,), np.float32)
    s = np.float32(0.0)
    return Transition(obs=z(env.observation_size), action=z(env.action_size), reward=s,
                      next_obs=z(env.observation_size), terminated=s, truncated=s,
                      s=z(env.state_size), next_s=z(env.state_size), goal=z(env.goal_size),
                      conf=s)


def hvat_capacity(cfg: Config) -> int:
    """HVAT buffer rows; one placeholder row when HVAT is off (no memory spent)."""
    return cfg.replay.hvat_capacity if cfg.train.hvat else 1


def unstack_seed(tree: Any, i: int) -> Any:
    """The ``i``-th seed's slice of a seed-stacked pytree."""
    return jax.tree.map(lambda x: x[i], tree)
