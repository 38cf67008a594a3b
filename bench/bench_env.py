"""Batched MJX env steps/s (reach, pointer) against MuJoCo C ``mj_step`` on one core.

Ours: ``jit(scan(vmap(env.step)))`` over N envs with fixed random actions; throughput is
control steps (env steps) per second summed over envs. Peer: the same MJCF with the same
timestep and solver settings stepped by ``mujoco.mj_step`` in one Python thread, one control
step = ``sim_substeps`` ``mj_step`` calls. Second peer (when ``playground`` is installed):
MuJoCo Playground's ``FingerTurnEasy`` (dm_control finger: one 2-joint finger turning a hinged
spinner, 4 substeps of 5 ms a 20 ms control step) under MJX with ``impl="jax"``, stepped by
the same rollout at the same N, against our ``pointer`` task (the closest of ours: fingertips
turning a hinged blade).
"""

from __future__ import annotations

import time

import jax
import mujoco
import numpy as np

from bench.common import row, time_fn

STEPS = 20  # control steps per timed scan


def make_rollout(env, n: int, steps: int):
    """``(rollout, st0, acts)``: ``rollout(st0, acts)`` runs ``steps`` control steps of ``n``
    vmapped envs from their reset states under fixed random actions ``[steps, n, A]`` and
    returns the final observations ``[n, obs]`` (``reset``/``step``/``action_size``/``.obs``
    interface: dexjax and Playground envs alike)."""
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    st0 = jax.jit(jax.vmap(env.reset))(keys)
    acts = jax.random.uniform(jax.random.PRNGKey(1), (steps, n, env.action_size),
                              minval=-1.0, maxval=1.0)

    @jax.jit
    def rollout(st, acts):
        def body(st, a):
            st = jax.vmap(env.step)(st, a)
            return st, ()
        return jax.lax.scan(body, st, acts)[0].obs

    return rollout, st0, acts


def _ours(env, n: int, steps: int) -> float:
    """Seconds for ``steps`` control steps of ``n`` vmapped envs."""
    rollout, st0, acts = make_rollout(env, n, steps)
    t = time_fn(lambda: rollout(st0, acts), warmup=1, repeats=3)
    return t["median_s"]


def _peer(env, control_steps: int) -> float:
    """Seconds for ``control_steps`` control steps of MuJoCo C on one core."""
    m = env.mj_model
    d = mujoco.MjData(m)
    hand = env.hand
    d.qpos[hand.hand_qpos] = [0, 0, 0.3, 0, 0, 0.3]
    rng = np.random.default_rng(0)
    mid, half = np.asarray(hand.ctrl_mid), np.asarray(hand.ctrl_half)
    acts = rng.uniform(-1, 1, (control_steps, env.action_size))
    t0 = time.perf_counter()
    for a in acts:
        d.ctrl[:] = mid + a * half
        for _ in range(env.cfg.sim_substeps):
            mujoco.mj_step(m, d)
    return time.perf_counter() - t0


def _playground_finger():
    """Playground's FingerTurnEasy under MJX (``impl="jax"``, DESIGN.md), or None."""
    try:
        from mujoco_playground import registry
    except ImportError as e:
        print(f"[bench env] Playground peer skipped: {e} (pip install playground)")
        return None
    return registry.load("FingerTurnEasy", config_overrides={"impl": "jax"})


def run(quick: bool) -> list[dict]:
    import jax

    import dexjax.envs as E

    on_gpu = jax.default_backend() == "gpu"
    # CPU stops at 1024: at 4096 envs the XLA CPU run of this rollout hung (0% CPU in
    # block_until_ready, jax 0.10.2, 2 cores); not investigated further.
    # GPU: the two sizes only (each size is one MJX compile; device time is scarce).
    sizes = [1, 256] if quick else ([4096, 16384] if on_gpu else [1, 256, 1024])
    rows = []
    for task in E.TASKS:
        env = E.make(task)
        peer_steps = 2000 if quick else 20000
        peer_s = _peer(env, peer_steps)
        peer_tp = peer_steps / peer_s
        for n in sizes:
            steps = STEPS if n > 1 else 100
            sec = _ours(env, n, steps)
            rows.append(row(f"env_step/{task}", f"N={n}", sec, n * steps / sec, "steps/s",
                            peer="mujoco C mj_step (1 core)", peer_throughput=peer_tp,
                            sim_substeps=env.cfg.sim_substeps, batch=n))
    finger = _playground_finger()
    if finger is not None:
        pointer = {r["batch"]: r for r in rows if r["kernel"] == "env_step/pointer"}
        for n in sizes:
            steps = STEPS if n > 1 else 100
            sec = _ours(finger, n, steps)
            ours = pointer[n]
            rows.append(row("env_step/pointer vs Playground", f"N={n}", ours["median_s"],
                            ours["throughput"], "steps/s", peer="Playground FingerTurnEasy MJX",
                            peer_throughput=n * steps / sec, peer_median_s=sec))
    return rows


if __name__ == "__main__":
    import json
    import sys

    for r in run(quick="--quick" in sys.argv):
        print(json.dumps(r))
