"""Fig. 10: fingertip paths of iLQR-MPC on the reach task (paper Section 3, Table 3).

(a) MPC planning ``--horizon`` (10) steps ahead on the true MJX dynamics
    (``env.physics_dynamics``) towards random reachable fingertip targets. Writes
    ``fig10a_paths.png`` (one panel per target: start dot, target star, path; green finger 1,
    red finger 2, as in the paper) and ``fig10a_errors.csv`` (final fingertip error per target
    and finger, in metres) plus ``fig10a.md``, under ``experiments/results/fig10/``.

(b) MPC on learned models after increasing amounts of model training is done by whoever
    integrates the dynamics model: ``--model-checkpoint`` is the hook. The intended use is
    ``planner.mpc(model_fn, cost_on_s, x0, U, cfg, T, dyn_params=model_params,
    system_fn=env.physics_dynamics, to_plan_state=lambda x: env.physics_to_s(x, zeros))``,
    i.e. plan on the model in ``s`` space, act on MJX. Not implemented here yet.

Usage: ``python experiments/fig10_mpc.py [--tiny] [--targets 4] [--steps 40] [--out DIR]``.
Exit code 3 means the environment package is not available.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dexjax import planner  # noqa: E402
from dexjax.config import PlannerConfig  # noqa: E402


def _tips(s: np.ndarray, H) -> np.ndarray:
    """``[..., 2, 3]`` fingertip positions (m) from model states ``s [..., state_size]``."""
    return (s[..., H.S_TIP] * H.TIP_POS_SCALE).reshape(s.shape[:-1] + (2, 3))


def run(args) -> dict:
    try:
        from dexjax import envs
        from dexjax.envs import hand as H
    except Exception as e:  # the env package is a separate issue
        print(f"dexjax.envs not available: {e}", file=sys.stderr)
        sys.exit(3)
    env = envs.make("reach")
    cfg = PlannerConfig(horizon=args.horizon, max_iterations=args.iterations)
    m = env.action_size
    zeros_u = jnp.zeros(m)

    def cost_fn(goal, x, u, t):
        return env.cost(env.physics_to_s(x, u), u, goal)

    def solve(key):
        state = env.reset(key)
        x0 = env.physics_state(state)
        res = planner.mpc(env.physics_dynamics, cost_fn, x0, jnp.zeros((args.horizon, m)), cfg,
                          args.steps, (), state.goal)
        S = jax.vmap(lambda x: env.physics_to_s(x, zeros_u))(res.X)
        return S, state.goal, res.plan_cost, res.info.iterations

    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.targets)
    t0 = time.perf_counter()
    S, goals, plan_cost, iters = jax.jit(jax.vmap(solve))(keys)
    jax.block_until_ready(S)
    wall = time.perf_counter() - t0
    S, goals = np.asarray(S), np.asarray(goals).reshape(-1, 2, 3)
    tips = _tips(S, H)                                   # [N, T+1, 2, 3]
    err0 = np.linalg.norm(tips[:, 0] - goals, axis=-1)   # [N, 2]
    errT = np.linalg.norm(tips[:, -1] - goals, axis=-1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "fig10a_errors.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["target", "finger", "initial_error_m", "final_error_m", "mean_iterations"])
        for i in range(len(goals)):
            for k in range(2):
                w.writerow([i, k + 1, f"{err0[i, k]:.5f}", f"{errT[i, k]:.5f}",
                            f"{np.asarray(iters[i]).mean():.2f}"])
    _plot(tips, goals, out / "fig10a_paths.png")
    md = [f"# Fig. 10(a): iLQR-MPC on true MJX dynamics (horizon {args.horizon}, "
          f"{args.steps} steps, {args.iterations} iterations)", "",
          "| target | finger 1 error (m) start -> end | finger 2 error (m) start -> end |",
          "|---|---|---|"]
    md += [f"| {i} | {err0[i, 0]:.4f} -> {errT[i, 0]:.4f} | {err0[i, 1]:.4f} -> {errT[i, 1]:.4f} |"
           for i in range(len(goals))]
    md += ["", f"Mean final error {errT.mean():.4f} m (initial {err0.mean():.4f} m); "
           f"wall time incl. compile {wall:.1f} s on {jax.devices()[0].device_kind}."]
    (out / "fig10a.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return {"initial_error": float(err0.mean()), "final_error": float(errT.mean()), "wall_s": wall}


def _plot(tips: np.ndarray, goals: np.ndarray, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(goals)
    fig = plt.figure(figsize=(4 * n, 4))
    for i in range(n):
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        for k, colour in enumerate(("green", "red")):
            p = tips[i, :, k]
            ax.plot(p[:, 0], p[:, 1], p[:, 2], color=colour, lw=1.5, label=f"finger {k + 1}")
            ax.scatter(*p[0], color=colour, marker="o", s=30)
            ax.scatter(*goals[i, k], color=colour, marker="*", s=120)
        ax.set_title(f"target {i}")
        ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_zlabel("z (m)")
    fig.axes[0].legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="1 target, 4 steps, horizon 3, 2 iterations")
    p.add_argument("--targets", type=int, default=4)
    p.add_argument("--steps", type=int, default=40, help="MPC control steps per target")
    p.add_argument("--horizon", type=int, default=10, help="planning horizon (paper: 10)")
    p.add_argument("--iterations", type=int, default=20, help="iLQR iterations per MPC step")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "experiments" / "results" / "fig10"))
    p.add_argument("--model-checkpoint", default=None,
                   help="Fig. 10(b) hook: plan on a learned model checkpoint (not implemented yet)")
    args = p.parse_args(argv)
    if args.model_checkpoint is not None:
        raise SystemExit("--model-checkpoint (Fig. 10(b)) is not implemented yet: see the "
                         "module docstring for the intended planner.mpc call")
    if args.tiny:
        args.targets, args.steps, args.horizon, args.iterations = 1, 4, 3, 2
    run(args)


if __name__ == "__main__":
    main()
