"""Batched adaptive iLQR on an MLP dynamics model (issue 4's benchmark).

Batch 256 (16 with ``quick``) x horizon 15 x 20 iterations; MLP dynamics state 24, action 4,
hidden 256-256 tanh (``x + MLP(x, u)``); smooth-distance goal cost plus U-shaped action cost.
Both line searches. Peer: a straightforward reference iLQR written here (Python loop over
iterations and line-search steps, jitted pieces, one problem at a time), timed on a few
problems and extrapolated to the batch.

FLOP count per problem (only useful work, from the solver's own counters in ``info``):
  F      = 2 (d_in h1 + h1 h2 + h2 n)                 one MLP step, d_in = n + m
  lin    = H (1 + n + m) F                            jacfwd: primal + (n+m) JVPs per step
         = H (1 + n) F                                jacrev: primal + n VJPs (CPU default)
  bwd    = H (4 n^3 + 6 n^2 m + 4 n m^2 + m^3/3)      Q_xx, Q_uu, Q_ux, Cholesky, V update
  roll   = H (F + 2 m n)                              closed-loop rollout (MLP + feedback)
  total  = roll (initial) + iterations * lin + backward_passes * bwd + rollouts * roll
Cost derivatives (O(H (n+m)^2)) are ignored. The machine's fp32 matmul rate is measured in the
same run with a 2048^3 ``jnp.dot``.

Measured before the batching work (CPU, 2 shared cores, quick mode, B=16): the vmapped
kernel was *slower* per problem than the one-at-a-time peer (sequential 5.3 s vs peer 0.33 s
for 16; parallel 2.9 s; 3-10% of the matmul rate).

Batching work (old = commit d785990's kernel, new = this one; same process, interleaved, min
of 3; the 2 cores are shared, so the matmul rate itself moved between 80 and 133 GFLOP/s
across runs: compare within a line only). Prediction -> measurement -> decision:

* Chunked sequential search (evaluate the alpha grid 8 at a time, take the FIRST decreasing
  alpha == what alpha /= 1.1 accepts; test_chunked_sequential_search_equals_one_at_a_time)
  plus an "active" flag in every inner loop condition (a problem whose backward pass failed
  kept the batched line-search loop running through all 32 alphas). Predicted: sequential
  close to parallel. Measured sequential: B1 15.2 -> 15.4 ms, B16 2044 -> 759 ms (2.7x),
  B64 5748 -> 4572 ms. Kept.
* Backward pass: Q blocks from one Z^T V Z with Z = [f_x f_u], mu Z^T Z outside the scan,
  unrolled Cholesky for m <= 8 instead of LAPACK potrf/trsm per tiny matrix. Predicted 2x on
  the pass. Measured (vmapped pass alone): B16 3.1 -> 1.9 ms, B64 11.6 -> 7.0 ms. Kept (the
  pass is only ~10% of a solve: linearisation dominates).
* ONE flat while_loop (trip = backward pass + search + relinearise on accept). Predicted: big
  win (the issue's hypothesis). Measured: parallel B16 469 -> 499 ms, B64 1895 -> 2078 ms,
  sequential B64 2496 -> 4452 ms, i.e. slower. Why: linearisation (29 MLP JVPs a step) is
  ~70% of a trip; nested, the batch linearises once per outer iteration, flat, problems
  desynchronise and nearly every trip (including mu-retry trips) linearises everyone.
  Reverted to the nested form (with the active flags above).
* Linearise the horizon 5 steps at a time (PlannerConfig.linearize_chunk, lax.map): the
  all-at-once JVP activations [B*15*28, 256] overflow the caches at B64. Measured parallel:
  B16 714 -> 700 ms (noise), B64 3628 -> 2769 ms. Kept, default 5.
* Parallel search end to end (old -> new): B1 12.7 -> 13.6 ms, B16 737 -> 700 ms, B64
  3416 -> 2769 ms (loaded machine). GFLOP/s here count the rollouts actually evaluated, so the
  chunked sequential search's figure includes its wasted rollouts (~2.4x the one-at-a-time
  count); time is the honest comparison.

* Session 6 (found on an H100 with ``bench/profile_plan.py``): the inner loop's ``lax.cond``
  around the search, under vmap, broadcast the model weights to every problem (a cond with a
  batched predicate becomes a select that batches all operands), so the rollouts ran batched
  GEMMs over per-problem weight copies. Replaced by a 0-or-1-trip while_loop
  (``ilqr._run_if``). Measured: H100 B4096 parallel 1654 -> 670 ms, sequential 4781 -> 1264
  ms; CPU B256 vmap sequential 10.7 -> 4.0 s; CPU map mode unchanged (no batch axis). Kept.
* Session 6: the Riccati step with 5 dots instead of 8 (``[Q | q]`` from one product, the
  value update as one product). Measured: CPU B64 map-mode solve 4-10% faster. Kept.

What bounds it now: under vmap the outer loop runs max over the batch of the iteration count
(mean ~11, max 20), so ~half the linearisations are for finished problems; the per-problem
time at B16 is still ~2.5x the unbatched one. Not tried yet: jacrev for n < n+m, skipping
inner loops by fusing the mu retries into one vectorised backward pass over several mu.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import row, time_fn
from dexjax import planner
from dexjax.config import PlannerConfig
from dexjax.planner import costs, lqr

N, M, H1, H2, HOR, ITERS = 24, 4, 256, 256, 15, 20


def mlp(p, x, u):
    """``x + 0.1 MLP(x, u)`` in flax's row-vector convention (``h @ W``, ``W [in, out]``), as
    dexjax's own models (``nn.Dense``, ``nets._Affine``) are written: under jacfwd + vmap the
    dominant JVP matmul is then ``[H (n+m), 256] @ [256, 256]``, which XLA:CPU runs faster than
    the ``[256, 256] @ [256, H (n+m)]`` of the ``W @ h`` form (session 5: 1.27x on a whole
    B64 solve in one process; see the session-5 section of ``bench/README.md``)."""
    h = jnp.tanh(jnp.concatenate([x, u]) @ p["W0"] + p["b0"])
    h = jnp.tanh(h @ p["W1"] + p["b1"])
    return x + 0.1 * (h @ p["W2"])


def cost(goal, x, u, t):
    d = jnp.sum(costs.smooth_distance(x - goal))
    return jnp.where(t == HOR, 10.0 * d, d + 0.1 * jnp.sum(costs.u_shaped(u)))


def _params(key):
    ks = jax.random.split(key, 3)
    # Drawn as [out, in] (the draws of the earlier W @ h form, so costs stay comparable) and
    # stored transposed, [in, out].
    g = lambda k, o, i: (jax.random.normal(k, (o, i)) / np.sqrt(i)).T  # noqa: E731
    return {"W0": g(ks[0], H1, N + M), "b0": jnp.zeros(H1), "W1": g(ks[1], H2, H1),
            "b1": jnp.zeros(H2), "W2": g(ks[2], N, H2)}


def _flops(iters, passes, rollouts, jacobian: str = "forward"):
    F = 2 * ((N + M) * H1 + H1 * H2 + H2 * N)
    # jacfwd: primal + (n + m) JVPs a step; jacrev: primal + n VJPs (each the same matmuls).
    lin = HOR * (1 + N + (M if jacobian == "forward" else 0)) * F
    bwd = HOR * (4 * N**3 + 6 * N**2 * M + 4 * N * M**2 + M**3 / 3)
    roll = HOR * (F + 2 * M * N)
    return roll + iters * lin + passes * bwd + rollouts * roll


def _matmul_gflops():
    a = jax.random.normal(jax.random.PRNGKey(0), (2048, 2048), jnp.float32)
    f = jax.jit(lambda a: a @ a)
    t = time_fn(lambda: f(a), warmup=1, repeats=3)
    return 2 * 2048**3 / t["median_s"] / 1e9


# ---------------------------------------------------------------------- reference peer
_lin = jax.jit(planner.linearize, static_argnums=(0, 1))
_bwd = jax.jit(planner.backward_pass, static_argnums=(2,))
_roll = jax.jit(planner.rollout, static_argnums=(0,))
_cost = jax.jit(planner.trajectory_cost, static_argnums=(0,))


@jax.jit
def _closed(p, X, U, k, K, alpha):
    def step(x, inp):
        xr, ur, kt, Kt = inp
        u = ur + alpha * kt + Kt @ (x - xr)
        return mlp(p, x, u), (x, u)

    xH, (Xs, Us) = jax.lax.scan(step, X[0], (X[:-1], U, k, K))
    return jnp.concatenate([Xs, xH[None]]), Us


def reference_ilqr(p, x0, U, goal, cfg: PlannerConfig):
    """Textbook iLQR: Python loops, sequential line search, same μ schedule (Tassa 2012)."""
    X = _roll(mlp, p, x0, U)
    J = float(_cost(cost, goal, X, U))
    mu, delta = cfg.mu0, cfg.delta_star
    for _ in range(cfg.max_iterations):
        lin = _lin(mlp, cost, p, goal, X, U)
        accepted = False
        while not accepted and mu <= cfg.mu_max:
            bp = _bwd(lin, mu, "state")
            if bool(bp.ok):
                alpha = 1.0
                while alpha >= cfg.alpha_min:
                    Xn, Un = _closed(p, X, U, bp.k, bp.K, alpha)
                    Jn = float(_cost(cost, goal, Xn, Un))
                    if np.isfinite(Jn) and Jn < J:
                        accepted = True
                        break
                    alpha /= cfg.alpha_decay
            if accepted:
                delta = min(1 / cfg.delta0, delta / cfg.delta0)
                mu = mu * delta if mu * delta >= cfg.mu_min else 0.0
            else:
                delta = max(cfg.delta0, delta * cfg.delta0)
                mu = max(cfg.mu_min, mu * delta)
        if not accepted:
            break
        rel = (J - Jn) / abs(J)
        X, U, J = Xn, Un, Jn
        if rel <= cfg.tolerance:
            break
    return X, U, J


def run(quick: bool) -> list[dict]:
    on_gpu = jax.default_backend() == "gpu"
    batches = [16] if quick else ([256, 4096] if on_gpu else [256])
    rows = []
    for batch in batches:
        rows += _run_batch(batch, quick)
    return rows


def _problem(batch: int):
    """The bench's batch of problems: ``(params, X0 [B, n], U0 [B, H, m], G [B, n])``."""
    kp, kx, kg = jax.random.split(jax.random.PRNGKey(0), 3)
    X0 = jax.random.normal(kx, (batch, N))
    G = jax.random.normal(kg, (batch, N))
    return _params(kp), X0, jnp.zeros((batch, HOR, M)), G


def _size(batch: int) -> str:
    return f"B{batch}xH{HOR}xI{ITERS} mlp{N}+{M}-{H1}-{H2}"


def _run_batch(batch: int, quick: bool) -> list[dict]:
    p, X0, U0, G = _problem(batch)
    peak = _matmul_gflops()

    # Peer: a few problems one at a time, extrapolated to the batch.
    n_ref = 2 if quick else 4
    cfg_ref = PlannerConfig(horizon=HOR, max_iterations=ITERS)
    reference_ilqr(p, X0[0], U0[0], G[0], cfg_ref)  # compile
    t0 = time.perf_counter()
    ref_costs = [reference_ilqr(p, X0[i], U0[i], G[i], cfg_ref)[2] for i in range(n_ref)]
    ref = {"peer_throughput": batch / ((time.perf_counter() - t0) / n_ref * batch),
           "peer_mean_cost_first": float(np.mean(ref_costs)), "n_ref": n_ref}

    # "map": lax.map over problems in one jit (planner.batch_solver, the CPU default of HVAT
    # planning); on the GPU it would serialise 4096 solves, so it is timed on CPU only.
    variants = [("sequential", "vmap"), ("parallel", "vmap")]
    if jax.default_backend() == "cpu":
        variants.append(("parallel", "map"))
    rows = [variant_row(p, X0, U0, G, ls, mode, peak, ref, quick) for ls, mode in variants]
    if jax.default_backend() == "cpu":
        rows += host_devices_rows(batch, quick, peak, ref)
    return rows


def variant_row(p, X0, U0, G, ls: str, mode: str, peak: float, ref: dict, quick: bool,
                mesh=None) -> dict:
    """One timed solve of the batch: ``line_search`` ``ls``, ``batch_solver`` mode ``mode``
    (with ``mesh``: each device maps its share), its FLOP rate against ``peak`` and the
    reference peer ``ref`` measured in the same run."""
    batch = int(X0.shape[0])
    # vmap on CPU: linearise 5 steps at a time (cache-sized, PlannerConfig docs);
    # otherwise the default whole-horizon linearisation.
    chunk = 5 if (mode == "vmap" and jax.default_backend() == "cpu") else 0
    cfg = planner.resolve_line_search_chunk(
        PlannerConfig(horizon=HOR, max_iterations=ITERS, line_search=ls,
                      linearize_chunk=chunk), planner.resolve_batch_mode(mode, mesh))
    solve = jax.jit(planner.batch_solver(
        lambda x0, U, g: planner.ilqr(mlp, cost, x0, U, cfg, p, g), mode, mesh))
    t = time_fn(lambda: solve(X0, U0, G), warmup=1, repeats=2 if quick else 3)
    _, _, info = solve(X0, U0, G)
    jac = lqr.resolve_jacobian(cfg.jacobian, lambda x, u: mlp(p, x, u), X0[0], U0[0, 0])
    fl = float(np.sum(_flops(np.asarray(info.iterations), np.asarray(info.num_backward_passes),
                             np.asarray(info.num_rollouts), jac)))
    gflops = fl / t["median_s"] / 1e9
    ndev = 1 if mesh is None else int(mesh.devices.size)
    name = f"ilqr_{ls}" + ("_lax_map" if mode == "map" else "") + \
        (f"_{ndev}dev" if ndev > 1 else "")
    n_ref = ref["n_ref"]
    return row(name, _size(batch), t["median_s"], batch / t["median_s"], "problems/s",
               peer="reference iLQR (python loops, 1 problem at a time)",
               peer_throughput=ref["peer_throughput"],
               final_mean_cost=float(jnp.mean(info.cost_final)),
               initial_mean_cost=float(jnp.mean(info.cost_initial)),
               peer_mean_cost_first=ref["peer_mean_cost_first"],
               ours_mean_cost_first=float(jnp.mean(info.cost_final[:n_ref])),
               mean_iterations=float(jnp.mean(info.iterations)),
               mean_rollouts=float(jnp.mean(info.num_rollouts)),
               linearize_chunk=chunk, jacobian=jac,
               line_search_chunk=cfg.line_search_chunk,
               riccati_precision=cfg.riccati_precision,
               mean_backward_passes=float(jnp.mean(info.num_backward_passes)),
               gflops=gflops, matmul_gflops=peak, fraction_of_matmul=gflops / peak,
               batch=batch, devices=ndev)


def host_devices_rows(batch: int, quick: bool, peak: float, ref: dict,
                      ndev: int | None = None) -> list[dict]:
    """The CPU default (``map``, parallel search) on every core: a child process with
    ``ndev`` host devices (default: the machine's cores; the count is fixed when jax starts,
    so it cannot be this process), each mapping over its ``batch / ndev`` problems
    (``batch_solver(..., mesh=...)``). The 2048^3 matmul that ``peak`` measures runs on every
    core too, so this row is the like-for-like fraction. Its FLOP rate is against this
    process's ``peak`` and its peer ``ref``, both measured in the same run. None on one core
    or when the batch does not split."""
    ndev = ndev or (os.cpu_count() or 1)
    if ndev < 2 or batch % ndev:
        return []
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=" ".join([os.environ.get("XLA_FLAGS", ""),
                                   f"--xla_force_host_platform_device_count={ndev}"]))
    args = [sys.executable, "-m", "bench.ilqr_host_devices", "--batch", str(batch),
            "--peak", repr(peak), "--ref", json.dumps(ref)] + (["--quick"] if quick else [])
    r = subprocess.run(args, env=env, capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        raise RuntimeError(f"bench.ilqr_host_devices failed (rc {r.returncode}):\n"
                           f"{(r.stdout + r.stderr)[-3000:]}")
    return [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]


if __name__ == "__main__":
    for r in run("--full" not in sys.argv):
        print(json.dumps(r))
