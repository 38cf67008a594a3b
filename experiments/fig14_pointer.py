"""Figs. 13-14: a trained HVAT-SAC policy turning the pointer to several random targets.

Runs the deterministic policy of seed 0 of a trained pointer run for ``--targets`` episodes
(fresh random goals and start angles from ``--seed``) and writes, under ``--out``
(``experiments/results/fig14/``):

- ``fig14_pointer.png``: pointer angle (degrees) against time, one colour per target, the
  target angle dashed (Fig. 14);
- ``fig14_angles.csv``: ``target, t_s, angle_deg, goal_deg, error_deg``;
- ``fig13_pointer.gif``: the first episode rendered from the scene camera (Fig. 13);
- ``fig14.md``: final angle errors and where the policy came from.

``--run-dir`` takes a run folder written by ``dexjax.train`` (its ``config.json`` and the
newest valid checkpoint, restored with ``dexjax.checkpoint.Checkpointer``); without it a small
HVAT-SAC pointer run is trained first (``--tiny``: a few hundred env steps, to exercise the
pipeline, not to turn the pointer).

Usage: ``python -m experiments fig14_pointer [--run-dir runs/X] [--tiny] [--targets 4]
[--steps 150]``.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

OUT = ROOT / "experiments" / "results" / "fig14"


def _train_small(tiny: bool, out: Path) -> Path:
    import dexjax
    from dexjax.config import Config

    over = {"env.task": "pointer", "train.agent": "sac", "train.hvat": True,
            "train.tensorboard": False, "train.progress": False, "train.checkpoint_every": 0,
            "train.run_dir": str(out / "train_runs"), "train.run_name": "fig14-pointer"}
    if tiny:
        from experiments.compare import TINY

        over.update({**TINY.common, **TINY.offpolicy, "train.num_envs": 4,
                     "train.chunk_length": 50, "train.total_env_steps": 400})
    else:
        # The compare study's cpu-small settings, which turned the pointer to a normalised
        # score of 0.79 (IQM of 5 seeds) in 100k env steps (experiments/results/
        # compare-cpu-pointer-100k); ~5 min for one seed on 2 CPU cores.
        from experiments.compare import DEFAULT

        over.update({**DEFAULT.common, **DEFAULT.offpolicy, "train.total_env_steps": 100_000,
                     "train.chunk_length": 100})
    cfg = Config().replace(**over).validate()
    from experiments.compare import set_aside

    set_aside(Path(cfg.train.run_dir) / cfg.train.run_name)
    res = dexjax.train(cfg)
    return res


def policy_from_result(res):
    """``(cfg, env, act_fn, policy)`` of seed 0 of a ``TrainResult`` just trained."""
    from dexjax import envs
    from dexjax.config import Config
    from dexjax.train import step as step_lib
    from dexjax.train.state import unstack_seed

    cfg = Config.from_json((res.run_dir / "config.json").read_text())
    env = envs.make(cfg.env.task, cfg=cfg.env)
    agent = step_lib.make_agent(cfg, env.observation_size, env.action_size)
    return (cfg, env, lambda st, obs, k: agent.act(st, obs, k, True),
            unstack_seed(res.state.seeds.agent, 0))


def load_policy(run_dir: Path):
    """``(cfg, env, act_fn)`` of seed 0 of a trained off-policy run folder."""
    from dexjax import envs
    from dexjax.checkpoint import Checkpointer
    from dexjax.config import Config
    from dexjax.envs.wrappers import AutoReset
    from dexjax.train import step as step_lib
    from dexjax.train.state import unstack_seed

    cfg = Config.from_json((run_dir / "config.json").read_text())
    if cfg.env.task != "pointer" or cfg.train.agent == "ppo":
        raise SystemExit(f"{run_dir}: need an off-policy pointer run, got task "
                         f"{cfg.env.task!r}, agent {cfg.train.agent!r}")
    train_env = AutoReset(envs.make(cfg.env.task, cfg=cfg.env))
    init, _ = step_lib.make(cfg, train_env)
    target = jax.jit(init)(jax.random.PRNGKey(cfg.train.seed))
    state, _, _ = Checkpointer(run_dir / "checkpoints").restore(target)
    agent = step_lib.make_agent(cfg, train_env.observation_size, train_env.action_size)
    policy = unstack_seed(state.seeds.agent, 0)
    env = envs.make(cfg.env.task, cfg=cfg.env)
    return cfg, env, lambda st, obs, k: agent.act(st, obs, k, True), policy


def run(args) -> dict:
    from dexjax.envs import hand as H
    from dexjax.train import evaluate as ev

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.run_dir:
        run_dir = Path(args.run_dir)
        cfg, env, act_fn, policy = load_policy(run_dir)
    else:  # the state in hand: no checkpoint round trip needed
        res = _train_small(args.tiny, out)
        run_dir = res.run_dir
        cfg, env, act_fn, policy = policy_from_result(res)
    episode = ev.make_episode(env, args.steps, act_fn, with_trajectory=True)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(args.seed), 14), args.targets)
    _, traj = jax.jit(jax.vmap(episode, in_axes=(None, 0, 0)))(policy, keys, keys)
    s, goal = np.asarray(traj.s), np.asarray(traj.goal)        # [K, T, n], [K, T, 2]
    angle = np.degrees(np.arctan2(s[..., H.S_POINTER][..., 1], s[..., H.S_POINTER][..., 0]))
    goal_deg = np.degrees(np.arctan2(goal[..., 1], goal[..., 0]))
    err = (angle - goal_deg + 180.0) % 360.0 - 180.0
    t = (np.arange(args.steps) + 1) * cfg.env.ctrl_dt
    with open(out / "fig14_angles.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["target", "t_s", "angle_deg", "goal_deg", "error_deg"])
        for k in range(args.targets):
            for i in range(args.steps):
                w.writerow([k, f"{t[i]:.3f}", f"{angle[k, i]:.3f}", f"{goal_deg[k, i]:.3f}",
                            f"{err[k, i]:.3f}"])
    _plot(t, angle, goal_deg, out / "fig14_pointer.png")
    gif = out / "fig13_pointer.gif"
    try:
        from dexjax.envs import render

        first = jax.tree.map(lambda x: x[0], traj)
        render.write_video(render.render(env, first), str(gif),
                           fps=int(round(1.0 / cfg.env.ctrl_dt)))
        gif_note = f"`{gif.name}` (episode 0)"
    except Exception as e:  # rendering needs EGL; the figure must not depend on it
        gif_note = f"GIF skipped: {e}"
    origin = ("tiny smoke run" if args.tiny and not args.run_dir else
              f"trained run: {cfg.train.agent.upper()}{' + HVAT' if cfg.train.hvat else ''}, "
              f"{cfg.train.total_env_steps} env steps, {cfg.train.num_envs} envs, "
              f"nets {cfg.sac.hidden_sizes}")
    try:
        run_dir = Path(run_dir).resolve().relative_to(ROOT)
    except ValueError:
        pass
    md = ["# Fig. 14: pointer angle under the trained HVAT-SAC policy", "",
          f"Policy: seed 0 of `{run_dir}` ({origin}); {args.targets} random "
          f"targets, {args.steps} steps of {cfg.env.ctrl_dt} s.", "",
          "| target | goal (deg) | start (deg) | final (deg) | final error (deg) |",
          "|---|---|---|---|---|"]
    md += [f"| {k} | {goal_deg[k, 0]:.1f} | {angle[k, 0]:.1f} | {angle[k, -1]:.1f} | "
           f"{err[k, -1]:.1f} |" for k in range(args.targets)]
    md += ["", f"Mean |final error| {np.abs(err[:, -1]).mean():.1f} deg. Figure "
           "`fig14_pointer.png`; video " + gif_note + "."]
    (out / "fig14.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return {"final_abs_error_deg": float(np.abs(err[:, -1]).mean()), "run_dir": str(run_dir)}


def _plot(t, angle, goal_deg, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for k in range(angle.shape[0]):
        (line,) = ax.plot(t, angle[k], lw=1.5, label=f"target {k}")
        ax.axhline(goal_deg[k, 0], color=line.get_color(), ls="--", lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("pointer angle (deg)")
    ax.set_ylim(-185, 185)
    ax.legend(fontsize=8)
    ax.set_title("Pointer orientation (dashed: targets)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run-dir", default=None, help="trained pointer run folder")
    p.add_argument("--tiny", action="store_true", help="train a tiny run; 2 targets, 25 steps")
    p.add_argument("--targets", type=int, default=4)
    p.add_argument("--steps", type=int, default=150, help="control steps per target")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(OUT))
    args = p.parse_args(argv)
    if args.tiny:
        args.targets, args.steps = 2, 25
    return run(args)


if __name__ == "__main__":
    main()
