"""GAN-trained dynamics ensemble (paper Section 2.1, eqs. 1-4, 21, 31-33; Table 2).

``init`` / ``update`` train ES generator-discriminator pairs; ``predict`` (ensemble mean of
``s + Δs``), ``predict_members``, ``uncertainty`` (eq. 21) and ``confidence`` work on one
example with ``state.params`` (or ``fold(state.params)``, the same model pre-folded for
planning); ``short_span_error`` / ``long_span_error`` (eqs. 31-33) on one
trajectory, ``short_span_errors`` / ``long_span_errors`` on a batch of trajectories.
"""

from dexjax.dynamics.errors import (long_span_error, long_span_error_fn, long_span_errors,
                                    long_span_rollout, short_span_error, short_span_error_fn,
                                    short_span_errors)
from dexjax.dynamics.gan import (DynamicsState, discriminator_loss, discriminator_objective,
                                 generator_loss, generator_objective, init, make_nets,
                                 make_optimizers, rollout_regression, trace_count,
                                 update)
from dexjax.dynamics.model import (DynamicsParams, Normalizer, confidence,
                                   confidence_from_uncertainty, decode_delta, encode_delta, fold,
                                   member_deltas, predict, predict_members, uncertainty)

__all__ = [
    "DynamicsParams", "DynamicsState", "Normalizer", "confidence", "confidence_from_uncertainty",
    "decode_delta", "discriminator_loss", "discriminator_objective", "encode_delta", "fold",
    "generator_loss", "generator_objective",
    "init", "long_span_error", "long_span_error_fn", "long_span_errors", "long_span_rollout",
    "make_nets", "make_optimizers", "member_deltas", "predict", "predict_members",
    "rollout_regression",
    "short_span_error", "short_span_error_fn", "short_span_errors", "trace_count",
    "uncertainty", "update",
]
