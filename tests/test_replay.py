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


def test_sample_sequences_windows_and_mask():
    # Two envs written together (stride 2) for t = 0..6 into 12 slots, so t = 6 overwrites
    # t = 0; env 0 ends its episode at t = 2 (auto-reset: next row starts a new episode, s =
    # 500 + t). A window is valid up to step k iff its rows are one env's consecutive steps of
    # one episode: the oracle reads (env, episode, t) off the row ids, not the s == next_s test.
    def s_of(e, t):
        return 100.0 * e + t if (e == 1 or t <= 2) else 500.0 + t

    ident = {}
    buf = replay.init(12, _example())
    for t in range(7):
        s = jnp.array([[s_of(0, t)], [s_of(1, t)]])
        nxt = jnp.array([[s_of(0, t) + 1.0], [s_of(1, t) + 1.0]])  # final state when t == 2
        for e in range(2):
            ident[float(s[e, 0])] = (e, 0 if e == 1 or t <= 2 else 1, t)
        buf = replay.add(buf, _rows(0, 2).replace(s=s, next_s=nxt))
    rows, valid = jax.jit(replay.sample_sequences, static_argnums=(2, 3, 4))(
        buf, jax.random.key(0), 400, 3, 2)
    assert rows.s.shape == (400, 3, 1) and rows.action.shape == (400, 3, 1)
    assert valid.shape == (400, 3) and valid.dtype == jnp.float32
    starts = set()
    for s_w, v in zip(np.asarray(rows.s[..., 0]), np.asarray(valid)):
        starts.add(s_w[0])
        ids = [ident[x] for x in s_w]
        want = [1.0]
        for k in range(1, 3):
            same = ids[k][:2] == ids[k - 1][:2] and ids[k][2] == ids[k - 1][2] + 1
            want.append(want[-1] * float(same))
        np.testing.assert_array_equal(v, want, err_msg=str(ids))
    assert len(starts) == 12  # every filled slot starts some window
    # at the seam (t = 6 then the oldest surviving row, t = 1) and after env 0's episode end
    # the windows break; env 1 runs unbroken from t = 1 to t = 6
    assert 0.0 < float(valid[:, 2].mean()) < 1.0
    with pytest.raises(ValueError, match="length >= 1"):
        replay.sample_sequences(buf, jax.random.key(0), 4, 0, 2)
