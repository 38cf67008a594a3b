"""Fig. 10: fingertip paths of iLQR-MPC on the reach task (paper Section 3, Table 3).

(a) MPC planning ``--horizon`` (10) steps ahead on the true MJX dynamics
    (``env.physics_dynamics``) towards random reachable fingertip targets. Writes
    ``fig10a_paths.png`` (one panel per target: start dot, target star, path; green finger 1,
    red finger 2, as in the paper) and ``fig10a_errors.csv`` (final fingertip error per target
    and finger, in metres) plus ``fig10a.md``, under ``experiments/results/fig10/``.

(b) MPC on learned models after increasing amounts of model training (``--part b`` or
    ``both``): ``--transitions`` transitions of the fixed AR(1) random policy of Fig. 9 are
    collected once; one GAN ensemble (``dexjax.dynamics``, chi 0.4) is trained in stages up to
    each count in ``--model-updates`` (cumulative); after each stage the same targets are
    solved by ``planner.mpc`` planning on the ensemble-mean model (``dynamics.predict`` on the
    paper's state ``s``) while acting on MJX (``system_fn=env.physics_dynamics``). Writes
    ``fig10b_paths.png`` (one row per stage), ``fig10b_errors.csv`` (final fingertip error per
    stage, target and finger, with the model's one-step error on held-out data) and
    ``fig10b.md``. Stage 0 is the model after one update (its normaliser fitted, its networks
    untrained: the control).

Usage: ``python experiments/fig10_mpc.py [--tiny] [--part a|b|both] [--targets 4] [--steps 40]
[--model-updates 0,250,1000,4000] [--out DIR]``. Exit code 3 means the environment package is
not available.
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
    """Fig. 10(a) and/or (b) as ``args.part`` says; returns their summaries."""
    out = {}
    if args.part in ("a", "both"):
        out["a"] = run_a(args)
    if args.part in ("b", "both"):
        out["b"] = run_b(args)
    return out


def run_a(args) -> dict:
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
          f"Command: `python experiments/fig10_mpc.py {' '.join(sys.argv[1:])}`", "",
          "| target | finger 1 error (m) start -> end | finger 2 error (m) start -> end |",
          "|---|---|---|"]
    md += [f"| {i} | {err0[i, 0]:.4f} -> {errT[i, 0]:.4f} | {err0[i, 1]:.4f} -> {errT[i, 1]:.4f} |"
           for i in range(len(goals))]
    md += ["", f"Mean final error {errT.mean():.4f} m (initial {err0.mean():.4f} m); "
           f"wall time incl. compile {wall:.1f} s on {jax.devices()[0].device_kind}."]
    (out / "fig10a.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return {"initial_error": float(err0.mean()), "final_error": float(errT.mean()), "wall_s": wall}


def run_b(args) -> dict:
    """Fig. 10(b): plan on the learned ensemble after each training stage, act on MJX."""
    from dexjax import dynamics as dyn
    from dexjax import envs
    from dexjax.config import DynamicsConfig
    from dexjax.envs import hand as H
    from experiments.fig9_dynamics import _Batch, collect, make_round

    env = envs.make("reach")
    cfg = PlannerConfig(horizon=args.horizon, max_iterations=args.iterations)
    m = env.action_size
    zeros_u = jnp.zeros(m)
    stages = sorted({int(x) for x in str(args.model_updates).split(",")})
    k_data, k_eval, k_model, k_train = jax.random.split(jax.random.PRNGKey(args.seed + 1), 4)
    t0 = time.perf_counter()
    steps = max(1, args.transitions // args.collect_envs)
    S, A = collect(env, k_data, args.collect_envs, steps)
    s, a, s1 = (S[:, :-1].reshape(-1, S.shape[-1]), A.reshape(-1, A.shape[-1]),
                S[:, 1:].reshape(-1, S.shape[-1]))
    S_ev, A_ev = collect(env, k_eval, 4, 50)
    dcfg = DynamicsConfig(hidden_size=args.hidden, batch_size=args.batch)
    state = dyn.init(k_model, dcfg, env.state_size, env.action_size)
    state, _ = dyn.update(state, _Batch(s[: args.batch], a[: args.batch], s1[: args.batch]),
                          k_model)   # fits the normaliser; stage "0" = 1 update
    round_fn = {}

    def cost_on_s(goal, z, u, t):
        return env.cost(z, u, goal)

    def to_s(x):
        return env.physics_to_s(x, zeros_u)

    @jax.jit
    def solve_all(params, keys):
        def solve(key):
            st = env.reset(key)
            res = planner.mpc(dyn.predict, cost_on_s, env.physics_state(st),
                              jnp.zeros((args.horizon, m)), cfg, args.steps, params, st.goal,
                              system_fn=env.physics_dynamics, to_plan_state=to_s)
            return jax.vmap(to_s)(res.X), st.goal
        return jax.vmap(solve)(keys)

    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.targets)  # (a)'s targets
    done, rows, all_tips, goals = 1, [], [], None
    for target in stages:
        todo = max(0, target - done)
        if todo:
            round_fn.setdefault(todo, make_round(todo, args.batch))
            state, _ = round_fn[todo](state, s, a, s1, jax.random.fold_in(k_train, target))
            done += todo
        one_step = float(jnp.mean(dyn.short_span_errors(state.params, S_ev, A_ev)))
        Sx, g = solve_all(dyn.fold(state.params), keys)  # polar layers pre-folded
        tips = _tips(np.asarray(Sx), H)
        goals = np.asarray(g).reshape(-1, 2, 3)
        errT = np.linalg.norm(tips[:, -1] - goals, axis=-1)
        err0 = np.linalg.norm(tips[:, 0] - goals, axis=-1)
        all_tips.append(tips)
        rows.append({"updates": done, "one_step_error": one_step,
                     "initial_error_m": float(err0.mean()), "final_error_m": float(errT.mean()),
                     "per_target": errT})
        print(f"[fig10b] {done} updates: one-step error {one_step:.4g}, final fingertip "
              f"error {errT.mean():.4f} m (start {err0.mean():.4f})", flush=True)
    wall = time.perf_counter() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "fig10b_errors.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model_updates", "one_step_error", "target", "finger", "final_error_m"])
        for r in rows:
            for i in range(args.targets):
                for k in range(2):
                    w.writerow([r["updates"], f"{r['one_step_error']:.5g}", i, k + 1,
                                f"{r['per_target'][i, k]:.5f}"])
    _plot_stages(all_tips, goals, [r["updates"] for r in rows], out / "fig10b_paths.png")
    md = [f"# Fig. 10(b): iLQR-MPC planning on the learned GAN ensemble, acting on MJX "
          f"(horizon {args.horizon}, {args.steps} steps, {args.iterations} iterations)", "",
          f"Command: `python experiments/fig10_mpc.py {' '.join(sys.argv[1:])}`", "",
          f"Model: 3-member GAN ensemble (chi {dcfg.chi}, hidden {args.hidden}, batch "
          f"{args.batch}) trained on {s.shape[0]} random-policy transitions; one-step error is "
          "eq. 31 on 4 held-out 50-step trajectories.", "",
          "| model updates | one-step error | final fingertip error (m), mean | start (m) |",
          "|---|---|---|---|"]
    md += [f"| {r['updates']} | {r['one_step_error']:.4g} | {r['final_error_m']:.4f} | "
           f"{r['initial_error_m']:.4f} |" for r in rows]
    md += ["", f"Wall time incl. compile and model training {wall:.0f} s on "
           f"{jax.devices()[0].device_kind}. Compare with Fig. 10(a) (true dynamics) in "
           "`fig10a.md`."]
    (out / "fig10b.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return {"updates": [r["updates"] for r in rows],
            "final_error": [r["final_error_m"] for r in rows],
            "one_step_error": [r["one_step_error"] for r in rows], "wall_s": wall}


def _draw_paths(ax, tips: np.ndarray, goal: np.ndarray, dot: int, star: int) -> None:
    """Both fingertip paths ``tips [T+1, 2, 3]`` of one episode on a 3-D axis: start dot,
    target star (``goal [2, 3]``), green finger 1, red finger 2 (the paper's colours)."""
    for k, colour in enumerate(("green", "red")):
        p = tips[:, k]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=colour, lw=1.5, label=f"finger {k + 1}")
        ax.scatter(*p[0], color=colour, marker="o", s=dot)
        ax.scatter(*goal[k], color=colour, marker="*", s=star)


def _plot_stages(all_tips: list, goals: np.ndarray, stages: list, path: Path) -> None:
    """One row of 3-D path panels per training stage (start dot, target star, finger colour)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, r = len(goals), len(stages)
    fig = plt.figure(figsize=(3.5 * n, 3.5 * r))
    for j, tips in enumerate(all_tips):
        for i in range(n):
            ax = fig.add_subplot(r, n, j * n + i + 1, projection="3d")
            _draw_paths(ax, tips[i], goals[i], dot=20, star=100)
            ax.set_title(f"{stages[j]} updates, target {i}", fontsize=8)
            ax.tick_params(labelsize=5)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _plot(tips: np.ndarray, goals: np.ndarray, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(goals)
    fig = plt.figure(figsize=(4 * n, 4))
    for i in range(n):
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        _draw_paths(ax, tips[i], goals[i], dot=30, star=120)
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
    p.add_argument("--part", choices=("a", "b", "both"), default="a",
                   help="(a) true dynamics, (b) learned models, or both")
    p.add_argument("--model-updates", default="0,250,1000,4000",
                   help="(b) cumulative ensemble updates after which MPC is evaluated")
    p.add_argument("--transitions", type=int, default=10_000, help="(b) training transitions")
    p.add_argument("--collect-envs", type=int, default=20, help="(b) parallel collection envs")
    p.add_argument("--hidden", type=int, default=256, help="(b) model hidden size (Table 2)")
    p.add_argument("--batch", type=int, default=256, help="(b) model batch size")
    args = p.parse_args(argv)
    if args.tiny:
        args.targets, args.steps, args.horizon, args.iterations = 1, 4, 3, 2
        args.model_updates, args.transitions, args.collect_envs = "0,3", 40, 4
        args.hidden, args.batch = 16, 16
    for name in ("targets", "steps", "horizon", "iterations", "transitions", "collect_envs",
                 "hidden", "batch"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    return run(args)


if __name__ == "__main__":
    main()
