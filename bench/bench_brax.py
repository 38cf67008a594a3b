"""Brax's own SAC and PPO trainers on our ``pointer`` task, next to dexjax's, same budget.

Peers of issue 8: Brax 0.14.2 (optional extra ``dexjax[brax]``; this bench returns no rows and
says so when Brax is absent) trains through ``dexjax.envs.brax_compat.BraxEnv``; dexjax trains
the same task with matched sizes in the same process:

* SAC: N envs, K gradient updates per vector step (Brax ``grad_updates_per_step``; dexjax
  ``train.sac_updates_per_step``), batch 256, 256x256 nets, HVAT off — the same update ratio.
  dexjax's HVAT-SAC step is reported against the same Brax number.
* PPO: N envs, rollout T, 4 minibatches x 4 epochs, 64x64 policy and value nets (Brax
  ``batch_size * num_minibatches * unroll_length == T * N`` env steps an update).

Throughput is steady-state env steps/s: Brax's ``training/sps`` of its last training epoch,
dexjax's median chunk after warm-up. Brax is given three training epochs (``num_evals=4``):
with ``jax_log_compiles`` its first AND second epochs compile (the second because a leaf of its
carried state changes from weak to strong type after one epoch; our env's states have no weak
leaves), so only the third is warm. Returns: Brax's
``eval/episode_reward`` at the end of its budget (stochastic-policy evaluation on
``num_eval_envs`` episodes), reported for information only — at these budgets neither learns
much and the two evaluators differ (Brax: its own eval episodes; dexjax does not evaluate here).

Brax 0.14.2 calls ``jax.device_put_replicated``, removed in jax 0.10: the one-line shim below
(``dexjax.envs.brax_compat.patch_jax_for_brax``) restores it for this process only.
"""

from __future__ import annotations

import functools
import time

import jax

from bench.common import row, time_fn


def _brax_run(train_fn, **kw) -> tuple[float, float, float]:
    """Runs a Brax trainer; returns (last-epoch sps, final eval return, wall seconds)."""
    seen: list[dict] = []
    t0 = time.perf_counter()
    train_fn(progress_fn=lambda step, m: seen.append(dict(m)), **kw)
    wall = time.perf_counter() - t0
    sps = [float(m["training/sps"]) for m in seen if "training/sps" in m]
    ret = [float(m["eval/episode_reward"]) for m in seen if "eval/episode_reward" in m]
    return (sps[-1] if sps else float("nan")), (ret[-1] if ret else float("nan")), wall


def _ours_sac(task: str, n: int, k: int, chunk: int, hvat: bool) -> float:
    from bench.bench_train import _cfg, _steps_per_s

    cfg = _cfg(n, chunk, **{"env.task": task, "train.sac_updates_per_step": k,
                            "train.hvat": hvat, "train.plan_batch": min(n, 64)})
    return _steps_per_s(cfg, prefill_chunks=1)[1]


def _ours_ppo(task: str, n: int, t: int, iters: int) -> float:
    from dexjax import envs
    from dexjax.config import PPOConfig
    from dexjax.envs.wrappers import AutoReset
    from dexjax.train.onpolicy import _init_seed, make_chunk

    env = AutoReset(envs.make(task))
    cfg = PPOConfig(rollout_length=t, hidden_sizes=(64, 64), num_epochs=4, num_minibatches=4)
    carry = {"c": jax.jit(lambda k: _init_seed(env, cfg, n, k))(jax.random.PRNGKey(0))}
    chunk = make_chunk(env, cfg, iters)

    def once():
        carry["c"], m = chunk(carry["c"])
        return m

    med = time_fn(once, warmup=1, repeats=3)["median_s"]
    return iters * t * n / med


def run(quick: bool) -> list[dict]:
    try:
        from brax.training.agents.ppo import networks as ppo_networks
        from brax.training.agents.ppo import train as brax_ppo
        from brax.training.agents.sac import train as brax_sac
    except ImportError as e:
        print(f"[bench brax] skipped: brax is not installed ({e}); pip install -e '.[brax]'")
        return []
    from dexjax import envs
    from dexjax.envs.brax_compat import BraxEnv, patch_jax_for_brax

    patch_jax_for_brax()

    on_gpu = jax.default_backend() == "gpu"
    task = "pointer"
    n = 16 if quick else (1024 if on_gpu else 16)
    k = 4
    chunk = 20 if quick else 50
    episode_length = envs.make(task).cfg.episode_length
    rows = []

    # --- SAC: Brax vs dexjax at the same N, K, batch, nets
    epochs = 3
    budget = 256 + epochs * chunk * n * (1 if quick else 2)
    sps, ret, wall = _brax_run(
        brax_sac.train, environment=BraxEnv(envs.make(task)), num_timesteps=budget,
        episode_length=episode_length, num_envs=n, num_eval_envs=n, batch_size=256,
        grad_updates_per_step=k, learning_rate=3e-4, discounting=0.99, min_replay_size=256,
        max_replay_size=100_000, num_evals=epochs + 1, seed=0)
    ours_plain = _ours_sac(task, n, k, chunk, hvat=False)
    ours_hvat = _ours_sac(task, n, k, chunk, hvat=True)
    size = f"{n} envs, K={k}, B256"
    rows.append(row(f"dexjax SAC train step ({task})", size, n * chunk / ours_plain, ours_plain,
                    "env steps/s", "Brax SAC train", sps, batch=n, brax_return=ret,
                    brax_wall_s=wall, brax_budget=budget))
    rows.append(row(f"dexjax HVAT-SAC train step ({task})", size, n * chunk / ours_hvat,
                    ours_hvat, "env steps/s", "Brax SAC train", sps, batch=n))

    # --- PPO: Brax vs dexjax, T * N env steps an update, 4 minibatches x 4 epochs
    t = 64
    iters = 2 if quick else 5
    nets = functools.partial(ppo_networks.make_ppo_networks,
                             policy_hidden_layer_sizes=(64, 64),
                             value_hidden_layer_sizes=(64, 64))
    budget = epochs * iters * t * n
    sps, ret, wall = _brax_run(
        brax_ppo.train, environment=BraxEnv(envs.make(task)), num_timesteps=budget,
        episode_length=episode_length, num_envs=n, num_eval_envs=n, unroll_length=t,
        batch_size=n // 4, num_minibatches=4, num_updates_per_batch=4, learning_rate=3e-4,
        discounting=0.99, network_factory=nets, num_evals=epochs + 1, seed=0)
    ours = _ours_ppo(task, n, t, iters)
    rows.append(row(f"dexjax PPO train ({task})", f"{n} envs, T={t}, 4x4", t * n * iters / ours,
                    ours, "env steps/s", "Brax PPO train", sps, batch=n, brax_return=ret,
                    brax_wall_s=wall, brax_budget=budget))
    return rows


if __name__ == "__main__":
    from bench.__main__ import print_table

    print_table(run(quick=True))
