"""Environment wrappers with the same interface as the wrapped env."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dexjax.envs.env import EnvState, validate_action


class AutoReset:
    """Resets an env when a step ends its episode (terminated or truncated).

    The reset key comes from ``state.info["key"]``, split once per reset (deterministic).
    ``state.info["final_obs"]`` / ``["final_s"]`` hold the observation / model state the step
    produced *before* any reset (equal to ``obs`` / ``s`` on non-final steps), so a truncated
    transition can bootstrap from them. ``reward``, ``terminated``, ``truncated`` and ``metrics``
    refer to the step just taken; ``data``, ``obs``, ``s``, ``goal`` and ``step`` to the new
    episode where it was reset.
    """

    def __init__(self, env):
        self.env = env
        self._reset_jit = jax.jit(self._reset)
        self._step_jit = jax.jit(self._step)

    def __getattr__(self, name):
        # observation_size, cost, obs, physics_* ... pass through to the wrapped env.
        return getattr(self.env, name)

    @property
    def unwrapped(self):
        return getattr(self.env, "unwrapped", self.env)

    def reset(self, key: jax.Array) -> EnvState:
        return self._reset(key) if isinstance(key, jax.core.Tracer) else self._reset_jit(key)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        if isinstance(action, jax.core.Tracer) or isinstance(state.s, jax.core.Tracer):
            return self._step(state, action)
        validate_action(self.unwrapped, action)
        return self._step_jit(state, jnp.asarray(action))

    def _reset(self, key: jax.Array) -> EnvState:
        st = self.env.reset(key)
        return st.replace(info={**st.info, "final_obs": st.obs, "final_s": st.s})

    def _step(self, state: EnvState, action: jax.Array) -> EnvState:
        st = self.env.step(state, action)
        done = jnp.maximum(st.terminated, st.truncated) > 0
        key, k_reset = jax.random.split(st.info["key"])
        fresh = self.env.reset(k_reset)

        def pick(new, old):
            return jnp.where(done, new, old)

        info = {**st.info, "key": pick(key, st.info["key"]), "final_obs": st.obs,
                "final_s": st.s}
        return st.replace(data=jax.tree.map(pick, fresh.data, st.data),
                          obs=pick(fresh.obs, st.obs), s=pick(fresh.s, st.s),
                          goal=pick(fresh.goal, st.goal), step=pick(fresh.step, st.step),
                          info=info)
