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
control step; ~1 min of compile on CPU; the ``--gpu-sized`` one, 16 x 500 steps at 20
iterations, does not fit one 10-minute device command). It is therefore computed in segments
of 50 control steps, each saved to ``<key>.partial.npz`` beside the JSON: a killed run loses
at most one segment, and the next call resumes it.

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


def make_mpc(env, pcfg: PlannerConfig):
    """``(start, body)`` of receding-horizon iLQR on the true dynamics, for one episode:
    ``start(reset_key) -> carry`` (the reset state and a zero warm start ``[H, A]``) and the
    ``lax.scan`` body ``body(carry, None) -> (carry, (reward, distance, iLQR iterations))``
    of one control step."""
    from dexjax.planner import ilqr
    from dexjax.planner.mpc import shift_plan

    def cost_fn(goal, x, u, t):
        return env.cost(env.physics_to_s(x, u), u, goal)

    def start(reset_key):
        return env.reset(reset_key), jnp.zeros((pcfg.horizon, env.action_size))

    def body(carry, _):
        st, U = carry
        x = env.physics_state(st)
        _, Uplan, info = ilqr(env.physics_dynamics, cost_fn, x, U, pcfg, (), st.goal)
        nxt = env.step(st, jnp.clip(Uplan[0], -1.0, 1.0))
        return (nxt, shift_plan(Uplan)), (nxt.reward, nxt.metrics["distance"], info.iterations)

    return start, body


def make_episode(env, length: int, pcfg: PlannerConfig):
    """``episode(reset_key) -> metrics`` of receding-horizon iLQR on the true dynamics (the
    whole episode as one scan; ``oracle`` runs the same steps in resumable segments)."""
    start, body = make_mpc(env, pcfg)

    def episode(reset_key):
        _, (rewards, dist, iters) = jax.lax.scan(body, start(reset_key), None, length=length)
        return {"return": rewards.sum(), "distance_final": dist[-1],
                "distance_mean": dist.mean(), "iterations": iters.mean()}

    return episode


def segment_length(length: int, segment: int) -> int:
    """The largest divisor of ``length`` that is at most ``segment`` (one compiled segment)."""
    return max(d for d in range(1, max(1, min(segment, length)) + 1) if length % d == 0)


def _save_partial(path: Path, carry, outs: dict, done: int, wall: float, calls: int,
                  devices: str = "") -> None:
    leaves = jax.tree_util.tree_leaves(jax.device_get(carry))
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, done=done, wall=wall, calls=calls, devices=devices,
             **{f"out_{k}": v for k, v in outs.items()},
             **{f"leaf{i}": np.asarray(x) for i, x in enumerate(leaves)})
    tmp.replace(path)  # atomic: a kill mid-write keeps the previous partial


def _load_partial(path: Path, carry):
    """``(carry, outs, done, wall, calls, devices)`` from a partial file (``devices``: the
    comma-joined device kinds that ran its segments), checked against ``carry``'s
    structure (ValueError naming the file if it does not fit)."""
    z = np.load(path)
    leaves, treedef = jax.tree_util.tree_flatten(carry)
    n = sum(k.startswith("leaf") for k in z.files)
    stored = [z[f"leaf{i}"] for i in range(n)]
    if n != len(leaves) or any(a.shape != b.shape or a.dtype != b.dtype
                               for a, b in zip(stored, leaves)):
        raise ValueError(f"partial oracle file {path} does not match this oracle's state; "
                         "delete it or pass force=True (--force-oracle)")
    outs = {k[4:]: z[k] for k in z.files if k.startswith("out_")}
    return (jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in stored]), outs,
            int(z["done"]), float(z["wall"]), int(z["calls"]),
            str(z["devices"]) if "devices" in z.files else "")


def oracle(env_cfg: EnvConfig, seed: int, episodes: int, length: int, horizon: int = 10,
           iterations: int = 20, force: bool = False, cache_dir: Path | None = None,
           segment: int = 50, max_segments: int | None = None,
           batch_mode: str = "auto") -> dict | None:
    """Mean iLQR-MPC return on the trainer's evaluation episodes (cached, resumable).

    The episodes run in segments of ``segment_length(length, segment)`` control steps (one
    compiled, vmapped scan each); after every segment the MPC state and the per-step outputs
    are saved to ``<cache file>.partial.npz``, and a later call continues from there (so an
    oracle longer than one device command is computed over several, each killed by its
    timeout). The segments reproduce the single-scan episode (``make_episode``; tested).

    Args:
      env_cfg: the env config of the runs being normalised (``cfg.env``).
      seed: ``cfg.train.seed`` (fixes the evaluation goals and start states).
      episodes: ``cfg.train.eval_episodes``; length: ``cfg.train.eval_episode_length``.
      horizon, iterations: planner horizon (paper's MPC experiment: 10) and iLQR iterations.
      force: recompute even if cached (and drop a partial result).
      segment: control steps per compiled segment (at most).
      max_segments: stop after this many segments in this call (partial saved; returns None).
      batch_mode: how the episodes are batched (``planner.batch_solver``): ``"auto"`` runs them
        one after another with ``lax.map`` on a single CPU device (a vmapped batch hangs
        there, see the comment below) and as one ``vmap`` elsewhere; results agree to float
        rounding either way, so the cache key does not include it.

    Returns:
      dict with ``return`` (mean), ``returns`` (per episode), ``random_return`` (uniform random
      policy on the same episodes, as the trainer computes it), distances, timings, the key;
      ``None`` when stopped by ``max_segments`` before the end.
    """
    from dexjax import envs
    from dexjax.planner import batch_solver
    from dexjax.train import evaluate as ev

    path = cache_path(env_cfg, seed, episodes, length, horizon, iterations, cache_dir)
    partial = path.with_name(path.stem + ".partial.npz")
    if path.exists() and not force:
        return json.loads(path.read_text())
    env = envs.make(env_cfg.task, cfg=env_cfg)
    pcfg = PlannerConfig(horizon=horizon, max_iterations=iterations)
    keys = ev.eval_keys(seed, episodes)
    start, body = make_mpc(env, pcfg)
    seg = segment_length(length, segment)
    # Episodes one after another (``lax.map``) on a single CPU device, batched elsewhere: the
    # vmapped MPC (4 episodes x iLQR-on-MJX while loops) never returns from its first segment
    # under jax 0.10.2's CPU runtime (every worker thread idle, the caller blocked in
    # ``Execute``; 8 of 8 tries in session 15, with and without async dispatch, multi-threaded
    # Eigen, XNNPACK or the thunk runtime), while one episode at a time completes.
    run = jax.jit(batch_solver(lambda c: jax.lax.scan(body, c, None, length=seg),
                               mode=batch_mode))
    t0 = time.perf_counter()
    carry = jax.jit(jax.vmap(start))(keys)
    outs = {"reward": np.zeros((episodes, 0), np.float32),
            "distance": np.zeros((episodes, 0), np.float32),
            "iterations": np.zeros((episodes, 0), np.float32)}
    done, wall0, calls, devices = 0, 0.0, 1, ""
    path.parent.mkdir(parents=True, exist_ok=True)
    if partial.exists() and not force:
        carry, outs, done, wall0, calls, devices = _load_partial(partial, carry)
        if done % seg or outs["reward"].shape != (episodes, done):
            raise ValueError(f"partial oracle file {partial} stopped at step {done}, which "
                             f"segments of {seg} steps do not continue; pass the segment it "
                             "was made with, or force=True")
        calls += 1
        print(f"[oracle] {path.name}: resuming at step {done}/{length}", flush=True)
    for _ in range(length // seg if max_segments is None else max_segments):
        if done >= length:
            break
        carry, ys = run(carry)
        ys = jax.device_get(ys)  # [E, seg] each
        for k, y in zip(("reward", "distance", "iterations"), ys):
            outs[k] = np.concatenate([outs[k], np.asarray(y, np.float32)], axis=1)
        done += seg
        here = jax.devices()[0].device_kind
        if here not in devices.split(","):
            devices = ",".join(d for d in (devices, here) if d)
        _save_partial(partial, carry, outs, done, wall0 + time.perf_counter() - t0, calls,
                      devices)
        print(f"[oracle] {path.name}: {done}/{length} steps, "
              f"{wall0 + time.perf_counter() - t0:.0f} s", flush=True)
    if done < length:
        return None
    wall = wall0 + time.perf_counter() - t0
    _, evaluate_random = ev.make_evaluator(env, None, episodes, length, seed)
    rnd = jax.device_get(evaluate_random())
    returns = outs["reward"].sum(axis=1)
    out = {
        "task": env_cfg.task, "seed": seed, "episodes": episodes, "length": length,
        "horizon": horizon, "iterations": iterations, "env": dataclasses.asdict(env_cfg),
        "return": float(np.mean(returns)), "returns": returns.tolist(),
        "distance_final": float(np.mean(outs["distance"][:, -1])),
        "distance_mean": float(np.mean(outs["distance"])),
        "mean_ilqr_iterations": float(np.mean(outs["iterations"])),
        "random_return": float(np.mean(rnd["return"])),
        "random_distance_final": float(np.mean(rnd["distance_final"])),
        "wall_s_incl_compile": wall, "calls": calls, "segment": seg,
        "device": devices, "random_policy_device": jax.devices()[0].device_kind,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    partial.unlink(missing_ok=True)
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
    p.add_argument("--segment", type=int, default=50,
                   help="control steps per saved segment (resume granularity)")
    p.add_argument("--force", action="store_true")
    a = p.parse_args(argv)
    env_cfg = EnvConfig(task=a.task)
    if a.tiny:
        a.episodes, a.length, a.horizon, a.iterations = 2, 25, 3, 2
        env_cfg = dataclasses.replace(env_cfg, episode_length=25, sim_substeps=2)
    res = oracle(env_cfg, a.seed, a.episodes, a.length, a.horizon, a.iterations, a.force,
                 segment=a.segment)
    print(json.dumps({k: v for k, v in res.items() if k != "env"}, indent=2))
    return res


if __name__ == "__main__":
    main()
