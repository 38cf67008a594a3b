"""Short- and long-span prediction errors (paper Section 3.1, eqs. 31-33, Fig. 9).

Both follow eq. 31/32 literally: ``δ = mean( Σ_{i=0}^{T-1} |s_{i+1} - ŝ_{i+1}| )``: the absolute
error vector summed over the T steps, then averaged over the ``n`` state dimensions (and, in
the batched versions, the caller averages over trajectories). Note eq. 31's misprint
``ŝ = s - Dyn``: the model is ``s + Dyn`` (eq. 2), used here.

The ``*_fn`` forms take any one-step predictor ``step_fn(s [n], a [m]) -> s' [n]``, so an
exact model can be injected (tests); the others bind ``predict(params, ·, ·)``.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from dexjax.dynamics.model import DynamicsParams, predict

Array = jax.Array
StepFn = Callable[[Array, Array], Array]


def short_span_error_fn(step_fn: StepFn, S: Array, A: Array) -> Array:
    """Eq. 31, teacher forced: ``ŝ_{i+1} = step_fn(s_i, a_i)`` from the logged ``s_i``.

    Args:
      step_fn: one-step predictor ``(s [n], a [m]) -> [n]``.
      S: ``[T+1, n]`` logged states. A: ``[T, m]`` logged actions.

    Returns:
      ``[]`` the error summed over time, averaged over state dimensions.
    """
    S_hat = jax.vmap(step_fn)(S[:-1], A)
    return jnp.mean(jnp.sum(jnp.abs(S[1:] - S_hat), 0))


def long_span_error_fn(step_fn: StepFn, S: Array, A: Array) -> Array:
    """Eqs. 32-33, open loop: ``ŝ_0 = s_0``, ``ŝ_{i+1} = step_fn(ŝ_i, a_i)`` (eq. 33's
    ``s_i + Dyn(ŝ_i, a_i)`` is read as ``ŝ_i + Dyn(ŝ_i, a_i)``, as its second line says).

    Args / returns as ``short_span_error_fn``.
    """

    def body(s_hat, a):
        nxt = step_fn(s_hat, a)
        return nxt, nxt

    _, S_hat = jax.lax.scan(body, S[0], A)
    return jnp.mean(jnp.sum(jnp.abs(S[1:] - S_hat), 0))


def long_span_rollout(params: DynamicsParams, s0: Array, A: Array) -> Array:
    """Open-loop model rollout ``[T+1, n]`` from ``s0 [n]`` along ``A [T, m]`` (Fig. 9b)."""

    def body(s, a):
        nxt = predict(params, s, a)
        return nxt, nxt

    _, S_hat = jax.lax.scan(body, s0, A)
    return jnp.concatenate([s0[None], S_hat], 0)


def short_span_error(params: DynamicsParams, S: Array, A: Array) -> Array:
    """Eq. 31 for the ensemble-mean model: ``S [T+1, n]``, ``A [T, m]`` -> ``[]``."""
    return short_span_error_fn(lambda s, a: predict(params, s, a), S, A)


def long_span_error(params: DynamicsParams, S: Array, A: Array) -> Array:
    """Eqs. 32-33 for the ensemble-mean model: ``S [T+1, n]``, ``A [T, m]`` -> ``[]``."""
    return long_span_error_fn(lambda s, a: predict(params, s, a), S, A)


# Batched over N trajectories: ``S [N, T+1, n]``, ``A [N, T, m]`` -> ``[N]``.
short_span_errors = jax.jit(jax.vmap(short_span_error, in_axes=(None, 0, 0)))
long_span_errors = jax.jit(jax.vmap(long_span_error, in_axes=(None, 0, 0)))
