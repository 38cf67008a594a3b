"""Data-parallel training (issue 9) on 4 virtual CPU devices, in ONE subprocess.

``XLA_FLAGS=--xla_force_host_platform_device_count=4`` must be set before jax starts, so the
checks run in a child process executing this file (``_main``). Oracles: the plain 1-device
trainer path (``jit(init)`` + ``run_chunk``) for the metrics, bit-equality of the addressable
shards of replicated parameters, and checkpoints restored across layouts equal the saved state.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dexjax.config import Config

HERE = Path(__file__).resolve().parent
NDEV = 4
# Sizes this test relies on (divisible by NDEV), pinned over test_train.tiny's defaults.
PINNED = {"train.num_envs": 4, "replay.capacity": 512, "replay.hvat_capacity": 256,
          "train.plan_batch": 4}


def test_config_validation():
    with pytest.raises(ValueError, match="parallel.num_devices"):
        Config().replace(**{"parallel.num_devices": 3}).validate()  # 16 envs
    with pytest.raises(ValueError, match="parallel.data_axis"):
        Config().replace(**{"parallel.data_axis": ""}).validate()
    with pytest.raises(ValueError, match="parallel.process_id"):
        Config().replace(**{"parallel.num_processes": 2, "parallel.process_id": 2}).validate()
    cfg = Config().replace(**{"parallel.num_devices": 4})
    assert Config.from_json(cfg.to_json()) == cfg.validate()


# Slow-marked in session 11 (355 s: a second process with 4 host devices compiles the whole
# train step again; issue 9 is blocked on real multi-device hardware anyway).
@pytest.mark.slow
def test_sharded_equals_single_device(tmp_path):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={NDEV}",
               JAX_PLATFORMS="cpu", DEXJAX_TEST_TMP=str(tmp_path))
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(HERE.parent / ".jax_cache"))
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(Path(__file__))], env=env, cwd=HERE.parent,
                          capture_output=True, text=True, timeout=850)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-6000:]
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, out[-3000:]
    res = json.loads(lines[-1][len("RESULT "):])
    print(f"sharding subprocess: {time.perf_counter() - t0:.0f} s", res)
    assert res["ndev"] == NDEV


@pytest.mark.slow
def test_train_loop_on_4_devices_matches_1(tmp_path):
    """``dexjax.train`` end to end (mesh from the config, sharded init, checkpoints, process-0
    logging) on 4 virtual devices against the same run in this 1-device process."""
    sys.path.insert(0, str(HERE))
    import numpy as np
    from test_train import tiny

    import dexjax

    over = {"train.run_dir": str(tmp_path), "train.run_name": "one"}
    res = dexjax.train(tiny(**PINNED, **over))
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={NDEV}",
               JAX_PLATFORMS="cpu", DEXJAX_TEST_TMP=str(tmp_path))
    proc = subprocess.run([sys.executable, str(Path(__file__)), "train"], env=env,
                          cwd=HERE.parent, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-6000:]
    four = [json.loads(ln) for ln in (tmp_path / "four" / "metrics.jsonl").read_text().splitlines()]
    assert len(four) == len(res.history)
    for h1, h4 in zip(res.history, four):
        for k, v in h1.items():
            if k.startswith(("agent/", "env/", "eval/return", "dynamics/")):
                np.testing.assert_allclose(h4[k], v, rtol=2e-3, atol=2e-4, err_msg=k)


# ---------------------------------------------------------------------------- the child
def _main_train() -> None:
    sys.path.insert(0, str(HERE))
    from test_train import tiny

    import dexjax

    tmp = os.environ["DEXJAX_TEST_TMP"]
    res = dexjax.train(tiny(**PINNED, **{"train.run_dir": tmp, "train.run_name": "four"}))
    assert all(len(x.sharding.device_set) == NDEV for x in jax_leaves(res.state))


def jax_leaves(tree):
    import jax

    return [x for x in jax.tree.leaves(tree) if x.size]


def _main() -> None:
    import jax
    import numpy as np

    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    sys.path.insert(0, str(HERE))
    from test_train import tiny

    import dexjax
    from dexjax.checkpoint import Checkpointer
    from dexjax.envs.wrappers import AutoReset
    from dexjax.train import sharding
    from dexjax.train import step as step_lib

    assert jax.device_count() == NDEV, jax.devices()
    tmp = Path(os.environ["DEXJAX_TEST_TMP"])
    cfg = tiny(**PINNED)
    env = AutoReset(dexjax.envs.make(cfg.env.task, cfg=cfg.env))
    init, train_step = step_lib.make(cfg, env)
    key = jax.random.PRNGKey(0)
    L = cfg.train.chunk_length
    host = lambda tree: jax.tree.map(np.asarray, jax.device_get(tree))

    # Divisibility is checked with a clear error.
    try:
        sharding.make_mesh(tiny(**{**PINNED, "train.num_envs": 6}))
        raise AssertionError("num_envs=6 on 4 devices was accepted")
    except ValueError as e:
        assert "divisible" in str(e), e

    # constrain_batch: a no-op outside constrain_step, splits the batch axis inside it.
    mesh = sharding.make_mesh(cfg)
    x = np.ones((2, 8, 3), np.float32)
    assert sharding.constrain_batch(x) is x

    def toy_step(v):
        return v, {"y": jax.vmap(lambda r: sharding.constrain_batch(r) * 2.0)(v)}

    rep = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    hlo = jax.jit(sharding.constrain_step(toy_step, rep, mesh)).lower(x).as_text()
    assert '{"data"}' in hlo, hlo

    # 1-device reference: the plain trainer path.
    s1 = jax.jit(init)(key)
    s1_init = host(s1)
    m1 = []
    for _ in range(2):
        s1, m = step_lib.run_chunk(s1, train_step, L)
        m1.append(host(m))
    s1_host = host(s1)

    # 4 devices: same train_step, state placed by the rule, step pinned to it.
    assert mesh.size == NDEV
    shardings = sharding.state_shardings(jax.eval_shape(init, key), mesh)
    s4 = sharding.init_sharded(init, key, shardings)
    split = jax.sharding.PartitionSpec(None, "data")
    assert s4.seeds.episode_return.sharding.spec == split
    assert all(x.sharding.spec == split for x in jax.tree.leaves(s4.seeds.env) if x.size)
    assert all(x.sharding.spec == split for x in jax.tree.leaves(s4.seeds.real.data))
    assert all(x.sharding.is_fully_replicated for x in jax.tree.leaves(s4.seeds.agent))
    traces = []

    def counted(ts):
        traces.append(1)
        return train_step(ts)

    step4 = sharding.constrain_step(counted, shardings, mesh)
    m4 = []
    for _ in range(2):
        s4, m = step_lib.run_chunk(s4, step4, L)
        m4.append(host(m))
    assert len(traces) == 1, f"sharded chunk retraced ({len(traces)} traces)"
    bad = [(jax.tree_util.keystr(p), a.shape, a.sharding.spec, b.spec) for (p, a), b in
           zip(jax.tree_util.tree_flatten_with_path(s4)[0], jax.tree.leaves(shardings))
           if not a.sharding.is_equivalent_to(b, a.ndim)]
    assert not bad, f"chunk output left the placement: {bad[:5]}"
    assert step_lib.run_chunk._cache_size() == 2, "sharded chunk compiled more than once"

    # Same metrics as 1 device (float tolerance: reductions over the split env axis).
    worst = {}
    for c in range(2):
        assert m1[c].keys() == m4[c].keys()
        for k in m1[c]:
            np.testing.assert_allclose(m4[c][k], m1[c][k], rtol=2e-3, atol=2e-4,
                                       err_msg=f"chunk {c} {k}")
            worst[k] = max(worst.get(k, 0.0), float(np.max(np.abs(m4[c][k] - m1[c][k]))))
    assert float(np.asarray(m4[1]["train/learning"]).sum()) > 0, "no learning step ran"
    assert float(np.asarray(m4[1]["hvat/rounds"]).sum()) > 0, "no planning round ran"
    for a, b in zip(jax.tree.leaves(host(s4)), jax.tree.leaves(s1_host)):
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-4)

    # Replicated parameters are bit-identical on every device.
    for path, x in jax.tree_util.tree_flatten_with_path(s4.seeds.agent)[0]:
        shards = [np.asarray(s.data) for s in x.addressable_shards]
        assert len(shards) == NDEV
        for sh in shards[1:]:
            np.testing.assert_array_equal(sh, shards[0], err_msg=jax.tree_util.keystr(path))

    # A sharded checkpoint restores unsharded ...
    s4_host = host(s4)
    ck_a = Checkpointer(tmp / "sharded")
    ck_a.save(2, s4, cfg.to_json())
    r1, _, _ = ck_a.restore(jax.jit(init)(key))
    for a, b in zip(jax.tree.leaves(r1), jax.tree.leaves(s4_host)):
        assert len(a.sharding.device_set) == 1
        np.testing.assert_array_equal(np.asarray(a), b)
    # ... and an unsharded one restores sharded, then trains on the mesh like 1 device.
    ck_b = Checkpointer(tmp / "single")
    ck_b.save(2, s1, cfg.to_json())
    r4, _, _ = ck_b.restore(sharding.init_sharded(init, key, shardings))
    r4 = sharding.place(r4, shardings)
    for a, b, sh in zip(jax.tree.leaves(r4), jax.tree.leaves(s1_host), jax.tree.leaves(shardings)):
        assert a.sharding.is_equivalent_to(sh, a.ndim), (a.sharding, sh)
        np.testing.assert_array_equal(np.asarray(a), b)
    r4, m_r4 = step_lib.run_chunk(r4, step4, L)
    s1, m_s1 = step_lib.run_chunk(s1, train_step, L)
    assert len(traces) == 1, "restored state retraced the sharded chunk"
    for k in m_s1:
        np.testing.assert_allclose(np.asarray(m_r4[k]), np.asarray(m_s1[k]), rtol=2e-3,
                                   atol=2e-4, err_msg=f"after restore {k}")
    del s1_init
    print("RESULT " + json.dumps({"ndev": NDEV, "worst_abs_diff": worst}))


if __name__ == "__main__":
    _main_train() if sys.argv[1:] == ["train"] else _main()


_PLAN_CHILD = r'''
import sys
import jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, "tests")
from test_train import tiny
from dexjax import dynamics as dyn, envs
from dexjax.train import sharding, step as step_lib
assert jax.device_count() == 2, jax.devices()
cfg = tiny()
env = envs.make(cfg.env.task, cfg=cfg.env)
agent = step_lib.make_agent(cfg, env.observation_size, env.action_size)
kd, ka, ks, kg, kp = jax.random.split(jax.random.PRNGKey(0), 5)
S, B = 2, cfg.train.plan_batch
dp = dyn.fold(dyn.init(kd, cfg.dynamics, env.state_size, env.action_size, None).params)
pp = agent.policy_params(agent.init(ka))
s0 = 0.1 * jax.random.normal(ks, (S, B, env.state_size))
goals = jax.vmap(jax.vmap(env.sample_goal))(jax.random.split(kg, (S, B)))
keys = jax.random.split(kp, S)
# the trainer's seed vmap; a fresh function each time (jax caches traces by function, and
# the mesh is read while tracing, as in the trainer's freshly traced step)
seeds = lambda: jax.vmap(step_lib.make_hvat_solver(cfg, env, agent), in_axes=(None, None, 0, 0, 0))
ref = jax.jit(seeds())(dp, pp, s0, goals, keys)           # no mesh: lax.map on one device
mesh = sharding.make_mesh(cfg)
token = sharding._TRACE_MESH.set(mesh)                    # as constrain_step does
try:
    text = str(jax.make_jaxpr(seeds())(dp, pp, s0, goals, keys))
    got = jax.jit(seeds())(dp, pp, s0, goals, keys)
    odd = str(jax.make_jaxpr(seeds())(dp, pp, s0[:, :3], goals[:, :3], keys))
finally:
    sharding._TRACE_MESH.reset(token)
assert "shard_map" in text, "no per-device map on the CPU mesh"
assert "shard_map" not in odd, "a batch of 3 over 2 devices was split"
for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
print("PLAN-OK")
'''


def test_hvat_planning_maps_each_devices_share_on_a_cpu_mesh():
    """Inside ``constrain_step`` on a 2-device CPU mesh (a child process), HVAT planning
    (``make_hvat_solver`` under the seed vmap) maps each device's share of the batch
    (``shard_map`` in the program) and plans exactly what the one-device ``lax.map`` plans;
    a batch that does not split keeps jit's partitioner."""
    env = dict(os.environ, XLA_FLAGS=" ".join([os.environ.get("XLA_FLAGS", ""),
                                               "--xla_force_host_platform_device_count=2"]),
               JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", _PLAN_CHILD], env=env, cwd=HERE.parent,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "PLAN-OK" in r.stdout, (r.stdout + r.stderr)[-4000:]
