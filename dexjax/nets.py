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
class TanhGaussianActor(nn.Module):
    """ActorNet of SAC (eq. 27): obs ``[..., obs]`` -> ``(mean, log_std)``, each ``[..., act]``.

    The action is ``tanh(mean + exp(log_std) * eps)``; sampling and the log-density with the
    tanh correction live in ``dexjax.agents.sac.networks``. ``log_std`` is clipped to
    ``[log_std_min, log_std_max]`` so the Gaussian never collapses or explodes.
    """

    action_size: int
    hidden_sizes: Sequence[int] = (256, 256)
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        h = MLP(tuple(self.hidden_sizes), activate_final=True, name="torso")(obs)
        mean = nn.Dense(self.action_size, name="mean")(h)
        log_std = nn.Dense(self.action_size, name="log_std")(h)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


class TwinQNetwork(nn.Module):
    """CriticNet (twin Q): ``(obs [..., obs], action [..., act])`` -> ``[..., 2]``."""

    hidden_sizes: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        qs = [MLP(tuple(self.hidden_sizes) + (1,), name=f"q{i}")(x)[..., 0] for i in range(2)]
        return jnp.stack(qs, axis=-1)


class ValueNetwork(nn.Module):
    """ValueNet / TargetValueNet: obs ``[..., obs]`` -> ``[...]``."""

    hidden_sizes: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return MLP(tuple(self.hidden_sizes) + (1,), name="v")(obs)[..., 0]



# ---------------------------------------------------------------- polar layers (dynamics)

# Section 2.1: the polarity convolution is "initialized to a normal distribution with a mean
# of 0 and variance of sqrt(1/8)". We take the text literally: variance sqrt(1/8) ~= 0.354,
# i.e. stddev (1/8)**(1/4) ~= 0.595 (the other reading, stddev sqrt(1/8), is ~0.354).
POLAR_INIT_STDDEV = (1.0 / 8.0) ** 0.25


class PolarBlock(nn.Module):
    """One polar micro-block of Dyn_theta / Disc_eps (paper Section 2.1, Fig. 3; Table 2).

    A kernel-1, stride-1 1-D convolution over the element axis with ``channels`` output
    channels and one input channel gives every element ``x_i`` its own "polarity" features
    ``w_c * x_i + b_c`` (weights shared across elements). A kernel-1 conv over a
    one-channel signal is exactly a Dense(channels) on a trailing singleton axis, which is how
    it is written here (same maths, no conv batching rules). Then flatten, Dense + ReLU.

    Input ``[..., d]`` -> polarity ``[..., d, channels]`` -> flat ``[..., d * channels]``
    -> output ``[..., hidden]``.
    """

    channels: int = 16
    hidden: int = 256

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        init = nn.initializers.normal(stddev=POLAR_INIT_STDDEV)
        p = nn.Dense(self.channels, kernel_init=init, name="conv")(x[..., None])
        p = p.reshape(*x.shape[:-1], x.shape[-1] * self.channels)
        return nn.relu(nn.Dense(self.hidden, name="dense")(p))


class PolarNet(nn.Module):
    """``num_polar_layers`` PolarBlocks, then ``num_mapping_layers`` Dense layers (ReLU between,
    last linear) to ``out_size`` (paper Section 2.1 and note 7 of DESIGN.md).

    Used for the generator (``out_size = n``, predicts normalised ``Δs``) and the discriminator
    (``out_size = 1``, a logit; the caller applies the sigmoid). Input ``[..., d]`` -> output
    ``[..., out_size]``.
    """

    out_size: int
    num_polar_layers: int = 2
    channels: int = 16
    hidden: int = 256
    num_mapping_layers: int = 3

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i in range(self.num_polar_layers):
            x = PolarBlock(self.channels, self.hidden, name=f"polar_{i}")(x)
        sizes = [self.hidden] * (self.num_mapping_layers - 1) + [self.out_size]
        return MLP(sizes, name="mapping")(x)
