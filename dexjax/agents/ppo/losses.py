"""On-policy maths shared by PPO, A2C and vanilla policy gradient.

- ``gae``: generalised advantage estimation (Schulman et al. 2016) for one env, ``[T]``.
- ``surrogate_loss``: one loss for the three algorithms; the algorithm only changes settings:

  ===========  ============  ==========  =================  ===========
  algorithm    ratio clip    lambda      value baseline     epochs/mb
  ===========  ============  ==========  =================  ===========
  ``ppo``      clip_epsilon  gae_lambda  yes                cfg
  ``a2c``      none          gae_lambda  yes                1 / 1
  ``pg``       none          1           ``pg_baseline``    1 / 1
  ===========  ============  ==========  =================  ===========

  With no clip the surrogate ``ratio * A`` has the REINFORCE gradient ``grad log pi * A`` at
  the behaviour policy (ratio 1), which is where a single epoch evaluates it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dexjax.config import PPOConfig
from dexjax.types import Array


class GAEOutput(NamedTuple):
    """Advantages and value targets, each ``[T]`` (or ``[T, ...]``)."""

    advantages: Array
    returns: Array


def gae(rewards: Array, values: Array, next_values: Array, terminated: Array, truncated: Array,
        discount: float, lam: float) -> GAEOutput:
    """Generalised advantage estimates by a reverse ``lax.scan`` over time.

    ``delta_t = r_t + gamma * (1 - term_t) * V(s'_t) - V(s_t)`` and
    ``A_t = delta_t + gamma * lam * (1 - done_t) * A_{t+1}`` with ``done = term | trunc``.
    ``s'_t`` is the true next observation (the final one when the episode ended), so a
    truncated step bootstraps with the value of its final observation, a terminated step does
    not bootstrap, and no trace crosses an episode boundary. The last step bootstraps with
    ``next_values[-1]`` (the rollout cut is treated as a truncation).

    Args:
      rewards, values, next_values, terminated, truncated: ``[T, ...]`` (leading axis is time;
        trailing axes, e.g. envs, are carried elementwise).
      discount: gamma.
      lam: GAE lambda; 1 gives Monte-Carlo returns minus the baseline, 0 one-step TD.

    Returns:
      ``GAEOutput(advantages, returns = advantages + values)``.
    """
    term = terminated.astype(rewards.dtype)
    done = jnp.maximum(term, truncated.astype(rewards.dtype))
    deltas = rewards + discount * (1.0 - term) * next_values - values

    def body(next_adv, xs):
        delta, d = xs
        adv = delta + discount * lam * (1.0 - d) * next_adv
        return adv, adv

    _, adv = jax.lax.scan(body, jnp.zeros_like(deltas[0]), (deltas, done), reverse=True)
    return GAEOutput(advantages=adv, returns=adv + values)


def settings(cfg: PPOConfig) -> dict:
    """Static knobs of the one on-policy code path for ``cfg.algorithm`` (table above)."""
    ppo = cfg.algorithm == "ppo"
    baseline = cfg.algorithm != "pg" or cfg.pg_baseline
    return {
        "clip": cfg.clip_epsilon if ppo else None,
        "lam": 1.0 if cfg.algorithm == "pg" else cfg.gae_lambda,
        "baseline": baseline,
        "value_coef": cfg.value_coef if baseline else 0.0,
        "num_epochs": cfg.num_epochs if ppo else 1,
        "num_minibatches": cfg.num_minibatches if ppo else 1,
    }


def gaussian_log_prob(mean: Array, log_std: Array, x: Array) -> Array:
    """Log density of a diagonal Gaussian, summed over the last axis: ``[..., act] -> [...]``."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z ** 2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gaussian_entropy(log_std: Array) -> Array:
    """Entropy of a diagonal Gaussian, summed over the last axis."""
    return jnp.sum(log_std + 0.5 * (1.0 + jnp.log(2.0 * jnp.pi)), axis=-1)


def surrogate_loss(mean: Array, log_std: Array, value: Array, action: Array,
                   old_log_prob: Array, advantages: Array, returns: Array, *, clip: float | None,
                   value_coef: float, entropy_coef: float, normalize_advantages: bool
                   ) -> tuple[Array, dict]:
    """``L = L_pi + value_coef * L_V - entropy_coef * H`` on one minibatch ``[B, ...]``.

    ``L_pi = -mean min(rho A, clip(rho, 1-eps, 1+eps) A)`` with ``rho = pi(a|s) / pi_old(a|s)``
    (no clipping when ``clip is None``), ``L_V = 0.5 * mean (V(s) - R)^2`` with the returns
    ``R`` treated as constants, ``H`` the mean Gaussian entropy.

    Args:
      mean, log_std: ``[B, act]`` policy outputs; value ``[B]``.
      action: ``[B, act]`` sampled (unclipped) actions; old_log_prob, advantages, returns ``[B]``.

    Returns:
      ``(loss, aux)`` with the three terms, the approximate KL and the clip fraction.
    """
    adv = jax.lax.stop_gradient(advantages)
    if normalize_advantages:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    returns = jax.lax.stop_gradient(returns)
    log_prob = gaussian_log_prob(mean, log_std, action)
    log_ratio = log_prob - jax.lax.stop_gradient(old_log_prob)
    ratio = jnp.exp(log_ratio)
    surr = ratio * adv
    if clip is not None:
        surr = jnp.minimum(surr, jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * adv)
        clip_frac = jnp.mean((jnp.abs(ratio - 1.0) > clip).astype(ratio.dtype))
    else:
        clip_frac = jnp.zeros(())
    policy_loss = -jnp.mean(surr)
    value_loss = 0.5 * jnp.mean((value - returns) ** 2)
    entropy = jnp.mean(gaussian_entropy(log_std))
    loss = policy_loss + value_coef * value_loss - entropy_coef * entropy
    aux = {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy,
           "approx_kl": jnp.mean(ratio - 1.0 - log_ratio), "clip_fraction": clip_frac}
    return loss, aux
