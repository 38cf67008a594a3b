"""PPO / A2C / vanilla policy gradient: one on-policy agent, ``cfg.algorithm`` picks settings.

Policy: a diagonal Gaussian ``N(mu(s), exp(log_std)^2)`` with a state-independent, learned
``log_std``. It is a *clipped* Gaussian: ``act`` returns the raw (unclipped) sample together
with its exact log-density, the rollout stores that raw sample, and the environment receives
``env_action(action) = clip(action, -1, 1)``. Storing the raw sample keeps the probability
ratio of PPO exact (a clipped action has no density); the clip only happens at the env.

Value: a separate MLP ``V(s)`` (no shared torso). Both live in one params tree with one
optimiser (``clip_by_global_norm`` + Adam). See ``losses.py`` for the settings table.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from dexjax import normalizer
from dexjax.agents.ppo import losses
from dexjax.config import PPOConfig
from dexjax.nets import MLP
from dexjax.types import Array, Metrics, Params, PRNGKey


class ActorCritic(nn.Module):
    """``[..., obs] -> (mean [..., act], log_std [..., act], value [...])``."""

    hidden_sizes: tuple[int, ...]
    action_size: int
    init_log_std: float = -0.5

    @nn.compact
    def __call__(self, obs: Array) -> tuple[Array, Array, Array]:
        hidden = tuple(self.hidden_sizes)
        mean = MLP(hidden + (self.action_size,), activation=nn.tanh, name="policy")(obs)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std),
                             (self.action_size,))
        value = MLP(hidden + (1,), activation=nn.tanh, name="value")(obs)[..., 0]
        return mean, jnp.broadcast_to(log_std, mean.shape), value


@struct.dataclass
class Rollout:
    """``T`` steps of ``N`` envs, every leaf ``[T, N, ...]``.

    Attributes:
      obs: ``[T, N, obs]`` observation the action was taken in.
      action: ``[T, N, act]`` raw Gaussian sample (the env saw its clip to [-1, 1]).
      reward: ``[T, N]`` unscaled reward.
      terminated: ``[T, N]`` 1.0 where the step ended the episode in a terminal state.
      truncated: ``[T, N]`` 1.0 where the time limit cut the episode (bootstraps).
      log_prob: ``[T, N]`` log-density of ``action`` under the behaviour policy.
      value: ``[T, N]`` ``V(obs)`` under the behaviour params.
      next_obs: ``[T, N, obs]`` true next observation: the *final* observation where the
        episode ended (``info["final_obs"]``), not the reset one. Its value bootstraps
        truncated steps and the rollout's last step.
    """

    obs: Array
    action: Array
    reward: Array
    terminated: Array
    truncated: Array
    log_prob: Array
    value: Array
    next_obs: Array


def network(cfg: PPOConfig, action_size: int) -> ActorCritic:
    return ActorCritic(tuple(cfg.hidden_sizes), action_size, cfg.init_log_std)


def _optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    """The one optimiser of the on-policy agent, built in this one place."""
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                       optax.adam(cfg.learning_rate))


@struct.dataclass
class PPOState:
    """Params (policy + value + log_std), optimiser state, update counter, static config.

    ``obs_stats`` holds running observation statistics; they are applied only when
    ``cfg.normalize_observations`` (otherwise they are carried but unused).
    """

    params: Params
    opt_state: optax.OptState
    obs_stats: normalizer.RunningStats
    step: Array
    cfg: PPOConfig = struct.field(pytree_node=False)
    action_size: int = struct.field(pytree_node=False)


def init(key: PRNGKey, cfg: PPOConfig, obs_size: int, action_size: int) -> PPOState:
    params = network(cfg, action_size).init(key, jnp.zeros((1, obs_size)))
    return PPOState(params=params, opt_state=_optimizer(cfg).init(params),
                    obs_stats=normalizer.init(obs_size), step=jnp.zeros((), jnp.int32), cfg=cfg,
                    action_size=action_size)


def env_action(action: Array) -> Array:
    """What the environment receives: the raw Gaussian sample clipped to ``[-1, 1]``."""
    return jnp.clip(action, -1.0, 1.0)


def act(state: PPOState, obs: Array, key: PRNGKey, deterministic: bool = False
        ) -> tuple[Array, Array, Array]:
    """Samples the behaviour policy.

    Args:
      obs: ``[..., obs]``.
      deterministic: return the mean instead of a sample.

    Returns:
      ``(action [..., act] raw (unclipped; pass through env_action), log_prob [...],
      value [...])``.
    """
    mean, log_std, value = network(state.cfg, state.action_size).apply(
        state.params, _normalize(state, obs))
    if deterministic:
        action = mean
    else:
        action = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return action, losses.gaussian_log_prob(mean, log_std, action), value


def _normalize(state: PPOState, obs: Array) -> Array:
    if not state.cfg.normalize_observations:
        return obs
    return normalizer.normalize(state.obs_stats, obs, max_abs_value=10.0)


def loss(params: Params, batch: dict, key: PRNGKey, *, cfg: PPOConfig, action_size: int
         ) -> tuple[Array, Metrics]:
    """The on-policy loss of ``cfg.algorithm`` on a minibatch (``losses.surrogate_loss``).

    Args:
      batch: ``{"obs" [B, obs], "action" [B, act], "log_prob" [B], "advantages" [B],
        "returns" [B]}``.
      key: unused (the loss is deterministic); kept for the common signature.
    """
    del key
    st = losses.settings(cfg)
    mean, log_std, value = network(cfg, action_size).apply(params, batch["obs"])
    return losses.surrogate_loss(mean, log_std, value, batch["action"], batch["log_prob"],
                                 batch["advantages"], batch["returns"], clip=st["clip"],
                                 value_coef=st["value_coef"], entropy_coef=cfg.entropy_coef,
                                 normalize_advantages=cfg.normalize_advantages)


def advantages(state: PPOState, rollout: Rollout) -> losses.GAEOutput:
    """GAE (or Monte-Carlo returns for ``pg``) of a rollout, ``[T, N]`` each, no gradient.

    Values of ``next_obs`` come from the current params, which are the behaviour params
    when called at the start of ``update``. Without a baseline (``pg`` with
    ``pg_baseline=False``) all values are 0: pure discounted returns inside the rollout.
    """
    cfg, st = state.cfg, losses.settings(state.cfg)
    _, _, next_values = network(cfg, state.action_size).apply(
        state.params, _normalize(state, rollout.next_obs))
    values = rollout.value
    if not st["baseline"]:
        values, next_values = jnp.zeros_like(values), jnp.zeros_like(next_values)
    out = losses.gae(cfg.reward_scale * rollout.reward, values, next_values,
                     rollout.terminated, rollout.truncated, cfg.discount, st["lam"])
    return jax.tree_util.tree_map(jax.lax.stop_gradient, out)


def update(state: PPOState, rollout: Rollout, key: PRNGKey) -> tuple[PPOState, Metrics]:
    """Epochs of minibatch gradient steps on one rollout ``[T, N, ...]``.

    ``ppo``: ``num_epochs`` passes, each a fresh permutation of the ``T * N`` samples split
    into ``num_minibatches`` (a remainder is dropped); ``a2c`` / ``pg``: one step on all.

    Returns:
      ``(state, metrics)`` averaged over all gradient steps.
    """
    cfg, st = state.cfg, losses.settings(state.cfg)
    opt = _optimizer(cfg)
    gae_out = advantages(state, rollout)
    flat = {"obs": _normalize(state, rollout.obs), "action": rollout.action,
            "log_prob": rollout.log_prob,
            "advantages": gae_out.advantages, "returns": gae_out.returns}
    n = rollout.reward.shape[0] * rollout.reward.shape[1]
    flat = jax.tree_util.tree_map(lambda x: x.reshape((n,) + x.shape[2:]), flat)
    num_mb = st["num_minibatches"]
    mb_size = n // num_mb
    loss_fn = functools.partial(loss, cfg=cfg, action_size=state.action_size)
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def minibatch_step(carry, xs):
        params, opt_state = carry
        mb, k = xs
        (value, aux), grads = grad_fn(params, mb, k)
        updates, opt_state = opt.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), {"loss": value, **aux}

    def epoch(carry, k):
        k_perm, k_mb = jax.random.split(k)
        perm = jax.random.permutation(k_perm, n)[:num_mb * mb_size]
        mbs = jax.tree_util.tree_map(
            lambda x: x[perm].reshape((num_mb, mb_size) + x.shape[1:]), flat)
        return jax.lax.scan(minibatch_step, carry, (mbs, jax.random.split(k_mb, num_mb)))

    (params, opt_state), metrics = jax.lax.scan(
        epoch, (state.params, state.opt_state), jax.random.split(key, st["num_epochs"]))
    metrics = jax.tree_util.tree_map(jnp.mean, metrics)
    metrics["advantage_mean"] = jnp.mean(gae_out.advantages)
    metrics["return_mean"] = jnp.mean(gae_out.returns)
    obs_stats = state.obs_stats
    if cfg.normalize_observations:  # refreshed after the update: act and update saw the same
        obs_stats = normalizer.update(obs_stats, rollout.obs.reshape((n,) + rollout.obs.shape[2:]))
    return state.replace(params=params, opt_state=opt_state, obs_stats=obs_stats,
                         step=state.step + 1), metrics
