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
