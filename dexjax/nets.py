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
    """CriticNet (twin Q): ``(obs [..., obs], action [..., act])`` -> ``[..., 2]``.

    The two heads are one ``nn.vmap``-ed MLP: parameters ``params["q"]["dense_i"]`` carry a
    leading head axis of 2 (``kernel [2, in, out]``, ``bias [2, out]``; head ``k`` is index
    ``k``, independently initialised), so each critic matmul is one batched matmul of both
    heads. On an H100 that made the whole SAC update 1.12x faster than two separate MLPs
    (``bench/sac_variants.py``, B256, 256x256; on the 2-core CPU 0.96x). Runs checkpointed
    before this layout (session 8) have a different critic tree (heads ``q0``, ``q1``).
    """

    hidden_sizes: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        heads = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True},
                        in_axes=None, out_axes=-1, axis_size=2)
        return heads(tuple(self.hidden_sizes) + (1,), name="q")(x)[..., 0, :]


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


class _Affine(nn.Module):
    """Declares the ``kernel [in, features]`` and ``bias [features]`` of one ``nn.Dense`` (same
    names, shapes, initialisers and RNG stream) and returns them without applying them."""

    in_features: int
    features: int
    kernel_init: Callable = nn.linear.default_kernel_init

    @nn.compact
    def __call__(self) -> tuple[jax.Array, jax.Array]:
        kernel = self.param("kernel", self.kernel_init, (self.in_features, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return kernel, bias


def fold_polar(conv: dict, dense: dict) -> tuple[jax.Array, jax.Array]:
    """The one ``Dense(d -> hidden)`` that a polar block's conv + Dense compose into.

    There is no nonlinearity between the kernel-1 conv and the Dense, so with conv weights
    ``w [C]``, ``b [C]`` and Dense ``W [d C, H]``, ``W_b [H]``:
    ``Dense(flatten(x_i w_c + b_c)) = x @ W_eff + b_eff`` with
    ``W_eff[i] = sum_c w_c W[i C + c]`` (``[d, H]``) and ``b_eff = sum_{i,c} b_c W[i C + c] + W_b``.

    Args:
      conv: ``{"kernel": [1, C], "bias": [C]}``; dense: ``{"kernel": [d C, H], "bias": [H]}``.
    Returns:
      ``(W_eff [d, H], b_eff [H])``.
    """
    c = conv["kernel"].shape[-1]
    w = dense["kernel"].reshape(-1, c, dense["kernel"].shape[-1])  # [d, C, H]
    return (jnp.einsum("c,dch->dh", conv["kernel"][0], w),
            jnp.einsum("c,dch->h", conv["bias"], w) + dense["bias"])


class PolarBlock(nn.Module):
    """One polar micro-block of Dyn_theta / Disc_eps (paper Section 2.1, Fig. 3; Table 2).

    A kernel-1, stride-1 1-D convolution over the element axis with ``channels`` output
    channels and one input channel gives every element ``x_i`` its own "polarity" features
    ``w_c * x_i + b_c`` (weights shared across elements); they are flattened and go through
    Dense + ReLU. Parameters: ``conv`` (``kernel [1, C]``, ``bias [C]``, the conv as a
    Dense(C) on a trailing singleton axis) and ``dense`` (``kernel [d C, H]``, ``bias [H]``).

    Computed folded: conv and Dense are both affine, so they compose into one
    ``Dense(d -> H)`` (``fold_polar``), formed once a call from the parameters and applied to
    the batch: ``d H`` multiply-adds an example instead of ``d C H`` (C = 16 x fewer), the
    same function of the same parameters (gradients flow through the fold). Input ``[..., d]``
    -> output ``[..., hidden]``.
    """

    channels: int = 16
    hidden: int = 256

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        init = nn.initializers.normal(stddev=POLAR_INIT_STDDEV)
        kc, bc = _Affine(1, self.channels, init, name="conv")()
        kd, bd = _Affine(d * self.channels, self.hidden, name="dense")()
        w, b = fold_polar({"kernel": kc, "bias": bc}, {"kernel": kd, "bias": bd})
        return nn.relu(x @ w + b)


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


class FoldedPolarNet(nn.Module):
    """A ``PolarNet`` with every polar block folded into one ``Dense + ReLU`` (``fold_polar_net``):
    the same function, for evaluation only (train the ``PolarNet``). ``[..., d] -> [..., out]``."""

    out_size: int
    num_polar_layers: int = 2
    hidden: int = 256
    num_mapping_layers: int = 3

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i in range(self.num_polar_layers):
            x = nn.relu(nn.Dense(self.hidden, name=f"polar_{i}")(x))
        sizes = [self.hidden] * (self.num_mapping_layers - 1) + [self.out_size]
        return MLP(sizes, name="mapping")(x)


def fold_polar_net(net: PolarNet, params: dict) -> tuple[FoldedPolarNet, dict]:
    """Pre-folds a ``PolarNet``'s polar blocks for repeated evaluation with fixed parameters
    (planning: the model is called ``H x iterations x line-search`` times with one parameter
    set, so the fold is done once here instead of in every call).

    Args:
      net: the ``PolarNet``; params: one member's ``{"params": ...}`` as ``net.init`` made it.
    Returns:
      ``(folded_net, folded_params)`` with ``folded_net.apply(folded_params, x)`` equal to
      ``net.apply(params, x)`` up to float rounding.
    """
    p = params["params"]
    folded = {f"polar_{i}": dict(zip(("kernel", "bias"), fold_polar(p[f"polar_{i}"]["conv"],
                                                                    p[f"polar_{i}"]["dense"])))
              for i in range(net.num_polar_layers)}
    folded["mapping"] = p["mapping"]
    return (FoldedPolarNet(net.out_size, net.num_polar_layers, net.hidden,
                           net.num_mapping_layers), {"params": folded})
