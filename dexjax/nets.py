"""flax.linen network modules shared by the agents and the dynamics model.

Owners: the SAC section (MLP, actor, critics, value) and the dynamics section (polar layers)
are edited independently; keep each in its own part of the file.
"""

from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class MLP(nn.Module):
    """Dense layers with an activation between them; the last layer is linear.

    Input ``[..., d_in]`` -> output ``[..., layer_sizes[-1]]``.
    """

    layer_sizes: Sequence[int]
    activation: Callable[[jax.Array], jax.Array] = nn.relu
    kernel_init: Callable = nn.initializers.lecun_uniform()
    activate_final: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, size in enumerate(self.layer_sizes):
            x = nn.Dense(size, kernel_init=self.kernel_init, name=f"dense_{i}")(x)
            if i < len(self.layer_sizes) - 1 or self.activate_final:
                x = self.activation(x)
        return x


# ---------------------------------------------------------------- SAC networks (agents/sac)


# ---------------------------------------------------------------- polar layers (dynamics)
