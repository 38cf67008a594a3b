"""The normalised score's "1": iLQR-MPC on the true MJX dynamics (DESIGN.md note 9, issue 7).

On exactly the trainer's evaluation episodes: the same reset keys
(``dexjax.train.evaluate.eval_keys(seed, E)``, so the same start states and goals), the same
episode length ``L`` and the same reward (``env.step``'s ``-cost``). At every control step the
adaptive iLQR kernel plans ``horizon`` steps on ``env.physics_dynamics`` (the simulator itself,
differentiated with ``jacfwd``) from the current physics state, the first control is applied
with ``env.step``, and the plan is shifted as the next warm start (``planner.mpc``'s scheme).
The planner's stage cost is ``env.cost(physics_to_s(x_t, u_t), u_t, goal)`` (as Fig. 10),
while the reward scores the state after the step; the oracle is therefore a strong
controller, not a bound: a learned policy may score above 1.

The result (per-episode and mean returns, the random policy's return on the same episodes,
timings) is cached as JSON under ``experiments/results/oracle/`` keyed by (task, seed, E, L,
horizon, iterations, env-config hash), because it is expensive (one iLQR through MJX per
control step; ~1 min of compile on CPU).

Usage: ``python experiments/oracle.py --task pointer --episodes 4 --length 100
[--horizon 10 --iterations 20] [--tiny] [--force]``. This CLI uses ``EnvConfig(task=...)``
with its default fields, so its cache entry is the one a study uses only where the study's env
config is the default; to fill the cache a ``compare`` budget reads, run
``python -m experiments compare --gpu-sized --tasks reach --oracle-only`` (any budget flag).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dexjax.config import EnvConfig, PlannerConfig  # noqa: E402

CACHE = ROOT / "experiments" / "results" / "oracle"


def cache_path(env_cfg: EnvConfig, seed: int, episodes: int, length: int, horizon: int,
               iterations: int, cache_dir: Path | None = None) -> Path:
    """JSON file of one oracle measurement (the env config enters through a short hash);
    ``cache_dir`` defaults to the module's ``CACHE``."""
    cache_dir = CACHE if cache_dir is None else cache_dir
    h = hashlib.sha1(json.dumps(dataclasses.asdict(env_cfg), sort_keys=True).encode())
    return Path(cache_dir) / (f"{env_cfg.task}_seed{seed}_E{episodes}_L{length}_H{horizon}"
                              f"_it{iterations}_{h.hexdigest()[:8]}.json")


def make_episode(env, length: int, pcfg: PlannerConfig):
    """``episode(reset_key) -> metrics`` of receding-horizon iLQR on the true dynamics."""
    from dexjax.planner import ilqr
    from dexjax.planner.mpc import shift_plan

    def cost_fn(goal, x, u, t):
        return env.cost(env.physics_to_s(x, u), u, goal)

    def episode(reset_key):
        state = env.reset(reset_key)
        U0 = jnp.zeros((pcfg.horizon, env.action_size))

        def body(carry, _):
            st, U = carry
            x = env.physics_state(st)
            _, Uplan, info = ilqr(env.physics_dynamics, cost_fn, x, U, pcfg, (), st.goal)
            nxt = env.step(st, jnp.clip(Uplan[0], -1.0, 1.0))
            return (nxt, shift_plan(Uplan)), (nxt.reward, nxt.metrics["distance"],
                                              info.iterations)

        _, (rewards, dist, iters) = jax.lax.scan(body, (state, U0), None, length=length)
        return {"return": rewards.sum(), "distance_final": dist[-1],
                "distance_mean": dist.mean(), "iterations": iters.mean()}

    return episode


def oracle(env_cfg: EnvConfig, seed: int, episodes: int, length: int, horizon: int = 10,
           iterations: int = 20, force: bool = False, cache_dir: Path | None = None) -> dict:
    """Mean iLQR-MPC return on the trainer's evaluation episodes (cached).

    Args:
      env_cfg: the env config of the runs being normalised (``cfg.env``).
      seed: ``cfg.train.seed`` (fixes the evaluation goals and start states).
      episodes: ``cfg.train.eval_episodes``; length: ``cfg.train.eval_episode_length``.
      horizon, iterations: planner horizon (paper's MPC experiment: 10) and iLQR iterations.
      force: recompute even if cached.

    Returns:
      dict with ``return`` (mean), ``returns`` (per episode), ``random_return`` (uniform random
      policy on the same episodes, as the trainer computes it), distances, timings, the key.
    """
    from dexjax import envs
    from dexjax.train import evaluate as ev

    path = cache_path(env_cfg, seed, episodes, length, horizon, iterations, cache_dir)
    if path.exists() and not force:
        return json.loads(path.read_text())
    env = envs.make(env_cfg.task, cfg=env_cfg)
    pcfg = PlannerConfig(horizon=horizon, max_iterations=iterations)
    keys = ev.eval_keys(seed, episodes)
    t0 = time.perf_counter()
    m = jax.jit(jax.vmap(make_episode(env, length, pcfg)))(keys)
    m = jax.device_get(m)
    wall = time.perf_counter() - t0
    _, evaluate_random = ev.make_evaluator(env, None, episodes, length, seed)
    rnd = jax.device_get(evaluate_random())
    out = {
        "task": env_cfg.task, "seed": seed, "episodes": episodes, "length": length,
        "horizon": horizon, "iterations": iterations, "env": dataclasses.asdict(env_cfg),
        "return": float(np.mean(m["return"])), "returns": np.asarray(m["return"]).tolist(),
        "distance_final": float(np.mean(m["distance_final"])),
        "distance_mean": float(np.mean(m["distance_mean"])),
        "mean_ilqr_iterations": float(np.mean(m["iterations"])),
        "random_return": float(np.mean(rnd["return"])),
        "random_distance_final": float(np.mean(rnd["distance_final"])),
        "wall_s_incl_compile": wall, "device": jax.devices()[0].device_kind,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pointer", choices=("reach", "pointer"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--length", type=int, default=100)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--tiny", action="store_true",
                   help="2 episodes of 25 steps, horizon 3, 2 iterations, 2 sub-steps")
    p.add_argument("--force", action="store_true")
    a = p.parse_args(argv)
    env_cfg = EnvConfig(task=a.task)
    if a.tiny:
        a.episodes, a.length, a.horizon, a.iterations = 2, 25, 3, 2
        env_cfg = dataclasses.replace(env_cfg, episode_length=25, sim_substeps=2)
    res = oracle(env_cfg, a.seed, a.episodes, a.length, a.horizon, a.iterations, a.force)
    print(json.dumps({k: v for k, v in res.items() if k != "env"}, indent=2))
    return res


if __name__ == "__main__":
    main()
