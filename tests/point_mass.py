"""A tiny pure-JAX 2-D point-mass env with the dexjax env interface, shared by agent tests."""

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class PointState:
    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    info: dict
    pos: jax.Array
    t: jax.Array
    key: jax.Array


class PointMass:
    """2-D point pushed by ``0.2 * action``; reward ``1 - |pos|`` (positive near the origin, so
    terminating early is never attractive).

    Starts uniformly in ``[-1, 1]^2``; terminates beyond radius 2, truncates after
    ``episode_length`` steps; auto-resets, keeping the final obs in ``info["final_obs"]``.
    """

    observation_size = 2
    action_size = 2

    def __init__(self, episode_length: int = 20):
        self.episode_length = episode_length

    def _start(self, key):
        key, k = jax.random.split(key)
        return jax.random.uniform(k, (2,), minval=-1.0, maxval=1.0), key

    def reset(self, key):
        pos, key = self._start(key)
        z = jnp.zeros(())
        return PointState(obs=pos, reward=z, terminated=z, truncated=z,
                          info={"final_obs": pos}, pos=pos, t=jnp.zeros((), jnp.int32), key=key)

    def step(self, state, action):
        pos = state.pos + 0.2 * jnp.clip(action, -1.0, 1.0)
        dist = jnp.linalg.norm(pos)
        t = state.t + 1
        terminated = (dist > 2.0).astype(jnp.float32)
        truncated = ((t >= self.episode_length) & (terminated == 0)).astype(jnp.float32)
        done = jnp.maximum(terminated, truncated) > 0
        new_pos, key = self._start(state.key)
        reset_pos = jnp.where(done, new_pos, pos)
        return PointState(obs=reset_pos, reward=1.0 - dist, terminated=terminated,
                          truncated=truncated, info={"final_obs": pos}, pos=reset_pos,
                          t=jnp.where(done, 0, t), key=key)
