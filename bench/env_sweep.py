"""GPU diagnostic for the batched env step (issue 8): what the env's control step costs at the
issue's 16384 envs and above, with the physics sub-steps as a loop or unrolled. Not part of
``make bench`` (its sizes are for a GPU); run
``python -m bench.env_sweep [--tasks reach,pointer] [--sizes 16384,65536]
[--variants fori,unroll,raw] [--out DIR]``.

Same rollout as ``bench/bench_env.py`` (``jit(scan(vmap(env.step)))``, 20 control steps, fixed
random actions); the variants change only how one control step runs its ``sim_substeps``
``mjx.step`` calls:

* ``fori``: ``lax.fori_loop`` (the env's code, ``Hand.control_step``);
* ``unroll``: a Python loop, so the sub-steps are one straight-line program that XLA can fuse
  across and that has no device loop (and no loop-predicate round trip) of its own;
* ``raw``: no env at all, only ``d.ctrl`` set from the action and the ``fori_loop`` of
  ``mjx.step`` (what MJX itself costs at this size: the bound under the env's own work of
  kinematics for the observation, reward, NaN guard and auto-reset). Its "observation" is
  ``qpos``, so its difference column is not comparable;
* ``substep``: one vmapped ``mjx.step`` alone (one physics sub-step, no loop), with the number
  of kernels its compiled program launches (``kernels``: fusion and custom-call sites, counted
  in the compiled HLO text: static sites, so a loop body's kernels (the constraint solver's)
  count once though they run once a trip; a few plain ops may launch kernels too) and the
  time per site (``us_per_kernel``): on a GPU, a step bound by its kernel count sits near a
  few microseconds a kernel whatever the batch. Its ``control_steps_per_s`` is sub-steps/s.

Each row records the final observations' largest difference to the first variant of its task
and size (0 when the variants compute the same thing) and is printed as one JSON line as soon
as it is measured; all rows go to ``<out>/env_sweep-default.json`` (``env_sweep-cb.json`` when
``XLA_FLAGS`` turns command buffers on). XLA flags (for example
``XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL``, CUDA graphs for loops) are
set from the environment by the caller and recorded in each row.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
from mujoco import mjx

from bench.bench_env import STEPS, make_rollout
from bench.common import time_fn


def _unrolled(hand):
    """``Hand.control_step`` with the sub-steps as a Python loop."""
    def control_step(d):
        for _ in range(hand.cfg.sim_substeps):
            d = mjx.step(hand.mx, d)
        return d
    return control_step


def _rollout_time(env, n: int, steps: int):
    rollout, st0, acts = make_rollout(env, n, steps)
    t = time_fn(lambda: rollout(st0, acts), warmup=1, repeats=5)
    return t, rollout(st0, acts)


def _raw_time(env, n: int, steps: int):
    """The same rollout with only MJX: ctrl from the action, ``sim_substeps`` ``mjx.step``."""
    hand = env.hand
    _, st0, acts = make_rollout(env, n, steps)  # the same reset states and actions
    d0 = st0.data

    @jax.jit
    def rollout(d, acts):
        def one(d, a):
            return hand.control_step(d.replace(ctrl=hand.ctrl_from_action(a)))

        def body(d, a):
            return jax.vmap(one)(d, a), ()
        return jax.lax.scan(body, d, acts)[0].qpos

    t = time_fn(lambda: rollout(d0, acts), warmup=1, repeats=5)
    return t, rollout(d0, acts)


def count_kernels(compiled_text: str) -> int:
    """Fusion and custom-call sites in a compiled HLO module's text (kernel launches, roughly).

    Fused computations hold plain ops, so only the call sites (``= ... fusion(`` and
    ``custom-call(``) are counted, wherever they sit (entry or loop bodies)."""
    return len(re.findall(r"\b(?:fusion|custom-call)\(", compiled_text))


def _substep_time(env, n: int):
    """One vmapped ``mjx.step`` from the reset states: (timing, qpos, kernel count)."""
    hand = env.hand
    _, st0, _ = make_rollout(env, n, 1)
    step = jax.jit(jax.vmap(lambda d: mjx.step(hand.mx, d)))
    kernels = count_kernels(step.lower(st0.data).compile().as_text())
    t = time_fn(lambda: step(st0.data).qpos, warmup=1, repeats=20)
    return t, step(st0.data).qpos, kernels


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="reach,pointer")
    ap.add_argument("--sizes", default="16384")
    ap.add_argument("--variants", default="fori,unroll,raw")
    ap.add_argument("--out", default=".")
    args = ap.parse_args(argv)

    variants = args.variants.split(",")
    unknown = sorted(set(variants) - {"fori", "unroll", "raw", "substep"})
    if unknown:
        raise SystemExit(f"unknown variant(s) {unknown} (choose from fori, unroll, raw, substep)")

    import dexjax.envs as E

    rows = []
    flags = os.environ.get("XLA_FLAGS", "")
    for task in args.tasks.split(","):
        for n in [int(s) for s in args.sizes.split(",")]:
            first = None
            for variant in variants:
                env = E.make(task)
                if variant == "unroll":
                    env.hand.control_step = _unrolled(env.hand)
                extra = {}
                if variant == "substep":
                    t, obs, k = _substep_time(env, n)
                    extra = {"kernels": k, "us_per_kernel": t["median_s"] / k * 1e6}
                else:
                    t, obs = (_raw_time if variant == "raw" else _rollout_time)(env, n, STEPS)
                steps = 1 if variant == "substep" else STEPS
                diff = None
                if variant not in ("raw", "substep"):
                    first = obs if first is None else first
                    diff = float(jnp.max(jnp.abs(obs - first)))
                r = {"task": task, "envs": n, "variant": variant, "steps": steps, **t, **extra,
                     "control_steps_per_s": n * steps / t["median_s"],
                     "max_obs_diff_vs_first": diff,
                     "xla_flags": flags, "device": jax.devices()[0].device_kind}
                print(json.dumps(r), flush=True)
                rows.append(r)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    tag = "cb" if "command_buffer" in flags else "default"
    (Path(args.out) / f"env_sweep-{tag}.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
