"""Receding-horizon control with the adaptive iLQR kernel (Section 3, Fig. 10).

At each control step the planner solves a ``H``-step problem from the current state with the
planning dynamics (the learned model or the true simulator), the first control is applied to
the controlled system, and the plan is shifted by one step as the next warm start.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from dexjax.config import PlannerConfig
from dexjax.planner.ilqr import ILQRInfo, ilqr
from dexjax.planner.lqr import CostFn, DynamicsFn


class MPCResult(NamedTuple):
    """Executed closed-loop trajectory of ``T`` control steps."""

    X: jax.Array
    """``[T+1, n_sys]`` states of the controlled system."""
    U: jax.Array
    """``[T, m]`` applied controls."""
    plan_cost: jax.Array
    """``[T]`` planned (predicted) cost of each solve."""
    info: ILQRInfo
    """Per-step solver info, every field with a leading ``[T]`` axis."""


def shift_plan(U: jax.Array, fill: str = "last") -> jax.Array:
    """Warm start: drop the executed control and append the last one (``"last"``) or zeros."""
    tail = U[-1:] if fill == "last" else jnp.zeros_like(U[-1:])
    return jnp.concatenate([U[1:], tail])


@functools.partial(jax.jit, static_argnames=("dynamics_fn", "cost_fn", "cfg", "num_steps",
                                             "system_fn", "to_plan_state", "fill"))
def mpc(dynamics_fn: DynamicsFn, cost_fn: CostFn, x0: jax.Array, U_init: jax.Array,
        cfg: PlannerConfig, num_steps: int, dyn_params: Any = (), cost_params: Any = (),
        system_fn: Callable | None = None, system_params: Any = (),
        to_plan_state: Callable | None = None, fill: str = "last") -> MPCResult:
    """Runs ``num_steps`` of receding-horizon iLQR (one ``lax.scan``, one problem; vmap outside).

    Args:
      dynamics_fn: planning model ``dynamics_fn(dyn_params, z, u) -> z_next``.
      cost_fn: ``cost_fn(cost_params, z, u, t) -> scalar`` (``t == H`` terminal), as in ``ilqr``.
      x0: ``[n_sys]`` start state of the controlled system.
      U_init: ``[H, m]`` first warm start (the horizon is ``U_init.shape[0]``; 10 for Fig. 10).
      cfg: planner configuration (static).
      num_steps: ``T`` control steps (static).
      dyn_params, cost_params: arrays of the planning model and the cost (e.g. the goal).
      system_fn: the controlled system ``system_fn(system_params, x, u) -> x_next``; ``None``
        means the planning model itself (pure model-based rollout). For planning on a learned
        model while acting in MJX, pass the model as ``dynamics_fn`` and
        ``env.physics_dynamics`` as ``system_fn`` with ``to_plan_state``.
      to_plan_state: maps a system state to the planner's state (``None``: identity), e.g.
        ``lambda x: env.physics_to_s(x, zeros)`` for a learned model on ``s``.
      fill: how the shifted plan is completed, ``"last"`` (repeat) or ``"zero"``.
    Returns:
      :class:`MPCResult`.
    """
    sys_fn = system_fn if system_fn is not None else dynamics_fn
    sys_params = system_params if system_fn is not None else dyn_params
    obs = to_plan_state if to_plan_state is not None else (lambda x: x)

    def step(carry, _):
        x, U = carry
        z = obs(x)
        _, Uplan, info = ilqr(dynamics_fn, cost_fn, z, U, cfg, dyn_params, cost_params)
        u = Uplan[0]
        x_next = sys_fn(sys_params, x, u)
        return (x_next, shift_plan(Uplan, fill)), (x, u, info.cost_final, info)

    (xT, _), (Xs, U, pc, infos) = lax.scan(step, (x0, U_init), None, length=num_steps)
    return MPCResult(X=jnp.concatenate([Xs, xT[None]]), U=U, plan_cost=pc, info=infos)
