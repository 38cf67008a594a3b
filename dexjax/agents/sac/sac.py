"""Improved SAC (Section 2.5): state, init, fused multi-step update, acting.

SAC-v1 (Haarnoja et al. 2018) with twin critics, a value network and a Polyak-averaged target
value network, learning from real transitions and from planner-generated HVAT transitions
(critic weighted by model confidence, eq. 20; value target eq. 22). With no HVAT batch (or
``hvat_valid = 0``) the same code is the plain-SAC baseline.

Temperature (DESIGN.md note 3): the default is Table 1 read as SAC-v1, reward scale 10 and a
fixed temperature alpha = 1 (equivalently alpha = 0.1 on unscaled rewards), because that is the
paper's algorithm and it learned faster in our measurement: on the 1-D point-mass test of
``tests/test_sac.py`` (seed 0, 16 envs, 1600 env steps per chunk) reward scale 10 / alpha 1
reached an evaluation return of -2.19 after 12 chunks (clears -3 at chunk 10), SAC-v2 with
learned alpha on unscaled rewards -3.67 (best of 12, never clearing -3).
``learn_temperature=True`` switches to SAC-v2 tuning towards ``target_entropy`` (default
``-action_size``) for tasks where a fixed scale fits badly.

All four gradients of one step are taken at the step's starting parameters (the simultaneous
update of the SAC-v1 reference code), then applied; then the target V is moved by
``optax.incremental_update(value, target, tau)``.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from dexjax import normalizer
from dexjax.agents.sac import losses
from dexjax.agents.sac.networks import make_networks, sample_tanh_gaussian
from dexjax.config import SACConfig
from dexjax.types import Transition

OBS_CLIP = 10.0
"""Normalised observations are clipped to [-OBS_CLIP, OBS_CLIP] (guards the first updates,
when the running statistics rest on few samples)."""


class Optimizers(NamedTuple):
    actor: optax.GradientTransformation
    critic: optax.GradientTransformation
    value: optax.GradientTransformation
    alpha: optax.GradientTransformation


def make_optimizers(cfg: SACConfig) -> Optimizers:
    """The one place the optimisers are built: Adam at ``cfg.learning_rate`` (Table 1)."""
    adam = optax.adam(cfg.learning_rate)
    return Optimizers(actor=adam, critic=adam, value=adam, alpha=adam)


@struct.dataclass
class SACState:
    """Everything the SAC update reads and writes."""

    actor_params: dict
    critic_params: dict
    value_params: dict
    target_value_params: dict
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    value_opt_state: optax.OptState
    log_alpha: jax.Array
    alpha_opt_state: optax.OptState
    obs_stats: normalizer.RunningStats
    step: jax.Array
    cfg: SACConfig = struct.field(pytree_node=False)
    obs_size: int = struct.field(pytree_node=False)
    action_size: int = struct.field(pytree_node=False)


@struct.dataclass
class PolicyParams:
    """What acting needs: actor parameters and the observation normaliser."""

    actor_params: dict
    obs_stats: normalizer.RunningStats
    hidden_sizes: tuple = struct.field(pytree_node=False)
    action_size: int = struct.field(pytree_node=False)
    normalize_observations: bool = struct.field(pytree_node=False)


def init(key: jax.Array, cfg: SACConfig, obs_size: int, action_size: int) -> SACState:
    """Initial state: fresh networks, target V = V, alpha = ``cfg.init_temperature``."""
    nets = make_networks(cfg.hidden_sizes, action_size)
    opt = make_optimizers(cfg)
    k_actor, k_critic, k_value = jax.random.split(key, 3)
    obs = jnp.zeros((1, obs_size))
    act = jnp.zeros((1, action_size))
    actor_params = nets.actor_init(k_actor, obs)
    critic_params = nets.critic_init(k_critic, obs, act)
    value_params = nets.value_init(k_value, obs)
    log_alpha = jnp.asarray(math.log(cfg.init_temperature), jnp.float32)
    return SACState(
        actor_params=actor_params, critic_params=critic_params, value_params=value_params,
        target_value_params=value_params,
        actor_opt_state=opt.actor.init(actor_params),
        critic_opt_state=opt.critic.init(critic_params),
        value_opt_state=opt.value.init(value_params),
        log_alpha=log_alpha, alpha_opt_state=opt.alpha.init(log_alpha),
        obs_stats=normalizer.init((obs_size,)), step=jnp.zeros((), jnp.int32),
        cfg=cfg, obs_size=obs_size, action_size=action_size)


def _normalize(stats, obs, enabled: bool):
    return normalizer.normalize(stats, obs, max_abs_value=OBS_CLIP) if enabled else obs


def update_normalizer(state: SACState, obs_batch: jax.Array) -> SACState:
    """Merges ``obs_batch [B, obs]`` into the running observation statistics (no-op when
    ``cfg.normalize_observations`` is False)."""
    if not state.cfg.normalize_observations:
        return state
    return state.replace(obs_stats=normalizer.update(state.obs_stats, obs_batch))


def policy_params(state: SACState) -> PolicyParams:
    return PolicyParams(actor_params=state.actor_params, obs_stats=state.obs_stats,
                        hidden_sizes=tuple(state.cfg.hidden_sizes),
                        action_size=state.action_size,
                        normalize_observations=state.cfg.normalize_observations)


def policy_apply(params: PolicyParams, obs: jax.Array, key: jax.Array,
                 deterministic: bool = False) -> jax.Array:
    """Action ``[..., act]`` in [-1, 1] for ``obs [..., obs]`` (raw, unnormalised).

    Stochastic: a tanh-Gaussian sample; deterministic: ``tanh(mean)``.
    """
    nets = make_networks(params.hidden_sizes, params.action_size)
    x = _normalize(params.obs_stats, obs, params.normalize_observations)
    mean, log_std = nets.actor(params.actor_params, x)
    if deterministic:
        return jnp.tanh(mean)
    return sample_tanh_gaussian(mean, log_std, key)[0]


def act(state: SACState, obs: jax.Array, key: jax.Array, deterministic: bool = False):
    """``policy_apply(policy_params(state), obs, key, deterministic)``."""
    return policy_apply(policy_params(state), obs, key, deterministic)


def make_loss_batch(state: SACState, real: Transition, hvat: Transition | None,
                    hvat_valid) -> losses.LossBatch:
    """Concatenates real ``[B_r]`` and HVAT ``[B_h]`` rows, normalises observations and sets
    the per-row flags and weights (see ``losses`` for the combination rule). An HVAT row's
    mask is ``hvat_valid``, times ``conf >= cfg.confidence_threshold`` when that threshold is
    positive (a dropped row leaves every loss and its denominator)."""
    cfg = state.cfg
    norm = functools.partial(_normalize, state.obs_stats, enabled=cfg.normalize_observations)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    b_r = real.reward.shape[0]
    parts = [real] if hvat is None or hvat.reward.shape[0] == 0 else [real, hvat]
    cat = lambda f: jnp.concatenate([f32(f(p)) for p in parts], axis=0)  # noqa: E731
    ones_r = jnp.ones((b_r,), jnp.float32)
    if len(parts) == 2:
        b_h = hvat.reward.shape[0]
        conf = jnp.clip(f32(hvat.conf), 0.0, 1.0)
        valid = jnp.broadcast_to(f32(hvat_valid), (b_h,))
        if cfg.confidence_threshold > 0.0:
            valid = valid * (conf >= cfg.confidence_threshold)
        w_h = valid * (conf if cfg.confidence_weighting else 1.0)
        flag = jnp.concatenate([0.0 * ones_r, jnp.ones((b_h,), jnp.float32)])
        mask = jnp.concatenate([ones_r, valid])
        weight = jnp.concatenate([ones_r, w_h])
    else:
        flag, mask, weight = None, ones_r, ones_r
    return losses.LossBatch(obs=norm(cat(lambda p: p.obs)), action=cat(lambda p: p.action),
                            reward=cat(lambda p: p.reward),
                            next_obs=norm(cat(lambda p: p.next_obs)),
                            terminated=cat(lambda p: p.terminated), hvat=flag, mask=mask,
                            critic_weight=weight)


def _hvat_kept(batch: losses.LossBatch) -> jax.Array:
    """Share of the HVAT rows that enter the losses (mask > 0); 0 without HVAT rows."""
    if batch.hvat is None:
        return jnp.zeros(())
    return jnp.sum(batch.hvat * (batch.mask > 0)) / jnp.maximum(jnp.sum(batch.hvat), 1.0)


def imitation_weight(cfg: SACConfig, step) -> float | jax.Array:
    """The planner-imitation weight at SAC gradient step ``step`` (scalar): ``sac.hvat_imitation``,
    decayed linearly to 0 over ``sac.hvat_imitation_decay_steps`` when that is positive (a
    Python float, and the actor loss's static switch, when the weight is constant)."""
    if cfg.hvat_imitation == 0.0 or cfg.hvat_imitation_decay_steps == 0:
        return cfg.hvat_imitation
    return optax.linear_schedule(cfg.hvat_imitation, 0.0, cfg.hvat_imitation_decay_steps)(step)


def update_step(state: SACState, real: Transition, hvat: Transition | None, key: jax.Array,
                hvat_valid=1.0) -> tuple[SACState, dict]:
    """One gradient step on real ``[B_r]`` (+ HVAT ``[B_h]``) rows; used by ``update``'s scan
    and by callers that sample from the replay buffer inside their own scan."""
    cfg = state.cfg
    nets = make_networks(cfg.hidden_sizes, state.action_size)
    opt = make_optimizers(cfg)
    batch = make_loss_batch(state, real, hvat, hvat_valid)
    grad = lambda f: jax.value_and_grad(f, has_aux=True)  # noqa: E731

    (l_c, aux_c), g_c = grad(losses.critic_loss)(
        state.critic_params, batch, None, target_value_params=state.target_value_params,
        networks=nets, reward_scale=cfg.reward_scale, discount=cfg.discount)
    (l_a, aux_a), g_a = grad(losses.actor_loss)(
        state.actor_params, batch, key, critic_params=state.critic_params,
        log_alpha=state.log_alpha, networks=nets, imitation=imitation_weight(cfg, state.step),
        q_data=aux_c["q_data"] if cfg.hvat_imitation_q_filter else None)
    # One policy sample for the policy loss and the value target (SAC-v1 reference code);
    # Q(s, a') and Q(s, a_data) come from the two losses above (all at the pre-step params).
    targets = losses.PolicyTargets(q_pi=aux_a["q_pi"], log_pi=aux_a["log_pi"],
                                   q_data=aux_c["q_data"])
    (l_v, aux_v), g_v = grad(losses.value_loss)(
        state.value_params, batch, None, actor_params=state.actor_params,
        critic_params=state.critic_params, log_alpha=state.log_alpha, networks=nets,
        targets=targets, data_weight=cfg.hvat_value_mix)

    def apply(tx, g, opt_state, params):
        updates, opt_state = tx.update(g, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    critic_params, critic_os = apply(opt.critic, g_c, state.critic_opt_state, state.critic_params)
    value_params, value_os = apply(opt.value, g_v, state.value_opt_state, state.value_params)
    actor_params, actor_os = apply(opt.actor, g_a, state.actor_opt_state, state.actor_params)
    log_alpha, alpha_os = state.log_alpha, state.alpha_opt_state
    l_t = jnp.zeros(())
    if cfg.learn_temperature:
        target_entropy = (cfg.target_entropy if cfg.target_entropy is not None
                          else -float(state.action_size))
        (l_t, _), g_t = grad(losses.temperature_loss)(
            state.log_alpha, batch, None, log_pi=aux_a["log_pi"], target_entropy=target_entropy)
        log_alpha, alpha_os = apply(opt.alpha, g_t, alpha_os, log_alpha)
    target = optax.incremental_update(value_params, state.target_value_params, cfg.tau)

    new_state = state.replace(
        actor_params=actor_params, critic_params=critic_params, value_params=value_params,
        target_value_params=target, actor_opt_state=actor_os, critic_opt_state=critic_os,
        value_opt_state=value_os, log_alpha=log_alpha, alpha_opt_state=alpha_os,
        step=state.step + 1)
    metrics = {"critic_loss": l_c, "value_loss": l_v, "actor_loss": l_a,
               "temperature_loss": l_t, "alpha": jnp.exp(state.log_alpha),
               "entropy": aux_a["entropy"], "q1": aux_c["q1"], "q_target": aux_c["q_target"],
               "v": aux_v["v"], "imitation_gap": aux_a["imitation"],
               "hvat_valid": jnp.asarray(hvat_valid, jnp.float32).mean(),
               "hvat_kept": _hvat_kept(batch)}
    return new_state, metrics


def update(state: SACState, real_batch: Transition, hvat_batch: Transition | None,
           key: jax.Array, hvat_valid=1.0) -> tuple[SACState, dict]:
    """``G`` gradient steps in one ``lax.scan``.

    Args:
      state: SAC state.
      real_batch: Transition with leading ``[G, B_r]``.
      hvat_batch: Transition ``[G, B_h]`` or None (plain SAC).
      key: PRNG key, split into one subkey per step.
      hvat_valid: scalar or ``[G]``; multiplies every HVAT loss term (0 while the HVAT buffer
        is empty).

    Returns:
      ``(state, metrics)``, metrics averaged over the ``G`` steps.
    """
    g = real_batch.reward.shape[0]
    valid = jnp.broadcast_to(jnp.asarray(hvat_valid, jnp.float32), (g,))
    keys = jax.random.split(key, g)

    def body(s, xs):
        real, hvat, k, v = xs
        return update_step(s, real, hvat, k, v)

    state, metrics = jax.lax.scan(body, state, (real_batch, hvat_batch, keys, valid))
    return state, jax.tree_util.tree_map(jnp.mean, metrics)
