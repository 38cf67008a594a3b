"""Analytic cost derivatives (eqs. 14, 15 corrected, 17, 18) against autodiff (DESIGN.md note 1)."""

import jax
import jax.numpy as jnp
import numpy as np

from dexjax.planner import costs


def _autodiff(fn, x, alpha):
    g = jax.vmap(jax.grad(lambda v: fn(v, alpha)))(x)
    h = jax.vmap(jax.grad(jax.grad(lambda v: fn(v, alpha))))(x)
    return g, h


def test_smooth_distance_derivatives_match_autodiff():
    with jax.enable_x64(True):
        e = jnp.linspace(-3.0, 3.0, 61)
        for alpha in (0.2, 0.5):
            g, h = _autodiff(costs.smooth_distance, e, alpha)
            np.testing.assert_allclose(costs.smooth_distance_grad(e, alpha), g, rtol=1e-12)
            np.testing.assert_allclose(costs.smooth_distance_hess(e, alpha), h, rtol=1e-12)
            # jax.hessian of the summed elementwise loss is diagonal with the same entries.
            H = jax.hessian(lambda v: jnp.sum(costs.smooth_distance(v, alpha)))(e[:5])
            np.testing.assert_allclose(H, jnp.diag(costs.smooth_distance_hess(e[:5], alpha)),
                                       atol=1e-12)


def test_eq15_as_printed_is_wrong():
    """Eq. 15 as printed, (e^2+a^2)^(-1/2) - e (e^2+a^2)^(-3/2), is not the second derivative of
    eq. 13: the last factor should be e^2, not e. It only agrees at e = 0 and e = 1."""
    with jax.enable_x64(True):
        e = jnp.array([-1.0, -0.1, 0.3, 0.5, 2.0])
        _, h = _autodiff(costs.smooth_distance, e, 0.2)
        printed = costs.smooth_distance_hess_as_printed(e, 0.2)
        assert np.all(np.abs(printed - h) > 1e-2 * np.abs(h))
        assert float(costs.smooth_distance_hess_as_printed(jnp.array(0.5), 0.2)) < 0.0  # concave!
        both = jnp.array([0.0, 1.0])
        _, h2 = _autodiff(costs.smooth_distance, both, 0.2)
        np.testing.assert_allclose(costs.smooth_distance_hess_as_printed(both, 0.2), h2,
                                   rtol=1e-12)


def test_u_shaped_derivatives_match_autodiff():
    with jax.enable_x64(True):
        a = jnp.linspace(-1.5, 1.5, 31)
        for alpha in (0.3, 1.0):
            g, h = _autodiff(costs.u_shaped, a, alpha)
            np.testing.assert_allclose(costs.u_shaped_grad(a, alpha), g, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(costs.u_shaped_hess(a, alpha), h, rtol=1e-12)


def test_cost_values():
    np.testing.assert_allclose(costs.smooth_distance(jnp.array([0.0, 10.0]), 0.2),
                               [0.0, np.sqrt(100.04) - 0.2], rtol=1e-6)
    np.testing.assert_allclose(costs.u_shaped(jnp.array([0.0, 0.3]), 0.3),
                               [0.0, 0.09 * (np.cosh(1.0) - 1.0)], rtol=1e-6)
