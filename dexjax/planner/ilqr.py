"""The adaptive iLQR kernel (Section 2.4, Fig. 7, Table 3): one problem, vmapped by the caller.

Each outer iteration linearises the current trajectory once, then an inner loop runs the
regularised backward pass and a line search until a trajectory with a strictly lower cost is
found; a failed backward pass (``Q_uu`` not positive definite) or a line search that reaches
its floor grows ``mu`` and reruns the backward pass on the same linearisation. Every loop is
a ``lax.while_loop`` whose carry is a named NamedTuple.

Batching (the caller vmaps the whole solve): a batched ``while_loop`` runs until its slowest
problem stops, every body for every problem. Each inner loop's condition therefore carries
the enclosing loop's "still active" flag, so a finished problem (or one whose backward pass
failed) never keeps an inner loop running. A single flat loop (one trip = backward pass +
search + relinearise-on-accept) was measured and reverted: linearisation is ~70% of a trip,
and once problems desynchronise nearly every flat trip linearises the whole batch, while the
nested form linearises once per outer iteration (``bench/bench_ilqr.py`` docstring).

Regularisation schedule (Tassa, Erez & Todorov 2012, Sec. II-F) and Table 3's symbols:

* ``delta0`` is the base factor Δ0 (Table 3: "initial gain coefficient" Δ0 = 1.5) and
  ``delta_star`` the initial value of the running factor Δ (Table 3: "gain coefficient"
  Δ* = 1.2); ``mu0`` = 0.1 is the initial μ and ``mu_max`` = 10 the give-up bound.
* increase: ``Δ <- max(Δ0, Δ·Δ0)``, ``μ <- max(μ_min, μ·Δ)``;
* decrease (after an accepted step): ``Δ <- min(1/Δ0, Δ/Δ0)``, ``μ <- μ·Δ`` and 0 once it
  falls below ``μ_min``.
* From μ0 = 0.1 with Δ* = 1.2, four consecutive increases give μ = 0.18, 0.49, 1.97, 12.0:
  the fourth exceeds μ_max, the solve stops and returns the best trajectory found so far.
  From μ = 0 (after accepted steps) it takes nine. ``max_retries`` (not in the paper, off by
  default) stops after that many retries (passes after the first) in one iteration instead:
  under ``vmap`` the batch runs each iteration's retries until its slowest problem is done.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from dexjax.config import PlannerConfig
from dexjax.planner.lqr import (BackwardResult, CostFn, DynamicsFn, backward_pass, linearize,
                                matmul_precision)


class ILQRInfo(NamedTuple):
    """What one solve did (all scalars)."""

    iterations: jax.Array
    """Outer iterations run (linearisations), int32."""
    alpha: jax.Array
    """Line-search step of the last accepted iteration; 0 if none was accepted."""
    mu: jax.Array
    """Final regularisation μ."""
    num_backward_failures: jax.Array
    """Backward passes that failed (non-positive-definite ``Q_uu``), int32."""
    cost_initial: jax.Array
    """Cost of the initial trajectory (NaN / inf mapped to +inf)."""
    cost_final: jax.Array
    """Cost of the returned trajectory, ``<= cost_initial``."""
    converged: jax.Array
    """True when the relative cost decrease or the expected decrease fell below
    ``cfg.tolerance``; False when the solve hit ``max_iterations`` or ``mu_max``."""
    num_backward_passes: jax.Array
    """Backward passes run (successful or not), int32; for FLOP counting."""
    num_rollouts: jax.Array
    """Closed-loop rollouts evaluated by the line searches, int32; for FLOP counting."""


class _Trial(NamedTuple):
    found: jax.Array
    X: jax.Array
    U: jax.Array
    cost: jax.Array
    alpha: jax.Array
    evals: jax.Array  # rollouts evaluated, int32


class _ChunkCarry(NamedTuple):
    chunk: jax.Array  # alphas chunk*C .. chunk*C + C-1 of the grid evaluated next
    trial: _Trial


class _InnerCarry(NamedTuple):
    mu: jax.Array
    delta: jax.Array
    failures: jax.Array
    passes: jax.Array
    rollouts: jax.Array
    small: jax.Array  # expected decrease below tolerance: converged, no step needed
    trial: _Trial


class _OuterCarry(NamedTuple):
    X: jax.Array
    U: jax.Array
    cost: jax.Array
    mu: jax.Array
    delta: jax.Array
    iteration: jax.Array
    alpha: jax.Array
    failures: jax.Array
    passes: jax.Array
    rollouts: jax.Array
    converged: jax.Array
    done: jax.Array


# ---------------------------------------------------------------------- rollouts and costs
def rollout(dynamics_fn: DynamicsFn, dyn_params, x0: jax.Array, U: jax.Array,
            unroll: int = 1) -> jax.Array:
    """Open-loop rollout.

    Args:
      x0: ``[n]``; U: ``[H, m]``.
      unroll: ``lax.scan`` unroll factor (``PlannerConfig.scan_unroll``).
    Returns:
      ``X`` ``[H+1, n]`` with ``X[0] = x0``.
    """
    def step(x, u):
        xn = dynamics_fn(dyn_params, x, u)
        return xn, xn

    _, Xs = lax.scan(step, x0, U, unroll=unroll)
    return jnp.concatenate([x0[None], Xs])


def policy_rollout(dynamics_fn: DynamicsFn, dyn_params, policy_fn: Callable, policy_params,
                   x0: jax.Array, horizon: int, key: jax.Array):
    """Initial reference trajectory from an existing control strategy (Section 2.4).

    Args:
      policy_fn: ``policy_fn(policy_params, x[n], key) -> u[m]``.
      horizon: ``H`` (static).
      key: PRNG key, split into one subkey per step.
    Returns:
      ``(X [H+1, n], U [H, m])``.
    """
    keys = jax.random.split(key, horizon)

    def step(x, k):
        u = policy_fn(policy_params, x, k)
        return dynamics_fn(dyn_params, x, u), (x, u)

    xH, (Xs, U) = lax.scan(step, x0, keys)
    return jnp.concatenate([Xs, xH[None]]), U


def trajectory_cost(cost_fn: CostFn, cost_params, X: jax.Array, U: jax.Array) -> jax.Array:
    """Eq. 5: ``sum_{t<H} l(x_t, u_t, t) + l(x_H, 0, H)``.

    Args:
      X: ``[H+1, n]``; U: ``[H, m]``.
    Returns:
      scalar cost (NaN passes through; the solver maps it to +inf).
    """
    H = U.shape[0]
    Up = jnp.concatenate([U, jnp.zeros((1,) + U.shape[1:], U.dtype)])
    ts = jnp.arange(H + 1)
    return jnp.sum(jax.vmap(lambda x, u, t: cost_fn(cost_params, x, u, t))(X, Up, ts))


def _safe(c: jax.Array, dtype) -> jax.Array:
    c = c.astype(dtype)
    return jnp.where(jnp.isfinite(c), c, jnp.inf)


def _closed_loop(dynamics_fn, dyn_params, cost_fn, cost_params, X, U, bp: BackwardResult,
                 alpha, dtype, unroll: int = 1, precision: str = "default"):
    """Forward pass ``u_t = U_t + alpha k_t + K_t (x_t - X_t)``; returns (X, U, safe cost).

    ``precision``: matmul precision of the feedback ``K_t (x_t - X_t)`` only (the model keeps
    the default; ``PlannerConfig.riccati_precision``)."""
    def step(x, inp):
        xr, ur, k, K = inp
        with matmul_precision(precision):
            fb = K @ (x - xr)
        u = ur + alpha * k + fb
        return dynamics_fn(dyn_params, x, u), (x, u)

    xH, (Xs, Un) = lax.scan(step, X[0], (X[:-1], U, bp.k, bp.K), unroll=unroll)
    Xn = jnp.concatenate([Xs, xH[None]])
    return Xn, Un, _safe(trajectory_cost(cost_fn, cost_params, Xn, Un), dtype)


# ---------------------------------------------------------------------- line searches
def _num_alphas(cfg: PlannerConfig) -> int:
    """Trials of the sequential search: alpha = decay^-j for j = 0..J with alpha >= alpha_min."""
    return int(math.floor(math.log(1.0 / cfg.alpha_min) / math.log(cfg.alpha_decay) + 1e-9)) + 1


AUTO_CHUNK = 8
"""What ``line_search_chunk = -1`` ("auto") means when the solve is not a GPU vmap."""


def resolve_line_search_chunk(cfg: PlannerConfig, mode: str) -> PlannerConfig:
    """``cfg`` with ``line_search_chunk = -1`` ("auto") resolved for batch ``mode``.

    ``"vmap"`` on an accelerator: 0 (the whole grid in one rollout: a batched chunk loop runs
    until the slowest problem has its step, measured 1.49x slower on an H200 HVAT round);
    otherwise (one problem, ``"map"``, a CPU vmap) :data:`AUTO_CHUNK`, so a step accepted in
    the first chunk skips the rest of the grid. Any other value is returned unchanged.
    """
    if cfg.line_search_chunk != -1:
        return cfg
    gpu_vmap = mode == "vmap" and jax.default_backend() != "cpu"
    return dataclasses.replace(cfg, line_search_chunk=0 if gpu_vmap else AUTO_CHUNK)


def _chunk_size(cfg: PlannerConfig) -> int:
    J = _num_alphas(cfg)
    C = AUTO_CHUNK if cfg.line_search_chunk == -1 else cfg.line_search_chunk
    return J if C <= 0 else min(C, J)


def _search_sequential(forward, cost_old, X, U, cfg: PlannerConfig, dtype, active) -> _Trial:
    """α = 1, 1/1.1, ... until the cost strictly decreases or α would drop below its floor.

    The grid is evaluated ``C = cfg.line_search_chunk`` step sizes at a time in one vmapped
    rollout, in order, and the FIRST (largest) decreasing α of the first chunk that has one
    is accepted. Rollouts of different α are independent, so this accepts exactly the α the
    one-at-a-time search accepts (``C = 1`` is that search); a larger ``C`` only wastes the
    rollouts after the accepted α in its chunk, and makes the step branch-free (``C >= J``:
    no loop at all) with batched matmuls instead of matrix-vector products. ``active`` gates
    the chunk loop: under vmap a problem whose backward pass failed would otherwise keep the
    batched loop running through every chunk (its rollouts never decrease the cost).
    """
    J, C = _num_alphas(cfg), _chunk_size(cfg)
    num_chunks = -(-J // C)
    idx = jnp.arange(num_chunks * C)
    alphas = jnp.asarray(cfg.alpha_decay, dtype) ** (-idx.astype(dtype))
    valid = idx < J  # the padding of the last chunk never wins

    def evaluate(chunk, evals):
        a = lax.dynamic_slice_in_dim(alphas, chunk * C, C)
        ok = lax.dynamic_slice_in_dim(valid, chunk * C, C)
        Xs, Us, costs = jax.vmap(forward)(a)
        dec = ok & (costs < cost_old)
        first = jnp.argmax(dec)
        found = active & dec[first]
        return _Trial(found, jnp.where(found, Xs[first], X), jnp.where(found, Us[first], U),
                      jnp.where(found, costs[first], cost_old), jnp.where(found, a[first], 0.0),
                      evals + C)

    if num_chunks == 1:
        return evaluate(0, jnp.zeros((), jnp.int32))

    def cond(c: _ChunkCarry):
        return active & (~c.trial.found) & (c.chunk < num_chunks)

    def body(c: _ChunkCarry):
        return _ChunkCarry(c.chunk + 1, evaluate(c.chunk, c.trial.evals))

    init = _ChunkCarry(jnp.zeros((), jnp.int32), _no_trial(X, U, cost_old, dtype))
    return lax.while_loop(cond, body, init).trial


def _search_parallel(forward, cost_old, X, U, cfg: PlannerConfig, dtype, active) -> _Trial:
    """K step sizes evenly spaced on the sequential search's log grid, in one vmapped rollout;
    the lowest strictly decreasing cost wins."""
    J = _num_alphas(cfg)
    idx = jnp.round(jnp.linspace(0.0, J - 1, cfg.num_parallel_alphas))
    alphas = jnp.asarray(cfg.alpha_decay, dtype) ** (-idx.astype(dtype))
    Xs, Us, costs = jax.vmap(forward)(alphas)
    costs = jnp.where(costs < cost_old, costs, jnp.inf)
    best = jnp.argmin(costs)
    found = active & jnp.isfinite(costs[best])
    return _Trial(found, jnp.where(found, Xs[best], X), jnp.where(found, Us[best], U),
                  jnp.where(found, costs[best], cost_old), jnp.where(found, alphas[best], 0.0),
                  jnp.asarray(cfg.num_parallel_alphas, jnp.int32))


def _no_trial(X, U, cost, dtype) -> _Trial:
    return _Trial(jnp.array(False), X, U, cost, jnp.zeros((), dtype), jnp.zeros((), jnp.int32))


def _run_if(pred: jax.Array, fn: Callable, default):
    """``fn()`` if ``pred`` else ``default`` (same pytree structure), as a ``while_loop`` of
    zero or one trip.

    Not ``lax.cond``: under ``vmap`` a cond with a batched predicate becomes a select whose
    batching rule broadcasts EVERY operand to the batch, the closed-over model weights
    included, so each problem's rollouts ran on its own copy of the weights: a batched GEMM
    of 8 rows a matrix that streams ``B x`` the weights from memory (measured on an H100:
    75 us per 256-wide layer call at B256, 85% of a planning round). A while loop keeps
    unbatched constants unbatched; unbatched, it skips ``fn`` like the cond did.
    """
    def body(c):
        return jnp.array(True), fn()

    _, out = lax.while_loop(lambda c: pred & ~c[0], body, (jnp.array(False), default))
    return out


# ---------------------------------------------------------------------- μ schedule
def _mu_increase(mu, delta, cfg: PlannerConfig):
    delta = jnp.maximum(cfg.delta0, delta * cfg.delta0)
    return jnp.maximum(cfg.mu_min, mu * delta), delta


def _mu_decrease(mu, delta, cfg: PlannerConfig):
    delta = jnp.minimum(1.0 / cfg.delta0, delta / cfg.delta0)
    mu = mu * delta
    return jnp.where(mu < cfg.mu_min, 0.0, mu), delta


# ---------------------------------------------------------------------- the solver
@functools.partial(jax.jit, static_argnames=("dynamics_fn", "cost_fn", "cfg"))
def ilqr(dynamics_fn: DynamicsFn, cost_fn: CostFn, x0: jax.Array, U0: jax.Array,
         cfg: PlannerConfig, dyn_params: Any = (), cost_params: Any = ()):
    """Adaptive iLQR for one problem (Sections 2.2-2.4, eqs. 5-12, Table 3).

    ``dynamics_fn``, ``cost_fn`` and ``cfg`` are static (hash by identity / value): pass the
    same function objects each call. Parameters are traced arrays, so a retrained model of the
    same shapes never recompiles. Vmap over problems at the call site, e.g.
    ``jax.vmap(lambda x0, U0, g: ilqr(f, l, x0, U0, cfg, params, g))(X0, U0s, goals)``.

    Args:
      dynamics_fn: ``dynamics_fn(dyn_params, x[n], u[m]) -> x_next[n]``, differentiable.
      cost_fn: ``cost_fn(cost_params, x[n], u[m], t) -> scalar``; ``t`` is a traced int32 and
        ``t == H`` is the terminal step (with ``u = 0``): branch with ``jnp.where``.
      x0: ``[n]`` start state.
      U0: ``[H, m]`` initial controls; the horizon ``H`` is ``U0.shape[0]`` (``cfg.horizon``
        is what callers use to build ``U0``), e.g. from :func:`policy_rollout`.
      cfg: the planner configuration.
      dyn_params, cost_params: pytrees of arrays.
    Returns:
      ``(X [H+1, n], U [H, m], info: ILQRInfo)``. The returned trajectory never costs more
      than the initial one; NaN / inf costs count as +inf and are rejected.
    """
    dtype = jnp.result_type(x0.dtype, U0.dtype, jnp.float32)
    x0, U0 = x0.astype(dtype), U0.astype(dtype)
    X0 = rollout(dynamics_fn, dyn_params, x0, U0, cfg.scan_unroll)
    cost0 = _safe(trajectory_cost(cost_fn, cost_params, X0, U0), dtype)
    search = _search_parallel if cfg.line_search == "parallel" else _search_sequential
    tol = jnp.asarray(cfg.tolerance, dtype)

    def inner(c: _OuterCarry, lin, active) -> _InnerCarry:
        def cond(s: _InnerCarry):
            # ``active``: under vmap a finished problem must not keep the batched loop going.
            go = active & (~s.trial.found) & (~s.small) & (s.mu <= cfg.mu_max)
            if cfg.max_retries >= 0:  # planner.max_retries: at most 1 + max_retries passes
                go = go & (s.passes - c.passes <= cfg.max_retries)
            return go

        def body(s: _InnerCarry):
            bp = backward_pass(lin, s.mu, cfg.regularization, cfg.scan_unroll,
                               cfg.riccati_precision)
            expected = -(bp.dv1 + bp.dv2)
            small = bp.ok & (expected <= tol * jnp.abs(c.cost))
            run = bp.ok & ~small
            forward = functools.partial(_closed_loop, dynamics_fn, dyn_params, cost_fn,
                                        cost_params, c.X, c.U, bp, dtype=dtype,
                                        unroll=cfg.scan_unroll,
                                        precision=cfg.riccati_precision)
            # Skipped when unbatched; under vmap it runs if any problem needs it (``run``
            # also gates the search's own loop). Not a lax.cond: see ``_run_if``.
            trial = _run_if(run, lambda: search(forward, c.cost, c.X, c.U, cfg, dtype, run),
                            _no_trial(c.X, c.U, c.cost, dtype))
            mu_d, delta_d = _mu_decrease(s.mu, s.delta, cfg)
            mu_i, delta_i = _mu_increase(s.mu, s.delta, cfg)
            mu = jnp.where(small, s.mu, jnp.where(trial.found, mu_d, mu_i))
            delta = jnp.where(small, s.delta, jnp.where(trial.found, delta_d, delta_i))
            return _InnerCarry(mu.astype(dtype), delta.astype(dtype),
                               s.failures + (~bp.ok).astype(jnp.int32), s.passes + 1,
                               s.rollouts + trial.evals, small, trial)

        init = _InnerCarry(c.mu, c.delta, c.failures, c.passes, c.rollouts, jnp.array(False),
                           _no_trial(c.X, c.U, c.cost, dtype))
        return lax.while_loop(cond, body, init)

    def outer_cond(c: _OuterCarry):
        return (~c.done) & (c.iteration < cfg.max_iterations)

    def outer_body(c: _OuterCarry):
        lin = linearize(dynamics_fn, cost_fn, dyn_params, cost_params, c.X, c.U,
                        second_order=cfg.second_order, chunk=cfg.linearize_chunk,
                        jacobian=cfg.jacobian, precision=cfg.jacobian_precision)
        s = inner(c, lin, outer_cond(c))
        acc = s.trial.found
        rel = (c.cost - s.trial.cost) / jnp.maximum(jnp.abs(c.cost), jnp.finfo(dtype).tiny)
        converged = s.small | (acc & (rel <= tol))
        return _OuterCarry(
            X=jnp.where(acc, s.trial.X, c.X), U=jnp.where(acc, s.trial.U, c.U),
            cost=jnp.where(acc, s.trial.cost, c.cost), mu=s.mu, delta=s.delta,
            iteration=c.iteration + 1, alpha=jnp.where(acc, s.trial.alpha, c.alpha),
            failures=s.failures, passes=s.passes, rollouts=s.rollouts, converged=converged,
            done=converged | ~(acc | s.small))

    zi = jnp.zeros((), jnp.int32)
    init = _OuterCarry(X=X0, U=U0, cost=cost0, mu=jnp.asarray(cfg.mu0, dtype),
                       delta=jnp.asarray(cfg.delta_star, dtype), iteration=zi,
                       alpha=jnp.zeros((), dtype), failures=zi, passes=zi, rollouts=zi,
                       converged=jnp.array(False), done=jnp.array(False))
    c = lax.while_loop(outer_cond, outer_body, init)
    info = ILQRInfo(iterations=c.iteration, alpha=c.alpha, mu=c.mu,
                    num_backward_failures=c.failures, cost_initial=cost0, cost_final=c.cost,
                    converged=c.converged, num_backward_passes=c.passes,
                    num_rollouts=c.rollouts)
    return c.X, c.U, info


def resolve_batch_mode(mode: str, mesh: "jax.sharding.Mesh | None" = None) -> str:
    """``"auto"`` -> ``"map"`` on CPU devices (one device, or each device of ``mesh``),
    ``"vmap"`` elsewhere (a GPU or TPU, or a CPU device mesh given no ``mesh``: there jit's
    partitioner splits the vmapped batch across the devices); other modes unchanged."""
    if mode == "auto":
        cpu = jax.default_backend() == "cpu"
        return "map" if cpu and (mesh is not None or jax.device_count() == 1) else "vmap"
    return mode


def batch_solver(fn: Callable, mode: str = "auto",
                 mesh: "jax.sharding.Mesh | None" = None) -> Callable:
    """Maps ``fn(*args)`` over the leading axis of every arg, for a batch of planning problems.

    Args:
      fn: one problem, e.g. ``lambda x0, goal: ilqr(...)``.
      mode: ``"vmap"`` (one batched program; loops run to the slowest problem), ``"map"``
        (``lax.map``: problems one after another in the same jit) or ``"auto"`` (``"map"`` on a
        single CPU device, where it measured 2x faster at B64, or on each device of a CPU
        ``mesh``; ``"vmap"`` elsewhere, including a CPU device mesh given no ``mesh``, whose
        batch axis jit's partitioner splits across devices).
      mesh: with ``"map"``, a device mesh whose first axis splits the batch: each device
        maps over its ``B / D`` problems at once (``jax.shard_map``), so a multi-core CPU with
        that many host devices (``XLA_FLAGS=--xla_force_host_platform_device_count=D``) solves
        on every core. Measured (bench/README CPU "Session 55", 2 cores, B256 x H15 x 20, the
        bench MLP): 3.49 s on one device, 1.85 s mapped on each of 2, 3.90 s vmapped across 2
        by the partitioner. ``B`` must be divisible by ``D``. Ignored with ``"vmap"`` (the
        partitioner already splits a sharded batch).
    Returns:
      ``batched(*args)`` with outputs stacked on a leading batch axis in every mode.
    """
    mode = resolve_batch_mode(mode, mesh)
    if mode == "vmap":
        return jax.vmap(fn)
    if mode != "map":
        raise ValueError(f"batch mode must be 'auto', 'vmap' or 'map', got {mode!r}")
    mapped = lambda *args: jax.lax.map(lambda a: fn(*a), args)  # noqa: E731
    if mesh is None or mesh.devices.size == 1:
        return mapped
    axis = mesh.axis_names[0]
    ndev = mesh.shape[axis]
    spec = jax.sharding.PartitionSpec(axis)

    def sharded(*args):
        batch = {int(x.shape[0]) for x in jax.tree_util.tree_leaves(args)}
        if len(batch) != 1 or next(iter(batch)) % ndev:
            raise ValueError(f"batch_solver: a batch of {sorted(batch)} problems does not "
                             f"split over the {ndev} devices of mesh axis {axis!r}")
        # check_vma=False: the solver's loop carries start unvarying (constants) and become
        # per-device values, which shard_map's type check would reject; each device's
        # problems are independent, so no value is shared across devices.
        return jax.shard_map(mapped, mesh=mesh, in_specs=spec, out_specs=spec,
                             check_vma=False)(*args)

    return sharded
