"""Device-resident ring buffers as pytrees (real and HVAT partitions).

A ``ReplayBuffer`` holds ``data``, a pytree whose leaves have a leading ``[capacity]`` axis,
plus ``insert_index`` and ``size`` as int32 device scalars: no host counters, so ``add`` and
``sample`` run inside ``jit`` / ``lax.scan`` and the buffer can be carried in a train state.

Slots are written from 0 upwards and wrap around, so the filled slots are always
``[0, size)``; ``sample`` draws uniformly from them and never returns an unwritten slot.
Both partitions use the same row type (``dexjax.types.Transition``); real rows carry
``conf = 1`` and HVAT rows the model confidence.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ReplayBuffer:
    """Ring buffer state.

    Attributes:
      data: pytree of ``[capacity, ...]`` arrays (zeros where unwritten).
      insert_index: ``[]`` int32 next slot to write.
      size: ``[]`` int32 number of filled slots, at most ``capacity``.
    """

    data: Any
    insert_index: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        """Static number of rows."""
        return jax.tree_util.tree_leaves(self.data)[0].shape[0]


def init(capacity: int, example: Any) -> ReplayBuffer:
    """Empty buffer of ``capacity`` rows shaped like ``example`` (one unbatched row pytree)."""
    if capacity < 1:
        raise ValueError(f"replay capacity must be >= 1, got {capacity}")
    data = jax.tree_util.tree_map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return ReplayBuffer(data=data, insert_index=jnp.zeros((), jnp.int32),
                        size=jnp.zeros((), jnp.int32))


def _leading(batch: Any) -> int:
    sizes = {x.shape[0] for x in jax.tree_util.tree_leaves(batch)}
    if len(sizes) != 1:
        raise ValueError(f"all leaves of a replay batch need the same leading size, got {sizes}")
    return sizes.pop()


def add(buffer: ReplayBuffer, batch: Any) -> ReplayBuffer:
    """Writes ``batch`` (leading ``[N]``, ``N`` static) at the insert index, wrapping around.

    The oldest rows are overwritten first, so the buffer always keeps the newest ``capacity``
    rows. Raises ``ValueError`` if ``N > capacity`` (rows would overwrite each other within
    one call) or if the batch's structure differs from the buffer's.
    """
    n, capacity = _leading(batch), buffer.capacity
    if n > capacity:
        raise ValueError(f"replay.add: batch of {n} rows exceeds the buffer capacity {capacity}")
    if jax.tree_util.tree_structure(batch) != jax.tree_util.tree_structure(buffer.data):
        raise ValueError("replay.add: batch structure differs from the buffer's rows")
    idx = (buffer.insert_index + jnp.arange(n, dtype=jnp.int32)) % capacity
    data = jax.tree_util.tree_map(
        lambda d, x: d.at[idx].set(x.astype(d.dtype), unique_indices=True), buffer.data, batch)
    return ReplayBuffer(data=data,
                        insert_index=((buffer.insert_index + n) % capacity).astype(jnp.int32),
                        size=jnp.minimum(buffer.size + n, capacity).astype(jnp.int32))


def sample(buffer: ReplayBuffer, key: jax.Array, n: int) -> Any:
    """``n`` rows drawn uniformly with replacement from the ``size`` filled slots.

    With ``size == 0`` every index is 0 and the rows are the buffer's zeros (a valid-shaped
    dummy batch); callers mask such batches (see ``sample_mixed``'s ``hvat_valid``).

    Returns:
      pytree of ``[n, ...]`` arrays.
    """
    idx = jax.random.randint(key, (n,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree_util.tree_map(lambda d: jnp.take(d, idx, axis=0), buffer.data)


def sample_mixed(real_buffer: ReplayBuffer, hvat_buffer: ReplayBuffer | None, key: jax.Array,
                 n: int, hvat_fraction: float):
    """Draws one minibatch split between the real and the HVAT partition.

    ``n_hvat = round(n * hvat_fraction)`` (static) rows come from the HVAT buffer and
    ``n - n_hvat`` from the real one.

    Returns:
      ``(real [n - n_hvat], hvat [n_hvat] or None, hvat_valid [])``: ``hvat`` is None when
      ``n_hvat == 0`` or ``hvat_buffer`` is None; ``hvat_valid`` is 1.0 if the HVAT buffer
      holds at least one row, else 0.0 (its rows are then zeros and must be masked; pass it to
      ``sac.update``).
    """
    if not 0.0 <= hvat_fraction <= 1.0:
        raise ValueError(f"hvat_fraction must be in [0, 1], got {hvat_fraction}")
    n_hvat = int(round(n * hvat_fraction)) if hvat_buffer is not None else 0
    key_real, key_hvat = jax.random.split(key)
    real = sample(real_buffer, key_real, n - n_hvat)
    if n_hvat == 0:
        return real, None, jnp.zeros((), jnp.float32)
    hvat = sample(hvat_buffer, key_hvat, n_hvat)
    return real, hvat, (hvat_buffer.size > 0).astype(jnp.float32)


def sample_sequences(buffer: ReplayBuffer, key: jax.Array, n: int, length: int,
                     stride: int) -> tuple[Any, jax.Array]:
    """``n`` windows of ``length`` consecutive transitions of one environment each.

    Rows are written ``stride`` (= the number of vectorised envs) at a time, so row ``i + k
    stride`` is the same environment ``k`` control steps after row ``i``. A window's start is
    drawn uniformly from the filled slots; its later rows wrap around the ring.

    Returns:
      ``(rows, valid)``: ``rows`` a pytree of ``[n, length, ...]`` arrays and ``valid [n,
      length]`` float32, 1.0 where the window is still one unbroken trajectory at that step:
      ``valid[:, 0] = 1`` and ``valid[:, k] = valid[:, k-1] * (s[:, k] == next_s[:, k-1])``
      bitwise. An episode end (auto-reset puts a fresh state in the next row while ``next_s``
      keeps the final one), the ring's write seam and unwritten slots all break that equality,
      so no index bookkeeping is needed. ``rows`` must have fields ``s`` and ``next_s``.
    """
    if length < 1 or stride < 1:
        raise ValueError(f"sample_sequences needs length >= 1 and stride >= 1, got length="
                         f"{length}, stride={stride}")
    start = jax.random.randint(key, (n,), 0, jnp.maximum(buffer.size, 1))
    idx = (start[:, None] + stride * jnp.arange(length)[None, :]) % buffer.capacity
    rows = jax.tree_util.tree_map(lambda d: jnp.take(d, idx, axis=0), buffer.data)
    return rows, window_mask(rows.s, rows.next_s)


def window_mask(s: jax.Array, next_s: jax.Array) -> jax.Array:
    """``valid [W, L]`` float32 of windows ``s, next_s [W, L, n]``: 1.0 while the window is
    one unbroken trajectory, ``valid[:, k] = valid[:, k-1] * (s[:, k] == next_s[:, k-1])``
    bitwise, ``valid[:, 0] = 1`` (see ``sample_sequences``)."""
    joined = jnp.all(s[:, 1:] == next_s[:, :-1], axis=-1).astype(jnp.float32)
    ones = jnp.ones(s.shape[:1] + (1,), jnp.float32)
    return jnp.cumprod(jnp.concatenate([ones, joined], 1), axis=1)
