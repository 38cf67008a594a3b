"""Brax ``Env`` interface over a dexjax env, so Brax's trainers can run on our tasks as a peer.

Brax is an optional extra (``pip install dexjax[brax]``) and is imported lazily: building the
wrapper works without it (states then use a stand-in class with Brax's field names). Brax's own
``EpisodeWrapper`` / ``AutoResetWrapper`` (applied by its trainers) handle episode length and
resets, so ``done`` here is our ``terminated`` only; ``info["truncation"]`` is Brax's.

Example::

    from brax.training.agents.ppo import train as ppo
    env = BraxEnv(dexjax.envs.make("reach"))
    make_policy, params, metrics = ppo.train(env, num_timesteps=..., episode_length=500, ...)
"""

from __future__ import annotations

from typing import Any

import jax
from flax import struct


@struct.dataclass
class _State:
    """Stand-in with the fields of ``brax.envs.base.State`` (used when brax is absent)."""

    pipeline_state: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array] = struct.field(default_factory=dict)
    info: dict[str, Any] = struct.field(default_factory=dict)


def _state_cls():
    try:
        from brax.envs.base import State
    except ImportError:
        return _State
    return State


def patch_jax_for_brax() -> None:
    """Restores ``jax.device_put_replicated`` (removed in jax 0.10, still called by Brax
    0.14.2's trainers) as a stacked copy of the tree, one row per device (DESIGN.md). Call it
    before a Brax trainer; a no-op where jax still has the function."""
    if not hasattr(jax, "device_put_replicated"):
        import jax.numpy as jnp

        jax.device_put_replicated = lambda x, devices: jax.tree_util.tree_map(
            lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x)


class BraxEnv:
    """Presents ``reset(rng)``, ``step(state, action)``, ``observation_size``, ``action_size``,
    ``backend`` and ``unwrapped`` like ``brax.envs.base.Env``; ``pipeline_state`` is our
    ``EnvState``."""

    def __init__(self, env):
        self.env = env
        self._State = _state_cls()

    @property
    def observation_size(self) -> int:
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self.env.cfg.ctrl_dt

    @property
    def unwrapped(self):
        return self

    def reset(self, rng: jax.Array):
        st = self.env.reset(rng)
        return self._State(pipeline_state=st, obs=st.obs, reward=st.reward, done=st.terminated,
                           metrics=dict(st.metrics), info={})

    def step(self, state, action: jax.Array):
        st = self.env.step(state.pipeline_state, action)
        return state.replace(pipeline_state=st, obs=st.obs, reward=st.reward,
                             done=st.terminated, metrics={**state.metrics, **st.metrics})


def _register() -> None:
    """Makes ``isinstance(BraxEnv(...), brax.envs.Env)`` true (Brax's trainers check it)
    without importing Brax where it is absent: a virtual subclass of its ``abc.ABC``."""
    try:
        from brax.envs.base import Env
    except ImportError:
        return
    Env.register(BraxEnv)


_register()
