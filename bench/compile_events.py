"""Runs ``python -m MODULE ARGS`` with jax's compile events written down, one JSON line each.

Where a cold ``dexjax.train`` spends its first minute is compiling; this says which program
compiled when, for how long, on which thread, and whether the persistent cache answered.
Usage (``bench/python_compile_events.sh`` wraps it as a ``$PY`` for
``experiments/gpu_pieces.sh``)::

    python -m bench.compile_events [--serial | --precompile MODE] -m MODULE [ARGS...]

``--precompile MODE`` sets ``dexjax.train.loop.PRECOMPILE`` first: ``auto`` (the default),
``chunk`` (the chunk traced first, compiled in the background), ``lowered`` (the chunk, then
the evaluation episode, traced in turn, each compiled in the background), ``all`` (session 48's: the
chunk and the evaluation episode on two background threads) or ``off`` (every program at
its first call, one after another); ``--serial`` is ``--precompile off``. Lines go to the file
``$COMPILE_EVENTS`` (appended; stderr when unset)::

    {"event": "backend_compile", "fun": "run_chunk", "start_s": 12.3, "seconds": 41.0,
     "thread": "dexjax-compile_1"}

``event`` is ``trace`` (jaxpr tracing), ``lower`` (jaxpr to MLIR), ``backend_compile`` (XLA,
a persistent-cache read included), ``cache_hit`` / ``cache_miss`` (the persistent cache's
answer, no ``fun``: the ``backend_compile`` line that follows on the same thread is its
program); ``start_s`` counts from this process's start (``/proc``), so it adds to
``process_age_at_train_s`` and ``train/wall_seconds``. Spans shorter than
``$COMPILE_EVENTS_MIN`` seconds (default 0.1: the eager ops' one-line programs) are not written
one by one; at exit one ``{"event": "short_<kind>", "count": n, "seconds": total}`` line a kind
sums them. ``python -m bench.compile_events --summary FILE`` prints the longest spans.
"""

from __future__ import annotations

import atexit
import json
import os
import runpy
import sys
import threading
import time

USAGE = ("usage: python -m bench.compile_events "
         "[--serial | --precompile auto|chunk|lowered|all|off] -m MODULE [ARGS...]")
_MODES = {"auto": "auto", "chunk": "chunk", "lowered": "lowered", "all": "all", "off": False}
_SPANS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
          "/jax/core/compile/backend_compile_duration": "backend_compile"}
_EVENTS = {"/jax/compilation_cache/cache_hits": "cache_hit",
           "/jax/compilation_cache/cache_misses": "cache_miss"}


def _process_start_epoch() -> float:
    """``time.time()`` at this process's start (Linux ``/proc``; now where that is missing)."""
    from experiments.compare import process_age_s

    age = process_age_s()
    return time.time() - (age or 0.0)


def install(write, t0: float, min_seconds: float = 0.0) -> dict[str, list[float]]:
    """Registers jax monitoring listeners that ``write(dict)`` one record an event, times
    counted from ``t0`` (epoch seconds); spans under ``min_seconds`` are only summed into the
    returned ``{kind: [count, seconds]}``."""
    from jax._src import monitoring

    short: dict[str, list[float]] = {}

    def span(event: str, start: float, end: float, **kw) -> None:
        if event in _SPANS and end - start < min_seconds:
            tally = short.setdefault(_SPANS[event], [0, 0.0])
            tally[0] += 1
            tally[1] += end - start
        elif event in _SPANS:
            write({"event": _SPANS[event], "fun": kw.get("fun_name"),
                   "start_s": round(start - t0, 3), "seconds": round(end - start, 3),
                   "thread": threading.current_thread().name})

    def point(event: str, **kw) -> None:
        if event in _EVENTS:
            write({"event": _EVENTS[event], "start_s": round(time.time() - t0, 3),
                   "thread": threading.current_thread().name})

    monitoring.register_event_time_span_listener(span)
    monitoring.register_event_listener(point)
    return short


def summary(path: str, top: int = 12) -> str:
    """The ``top`` longest spans of an events file, one line each, then the short sums."""
    records = [json.loads(line) for line in open(path) if line.strip()]
    spans = sorted((r for r in records if "seconds" in r and "fun" in r),
                   key=lambda r: -r["seconds"])[:top]
    lines = [f"{r['event']:16s} {r['seconds']:8.2f} s  from {r['start_s']:7.2f} s  "
             f"{r['thread']:18s} {r['fun']}" for r in spans]
    hits = sum(r["event"] == "cache_hit" for r in records)
    misses = sum(r["event"] == "cache_miss" for r in records)
    lines.append(f"persistent cache: {hits} hits, {misses} misses")
    lines += [f"{r['event']:16s} {r['seconds']:8.2f} s  in {r['count']} spans"
              for r in records if r["event"].startswith("short_")]
    return "\n".join(lines)


def parse(argv: list[str]) -> tuple[bool | str | None, str, list[str]]:
    """``(precompile, module, module_args)`` from this wrapper's ``argv`` (``precompile``: the
    value for ``loop.PRECOMPILE``, None to leave it); SystemExit(2) with the usage on anything
    else."""
    mode, rest = None, argv
    if rest[:1] == ["--serial"]:
        mode, rest = False, rest[1:]
    elif rest[:1] == ["--precompile"] and len(rest) > 1 and rest[1] in _MODES:
        mode, rest = _MODES[rest[1]], rest[2:]
    if len(rest) < 2 or rest[0] != "-m" or not rest[1]:
        print(USAGE, file=sys.stderr)
        raise SystemExit(2)
    return mode, rest[1], rest[2:]


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--summary"] and len(argv) == 2:
        print(summary(argv[1]))
        return
    mode, module, args = parse(argv)
    path = os.environ.get("COMPILE_EVENTS")
    sink = open(path, "a", buffering=1) if path else sys.stderr  # noqa: SIM115 (process-long)
    lock = threading.Lock()

    def write(record: dict) -> None:
        with lock:
            sink.write(json.dumps(record) + "\n")

    short = install(write, _process_start_epoch(),
                    float(os.environ.get("COMPILE_EVENTS_MIN", "0.1")))
    atexit.register(lambda: [write({"event": f"short_{k}", "count": n, "seconds": round(t, 3)})
                             for k, (n, t) in sorted(short.items())])
    if mode is not None:
        import dexjax.train.loop as loop

        loop.PRECOMPILE = mode
    sys.argv = [module] + args
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
