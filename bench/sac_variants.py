"""A/B of the SAC update's layout choices (issue 8): ``python -m bench.sac_variants [--g G]
[--rounds R] [--out DIR]``. Not part of ``make bench``.

Same step and sizes as ``bench/bench_sac.py`` (plain, B256, 256x256, obs 30, act 6, minibatch
sampled on device), G fused updates a call, the variants timed in interleaved rounds in one
process and compared by their medians:

* ``separate``: the twin critic as two MLPs (the library's layout until session 8);
* ``stacked``: the two heads as one ``nn.vmap``-ed MLP, parameters ``[2, ...]``
  (``nets.TwinQNetwork`` since session 8): every critic matmul becomes one batched matmul of
  both heads (half the kernels of the critic's forward and backward passes). Session 8, H100:
  1.13x / 1.12x over ``separate`` in two runs; 2-core CPU 0.94-0.98x;
* ``*_bf16``: the same under ``jax.default_matmul_precision("bfloat16")`` (on the H100
  identical results and times to the default: f32 matmuls already run as TF32 there).

Rows are printed as JSON lines and written to ``<out>/sac_variants.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from bench import bench_sac
from dexjax import nets
from dexjax.agents import sac
from dexjax.config import SACConfig


class SeparateTwinQ(nn.Module):
    """Twin Q as two MLPs ``q0``, ``q1``: ``(obs [..., o], action [..., a]) -> [..., 2]``."""

    hidden_sizes: tuple = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        qs = [nets.MLP(tuple(self.hidden_sizes) + (1,), name=f"q{i}")(x)[..., 0]
              for i in range(2)]
        return jnp.stack(qs, axis=-1)


def _variant(layout: str, precision: str | None, g: int, key, bufs: tuple):
    """(compiled fused update, its initial state) with ``nets.TwinQNetwork`` swapped while the
    state is initialised and the update traced for ``(state, key, *bufs)`` (restored
    afterwards)."""
    library = nets.TwinQNetwork
    nets.TwinQNetwork = SeparateTwinQ if layout == "separate" else library
    ctx = jax.default_matmul_precision(precision) if precision else contextlib.nullcontext()
    try:
        with ctx:
            state = sac.init(key, SACConfig(), bench_sac.OBS, bench_sac.ACT)
            fn = bench_sac._ours(g, 0.0)
            compiled = fn.lower(state, key, *bufs).compile()
    finally:
        nets.TwinQNetwork = library
    return compiled, state



def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    on_gpu = jax.default_backend() == "gpu"
    p.add_argument("--g", type=int, default=1000 if on_gpu else 50)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--capacity", type=int, default=1_000_000 if on_gpu else 100_000)
    p.add_argument("--variants", default="separate,stacked,separate_bf16,stacked_bf16")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    k_real, k_init, k_run = jax.random.split(jax.random.PRNGKey(0), 3)
    buf = bench_sac._filled_buffer(k_real, args.capacity)
    bufs = (buf, buf)
    fns, losses = {}, {}
    for v in args.variants.split(","):
        layout, _, prec = v.partition("_")
        fn, st = _variant(layout, {"bf16": "bfloat16"}.get(prec), args.g, k_init, bufs)
        losses[v] = float(jax.block_until_ready(fn(st, k_run, *bufs))[1])  # warm-up
        fns[v] = (fn, st)
    times = {v: [] for v in fns}
    for _ in range(args.rounds):
        for v, (fn, st) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(st, k_run, *bufs))
            times[v].append(time.perf_counter() - t0)
    base = float(np.median(times[next(iter(times))]))
    rows = []
    for v, ts in times.items():
        med = float(np.median(ts))
        r = {"variant": v, "g": args.g, "median_s": med, "updates_per_s": args.g / med,
             "vs_first": base / med, "final_critic_loss": losses[v],
             "device": jax.devices()[0].device_kind, "rounds": args.rounds}
        print(json.dumps(r), flush=True)
        rows.append(r)
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "sac_variants.json").write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
