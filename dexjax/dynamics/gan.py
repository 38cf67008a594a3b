"""GAN training of the dynamics ensemble (paper Section 2.1, eqs. 3-4; Table 2).

Generator ``Dyn_theta`` (normalised ``Δs``) and discriminator ``Disc_eps`` (a logit; ``D =
sigmoid(logit)``), both ``PolarNet``s, ES = 3 independent pairs trained in one vmapped step.

Losses (per ensemble member, on its own bootstrap minibatch):

* Generator, eq. 3: ``L_Dyn = mean[ χ log(1 - D(ŝ_{t+1})) ] + (1 - χ) mean ‖ε‖²/n`` with
  ``ŝ_{t+1} = s_t + Dyn(s_t, a_t)`` and ``ε = norm(s_{t+1} - s_t) - Dyn_norm(s_t, a_t)`` the
  error of the *normalised* ``Δs``. The paper writes ``‖·‖`` without saying which norm; we use
  the squared L2 norm averaged over dimensions (the MSE): it is smooth at 0 (a plain norm has
  a gradient of constant size, which keeps jittering around the optimum under Adam), it is
  the usual regression loss for learned dynamics, and on normalised ``Δs`` every state
  dimension weighs the same whatever its units. We keep the paper's saturating
  ``log(1 - D)`` form (minimised, it drives ``D(ŝ) -> 1``); its gradient is small while the
  discriminator confidently rejects ``ŝ``, but here the regression term carries the
  generator, so the adversarial term is a correction, not the main signal. χ = 0 (a static
  setting) removes the discriminator from the generator loss entirely: pure regression, the
  no-GAN ablation of Fig. 9.
* Discriminator: eq. 4 as printed feeds ``s_t`` as the real sample and asks to maximise; per
  DESIGN.md note 2 we implement the text instead: binary cross-entropy with real ``s_{t+1}``
  -> 1 and generated ``ŝ_{t+1}`` -> 0, ``L_Disc = -mean[log D(s_{t+1}) + log(1 - D(ŝ_{t+1}))]``,
  with ``ŝ`` under ``stop_gradient``. Inputs are next states normalised with the state part of
  the input statistics; the conditional variant (``DynamicsConfig.conditional_discriminator``)
  also sees the normalised ``(s_t, a_t)``.

Generator and discriminator step simultaneously (both gradients at the pre-step parameters).

Multi-step regression (``DynamicsConfig.rollout_steps = K > 1``, not in the paper): the batch
holds windows of ``K`` consecutive real transitions (``replay.sample_sequences``) and the
regression term of eq. 3 is averaged along the member's own open-loop rollout,
``ŝ_0 = s_0``, ``ŝ_{k+1} = ŝ_k + Dyn(ŝ_k, a_k)``, the error at step ``k`` being
``norm(s_{k+1} - ŝ_k) - Dyn_norm(ŝ_k, a_k)`` (so the error of ``ŝ_{k+1}`` in normalised-``Δs``
units), squared and divided by ``(k+1)²`` (per step of drift), differentiated through the whole
rollout and masked where a window crosses an episode end (``rollout_regression``).
``K = 1`` is eq. 3 exactly. The adversarial term, the discriminator, the normaliser and
``u_ref`` use the windows' first transitions. The planner rolls the model out ``H`` steps
open loop; a one-step fit leaves that drift untrained (issue 7's probe on the pointer).

Turn weighting (``DynamicsConfig.turn_weight = w != 1``, pointer with ``angle_prior``, not in
the paper): every regression mean above becomes a weighted mean, the transitions in which the
pointer turns by more than ``turn_threshold`` weighing ``w`` and the rest 1 (``turn_weights``);
``w`` may follow a schedule of the model updates (``turn_weight_at``: hold, then linear to
``turn_weight_final``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from dexjax.config import DynamicsConfig
from dexjax.dynamics.model import (
    DynamicsParams,
    Normalizer,
    decode_delta,
    encode_delta,
    member_delta_norm,
    normalise_input,
    normalise_state,
    uncertainty,
)
from dexjax.nets import PolarNet

Array = jax.Array

# u_ref: cumulative mean for the first 1/U_REF_RATE updates, then an EMA with this rate.
U_REF_RATE = 0.01

_TRACE_COUNT = [0]  # incremented each time ``_update`` is traced (tests: no retrace)


def trace_count() -> int:
    """How many times the update has been traced (compiled) in this process."""
    return _TRACE_COUNT[0]


@struct.dataclass
class DynamicsState:
    """Training state of the ensemble.

    Attributes:
      params: ``DynamicsParams`` (generators stacked ``[ES, ...]``, normaliser, ``u_ref``).
      disc: discriminator parameters stacked ``[ES, ...]``.
      gen_opt, disc_opt: AdamW states of generators and discriminators (stacked).
      step: ``[]`` int32 number of updates done.
      cfg: the static ``DynamicsConfig``.
      disc_def: the discriminator's ``PolarNet`` (static).
    """

    params: DynamicsParams
    disc: Any
    gen_opt: optax.OptState
    disc_opt: optax.OptState
    step: Array
    cfg: DynamicsConfig = struct.field(pytree_node=False)
    disc_def: PolarNet = struct.field(pytree_node=False)


def make_optimizers(cfg: DynamicsConfig) -> tuple[optax.GradientTransformation,
                                                  optax.GradientTransformation]:
    """The generator's and discriminator's optimisers (Table 2: AdamW, lr 1e-4, wd 1e-4)."""

    def tx():
        return optax.chain(optax.adamw(cfg.learning_rate, weight_decay=cfg.weight_decay))

    return tx(), tx()


def make_nets(cfg: DynamicsConfig, state_size: int) -> tuple[PolarNet, PolarNet]:
    """Generator (``out_size = n``) and discriminator (``out_size = 1``) definitions."""
    kw = dict(num_polar_layers=cfg.num_polar_layers, channels=cfg.polar_channels,
              hidden=cfg.hidden_size, num_mapping_layers=cfg.num_mapping_layers)
    return PolarNet(out_size=state_size, **kw), PolarNet(out_size=1, **kw)


def init(key: Array, cfg: DynamicsConfig, state_size: int, action_size: int,
         angle: tuple[int, int, int, float] | None = None) -> DynamicsState:
    """Initialises ES generator/discriminator pairs (independent keys) and their optimisers.
    ``angle``: ``DynamicsParams.angle`` (a hinge modelled with the kinematic prior), or None."""
    gen_def, disc_def = make_nets(cfg, state_size)
    k_gen, k_disc = jax.random.split(key)
    es = cfg.ensemble_size
    d_in = state_size + action_size
    d_disc = state_size + (d_in if cfg.conditional_discriminator else 0)
    gen = jax.vmap(lambda k: gen_def.init(k, jnp.zeros(d_in)))(jax.random.split(k_gen, es))
    disc = jax.vmap(lambda k: disc_def.init(k, jnp.zeros(d_disc)))(jax.random.split(k_disc, es))
    gen_tx, disc_tx = make_optimizers(cfg)
    params = DynamicsParams(gen=gen, norm=Normalizer.identity(state_size, action_size),
                            u_ref=jnp.zeros(()), gen_def=gen_def, state_size=state_size,
                            action_size=action_size, angle=angle)
    return DynamicsState(params=params, disc=disc, gen_opt=jax.vmap(gen_tx.init)(gen),
                         disc_opt=jax.vmap(disc_tx.init)(disc), step=jnp.zeros((), jnp.int32),
                         cfg=cfg, disc_def=disc_def)


# ------------------------------------------------------------------------------------ losses


def generator_objective(logit_fake: Array, dn_pred: Array, dn_true: Array, chi: float,
                        weight: Array | None = None) -> Array:
    """Eq. 3 from its pieces: ``χ mean log(1 - sigmoid(logit_fake)) + (1-χ) mean (dn_true -
    dn_pred)²``. ``logit_fake [B]`` (ignored when ``chi == 0``), ``dn_* [B, n]`` -> ``[]``.
    ``weight [B]`` (``turn_weights``) makes the regression mean a weighted mean over rows."""
    reg = _weighted_mean(jnp.mean((dn_true - dn_pred) ** 2, -1), weight)
    if chi == 0.0:  # static: the no-GAN ablation never touches the discriminator
        return reg
    adv = jnp.mean(jax.nn.log_sigmoid(-logit_fake))  # log(1 - D), stable
    return chi * adv + (1.0 - chi) * reg


def _weighted_mean(x: Array, weight: Array | None) -> Array:
    if weight is None:
        return jnp.mean(x)
    return jnp.sum(weight * x) / jnp.sum(weight)


def turn_weight_at(cfg: DynamicsConfig, step: Array | int | None = None) -> Array | float:
    """The turn weight after ``step`` model updates (``DynamicsState.step``, ``[]`` int):
    ``turn_weight`` until ``turn_weight_decay_begin``, then linear to ``turn_weight_final``
    over ``turn_weight_decay_steps`` updates, constant after (``optax.linear_schedule``).
    ``turn_weight`` itself when the schedule is off (``turn_weight_decay_steps == 0``) or
    ``step`` is None."""
    if cfg.turn_weight_decay_steps == 0 or step is None:
        return cfg.turn_weight
    return optax.linear_schedule(cfg.turn_weight, cfg.turn_weight_final,
                                 cfg.turn_weight_decay_steps, cfg.turn_weight_decay_begin)(step)


def turn_weights(angle: tuple[int, int, int, float] | None, cfg: DynamicsConfig, s: Array,
                 s1: Array, step: Array | int | None = None) -> Array | None:
    """Per-transition regression weights of ``DynamicsConfig.turn_weight``: ``[...]`` from
    ``s, s1 [..., n]``, ``turn_weight_at(cfg, step)`` where the hinge of ``angle`` turns by
    more than ``turn_threshold`` rad (``turn_signal``: ``|wrap(θ1 - θ)|``, or ``|wrap(θ1 - θ)
    - k v|`` for ``"kick"``), 1 elsewhere; None (eq. 3's plain mean) when the weight is 1
    throughout (``turn_weight == 1`` and no schedule) or without a hinge."""
    if angle is None or (cfg.turn_weight == 1.0 and cfg.turn_weight_decay_steps == 0):
        return None
    ic, _, iv, k = angle
    dth = encode_delta(angle, s, s1)[..., ic]  # the kick, wrap(θ1 - θ) - k v
    if cfg.turn_signal == "rotation":
        dth = dth + k * s[..., iv]
    turning = jnp.abs(dth) > cfg.turn_threshold
    return jax.lax.stop_gradient(jnp.where(turning, turn_weight_at(cfg, step), 1.0))


def discriminator_objective(logit_real: Array, logit_fake: Array) -> Array:
    """BCE (DESIGN.md note 2): ``-mean[log D(real) + log(1 - D(fake))]``.

    Shapes: ``[B]``, ``[B]`` -> ``[]``.
    """
    return -jnp.mean(jax.nn.log_sigmoid(logit_real) + jax.nn.log_sigmoid(-logit_fake))


def _disc_logit(disc_def: PolarNet, disc_p: Any, norm: Normalizer, s_next: Array, s: Array,
                a: Array, conditional: bool) -> Array:
    x = normalise_state(norm, s_next)
    if conditional:
        x = jnp.concatenate([x, normalise_input(norm, s, a)], -1)
    return disc_def.apply(disc_p, x)[..., 0]


def rollout_regression(gen_p: Any, norm: Normalizer, gen_def: PolarNet, s0: Array, a: Array,
                       s1: Array, valid: Array,
                       angle: tuple[int, int, int, float] | None = None,
                       weight: Array | None = None) -> Array:
    """Eq. 3's regression term along one member's open-loop rollout (module doc).

    ``s0 [B, n]`` the windows' first states, ``a [B, K, m]`` their actions, ``s1 [B, K, n]``
    the true next states, ``valid [B, K]`` the mask of ``replay.sample_sequences``. Returns
    ``[]``: the mean over valid ``(b, k)`` of ``mean_n (norm(s1_k - ŝ_k) - Dyn_norm(ŝ_k,
    a_k))² / (k + 1)²``, differentiable through ``ŝ``: the error of ``ŝ_{k+1}`` in
    normalised-``Δs`` units per step of drift, so a rollout that drifts steadily weighs every
    step alike (without the ``1/(k+1)²`` the last steps dominate, the more so in dimensions
    whose ``Δs`` varies little, e.g. the angle-prior residual). With ``K = 1`` it is the
    one-step term. ``weight [B, K]`` (``turn_weights`` of the real transitions) weighs each
    ``(b, k)`` in that mean beside the mask.
    """

    def step(s_hat, xs):
        a_k, s1_k = xs
        dn_pred = member_delta_norm(gen_def, gen_p, norm, s_hat, a_k)
        dn_true = (encode_delta(angle, s_hat, s1_k) - norm.out_mean) / norm.out_std
        err = jnp.mean((dn_true - dn_pred) ** 2, -1)
        return decode_delta(angle, s_hat, dn_pred * norm.out_std + norm.out_mean), err

    k = a.shape[1]
    # A broken window's later rows belong to another episode (or are unwritten): masked out,
    # and replaced by a finite state first, so not even a NaN there reaches the gradient.
    s1 = jnp.where(valid[..., None] > 0, s1, s0[:, None])
    _, err = jax.lax.scan(step, s0, (jnp.swapaxes(a, 0, 1), jnp.swapaxes(s1, 0, 1)))
    err = err / (jnp.arange(1.0, k + 1.0)[:, None] ** 2)  # per step of drift
    w = valid.T if weight is None else valid.T * weight.T  # [K, B]
    return jnp.sum(jnp.where(w > 0, err, 0.0) * w) / jnp.maximum(jnp.sum(w), 1.0)


def generator_loss(gen_p: Any, disc_p: Any, batch: tuple[Array, ...], norm: Normalizer,
                   gen_def: PolarNet, disc_def: PolarNet, cfg: DynamicsConfig,
                   angle: tuple[int, int, int, float] | None = None,
                   step: Array | int | None = None) -> tuple[Array, dict[str, Array]]:
    """Eq. 3 for one member. ``batch = (s [B, n], a [B, m], s_next [B, n])``, or windows
    ``(s [B, K, n], a [B, K, m], s_next [B, K, n], valid [B, K])`` for the multi-step
    regression (``rollout_regression``; the adversarial term on the first step); ``angle`` is
    ``DynamicsParams.angle`` (targets and ``s_hat`` through ``encode_delta`` /
    ``decode_delta``); ``step`` the model updates so far (``DynamicsState.step``, for the
    turn weight's schedule, ``turn_weight_at``).

    Returns ``(loss, aux)``; ``aux["s_hat"]`` is ``ŝ_{t+1} [B, n]`` (for the discriminator);
    ``aux["reg_loss"]`` the one-step regression term, ``aux["rollout_loss"]`` the multi-step
    one (equal to it for one-step batches).
    """
    s, a, s1 = batch[:3]
    windows = len(batch) == 4
    # the first transition of each window (the rows themselves for one-step batches)
    s, a0, s10 = (s[:, 0], a[:, 0], s1[:, 0]) if windows else (s, a, s1)
    dn_pred = member_delta_norm(gen_def, gen_p, norm, s, a0)
    dn_true = jax.lax.stop_gradient((encode_delta(angle, s, s10) - norm.out_mean) / norm.out_std)
    s_hat = decode_delta(angle, s, dn_pred * norm.out_std + norm.out_mean)
    if cfg.chi == 0.0:
        logit_fake = jnp.zeros(s.shape[0])
    else:
        logit_fake = _disc_logit(disc_def, disc_p, norm, s_hat, s, a0,
                                 cfg.conditional_discriminator)
    w0 = turn_weights(angle, cfg, s, s10, step)
    reg = _weighted_mean(jnp.mean((dn_true - dn_pred) ** 2, -1), w0)
    if windows:
        rollout = rollout_regression(gen_p, norm, gen_def, s, a, s1, batch[3], angle,
                                     turn_weights(angle, cfg, batch[0], s1, step))
        # eq. 3 with the rollout term in place of the one-step one
        loss = generator_objective(logit_fake, dn_pred, dn_true, cfg.chi, w0) + (
            1.0 - cfg.chi) * (rollout - reg)
    else:
        rollout = reg
        loss = generator_objective(logit_fake, dn_pred, dn_true, cfg.chi, w0)
    aux = {"reg_loss": reg, "rollout_loss": rollout, "s_hat": s_hat}
    return loss, aux


def discriminator_loss(disc_p: Any, s_hat: Array, batch: tuple[Array, Array, Array],
                       norm: Normalizer, disc_def: PolarNet, cfg: DynamicsConfig
                       ) -> tuple[Array, dict[str, Array]]:
    """BCE for one member: real ``s_next`` -> 1, generated ``s_hat`` (stop-gradient) -> 0."""
    s, a, s1 = batch
    s_hat = jax.lax.stop_gradient(s_hat)
    cond = cfg.conditional_discriminator
    l_real = _disc_logit(disc_def, disc_p, norm, s1, s, a, cond)
    l_fake = _disc_logit(disc_def, disc_p, norm, s_hat, s, a, cond)
    aux = {"d_real": jnp.mean(jax.nn.sigmoid(l_real)), "d_fake": jnp.mean(jax.nn.sigmoid(l_fake))}
    return discriminator_objective(l_real, l_fake), aux


# ------------------------------------------------------------------------------------ update


def _member_step(state: DynamicsState, norm: Normalizer, data: tuple[Array, ...],
                 gen_p, disc_p, gen_opt, disc_opt, key):
    """One GAN step of one member on its own bootstrap resample of ``data`` (rows or
    windows, see ``generator_loss``)."""
    cfg = state.cfg
    gen_def, disc_def = state.params.gen_def, state.disc_def
    gen_tx, disc_tx = make_optimizers(cfg)
    idx = jax.random.randint(key, (cfg.batch_size,), 0, data[0].shape[0])
    mb = tuple(x[idx] for x in data)
    (g_loss, g_aux), g_grad = jax.value_and_grad(generator_loss, has_aux=True)(
        gen_p, disc_p, mb, norm, gen_def, disc_def, cfg, state.params.angle, state.step)
    first = tuple(x[:, 0] for x in mb[:3]) if len(mb) == 4 else mb
    (d_loss, d_aux), d_grad = jax.value_and_grad(discriminator_loss, has_aux=True)(
        disc_p, g_aux["s_hat"], first, norm, disc_def, cfg)
    g_upd, gen_opt = gen_tx.update(g_grad, gen_opt, gen_p)
    d_upd, disc_opt = disc_tx.update(d_grad, disc_opt, disc_p)
    metrics = {"gen_loss": g_loss, "reg_loss": g_aux["reg_loss"],
               "rollout_loss": g_aux["rollout_loss"], "disc_loss": d_loss,
               "d_real": d_aux["d_real"], "d_fake": d_aux["d_fake"]}
    return (optax.apply_updates(gen_p, g_upd), optax.apply_updates(disc_p, d_upd), gen_opt,
            disc_opt, metrics)


@jax.jit
def _update(state: DynamicsState, s: Array, a: Array, s1: Array, key: Array,
            valid: Array | None = None):
    _TRACE_COUNT[0] += 1
    p = state.params
    data = (s, a, s1) if valid is None else (s, a, s1, valid)
    if valid is not None:  # windows: statistics and u_ref from the first transitions
        s, a, s1 = s[:, 0], a[:, 0], s1[:, 0]
    norm = p.norm.update(jnp.concatenate([s, a], -1), encode_delta(p.angle, s, s1))
    keys = jax.random.split(key, state.cfg.ensemble_size)
    step_fn = lambda *xs: _member_step(state, norm, data, *xs)  # noqa: E731
    gen, disc, gen_opt, disc_opt, m = jax.vmap(step_fn)(p.gen, state.disc, state.gen_opt,
                                                       state.disc_opt, keys)
    params = p.replace(gen=gen, norm=norm)
    # Reference uncertainty: running mean of the batch-mean eq. 21 uncertainty.
    u_batch = jnp.mean(jax.vmap(uncertainty, in_axes=(None, 0, 0))(params, s, a))
    step = state.step + 1
    w = jnp.maximum(1.0 / step.astype(jnp.float32), U_REF_RATE)
    params = params.replace(u_ref=p.u_ref + w * (u_batch - p.u_ref))
    metrics = {k: jnp.mean(v) for k, v in m.items()}
    metrics.update(uncertainty=u_batch, u_ref=params.u_ref)
    new = state.replace(params=params, disc=disc, gen_opt=gen_opt, disc_opt=disc_opt, step=step)
    return new, metrics


def update(state: DynamicsState, batch: Any, key: Array,
           valid: Array | None = None) -> tuple[DynamicsState, dict]:
    """One GAN step (generator AND discriminator) of every member, vmapped over members.

    Each member draws its own bootstrap resample (with replacement, ``cfg.batch_size`` rows) of
    ``batch`` with its own subkey of ``key``. The normaliser is first merged with the whole
    batch; ``u_ref`` is then updated from the new ensemble's uncertainty on the batch.
    Jitted; only the fields ``s [B, n]``, ``action [B, m]``, ``next_s [B, n]`` of ``batch``
    (e.g. a ``Transition``) are read, so any container type reuses the same compilation.

    With ``cfg.rollout_steps = K > 1`` the fields are windows ``[B, K, ...]`` and ``valid
    [B, K]`` their mask (both from ``replay.sample_sequences``): the multi-step regression of
    the module doc. ``ValueError`` if the shapes do not match ``K``.

    Returns:
      ``(state, metrics)``; metrics (member means): gen_loss, reg_loss, rollout_loss,
      disc_loss, d_real, d_fake, uncertainty, u_ref.
    """
    k = state.cfg.rollout_steps
    s, a, s1 = batch.s, batch.action, batch.next_s
    if k == 1:
        if valid is not None or s.ndim != 2:
            raise ValueError("dynamics.update: rollout_steps=1 takes rows s [B, n] and no "
                             f"valid mask, got s{tuple(s.shape)}, valid={valid is not None}")
        return _update(state, s, a, s1, key)
    if valid is None or s.ndim != 3 or s.shape[1] != k or valid.shape != s.shape[:2]:
        raise ValueError(f"dynamics.update: rollout_steps={k} takes windows s [B, {k}, n] and "
                         f"valid [B, {k}] (replay.sample_sequences), got s{tuple(s.shape)}, "
                         f"valid {None if valid is None else tuple(valid.shape)}")
    return _update(state, s, a, s1, key, valid)
