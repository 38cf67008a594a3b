"""DDPG (Lillicrap et al. 2016) as pure ``init`` / ``update`` / ``act`` functions.

One gradient step on a minibatch ``[B, ...]`` of ``Transition`` rows:

1. critic: ``L_Q = mean_i (Q(s_i, a_i) - y_i)^2`` with the target, under ``stop_gradient``,
   ``y = reward_scale * r + gamma * (1 - terminated) * Q'(s', mu'(s'))``. Truncated
   transitions bootstrap (the time limit is not part of the MDP); terminated ones do not.
2. actor: ``L_mu = -mean_i Q(s_i, mu(s_i))`` with the freshly updated critic held fixed.
3. targets: ``theta' <- tau * theta + (1 - tau) * theta'`` (``optax.incremental_update``).

``update`` runs ``G`` such steps in one ``lax.scan`` over a ``[G, B, ...]`` batch. Observation
normalisation is not part of this baseline (the caller may normalise observations upstream).
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from dexjax.config import DDPGConfig
from dexjax.nets import MLP
from dexjax.types import Array, Metrics, Params, PRNGKey, Transition


class DeterministicActor(nn.Module):
    """``mu(s) = tanh(MLP(s))``: ``[..., obs] -> [..., act]`` in ``[-1, 1]``."""

    hidden_sizes: tuple[int, ...]
    action_size: int

    @nn.compact
    def __call__(self, obs: Array) -> Array:
        return jnp.tanh(MLP(tuple(self.hidden_sizes) + (self.action_size,), name="mlp")(obs))


class QCritic(nn.Module):
    """``Q(s, a)``: ``[..., obs], [..., act] -> [...]``."""

    hidden_sizes: tuple[int, ...]

    @nn.compact
    def __call__(self, obs: Array, action: Array) -> Array:
        x = jnp.concatenate([obs, action], axis=-1)
        return MLP(tuple(self.hidden_sizes) + (1,), name="mlp")(x)[..., 0]


def networks(cfg: DDPGConfig, action_size: int) -> tuple[DeterministicActor, QCritic]:
    """The actor and critic modules for ``cfg`` (static, rebuilt wherever needed)."""
    return (DeterministicActor(tuple(cfg.hidden_sizes), action_size),
            QCritic(tuple(cfg.hidden_sizes)))


def _optimizers(cfg: DDPGConfig) -> tuple[optax.GradientTransformation, ...]:
    """All optimisers of DDPG, built in this one place."""
    return optax.adam(cfg.actor_learning_rate), optax.adam(cfg.critic_learning_rate)


@struct.dataclass
class DDPGState:
    """Everything DDPG carries from one update to the next.

    Attributes:
      actor_params, critic_params: online networks.
      target_actor_params, target_critic_params: Polyak-averaged copies.
      actor_opt_state, critic_opt_state: Adam states, one per optimiser.
      step: ``[]`` int32 gradient steps taken.
      cfg: the static config section.
      action_size: static action dimension.
    """

    actor_params: Params
    critic_params: Params
    target_actor_params: Params
    target_critic_params: Params
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    step: Array
    cfg: DDPGConfig = struct.field(pytree_node=False)
    action_size: int = struct.field(pytree_node=False)


def init(key: PRNGKey, cfg: DDPGConfig, obs_size: int, action_size: int) -> DDPGState:
    """Fresh networks (targets equal to the online ones) and optimiser states."""
    actor, critic = networks(cfg, action_size)
    k_actor, k_critic = jax.random.split(key)
    obs, act_ = jnp.zeros((1, obs_size)), jnp.zeros((1, action_size))
    actor_params = actor.init(k_actor, obs)
    critic_params = critic.init(k_critic, obs, act_)
    actor_opt, critic_opt = _optimizers(cfg)
    return DDPGState(actor_params=actor_params, critic_params=critic_params,
                     target_actor_params=actor_params, target_critic_params=critic_params,
                     actor_opt_state=actor_opt.init(actor_params),
                     critic_opt_state=critic_opt.init(critic_params),
                     step=jnp.zeros((), jnp.int32), cfg=cfg, action_size=action_size)


def critic_loss(critic_params: Params, batch: Transition, key: PRNGKey, *, cfg: DDPGConfig,
                action_size: int, target_actor_params: Params, target_critic_params: Params
                ) -> tuple[Array, Metrics]:
    """Mean squared TD error of ``Q`` against the target network's bootstrap.

    Args:
      critic_params: online critic (differentiated).
      batch: ``[B, ...]`` transitions.
      key: unused (DDPG targets are deterministic); kept for the common loss signature.

    Returns:
      ``(loss, {"q": mean Q, "target_q": mean y})``.
    """
    del key
    actor, critic = networks(cfg, action_size)
    next_a = actor.apply(target_actor_params, batch.next_obs)
    next_q = critic.apply(target_critic_params, batch.next_obs, next_a)
    # Termination stops the bootstrap; truncation does not (time limits are not terminal).
    y = cfg.reward_scale * batch.reward + cfg.discount * (1.0 - batch.terminated) * next_q
    y = jax.lax.stop_gradient(y)
    q = critic.apply(critic_params, batch.obs, batch.action)
    loss = jnp.mean((q - y) ** 2)
    return loss, {"q": jnp.mean(q), "target_q": jnp.mean(y)}


def actor_loss(actor_params: Params, batch: Transition, key: PRNGKey, *, cfg: DDPGConfig,
               action_size: int, critic_params: Params) -> tuple[Array, Metrics]:
    """Deterministic policy gradient loss ``-mean Q(s, mu(s))`` (critic held fixed)."""
    del key
    actor, critic = networks(cfg, action_size)
    a = actor.apply(actor_params, batch.obs)
    q = critic.apply(jax.lax.stop_gradient(critic_params), batch.obs, a)
    return -jnp.mean(q), {"policy_q": jnp.mean(q)}


def _gradient_step(state: DDPGState, batch: Transition, key: PRNGKey
                   ) -> tuple[DDPGState, Metrics]:
    cfg = state.cfg
    k_critic, k_actor = jax.random.split(key)
    actor_opt, critic_opt = _optimizers(cfg)

    c_loss_fn = functools.partial(critic_loss, cfg=cfg, action_size=state.action_size,
                                  target_actor_params=state.target_actor_params,
                                  target_critic_params=state.target_critic_params)
    (c_loss, c_aux), c_grads = jax.value_and_grad(c_loss_fn, has_aux=True)(
        state.critic_params, batch, k_critic)
    c_updates, critic_opt_state = critic_opt.update(c_grads, state.critic_opt_state,
                                                    state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, c_updates)

    a_loss_fn = functools.partial(actor_loss, cfg=cfg, action_size=state.action_size,
                                  critic_params=critic_params)
    (a_loss, a_aux), a_grads = jax.value_and_grad(a_loss_fn, has_aux=True)(
        state.actor_params, batch, k_actor)
    a_updates, actor_opt_state = actor_opt.update(a_grads, state.actor_opt_state,
                                                  state.actor_params)
    actor_params = optax.apply_updates(state.actor_params, a_updates)

    new_state = state.replace(
        actor_params=actor_params, critic_params=critic_params,
        target_actor_params=optax.incremental_update(actor_params, state.target_actor_params,
                                                     cfg.tau),
        target_critic_params=optax.incremental_update(critic_params,
                                                      state.target_critic_params, cfg.tau),
        actor_opt_state=actor_opt_state, critic_opt_state=critic_opt_state,
        step=state.step + 1)
    metrics = {"critic_loss": c_loss, "actor_loss": a_loss, **c_aux, **a_aux}
    return new_state, metrics


def update(state: DDPGState, batch: Transition, key: PRNGKey) -> tuple[DDPGState, Metrics]:
    """``G`` DDPG gradient steps in one ``lax.scan``.

    Args:
      state: current state.
      batch: ``[G, B, ...]`` transitions, one minibatch per gradient step.
      key: PRNG key (split into one subkey per step).

    Returns:
      ``(state, metrics)`` with metrics averaged over the ``G`` steps.
    """
    num_steps = jax.tree_util.tree_leaves(batch)[0].shape[0]
    keys = jax.random.split(key, num_steps)

    def body(s, xs):
        minibatch, k = xs
        return _gradient_step(s, minibatch, k)

    state, metrics = jax.lax.scan(body, state, (batch, keys))
    return state, jax.tree_util.tree_map(jnp.mean, metrics)


def act(state: DDPGState, obs: Array, key: PRNGKey, deterministic: bool = False) -> Array:
    """Action ``clip(mu(s) + N(0, exploration_noise^2), -1, 1)``; ``mu(s)`` if deterministic.

    Args:
      obs: ``[..., obs]``.

    Returns:
      ``[..., act]`` actions in ``[-1, 1]``.
    """
    actor, _ = networks(state.cfg, state.action_size)
    a = actor.apply(state.actor_params, obs)
    if deterministic:
        return a
    noise = state.cfg.exploration_noise * jax.random.normal(key, a.shape, a.dtype)
    return jnp.clip(a + noise, -1.0, 1.0)
