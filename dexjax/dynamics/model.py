"""The learned dynamics model: normaliser, ensemble prediction, uncertainty and confidence.

Model (paper eqs. 1-2, Section 2.1): ``s_{t+1} ≈ s_t + Dyn_theta(s_t, a_t)``. The generator
``Dyn_theta`` is a ``PolarNet`` that maps the normalised input ``[s, a]`` to the normalised
``Δs``; ``predict`` de-normalises. All functions here take ONE example (``s [n]``, ``a [m]``);
vmap at the call site.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dexjax.nets import FoldedPolarNet, PolarNet, fold_polar_net

Array = jax.Array

# Floor on the normaliser's standard deviation: a state dimension that never moves in the data
# would otherwise be divided by 0.
STD_EPS = 1e-4
# Guards 1/u in the confidence rule.
CONF_EPS = 1e-12


@struct.dataclass
class Normalizer:
    """Running mean / variance of the generator's input ``[s, a]`` and target ``Δs``.

    Merged batch by batch with Chan's parallel update (exact for the union of all batches).
    Before the first batch the statistics are the identity (mean 0, var 1).

    Attributes:
      count: ``[]`` samples seen.
      in_mean, in_var: ``[n + m]`` statistics of ``[s, a]``.
      out_mean, out_var: ``[n]`` statistics of ``Δs = s_{t+1} - s_t``.
    """

    count: Array
    in_mean: Array
    in_var: Array
    out_mean: Array
    out_var: Array

    @classmethod
    def identity(cls, state_size: int, action_size: int) -> "Normalizer":
        d = state_size + action_size
        return cls(count=jnp.zeros(()), in_mean=jnp.zeros(d), in_var=jnp.ones(d),
                   out_mean=jnp.zeros(state_size), out_var=jnp.ones(state_size))

    def update(self, x: Array, ds: Array) -> "Normalizer":
        """Merges a batch ``x [B, n+m]``, ``ds [B, n]`` into the running statistics."""
        nb = jnp.asarray(x.shape[0], jnp.float32)
        n = self.count + nb

        def merge(mean, var, batch):
            bm, bv = jnp.mean(batch, 0), jnp.var(batch, 0)
            delta = bm - mean
            new_mean = mean + delta * nb / n
            new_var = (self.count * var + nb * bv + delta**2 * self.count * nb / n) / n
            return new_mean, new_var

        in_mean, in_var = merge(self.in_mean, self.in_var, x)
        out_mean, out_var = merge(self.out_mean, self.out_var, ds)
        return Normalizer(n, in_mean, in_var, out_mean, out_var)

    @property
    def in_std(self) -> Array:
        return jnp.sqrt(self.in_var + STD_EPS**2)

    @property
    def out_std(self) -> Array:
        return jnp.sqrt(self.out_var + STD_EPS**2)


@struct.dataclass
class DynamicsParams:
    """Everything ``predict`` needs: the planner's ``dyn_params``.

    Attributes:
      gen: generator parameters, every leaf stacked ``[ES, ...]``.
      norm: the shared ``Normalizer``.
      u_ref: ``[]`` reference uncertainty for ``confidence`` (running mean of the eq. 21
        uncertainty on training batches; 0 before the first update).
      gen_def: the generator's ``PolarNet`` definition (static); a ``FoldedPolarNet`` after
        ``fold`` (evaluation only).
      state_size, action_size: ``n`` and ``m`` (static).
      angle: ``(i_cos, i_sin, i_vel, k)`` or None (static): a hinge in the state as
        ``(cos θ, sin θ, v)`` with angular velocity ``k v`` per control step, modelled with the
        kinematic prior of ``encode_delta`` (``DynamicsConfig.angle_prior``); None = eq. 2.
    """

    gen: Any
    norm: Normalizer
    u_ref: Array
    gen_def: PolarNet | FoldedPolarNet = struct.field(pytree_node=False)
    state_size: int = struct.field(pytree_node=False)
    action_size: int = struct.field(pytree_node=False)
    angle: tuple[int, int, int, float] | None = struct.field(pytree_node=False, default=None)


def fold(params: DynamicsParams) -> DynamicsParams:
    """The same model with every member's polar blocks pre-folded (``nets.fold_polar_net``):
    ``predict`` / ``confidence`` / ... of the result equal those of ``params`` up to float
    rounding, at ~1/C of the polar layers' cost a call (C = 16 channels), the fold paid once
    here. For evaluation with fixed parameters (HVAT planning, MPC); train the unfolded
    ``params``. Folding folded params returns them unchanged.
    """
    if isinstance(params.gen_def, FoldedPolarNet):
        return params
    nets = []

    def one(g):
        net, folded = fold_polar_net(params.gen_def, g)
        nets.append(net)
        return folded

    gen = jax.vmap(one)(params.gen)
    return params.replace(gen=gen, gen_def=nets[0])


def _wrap(x: Array) -> Array:
    return jnp.arctan2(jnp.sin(x), jnp.cos(x))


def encode_delta(angle: tuple[int, int, int, float] | None, s: Array, s1: Array) -> Array:
    """The generator's target ``y [..., n]`` for the transition ``s -> s1`` (``[..., n]``).

    Without ``angle``: ``y = s1 - s``, eq. 2's ``Δs``. With ``angle = (ic, is, iv, k)`` the
    hinge's entries change meaning: ``y[ic]`` is the rotation beyond the constant-velocity
    step, ``wrap(θ1 - θ) - k v`` (``θ = atan2(s[is], s[ic])``, ``v = s[iv]``), ``y[is] = 0``
    (unused), and ``y[iv] = s1[iv] - s[iv]`` as before. A free-spinning or resting hinge then
    has ``y ≈ 0``, where plain ``Δcos, Δsin`` are products of angle and velocity that a small
    network fits poorly (issue 7's probe: worse than predicting no change on the pointer).
    """
    y = s1 - s
    if angle is None:
        return y
    ic, is_, iv, k = angle
    th, th1 = jnp.arctan2(s[..., is_], s[..., ic]), jnp.arctan2(s1[..., is_], s1[..., ic])
    y = y.at[..., ic].set(_wrap(th1 - th) - k * s[..., iv])
    return y.at[..., is_].set(0.0)


def decode_delta(angle: tuple[int, int, int, float] | None, s: Array, y: Array) -> Array:
    """Inverse of ``encode_delta``: the next state ``[..., n]`` from ``s`` and ``y``. With
    ``angle`` the hinge's next ``(cos, sin)`` lie on the unit circle by construction."""
    s1 = s + y
    if angle is None:
        return s1
    ic, is_, iv, k = angle
    th1 = jnp.arctan2(s[..., is_], s[..., ic]) + k * s[..., iv] + y[..., ic]
    return s1.at[..., ic].set(jnp.cos(th1)).at[..., is_].set(jnp.sin(th1))


def normalise_input(norm: Normalizer, s: Array, a: Array) -> Array:
    """``[..., n]``, ``[..., m]`` -> normalised ``[..., n + m]``."""
    return (jnp.concatenate([s, a], -1) - norm.in_mean) / norm.in_std


def normalise_state(norm: Normalizer, s: Array) -> Array:
    """Normalises a (next) state with the state part of the input statistics (discriminator
    input)."""
    n = s.shape[-1]
    return (s - norm.in_mean[:n]) / norm.in_std[:n]


def member_delta_norm(gen_def: PolarNet, gen_member: Any, norm: Normalizer, s: Array,
                      a: Array) -> Array:
    """One member's normalised ``Δs``: ``[..., n]``."""
    return gen_def.apply(gen_member, normalise_input(norm, s, a))


def member_delta(gen_def: PolarNet, gen_member: Any, norm: Normalizer, s: Array,
                 a: Array) -> Array:
    """One member's de-normalised ``Δs = Dyn_theta(s, a)``: ``[..., n]``."""
    return member_delta_norm(gen_def, gen_member, norm, s, a) * norm.out_std + norm.out_mean


def member_deltas(params: DynamicsParams, s: Array, a: Array) -> Array:
    """``Δs`` of every member (``encode_delta``'s ``y`` with ``params.angle``): ``s [n]``,
    ``a [m]`` -> ``[ES, n]``."""
    f = lambda g: member_delta(params.gen_def, g, params.norm, s, a)  # noqa: E731
    return jax.vmap(f)(params.gen)


def predict_members(params: DynamicsParams, s: Array, a: Array) -> Array:
    """Per-member next states ``s + Δs_i`` (``decode_delta`` with ``params.angle``):
    ``s [n]``, ``a [m]`` -> ``[ES, n]``."""
    return decode_delta(params.angle, s, member_deltas(params, s, a))


def predict(params: DynamicsParams, s: Array, a: Array) -> Array:
    """Ensemble-mean next state ``s + mean_i Δs_i`` (eq. 2): ``s [n]``, ``a [m]`` -> ``[n]``.

    This is the planner's ``dynamics_fn(dyn_params, x, u)``; differentiable in ``s`` and ``a``.
    With ``params.angle`` the members' mean ``y`` is decoded by ``decode_delta``.
    """
    return decode_delta(params.angle, s, jnp.mean(member_deltas(params, s, a), 0))


def uncertainty(params: DynamicsParams, s: Array, a: Array) -> Array:
    """Eq. 21 EUCTN: variance across the ES members of ``Δs`` (population variance, ``/ES``
    as printed), averaged over the ``n`` state dimensions, in the data's own units.
    ``s [n]``, ``a [m]`` -> ``[]``."""
    return jnp.mean(jnp.var(member_deltas(params, s, a), axis=0))


def confidence_from_uncertainty(u: Array, u_ref: Array, scale: float = 1.0) -> Array:
    """``conf = clip(scale * u_ref / (u + 1e-12), 0, 1)`` (see ``confidence``)."""
    return jnp.clip(scale * u_ref / (u + CONF_EPS), 0.0, 1.0)


def confidence(params: DynamicsParams, s: Array, a: Array, scale: float = 1.0) -> Array:
    """Model confidence in [0, 1]: eq. 20's ``conf = 1 / EUCTN``, normalised and clipped.

    Rule: ``conf = clip(scale * u_ref / (u + 1e-12), 0, 1)`` with ``u = uncertainty(s, a)``
    (eq. 21) and ``u_ref = params.u_ref`` the running mean of the batch-mean uncertainty on the
    training batches (updated by ``update``: cumulative mean for the first 100 updates, then an
    exponential average with rate 0.01, so it tracks the ensemble as it converges). So a
    state-action pair the ensemble agrees on at least as well as on typical training data gets
    confidence 1, and confidence falls as ``u_ref / u`` off the data. ``scale`` is
    ``DynamicsConfig.confidence_scale``. Before the first update ``u_ref = 0`` and every
    confidence is 0 (an untrained model is trusted nowhere). ``s [n]``, ``a [m]`` -> ``[]``.
    """
    return confidence_from_uncertainty(uncertainty(params, s, a), params.u_ref, scale)
