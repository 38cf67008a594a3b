"""SAC networks bundle and the tanh-Gaussian policy distribution (eqs. 27-29).

The flax modules live in ``dexjax.nets`` (SAC section); this module binds them to the
configured sizes and provides the squashed-Gaussian maths for one batch of actions.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from dexjax import nets
from dexjax.config import SACConfig

_LOG_2PI = math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)


class Networks(NamedTuple):
    """Pure apply functions of the four SAC networks (the target V shares ``value``)."""

    actor: Callable  # (params, obs [..., o]) -> (mean, log_std) [..., a]
    critic: Callable  # (params, obs, action) -> [..., 2]
    value: Callable  # (params, obs) -> [...]
    actor_init: Callable
    critic_init: Callable
    value_init: Callable


def make_networks(hidden_sizes, action_size: int) -> Networks:
    """Builds the networks for ``hidden_sizes`` (e.g. ``SACConfig.hidden_sizes``)."""
    hidden = tuple(int(h) for h in hidden_sizes)
    actor = nets.TanhGaussianActor(action_size=action_size, hidden_sizes=hidden)
    critic = nets.TwinQNetwork(hidden_sizes=hidden)
    value = nets.ValueNetwork(hidden_sizes=hidden)
    return Networks(actor=actor.apply, critic=critic.apply, value=value.apply,
                    actor_init=actor.init, critic_init=critic.init, value_init=value.init)


def networks_from_config(cfg: SACConfig, action_size: int) -> Networks:
    return make_networks(cfg.hidden_sizes, action_size)


def tanh_log_det_jacobian(u: jax.Array) -> jax.Array:
    """``log|d tanh(u)/du| = log(1 - tanh(u)^2)`` summed over the last axis, in the stable form
    ``2 (log 2 - u - softplus(-2u))`` (no ``log(0)`` where ``tanh`` saturates)."""
    return jnp.sum(2.0 * (_LOG_2 - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, u: jax.Array) -> jax.Array:
    """Log-density of the diagonal Gaussian at ``u``, summed over the last axis."""
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z ** 2 - log_std - 0.5 * _LOG_2PI, axis=-1)


def tanh_gaussian_log_prob(mean: jax.Array, log_std: jax.Array, u: jax.Array) -> jax.Array:
    """``log pi(a|s)`` of ``a = tanh(u)`` by change of variables:
    ``log N(u; mean, std) - sum log(1 - tanh(u)^2)``. Shapes ``[..., a]`` -> ``[...]``."""
    return gaussian_log_prob(mean, log_std, u) - tanh_log_det_jacobian(u)


def sample_tanh_gaussian(mean: jax.Array, log_std: jax.Array, key: jax.Array
                         ) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample (eq. 27): ``a = tanh(mean + std * eps)``, ``eps ~ N(0, I)``.

    Returns:
      ``(action [..., a] in [-1, 1], log_prob [...])``; gradients flow through ``mean`` and
      ``log_std`` (the pathwise gradient of eq. 29).
    """
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    u = mean + jnp.exp(log_std) * eps
    # log N(u) written with eps directly: -(eps^2)/2 - log_std - log(2 pi)/2.
    log_prob = (jnp.sum(-0.5 * eps ** 2 - log_std - 0.5 * _LOG_2PI, axis=-1)
                - tanh_log_det_jacobian(u))
    return jnp.tanh(u), log_prob
