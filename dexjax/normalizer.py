"""Running mean / standard deviation of a stream of arrays, as pure functions on a pytree.

Statistics are merged batch by batch with the parallel form of Welford's algorithm (Chan,
Golub & LeVeque 1979): for the running ``(n_a, mean_a, M2_a)`` and a batch ``(n_b, mean_b,
M2_b)``::

    n     = n_a + n_b
    delta = mean_b - mean_a
    mean  = mean_a + delta * n_b / n
    M2    = M2_a + M2_b + delta**2 * n_a * n_b / n

which is exact (up to rounding) and stays stable for long streams, unlike summing ``x`` and
``x**2``. Nothing is stored on the host, so ``update`` runs under ``jit`` / ``lax.scan``.

Generic: any feature shape (``init(shape)``); a batch has one extra leading axis ``[B, *shape]``.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RunningStats:
    """Running moments of features of shape ``shape``.

    Attributes:
      count: ``[]`` float32 number of samples seen (float so huge streams do not overflow).
      mean: ``[*shape]`` running mean.
      m2: ``[*shape]`` running sum of squared deviations from the mean.
    """

    count: jax.Array
    mean: jax.Array
    m2: jax.Array

    @property
    def var(self) -> jax.Array:
        """Population variance ``M2 / n``; 1 before any sample arrives (identity normaliser)."""
        return jnp.where(self.count > 0, self.m2 / jnp.maximum(self.count, 1.0), 1.0)

    @property
    def std(self) -> jax.Array:
        return jnp.sqrt(self.var)


def init(shape: Sequence[int] | int, dtype=jnp.float32) -> RunningStats:
    """Empty statistics for features of shape ``shape`` (normalize is the identity until then)."""
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    return RunningStats(count=jnp.zeros((), jnp.float32), mean=jnp.zeros(shape, dtype),
                        m2=jnp.zeros(shape, dtype))


def update(stats: RunningStats, batch: jax.Array, weights: jax.Array | None = None
           ) -> RunningStats:
    """Merges a batch ``[B, *shape]`` into ``stats`` (parallel Welford).

    Args:
      stats: running statistics.
      batch: ``[B, *shape]`` samples.
      weights: optional ``[B]`` 0/1 mask (e.g. to skip padded rows); a row of weight 0 is ignored.

    Returns:
      The merged statistics; an all-zero-weight batch leaves them unchanged.
    """
    batch = jnp.asarray(batch, stats.mean.dtype)
    if weights is None:
        weights = jnp.ones(batch.shape[:1], stats.mean.dtype)
    w = weights.reshape(weights.shape + (1,) * (batch.ndim - 1)).astype(stats.mean.dtype)
    n_b = jnp.sum(weights).astype(jnp.float32)
    safe_nb = jnp.maximum(n_b, 1.0)
    mean_b = jnp.sum(w * batch, axis=0) / safe_nb
    m2_b = jnp.sum(w * (batch - mean_b) ** 2, axis=0)
    n = stats.count + n_b
    safe_n = jnp.maximum(n, 1.0)
    delta = mean_b - stats.mean
    mean = stats.mean + delta * (n_b / safe_n)
    m2 = stats.m2 + m2_b + delta ** 2 * (stats.count * n_b / safe_n)
    return RunningStats(count=n, mean=mean, m2=m2)


def normalize(stats: RunningStats, x: jax.Array, std_eps: float = 1e-6,
              max_abs_value: float | None = None) -> jax.Array:
    """``(x - mean) / sqrt(var + std_eps)``; ``x`` is ``[..., *shape]``.

    Constant features (var 0) map to 0 at the mean. ``max_abs_value`` optionally clips the
    result to ``[-max_abs_value, max_abs_value]``.
    """
    y = (x - stats.mean) / jnp.sqrt(stats.var + std_eps)
    if max_abs_value is not None:
        y = jnp.clip(y, -max_abs_value, max_abs_value)
    return y


def denormalize(stats: RunningStats, y: jax.Array, std_eps: float = 1e-6) -> jax.Array:
    """Inverse of ``normalize`` (without clipping): ``y * sqrt(var + std_eps) + mean``."""
    return y * jnp.sqrt(stats.var + std_eps) + stats.mean
