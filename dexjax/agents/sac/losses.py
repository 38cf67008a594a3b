"""Losses of the improved SAC (Section 2.5, eqs. 19-28) as pure functions.

Every loss is ``(params, batch, key, **context) -> (loss, aux)``: ``params`` are the
parameters being differentiated, ``context`` the (static or non-differentiated) rest.
Targets sit under ``jax.lax.stop_gradient``.

One ``LossBatch`` carries real and HVAT rows concatenated, with per-row flags. **Combination
rule** (one weighted mean over the concatenated batch)::

    J = sum_i w_i * l_i / sum_i m_i,     m_i = 1 (real) or hvat_valid (HVAT)

where ``l_i`` is the per-sample loss and ``w_i = m_i`` except in the critic on HVAT rows,
``w_i = m_i * conf_i`` (eq. 20). This equals the sum of the real and the HVAT means weighted
by their batch shares ``B_r / B`` and ``B_h / B``. Consequences: with ``conf = 1`` on every HVAT
row eq. 20 is exactly the plain critic loss on the concatenated batch; ``conf = 0`` removes that
sample's gradient but not its place in the denominator (``sum(w * err^2) / B``, as written in
eq. 20's expectation); ``hvat_valid = 0`` (empty HVAT buffer) removes the HVAT rows entirely
and the loss is the plain-SAC loss on the real rows alone.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dexjax.agents.sac.networks import Networks, sample_tanh_gaussian

sg = jax.lax.stop_gradient


class LossBatch(NamedTuple):
    """Real + HVAT rows, observations already normalised. All leading ``[B]``.

    Attributes:
      obs, next_obs: ``[B, o]``; action: ``[B, a]``; reward, terminated: ``[B]``.
      hvat: ``[B]`` 1.0 on HVAT rows (selects eq. 22's value target), 0.0 on real rows; None
        when the batch has no HVAT rows (plain SAC: ``Q(s, a_data)`` is then never computed).
      mask: ``[B]`` 1.0 on real rows, ``hvat_valid`` on HVAT rows (0 on the rows that
        ``sac.confidence_threshold`` drops, see ``sac.make_loss_batch``).
      critic_weight: ``[B]`` ``mask * conf`` on HVAT rows when confidence weighting is on,
        else ``mask`` (eq. 20).
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    hvat: jax.Array
    mask: jax.Array
    critic_weight: jax.Array


def _weighted_mean(w: jax.Array, x: jax.Array, mask: jax.Array) -> jax.Array:
    return jnp.sum(w * x) / jnp.maximum(jnp.sum(mask), 1.0)


def critic_loss(critic_params, batch: LossBatch, key, *, target_value_params,
                networks: Networks, reward_scale: float, discount: float):
    """Twin-Q critic loss, eqs. 19 (real) and 20 (HVAT, weighted by ``conf``).

    ``Q_hat = reward_scale * r + discount * (1 - terminated) * V_target(s')`` (SAC-v1; truncated
    rows bootstrap, terminated ones do not). Per sample ``l = 1/2 (Q1 - Q_hat)^2 +
    1/2 (Q2 - Q_hat)^2``, combined with ``critic_weight`` (module docstring).
    """
    del key
    v_next = networks.value(target_value_params, batch.next_obs)
    q_hat = sg(reward_scale * batch.reward + discount * (1.0 - batch.terminated) * v_next)
    q = networks.critic(critic_params, batch.obs, batch.action)  # [B, 2]
    err2 = jnp.sum(0.5 * (q - q_hat[:, None]) ** 2, axis=-1)
    loss = _weighted_mean(batch.critic_weight, err2, batch.mask)
    # q_data: min Q(s, a_data) [B], eq. 22's second term, reused by the value loss.
    return loss, {"q1": jnp.mean(q[:, 0]), "q_target": jnp.mean(q_hat),
                  "q_data": sg(jnp.min(q, axis=-1))}


class PolicyTargets(NamedTuple):
    """What the value target needs, already computed by the other losses of the same step
    (all ``[B]``, stop-gradient): ``q_pi = min Q(s, a')`` and ``log_pi = log pi(a'|s)`` for
    the actor loss's sample ``a' ~ pi`` (its aux ``q_pi`` / ``log_pi``), ``q_data =
    min Q(s, a_data)`` (the critic loss's aux ``q_data``; unused without HVAT rows)."""

    q_pi: jax.Array
    log_pi: jax.Array
    q_data: jax.Array | None


def value_loss(value_params, batch: LossBatch, key, *, actor_params, critic_params,
               log_alpha, networks: Networks, targets: PolicyTargets | None = None,
               data_weight: float = 0.5):
    """Value loss: SAC-v1 target on real rows, eq. 22 on HVAT rows.

    Real: ``V_hat = min Q(s, a') - alpha log pi(a'|s)``, ``a' ~ pi``;
    HVAT: ``V_hat = (1 - w) min Q(s, a') + w min Q(s, a_hvat) - alpha log pi(a'|s)`` with
    ``w = data_weight``: 0.5 is eq. 22 (the paper), 0 the plain SAC-v1 target on HVAT rows too.
    ``l = 1/2 (V(s) - V_hat)^2``.

    ``targets``: the actor loss's sample and the critic loss's ``Q(s, a_data)`` of the same
    step (``update_step``: one policy sample serves the value target and the policy loss, as
    in the SAC-v1 reference implementation, and no network is run twice on the same input);
    None samples ``a'`` here with ``key`` (same value as passing the actor loss's outputs
    for that key).
    """
    alpha = jnp.exp(log_alpha)
    if targets is None:
        mean, log_std = networks.actor(actor_params, batch.obs)
        a_pi, log_pi = sample_tanh_gaussian(mean, log_std, key)
        q_pi = jnp.min(networks.critic(critic_params, batch.obs, a_pi), axis=-1)
        q_data = None if batch.hvat is None else jnp.min(
            networks.critic(critic_params, batch.obs, batch.action), axis=-1)
    else:
        q_pi, log_pi, q_data = targets
    if batch.hvat is None:
        q_mix = q_pi
    else:
        q_mix = jnp.where(batch.hvat > 0, (1.0 - data_weight) * q_pi + data_weight * q_data,
                          q_pi)
    v_hat = sg(q_mix - alpha * log_pi)
    v = networks.value(value_params, batch.obs)
    loss = _weighted_mean(batch.mask, 0.5 * (v - v_hat) ** 2, batch.mask)
    return loss, {"v": jnp.mean(v), "v_target": jnp.mean(v_hat)}


def actor_loss(actor_params, batch: LossBatch, key, *, critic_params, log_alpha,
               networks: Networks, imitation: float = 0.0, q_data: jax.Array | None = None):
    """Actor loss, eq. 28 with temperature: ``alpha log pi(a|s) - min Q(s, a)``, ``a`` from the
    reparameterised eq. 27, over the states of real and HVAT rows.

    ``imitation = lambda > 0`` (``sac.hvat_imitation``; an extension, not in the paper) adds on
    each HVAT row ``lambda * sg(mean|Q|) * w_i * ||tanh(mean(s)) - a_hvat||^2`` with ``w_i``
    the row's ``critic_weight`` (confidence times mask), combined by the module's rule: the
    actor is pulled towards the planner's action where the model is trusted. ``mean|Q|``
    (over the masked rows, stop-gradient) makes ``lambda`` free of the reward scale, as in
    TD3+BC (Fujimoto & Gu 2021). No HVAT rows, or ``lambda = 0`` (a Python number): eq. 28
    exactly; a traced ``lambda`` (``sac.hvat_imitation_decay_steps``) keeps the term, times it.
    ``q_data = min Q(s, a_hvat) [B]`` (the critic loss's aux; ``sac.hvat_imitation_q_filter``)
    turns on the Q-filter of Nair et al. (2018): a row is imitated only where the critic rates
    the planner's action above the policy's sample, ``q_data > min Q(s, a')``, so the pull
    fades where the policy has overtaken the plans.

    Returns aux ``log_pi`` and ``q_pi = min Q(s, a)`` ``[B]`` (stop-gradient) for the
    temperature and value losses, and ``imitation``, the mean squared action gap on the
    HVAT rows (0 without them).
    """
    alpha = sg(jnp.exp(log_alpha))
    mean, log_std = networks.actor(actor_params, batch.obs)
    a, log_pi = sample_tanh_gaussian(mean, log_std, key)
    q = jnp.min(networks.critic(critic_params, batch.obs, a), axis=-1)
    loss = _weighted_mean(batch.mask, alpha * log_pi - q, batch.mask)
    gap = jnp.zeros(())
    if batch.hvat is not None and not (isinstance(imitation, (int, float)) and imitation == 0):
        d2 = jnp.sum((jnp.tanh(mean) - batch.action) ** 2, axis=-1)  # [B]
        q_scale = sg(_weighted_mean(batch.mask, jnp.abs(q), batch.mask))
        w_hvat = batch.hvat * batch.critic_weight  # 0 on real rows
        if q_data is not None:
            w_hvat = w_hvat * (sg(q_data) > sg(q))
        loss = loss + imitation * q_scale * _weighted_mean(w_hvat, d2, batch.mask)
        kept = batch.hvat * batch.mask
        gap = sg(_weighted_mean(kept, d2, kept))
    entropy = -_weighted_mean(batch.mask, log_pi, batch.mask)
    return loss, {"entropy": entropy, "log_pi": sg(log_pi), "q_pi": sg(q), "imitation": gap}


def temperature_loss(log_alpha, batch: LossBatch, key, *, log_pi, target_entropy: float):
    """SAC-v2 temperature loss ``-alpha * (log pi + target_entropy)`` (``log_pi`` fixed):
    alpha grows while the policy's entropy is below the target."""
    del key
    alpha = jnp.exp(log_alpha)
    loss = _weighted_mean(batch.mask, -alpha * sg(log_pi + target_entropy), batch.mask)
    return loss, {"alpha": alpha}
