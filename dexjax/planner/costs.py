"""Task costs of the planner and the reward (Section 2.3, eqs. 13-18).

Both the environment reward (``-cost``) and the planner use these functions. The solver
itself differentiates them with autodiff; the analytic derivatives below (eqs. 14, 15
corrected, 17, 18) exist to be tested against it (DESIGN.md note 1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def smooth_distance(e: jax.Array, alpha_s: float = 0.2) -> jax.Array:
    """Eq. 13, elementwise: ``l_s(e) = sqrt(e^2 + alpha_s^2) - alpha_s``.

    Args:
      e: ``[...]`` error ``s - s_goal``.
      alpha_s: smoothness (paper: 0.2).
    Returns:
      ``[...]`` loss, >= 0, zero at ``e = 0``, ~|e| far from it.
    """
    return jnp.sqrt(e**2 + alpha_s**2) - alpha_s


def u_shaped(a: jax.Array, alpha_a: float = 0.3) -> jax.Array:
    """Eq. 16, elementwise: ``l_a(a) = alpha_a^2 (cosh(a / alpha_a) - 1)``.

    Args:
      a: ``[...]`` control input, allowed range [-1, 1].
      alpha_a: U-shape coefficient (paper: 0.3).
    Returns:
      ``[...]`` loss, zero at ``a = 0``, growing exponentially past the allowed range.
    """
    return alpha_a**2 * (jnp.cosh(a / alpha_a) - 1.0)


# ---------------------------------------------------------------------- analytic derivatives
# The solver never calls these (it uses jax.grad / jax.hessian); tests/test_costs.py checks
# them against autodiff, elementwise.


def smooth_distance_grad(e: jax.Array, alpha_s: float = 0.2) -> jax.Array:
    """Eq. 14, elementwise: ``dl_s/de = e / sqrt(e^2 + alpha_s^2)`` (correct as printed)."""
    return e / jnp.sqrt(e**2 + alpha_s**2)


def smooth_distance_hess(e: jax.Array, alpha_s: float = 0.2) -> jax.Array:
    """Eq. 15 corrected (DESIGN.md note 1): ``d2l_s/de2 = alpha_s^2 (e^2 + alpha_s^2)^(-3/2)``.

    Always positive, so the smooth distance is convex; it peaks at ``1 / alpha_s`` at ``e = 0``.
    """
    return alpha_s**2 * (e**2 + alpha_s**2) ** -1.5


def smooth_distance_hess_as_printed(e: jax.Array, alpha_s: float = 0.2) -> jax.Array:
    """Eq. 15 exactly as printed: ``(e^2 + alpha_s^2)^(-1/2) - e (e^2 + alpha_s^2)^(-3/2)``.

    Wrong: the second term should be ``e^2 (e^2 + alpha_s^2)^(-3/2)`` (the quotient rule on
    eq. 14), which simplifies to :func:`smooth_distance_hess`. Kept only so a test can show the
    mismatch: it is not even symmetric in ``e`` (at ``e = -0.1, alpha_s = 0.2`` it gives 13.4
    against the true 3.58) and it is negative for ``e^2 - e + alpha_s^2 < 0`` (0.04 < e < 0.96
    at alpha_s = 0.2), which would make a Newton step go uphill.
    """
    r2 = e**2 + alpha_s**2
    return r2**-0.5 - e * r2**-1.5


def u_shaped_grad(a: jax.Array, alpha_a: float = 0.3) -> jax.Array:
    """Eq. 17, elementwise: ``dl_a/da = alpha_a sinh(a / alpha_a)`` (correct as printed)."""
    return alpha_a * jnp.sinh(a / alpha_a)


def u_shaped_hess(a: jax.Array, alpha_a: float = 0.3) -> jax.Array:
    """Eq. 18, elementwise: ``d2l_a/da2 = cosh(a / alpha_a)`` (correct as printed, >= 1)."""
    return jnp.cosh(a / alpha_a)
