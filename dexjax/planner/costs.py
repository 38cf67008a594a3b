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
