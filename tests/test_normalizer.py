"""Running mean/std: parallel Welford merge against numpy over the whole stream."""

import jax
import jax.numpy as jnp
import numpy as np

from dexjax import normalizer


def test_merge_matches_numpy_over_stream():
    rng = np.random.default_rng(0)
    chunks = [rng.normal(3.0, 2.0, size=(n, 4)).astype(np.float32) for n in (1, 7, 32, 5)]
    stats = normalizer.init(4)
    upd = jax.jit(normalizer.update)
    for c in chunks:
        stats = upd(stats, c)
    allx = np.concatenate(chunks)
    np.testing.assert_allclose(stats.count, len(allx))
    np.testing.assert_allclose(stats.mean, allx.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats.var, allx.var(0), rtol=1e-4)


def test_identity_before_data_and_roundtrip():
    stats = normalizer.init((2, 3))
    x = jnp.arange(6.0).reshape(2, 3)
    np.testing.assert_allclose(normalizer.normalize(stats, x), x, rtol=1e-5)
    stats = normalizer.update(stats, jnp.stack([x, 2 * x, -x]))
    y = normalizer.normalize(stats, x)
    np.testing.assert_allclose(normalizer.denormalize(stats, y), x, rtol=1e-5, atol=1e-5)


def test_weights_mask_rows_and_constant_feature():
    stats = normalizer.init(2)
    batch = jnp.array([[1.0, 5.0], [3.0, 5.0], [100.0, 5.0]])
    stats = normalizer.update(stats, batch, weights=jnp.array([1.0, 1.0, 0.0]))
    np.testing.assert_allclose(stats.mean, [2.0, 5.0])
    np.testing.assert_allclose(stats.var, [1.0, 0.0])
    # Constant feature: var 0 -> 0 at the mean, no NaN.
    assert np.all(np.isfinite(normalizer.normalize(stats, batch)))
    np.testing.assert_allclose(normalizer.normalize(stats, batch)[:, 1], 0.0)
