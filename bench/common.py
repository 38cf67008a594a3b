"""Shared timing helpers and the row format of ``make bench``.

Every ``bench/bench_*.py`` module exposes ``run(quick: bool) -> list[dict]``; each row is made
with ``row(...)``. ``bench/__main__.py`` collects the rows, prints one table and writes JSON.
"""

from __future__ import annotations

import statistics
import time
from typing import Any, Callable

import jax


def block(x: Any) -> Any:
    return jax.block_until_ready(x)


def time_fn(fn: Callable[[], Any], *, warmup: int = 2, repeats: int = 5) -> dict[str, float]:
    """Times ``fn()`` (which must return device arrays) after ``warmup`` calls.

    Returns:
      ``{"median_s", "min_s", "max_s", "repeats"}`` over ``repeats`` timed calls; every call is
      synchronised with ``block_until_ready``.
    """
    for _ in range(warmup):
        block(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(fn())
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times),
            "repeats": repeats}


def row(kernel: str, size: str, median_s: float, throughput: float, unit: str,
        peer: str = "", peer_throughput: float | None = None, **extra: Any) -> dict[str, Any]:
    """One table row: ``throughput`` in ``unit`` (higher is better) and, when a peer was
    measured in the same run, its throughput and the ratio ours / peer."""
    ratio = (throughput / peer_throughput) if peer_throughput else None
    return {"kernel": kernel, "size": size, "median_s": median_s, "throughput": throughput,
            "unit": unit, "peer": peer, "peer_throughput": peer_throughput, "ratio": ratio,
            "device": jax.devices()[0].device_kind, **extra}
