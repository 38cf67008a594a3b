"""Improved SAC with HVAT value iteration and confidence-weighted critic (Section 2.5)."""

from dexjax.agents.sac import losses
from dexjax.agents.sac.networks import make_networks, sample_tanh_gaussian, tanh_gaussian_log_prob
from dexjax.agents.sac.sac import (
                                        PolicyParams,
                                        SACState,
                                        act,
                                        imitation_weight,
                                        init,
                                        make_loss_batch,
                                        make_optimizers,
                                        policy_apply,
                                        policy_params,
                                        update,
                                        update_normalizer,
                                        update_step,
)

__all__ = ["init", "update", "update_step", "act", "policy_apply", "policy_params",
           "update_normalizer", "imitation_weight", "SACState", "PolicyParams", "losses",
           "make_networks", "make_optimizers", "make_loss_batch", "sample_tanh_gaussian",
           "tanh_gaussian_log_prob"]
