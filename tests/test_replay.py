"""Device ring buffers: wrap-around, never an unwritten slot, HVAT fraction, jit / no retrace."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dexjax import replay
from dexjax.types import Transition


def _rows(start, n, obs=3):
    ids = jnp.arange(start, start + n, dtype=jnp.float32)
    z = jnp.zeros((n,))
    return Transition(obs=jnp.tile(ids[:, None], (1, obs)), action=ids[:, None], reward=ids,
                      next_obs=jnp.tile(ids[:, None] + 1, (1, obs)), terminated=z, truncated=z,
                      s=ids[:, None], next_s=ids[:, None], goal=z[:, None], conf=jnp.ones((n,)))


def _example():
    return jax.tree_util.tree_map(lambda x: x[0], _rows(0, 1))


def test_wraparound_keeps_newest():
    buf = replay.init(10, _example())
    add = jax.jit(replay.add)
    start = 1  # ids start at 1 so an unwritten (zero) row is recognisable
    for n in (4, 4, 4, 4):  # 16 rows into 10 slots
        buf = add(buf, _rows(start, n))
        start += n
    assert int(buf.size) == 10 and int(buf.insert_index) == 16 % 10
    np.testing.assert_array_equal(np.sort(np.asarray(buf.data.reward)), np.arange(7, 17))
    # Ids 7..16 are the newest capacity rows; row 16 sits at slot (16-1) % 10 = 5.
    assert float(buf.data.reward[5]) == 16.0


def test_batch_larger_than_capacity_raises():
    buf = replay.init(4, _example())
    with pytest.raises(ValueError, match="exceeds the buffer capacity"):
        replay.add(buf, _rows(1, 5))


def test_never_samples_unwritten_slot_and_empty_gives_zeros():
    buf = replay.init(100, _example())
    empty = replay.sample(buf, jax.random.PRNGKey(0), 8)
    np.testing.assert_array_equal(empty.reward, 0.0)
    buf = replay.add(buf, _rows(1, 3))  # slots 0..2 filled with ids 1..3
    got = replay.sample(buf, jax.random.PRNGKey(1), 2000)
    vals = np.unique(np.asarray(got.reward))
    np.testing.assert_array_equal(vals, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(got.next_obs[:, 0], got.reward + 1)  # rows stay aligned


def test_mixed_fraction_and_validity():
    real = replay.add(replay.init(50, _example()), _rows(1, 20))
    hvat = replay.init(50, _example())
    fn = jax.jit(replay.sample_mixed, static_argnums=(3, 4))
    r, h, valid = fn(real, hvat, jax.random.PRNGKey(0), 64, 0.25)
    assert r.reward.shape == (48,) and h.reward.shape == (16,)
    assert float(valid) == 0.0
    hvat = replay.add(hvat, _rows(1000, 5))
    r, h, valid = fn(real, hvat, jax.random.PRNGKey(1), 64, 0.25)
    assert float(valid) == 1.0
    assert np.all(np.asarray(h.reward) >= 1000) and np.all(np.asarray(r.reward) < 1000)
    r, h, valid = replay.sample_mixed(real, hvat, jax.random.PRNGKey(2), 64, 0.0)
    assert h is None and r.reward.shape == (64,) and float(valid) == 0.0


def test_jit_no_retrace():
    traces = []

    def step(buf, batch, key):
        traces.append(1)
        buf = replay.add(buf, batch)
        return buf, replay.sample(buf, key, 4)

    f = jax.jit(step)
    buf = replay.init(8, _example())
    for i in range(3):
        buf, _ = f(buf, _rows(1 + 3 * i, 3), jax.random.PRNGKey(i))
    assert len(traces) == 1
    assert int(buf.size) == 8 and int(buf.insert_index) == 9 % 8
