"""Test-wide settings: a persistent XLA compilation cache.

Compile time, not run time, dominates this CPU suite (DESIGN.md): identical programs built
from fresh closures (each ``dexjax.train`` call builds its own) hit the on-disk cache instead
of recompiling. The cache lives in ``.jax_cache`` (git-ignored) unless
``JAX_COMPILATION_CACHE_DIR`` says otherwise.
"""

import os
from pathlib import Path

import jax

_cache = os.environ.get("JAX_COMPILATION_CACHE_DIR",
                        str(Path(__file__).resolve().parents[1] / ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
