"""Test-wide settings: a persistent XLA compilation cache.

Compile time, not run time, dominates this CPU suite (DESIGN.md): identical programs built
from fresh closures (each ``dexjax.train`` call builds its own) hit the on-disk cache instead
of recompiling. The cache lives in ``.jax_cache`` (git-ignored) unless
``JAX_COMPILATION_CACHE_DIR`` says otherwise.

XLA's CPU backend compiles at LLVM optimisation level 0 without its expensive passes: the
suite's programs run for seconds but compile for minutes, and level 0 cut the compile-bound
env fixture 90 s -> 62 s (2-core CPU, session 12). Set ``DEXJAX_TEST_XLA_OPT=1`` to test the
optimised build (what users run) instead; tolerances hold for both.
"""

import os
import threading
from pathlib import Path

if not os.environ.get("DEXJAX_TEST_XLA_OPT"):  # before jax starts its backend
    os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""),
                                        "--xla_backend_optimization_level=0",
                                        "--xla_llvm_disable_expensive_passes=true"]).strip()

import jax  # noqa: E402
import pytest  # noqa: E402

_cache = os.environ.get("JAX_COMPILATION_CACHE_DIR",
                        str(Path(__file__).resolve().parents[1] / ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# The two xdist workers take whole files (`--dist loadfile`) in collection order, so the
# longest files go first (longest-processing-time-first): alphabetically test_train.py, the
# longest, came last and ran alone at the end. xdist re-sorts files by their number of tests
# unless told `--no-loadscope-reorder` (the Makefile passes it): without it this order was
# ignored and test_train.py still ran last (session 24: 771 s; per-file sums that run, 2-core
# CPU: train 369 s, envs 247, planner 222, sac 168, dynamics 123, ppo 61, ddpg 35, bench 34).
# Session 40 (fresh clone, 2-core CPU): per-file sums 1 194 s (train 404, dynamics 193,
# planner 166, envs 163, sac 122, ppo 40), pytest 616 s: within 3% of the two-worker floor, so
# splitting test_train.py would not help; only fewer or cheaper compiles would.
_LONGEST_FIRST = ("test_train.py", "test_envs.py", "test_planner.py", "test_sac.py",
                  "test_dynamics.py", "test_ppo.py", "test_ddpg.py", "test_bench.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file


@pytest.fixture
def compile_log():
    """``[(program, thread name)]`` of every XLA compile while the test runs (a load from the
    persistent cache counts too: jax records ``backend_compile_duration`` around both)."""
    log = []

    def listener(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            log.append((kw.get("fun_name"), threading.current_thread().name))

    jax.monitoring.register_event_duration_secs_listener(listener)
    yield log
    jax.monitoring.unregister_event_duration_listener(listener)
