"""The GPU diagnostics' host-side pieces, on CPU: the trace summary and the CLI's checks."""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import profile_plan  # noqa: E402


def test_summarize_trace_counts_what_ran():
    """A traced jitted call shows up in the summary: some plane has events, busy <= span
    per line, and the top lists are sorted and bounded."""
    f = jax.jit(lambda x: jnp.tanh(x @ x.T).sum())
    x = jnp.ones((64, 64))
    f(x).block_until_ready()
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            t0 = time.perf_counter()
            f(x).block_until_ready()
            wall = time.perf_counter() - t0
        s = profile_plan.summarize_trace(d, wall, top=3)
    assert s["wall_s"] == wall and s["planes"], s
    lines = [ln for plane in s["planes"].values() for ln in plane.values()]
    assert any(ln["events"] > 0 for ln in lines)
    for ln in lines:
        assert len(ln["top_by_time"]) <= 3
        times = [e["total_s"] for e in ln["top_by_time"]]
        assert times == sorted(times, reverse=True)
    assert "error" in profile_plan.summarize_trace(tempfile.gettempdir() + "/no-such-dir", 0.0)


def test_cli_rejects_unknown_variants():
    with pytest.raises(SystemExit):
        profile_plan.main(["run", "--variants", "seq256,warp9"])


def test_env_sweep_rejects_unknown_variants_before_building_an_env():
    from bench import env_sweep

    with pytest.raises(SystemExit, match="warp9"):
        env_sweep.main(["--variants", "fori,warp9", "--tasks", "reach", "--sizes", "1"])


def test_env_sweep_counts_kernel_call_sites_not_the_ops_inside_fusions():
    from bench import env_sweep

    hlo = """
%fused_computation (p0: f32[4]) -> f32[4] {
  %p0 = f32[4]{0} parameter(0)
  ROOT %add = f32[4]{0} add(f32[4]{0} %p0, f32[4]{0} %p0)
}
ENTRY %main (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  %fusion = f32[4]{0} fusion(f32[4]{0} %x), kind=kLoop, calls=%fused_computation
  %fusion.1 = f32[4]{0} fusion(f32[4]{0} %fusion), kind=kLoop, calls=%fused_computation
  ROOT %custom-call = f32[4]{0} custom-call(f32[4]{0} %fusion.1), custom_call_target="x"
}"""
    assert env_sweep.count_kernels(hlo) == 3


def test_env_sweep_substep_row_times_one_physics_step_and_counts_its_kernels(tmp_path):
    """The ``substep`` variant end to end on 2 envs: one row, a positive kernel count, its
    time per kernel consistent with the median, and the JSON written."""
    import json

    from bench import env_sweep

    assert env_sweep.main(["--tasks", "reach", "--sizes", "2", "--variants", "substep",
                           "--out", str(tmp_path)]) == 0
    (row,) = json.loads((tmp_path / "env_sweep-default.json").read_text())
    assert row["variant"] == "substep" and row["steps"] == 1 and row["kernels"] > 10
    assert row["us_per_kernel"] == pytest.approx(row["median_s"] / row["kernels"] * 1e6)
    assert row["control_steps_per_s"] == pytest.approx(2 / row["median_s"])


def test_sac_variants_ab_runs_both_layouts_and_restores_the_library(tmp_path):
    """``bench.sac_variants`` times the two twin-critic layouts (one row each, finite losses,
    JSON written) and leaves ``nets.TwinQNetwork`` as it found it."""
    import json

    from bench import sac_variants
    from dexjax import nets

    library = nets.TwinQNetwork
    rows = sac_variants.main(["--g", "2", "--rounds", "1", "--capacity", "512",
                              "--variants", "separate,stacked", "--out", str(tmp_path)])
    assert nets.TwinQNetwork is library
    assert [r["variant"] for r in rows] == ["separate", "stacked"]
    for r in rows:
        assert r["updates_per_s"] > 0 and jnp.isfinite(r["final_critic_loss"])
    assert rows[0]["final_critic_loss"] != rows[1]["final_critic_loss"]  # different inits
    assert len(json.loads((tmp_path / "sac_variants.json").read_text())) == 2
    from bench import bench_sac

    buf = bench_sac._filled_buffer(jax.random.PRNGKey(1), 512)
    _, st = sac_variants._variant("separate", None, 1, jax.random.PRNGKey(0), (buf, buf))
    assert set(st.critic_params["params"]) == {"q0", "q1"}


def test_train_bench_rejects_a_chunk_that_splits_planning_rounds_unevenly(monkeypatch):
    """``BENCH_TRAIN_CHUNK`` not a multiple of ``train.plan_every`` with the HVAT variant timed:
    a clear error before anything is built (the timed chunks would hold different numbers of
    planning rounds); a non-positive chunk too."""
    from bench import bench_train

    monkeypatch.setenv("BENCH_TRAIN_CHUNK", "15")  # quick mode plans every 10 steps
    with pytest.raises(ValueError, match=r"chunk \(15 steps\) is not a multiple of "
                                         r"train.plan_every \(10\)"):
        bench_train.run(quick=True)
    monkeypatch.setenv("BENCH_TRAIN_CHUNK", "0")
    with pytest.raises(ValueError, match="BENCH_TRAIN_CHUNK must be a positive"):
        bench_train.run(quick=True)


# Slow-marked: its own plain-SAC compile (33-53 s on the 2-core CPU) for a bench-only knob;
# the rejection test above stays in the default run.
@pytest.mark.slow
def test_train_bench_times_the_chunk_length_it_is_given(monkeypatch):
    """``BENCH_TRAIN_CHUNK=10`` with the plain variant only (quick sizes, 8 envs): one row of
    ``8 envs x 10`` whose throughput is the chunk's 80 env steps over its median time."""
    from bench import bench_train

    monkeypatch.setenv("BENCH_TRAIN_CHUNK", "10")
    monkeypatch.setenv("BENCH_TRAIN_VARIANTS", "plain")
    monkeypatch.setenv("BENCH_TRAIN_PREFILL", "1")
    rows = bench_train.run(quick=True)
    assert len(rows) == 1
    (r,) = rows
    assert r["size"] == "8 envs x 10"
    assert r["throughput"] == pytest.approx(80 / r["median_s"], rel=1e-6)


_PROBE = """
import sys, jax, jax.numpy as jnp
import dexjax.train.loop as loop
print("PRECOMPILE", loop.PRECOMPILE, sys.argv[1:])
jax.jit(lambda x: jnp.sin(x) * 2 + 1)(jnp.ones(3)).block_until_ready()
"""


def test_compile_events_wrapper_logs_each_compile_and_the_persistent_cache(tmp_path):
    """``python -m bench.compile_events`` runs the module with its arguments, ``--serial``
    turns ``loop.PRECOMPILE`` off (``--precompile chunk`` sets it), every compile span is a
    JSON line (with the threshold at 0), and a second process with the same persistent cache
    logs a hit where the first logged a miss; ``--summary`` reads the file back."""
    import json
    import os
    import subprocess

    root = Path(__file__).resolve().parents[1]
    (tmp_path / "probe_mod.py").write_text(_PROBE)
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}:{root}", "COMPILE_EVENTS_MIN": "0",
           "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "cache"),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
           "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    logs = []
    for i, (flags, value) in enumerate([(["--serial"], "False"), ([], "auto"),
                                        (["--precompile", "chunk"], "chunk")]):
        env["COMPILE_EVENTS"] = str(tmp_path / f"ev{i}.jsonl")
        r = subprocess.run([sys.executable, "-m", "bench.compile_events", *flags, "-m",
                            "probe_mod", "a", "b"], env=env, capture_output=True, text=True,
                           cwd=root)
        assert r.returncode == 0, r.stderr[-800:]
        assert f"PRECOMPILE {value} ['a', 'b']" in r.stdout, r.stdout[-300:]
        logs.append([json.loads(line) for line in open(env["COMPILE_EVENTS"])])
    mine = [[e for e in log if e["event"] == "backend_compile" and "<lambda>" in e["fun"]]
            for log in logs]
    assert len(mine[0]) == 1, logs[0]
    assert mine[0][0]["thread"] == "MainThread", mine[0]
    assert 0 < mine[0][0]["start_s"] < 120, mine[0]
    misses = [sum(e["event"] == "cache_miss" for e in log) for log in logs]
    hits = [sum(e["event"] == "cache_hit" for e in log) for log in logs]
    assert misses[0] >= 1, f"first run: {misses[0]} misses (an empty cache)"
    assert hits[0] == 0, f"first run: {hits[0]} hits from an empty cache"
    assert hits[1] >= 1, f"second run: no hit from the first run's cache ({misses[1]} misses)"
    text = subprocess.run([sys.executable, "-m", "bench.compile_events", "--summary",
                           env["COMPILE_EVENTS"]], capture_output=True, text=True, cwd=root)
    assert f"persistent cache: {hits[-1]} hits" in text.stdout, text.stdout
    for bad_args in (["probe_mod"], ["--precompile", "sometimes", "-m", "probe_mod"]):
        bad = subprocess.run([sys.executable, "-m", "bench.compile_events", *bad_args],
                             capture_output=True, text=True, cwd=root)
        assert bad.returncode == 2, (bad_args, bad.returncode)
        assert "usage" in bad.stderr, bad.stderr
    from bench.compile_events import parse

    for mode in ("auto", "chunk", "lowered", "all"):  # each schedule loop.PRECOMPILE takes
        assert parse(["--precompile", mode, "-m", "m", "x"]) == (mode, "m", ["x"]), mode


def test_serial_compiles_wrapper_runs_experiments_and_rejects_other_commands():
    """``bench/python_serial_compiles.sh`` (the serial peer of the overlapped compiles' A/B)
    runs ``python -m experiments`` (its ``--help`` here) and refuses anything else."""
    import os
    import subprocess

    script = str(Path(__file__).resolve().parents[1] / "bench" / "python_serial_compiles.sh")
    env = {**os.environ, "PYTHON": sys.executable}
    ok = subprocess.run([script, "-m", "experiments", "compare", "--help"], env=env,
                        capture_output=True, text=True, cwd=Path(script).parents[1])
    assert ok.returncode == 0 and "--gpu-sized" in ok.stdout, ok.stderr[-500:]
    bad = subprocess.run([script, "-m", "bench"], env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and "usage" in bad.stderr


def test_ilqr_host_devices_row_solves_the_same_batch_on_every_core():
    """``bench_ilqr.host_devices_rows``: a child process with 2 host devices runs the CPU
    default (parallel search, ``map``) with each device mapping its half of the batch; its
    row is the same solve as this process's one-device row (same final costs), named and
    counted as such, its fraction against the peak it is given; no row on one core or for a
    batch that does not split."""
    from bench import bench_ilqr as b

    ref = {"peer_throughput": 10.0, "peer_mean_cost_first": 1.0, "n_ref": 2}
    p, X0, U0, G = b._problem(4)
    one = b.variant_row(p, X0, U0, G, "parallel", "map", 100.0, ref, quick=True)
    (two,) = b.host_devices_rows(4, True, 100.0, ref, ndev=2)
    assert two["kernel"] == "ilqr_parallel_lax_map_2dev" and two["devices"] == 2, two
    assert one["kernel"] == "ilqr_parallel_lax_map" and one["devices"] == 1, one
    assert two["batch"] == 4 and two["peer_throughput"] == 10.0, two
    assert abs(two["fraction_of_matmul"] - two["gflops"] / 100.0) < 1e-12, two
    assert abs(two["final_mean_cost"] - one["final_mean_cost"]) < 1e-4 * one["final_mean_cost"]
    assert two["mean_iterations"] == one["mean_iterations"], (one, two)
    assert b.host_devices_rows(4, True, 100.0, ref, ndev=1) == []
    assert b.host_devices_rows(5, True, 100.0, ref, ndev=2) == []
