"""Dynamics Jacobians of MJX's physics step along a planning horizon, by Jacobian mode (issue 8).

The iLQR oracle and ``train.hvat_dynamics="true"`` linearise the simulator itself
(``env.physics_dynamics``) at every iteration; this times ``planner.linearize`` on one fixed
10-step trajectory (the oracle's horizon) of each task with ``jacobian="forward"``
(``jax.jacfwd``) against ``"linearize"`` (``lqr.jac_linearize``: one ``jax.linearize``, the
tangents pushed through its linear map) in the same process, and checks that the two agree.
Not part of ``make bench`` (~100 s of compile a mode and task on the 2-core CPU); run
``python -m bench.mjx_jacobians [--tasks pointer,reach] [--horizon 10] [--out DIR]``.

Rows (printed as JSON lines and written to ``<out>/mjx_jacobians.json``): median time of the
whole-trajectory linearisation per mode, the ratio forward / linearize (> 1: linearize
faster) and the largest relative difference of ``f_x`` and ``f_u``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import time_fn
from dexjax import envs
from dexjax.config import EnvConfig
from dexjax.planner import lqr

MODES = ("forward", "linearize")


def measure(task: str, horizon: int, repeats: int = 5) -> dict:
    """One task's row: both modes' median seconds and their agreement."""
    env = envs.make(task, cfg=EnvConfig(task=task))
    st = env.reset(jax.random.PRNGKey(0))
    x0 = env.physics_state(st)
    U = 0.5 * jax.random.uniform(jax.random.PRNGKey(1), (horizon, env.action_size),
                                 minval=-1.0, maxval=1.0)

    def step(x, u):
        x2 = env.physics_dynamics((), x, u)
        return x2, x2

    X = jnp.concatenate([x0[None], jax.lax.scan(step, x0, U)[1]])

    def cost(p, x, u, t):
        return env.cost(env.physics_to_s(x, u), u, st.goal)

    out, lin = {"task": task, "horizon": horizon, "n": int(x0.size), "m": env.action_size}, {}
    for mode in MODES:
        f = jax.jit(lambda X, U, mode=mode: lqr.linearize(
            env.physics_dynamics, cost, (), (), X, U, jacobian=mode))
        lin[mode] = jax.block_until_ready(f(X, U))
        out[f"{mode}_median_s"] = time_fn(lambda: f(X, U), warmup=1, repeats=repeats)["median_s"]
    out["forward_over_linearize"] = out["forward_median_s"] / out["linearize_median_s"]
    for k in ("fx", "fu"):
        a, b = (np.asarray(getattr(lin[m], k)) for m in MODES)
        out[f"{k}_max_rel_diff"] = float(np.abs(a - b).max() / np.abs(a).max())
    out["device"] = jax.devices()[0].device_kind
    return out


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="pointer,reach")
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = p.parse_args(argv)
    rows = []
    for task in args.tasks.split(","):
        rows.append(measure(task, args.horizon, args.repeats))
        print(json.dumps(rows[-1]), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "mjx_jacobians.json").write_text(json.dumps(rows, indent=2))
    return rows


if __name__ == "__main__":
    main()
