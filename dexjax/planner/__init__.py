"""Adaptive iLQR planning kernel (Sections 2.2-2.4, eqs. 5-18): costs, LQR backward pass,
line searches, the iLQR loop and MPC. One problem per call; vmap at the call site."""

from dexjax.planner import costs
from dexjax.planner.ilqr import (ILQRInfo, batch_solver, ilqr, policy_rollout,
                                 resolve_batch_mode, resolve_line_search_chunk, rollout,
                                 trajectory_cost)
from dexjax.planner.lqr import BackwardResult, Linearization, backward_pass, linearize
from dexjax.planner.mpc import MPCResult, mpc, shift_plan

__all__ = ["costs", "ilqr", "batch_solver", "resolve_batch_mode", "resolve_line_search_chunk",
           "ILQRInfo", "rollout", "policy_rollout",
           "trajectory_cost", "mpc",
           "MPCResult", "shift_plan", "linearize", "backward_pass", "Linearization",
           "BackwardResult"]
