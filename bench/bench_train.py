"""The whole train step: env steps/s of plain SAC and HVAT-SAC, and the time split.

The split comes from configs that switch pieces off, all measured in the same process:

* ``act``: warm-up forever (``lax.cond`` skips every update) -> acting + storing only;
* ``plain``: act + K SAC updates (HVAT off);
* ``hvat-model``: plain + dynamics rounds, planning never due (``plan_every`` huge);
* ``hvat``: the full HVAT-SAC step (model rounds every M, planning every P).

SAC time = plain - act; model time = hvat-model - plain; planning = hvat - hvat-model.
The peer of ``hvat`` is ``plain`` (target on one H100/H200: hvat >= 0.5x plain).
Each variant's compile time is printed on its own (AOT ``lower().compile()``);
``BENCH_TRAIN_PREFILL`` (default 2) sets the chunks run before timing; ``BENCH_TRAIN_CHUNK``
sets the chunk's length in steps (default 100 on a GPU, 50 on the CPU): make it a multiple of
``train.plan_every`` so every timed chunk holds the same number of planning rounds (a chunk
that is not is rejected when the ``hvat`` variant is timed).
"""

from __future__ import annotations

import json
import os
import sys
import time

import jax

from bench.common import row, time_fn
from dexjax.config import Config
from dexjax.envs import make
from dexjax.envs.wrappers import AutoReset
from dexjax.train import step as step_lib


def _cfg(num_envs: int, chunk: int, **over) -> Config:
    base = {"train.num_envs": num_envs, "train.chunk_length": chunk,
            "train.warmup_steps": 0, "train.total_env_steps": num_envs * chunk,
            "replay.capacity": max(100_000, 4 * num_envs * chunk),
            "train.tensorboard": False, "train.progress": False}
    base.update(over)
    return Config().replace(**base).validate()


def _steps_per_s(cfg: Config, prefill_chunks: int, label: str = "") -> tuple[float, float]:
    env = AutoReset(make(cfg.env.task, cfg=cfg.env))
    init, train_step = step_lib.make(cfg, env)
    state = jax.jit(init)(jax.random.PRNGKey(0))
    # Compile ahead of time so the compile time is known (and printed) on its own: the full
    # HVAT program is the slowest compile of the project (GPU: MJX + GAN + iLQR + SAC).
    t0 = time.perf_counter()
    chunk = step_lib.run_chunk.lower(state, train_step=train_step,
                                     length=cfg.train.chunk_length).compile()
    print(f"[bench train] {label}: compiled in {time.perf_counter() - t0:.1f} s",
          file=sys.stderr, flush=True)
    prefill_chunks = int(os.environ.get("BENCH_TRAIN_PREFILL", prefill_chunks))
    for _ in range(prefill_chunks):  # fill buffers, fit the model once, so every piece runs
        state, _ = chunk(state)
    holder = {"s": state}

    def once():
        holder["s"], m = chunk(holder["s"])
        return m

    t = time_fn(once, warmup=1, repeats=3)
    env_steps = cfg.train.num_envs * cfg.train.chunk_length
    return t["median_s"], env_steps / t["median_s"]


def run(quick: bool) -> list[dict]:
    on_gpu = jax.default_backend() == "gpu"
    if quick:
        sizes, chunk = [8], 20
    else:
        sizes, chunk = ([2048], 100) if on_gpu else ([16], 50)
    chunk = int(os.environ.get("BENCH_TRAIN_CHUNK", chunk))
    if chunk < 1:
        raise ValueError(f"BENCH_TRAIN_CHUNK must be a positive number of steps, got {chunk}")
    rows = []
    # GPU: reach only (8 compiled variants for both tasks do not fit one 10-minute device call).
    tasks = ("reach",) if quick or on_gpu else ("reach", "pointer")
    for task in tasks:
        for n in sizes:
            common = {"env.task": task, "train.sac_updates_per_step": 4,
                      "train.model_update_every": 10, "train.plan_every": 10,
                      "train.plan_batch": min(n, 256)}
            if quick:
                common.update({"sac.hidden_sizes": (64, 64), "dynamics.hidden_size": 64,
                               "planner.max_iterations": 5, "train.plan_batch": 8,
                               "sac.batch_size": 64, "dynamics.batch_size": 64})
            variants = {
                "act": {"train.hvat": False, "train.warmup_steps": 10**9},
                "plain": {"train.hvat": False},
                "hvat-model": {"train.hvat": True, "train.plan_every": 10**9},
                "hvat": {"train.hvat": True},
            }
            # BENCH_TRAIN_OVERRIDES='{"planner.scan_unroll": 15}' (JSON) applies to every variant.
            extra = json.loads(os.environ.get("BENCH_TRAIN_OVERRIDES", "{}"))
            common.update(extra)
            tag = {"overrides": extra} if extra else {}
            # BENCH_TRAIN_VARIANTS=hvat (comma list) times a subset, e.g. on a short GPU lease.
            keep = os.environ.get("BENCH_TRAIN_VARIANTS")
            if keep:
                variants = {k: v for k, v in variants.items() if k in keep.split(",")}
            if "hvat" in variants and chunk % common["train.plan_every"]:
                # a round every P steps in chunks of C steps: timed chunks would hold
                # floor(C/P) or ceil(C/P) rounds, and their median would pick one at random
                raise ValueError(
                    f"the chunk ({chunk} steps) is not a multiple of train.plan_every "
                    f"({common['train.plan_every']}): set BENCH_TRAIN_CHUNK to one")
            res = {}
            for name, over in variants.items():
                cfg = _cfg(n, chunk, **{**common, **over})
                res[name] = _steps_per_s(cfg, prefill_chunks=2, label=f"{task} {n} envs {name}")
                # Partial results survive a device call that runs out of time.
                print(f"[bench train] {task} {n} envs {name}: {res[name][0]:.4f} s/chunk, "
                      f"{res[name][1]:.1f} env steps/s", file=sys.stderr, flush=True)
            if set(res) != set(("act", "plain", "hvat-model", "hvat")):
                rows += [row(f"train step {k} ({task})", f"{n} envs x {chunk}", v[0], v[1],
                             "env steps/s", batch=n, **tag) for k, v in res.items()]
                continue
            split = {
                "act_s": res["act"][0],
                "sac_s": res["plain"][0] - res["act"][0],
                "model_s": res["hvat-model"][0] - res["plain"][0],
                "plan_s": res["hvat"][0] - res["hvat-model"][0],
            }
            for name in ("plain", "hvat"):
                peer = ("plain SAC step", res["plain"][1]) if name == "hvat" else \
                    ("act only (env+store)", res["act"][1])
                rows.append(row(f"train step {name} ({task})", f"{n} envs x {chunk}",
                                res[name][0], res[name][1], "env steps/s", peer[0], peer[1],
                                batch=n, **tag, **(split if name == "hvat" else {})))
    return rows


if __name__ == "__main__":
    from bench.__main__ import print_table

    print_table(run(quick=True))
