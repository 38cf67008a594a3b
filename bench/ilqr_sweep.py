"""GPU diagnostic for the batched iLQR (issue 8): where a 4096-problem solve spends its time and
what the linearisation chunk and matmul precision buy. Not part of ``make bench`` (its sizes
are for a GPU); run ``python -m bench.ilqr_sweep [--batch B] [--out DIR]``.

Same model, cost and sizes as ``bench/bench_ilqr.py`` (MLP 24+4 -> 256 -> 256 -> 24, H = 15,
20 iterations, parallel line search with 8 step sizes). Rows:

* components, each jitted and vmapped over the batch on one fixed trajectory: ``linearize``
  (chunk 5 and whole horizon), ``backward_pass``, the 8-alpha closed-loop search, one rollout;
* whole solves: linearisation chunk, ``scan_unroll`` (1 vs the horizon) and
  ``jax.default_matmul_precision`` (``highest`` = full
  fp32, ``tensorfloat32``, ``bfloat16``, and the backend default) for the whole solve, the
  model alone or the LQR part alone (``PlannerConfig.riccati_precision``), with the mean final
  cost, its relative difference to the all-fp32 solve and the backward-pass counts, so "where
  is TF32 safe" is a measurement.

Each row is printed as one JSON line as soon as it is measured (a device call that runs out of
time keeps what it printed) and all rows go to ``<out>/ilqr_sweep.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bench.bench_ilqr import HOR, ITERS, M, N, _flops, _matmul_gflops, _params, cost, mlp
from bench.common import time_fn
from dexjax import planner
from dexjax.config import PlannerConfig
from dexjax.planner.ilqr import _closed_loop, _search_parallel
from dexjax.planner import lqr


def _precision(p: str | None):
    return contextlib.nullcontext() if p is None else jax.default_matmul_precision(p)


def components(X0, U0, G, p, chunk_sizes=(5, 0)) -> list[dict]:
    """Times the pieces of one iteration, each vmapped over the batch."""
    cfg = PlannerConfig(horizon=HOR, max_iterations=ITERS, line_search="parallel")
    roll = jax.jit(jax.vmap(lambda x0, U: planner.rollout(mlp, p, x0, U)))
    X = roll(X0, U0)
    rows = []
    lin = None
    for ch in chunk_sizes:
        f = jax.jit(jax.vmap(lambda X, U, g, ch=ch: planner.linearize(mlp, cost, p, g, X, U,
                                                                        chunk=ch)))
        t = time_fn(lambda: f(X, U0, G), warmup=1, repeats=5)
        rows.append({"piece": f"linearize chunk={ch}", **t})
        lin = f(X, U0, G)
    mu = jnp.full((X0.shape[0],), 0.1)
    bwd = jax.jit(jax.vmap(lambda lin, mu: planner.backward_pass(lin, mu, "state")))
    rows.append({"piece": "backward_pass", **time_fn(lambda: bwd(lin, mu), warmup=1, repeats=5)})
    bp = bwd(lin, mu)
    cost0 = jax.vmap(lambda X, U, g: planner.trajectory_cost(cost, g, X, U))(X, U0, G)

    def search_one(X, U, bp, c0, g):
        fwd = functools.partial(_closed_loop, mlp, p, cost, g, X, U, bp,
                                dtype=jnp.float32)
        return _search_parallel(fwd, c0, X, U, cfg, jnp.float32, jnp.array(True))

    srch = jax.jit(jax.vmap(search_one))
    rows.append({"piece": f"search ({cfg.num_parallel_alphas} alphas)",
                 **time_fn(lambda: srch(X, U0, bp, cost0, G), warmup=1, repeats=5)})
    rows.append({"piece": "rollout", **time_fn(lambda: roll(X0, U0), warmup=1, repeats=5)})
    return rows


def _model_at(precision: str):
    """The bench MLP with its matmuls (and their JVPs) at ``precision``; the Riccati pass,
    costs and feedback products stay at the backend default."""
    def f(p, x, u):
        with jax.default_matmul_precision(precision):
            return mlp(p, x, u)
    return f


_MODELS = {"": mlp, "tensorfloat32": _model_at("tensorfloat32"),
           "bfloat16": _model_at("bfloat16")}


def solve_row(X0, U0, G, p, *, chunk: int, precision: str | None, iters: int = ITERS,
              model_precision: str = "", unroll: int = 1,
              riccati: str = PlannerConfig.riccati_precision) -> dict:
    """One whole solve. ``precision``: ``jax.default_matmul_precision`` around everything
    (``None``: the backend default); ``model_precision``: the MLP's own matmuls;
    ``riccati``: ``PlannerConfig.riccati_precision`` (backward pass + feedback term)."""
    cfg = PlannerConfig(horizon=HOR, max_iterations=iters, line_search="parallel",
                        linearize_chunk=chunk, scan_unroll=unroll, riccati_precision=riccati)
    f = _MODELS[model_precision]
    with _precision(precision):
        solve = jax.jit(jax.vmap(lambda x0, U, g: planner.ilqr(f, cost, x0, U, cfg, p, g)))
        t = time_fn(lambda: solve(X0, U0, G), warmup=1, repeats=3)
        _, _, info = solve(X0, U0, G)
    jac = lqr.resolve_jacobian(cfg.jacobian, lambda x, u: f(p, x, u), X0[0], U0[0, 0])
    fl = float(np.sum(_flops(np.asarray(info.iterations), np.asarray(info.num_backward_passes),
                             np.asarray(info.num_rollouts), jac)))
    return {"piece": "solve", "linearize_chunk": chunk, "precision": precision or "default",
            "model_precision": model_precision or "same", "riccati_precision": riccati,
            "scan_unroll": unroll,
            "max_iterations": iters, "jacobian": jac, **t, "gflops": fl / t["median_s"] / 1e9,
            "final_mean_cost": float(jnp.mean(info.cost_final)),
            "initial_mean_cost": float(jnp.mean(info.cost_initial)),
            "mean_iterations": float(jnp.mean(info.iterations)),
            "max_iterations_run": int(jnp.max(info.iterations)),
            "mean_backward_passes": float(jnp.mean(info.num_backward_passes)),
            "max_backward_passes": int(jnp.max(info.num_backward_passes)),
            "mean_backward_failures": float(jnp.mean(info.num_backward_failures)),
            "mean_rollouts": float(jnp.mean(info.num_rollouts)),
            "final_costs": np.asarray(info.cost_final)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=4096 if jax.default_backend() == "gpu" else 16)
    ap.add_argument("--out", default="bench/results")
    ap.add_argument("--skip-components", action="store_true")
    args = ap.parse_args(argv)
    kp, kx, kg = jax.random.split(jax.random.PRNGKey(0), 3)
    p = _params(kp)
    B = args.batch
    X0, G = jax.random.normal(kx, (B, N)), jax.random.normal(kg, (B, N))
    U0 = jnp.zeros((B, HOR, M))
    rows = [{"piece": "fp32 matmul 2048^3 (default precision)", "gflops": _matmul_gflops()}]
    with jax.default_matmul_precision("highest"):
        rows.append({"piece": "fp32 matmul 2048^3 (highest)", "gflops": _matmul_gflops()})
    with jax.default_matmul_precision("tensorfloat32"):
        rows.append({"piece": "fp32 matmul 2048^3 (tensorfloat32)", "gflops": _matmul_gflops()})

    def emit(r):
        r = {"device": jax.devices()[0].device_kind, "batch": B, **r}
        rows.append(r)
        print(json.dumps({k: v for k, v in r.items() if k != "final_costs"}), flush=True)

    for r in rows[:3]:
        print(json.dumps(r), flush=True)
    if not args.skip_components:
        for r in components(X0, U0, G, p):
            emit(r)
    ref = None
    # Most informative first: a call that runs out of time keeps the rows printed so far.
    # The first row (all fp32) is the reference of the cost differences. Session 7 (H200):
    # all-fp32 solved 2.2x faster than the default (TF32 on the GPU), hence the
    # ``riccati`` rows: the LQR part alone at fp32 vs the backend default.
    for chunk, prec, mprec, unroll, ric in [
            (0, "highest", "", 1, "highest"), (0, None, "", 1, "default"),
            (0, None, "", 1, "highest"), (0, None, "bfloat16", 1, "highest"),
            (0, "bfloat16", "", 1, "highest"), (5, None, "", 1, "highest"),
            (0, None, "", HOR, "highest"), (0, None, "tensorfloat32", 1, "highest")]:
        r = solve_row(X0, U0, G, p, chunk=chunk, precision=prec, model_precision=mprec,
                      unroll=unroll, riccati=ric)
        ref = r["final_costs"] if ref is None else ref
        rel = np.abs(r["final_costs"] - ref) / np.maximum(np.abs(ref), 1e-12)
        r["median_rel_cost_diff_vs_highest"] = float(np.median(rel))
        r["p95_rel_cost_diff_vs_highest"] = float(np.percentile(rel, 95))
        emit(r)
    emit(solve_row(X0, U0, G, p, chunk=0, precision=None, iters=1))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ilqr_sweep.json").write_text(json.dumps(
        [{k: v for k, v in r.items() if k != "final_costs"} for r in rows], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
