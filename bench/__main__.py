"""``make bench``: every kernel against its peer, in one process, one table.

Each ``bench/bench_<name>.py`` exposes ``run(quick: bool) -> list[dict]`` with rows from
``bench.common.row``. This runner imports them (``--only env,sac`` selects), adds the
machine's fp32 matmul rate as the ceiling of FLOP-bound kernels, prints a table, writes
``bench/results/<device>-<time>.json`` and a PNG of time against batch size.

Usage: ``python -m bench [--quick] [--only a,b] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys
import time
import traceback
from pathlib import Path

import jax
import jax.numpy as jnp

from bench.common import row, time_fn

HERE = Path(__file__).parent


def matmul_rate(n: int = 2048) -> dict:
    """fp32 ``[n, n] @ [n, n]`` GFLOP/s: the ceiling for FLOP-bound kernels."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    t = time_fn(lambda: f(a), warmup=2, repeats=5)
    gflops = 2 * n**3 / t["median_s"] / 1e9
    return row("fp32 matmul", f"{n}x{n}", t["median_s"], gflops, "GFLOP/s")


def discover() -> list[str]:
    return sorted(m.name[len("bench_"):] for m in pkgutil.iter_modules([str(HERE)])
                  if m.name.startswith("bench_"))


def print_table(rows: list[dict]) -> None:
    head = f"{'kernel':34s} {'size':22s} {'median':>10s} {'throughput':>22s} " \
           f"{'peer':30s} {'peer thr.':>12s} {'ratio':>7s}"
    print(head)
    print("-" * len(head))
    for r in rows:
        peer_thr = "" if r.get("peer_throughput") is None else f"{r['peer_throughput']:.4g}"
        ratio = "" if r.get("ratio") is None else f"{r['ratio']:.2f}x"
        thr = f"{r['throughput']:.4g} {r['unit']}"
        print(f"{r['kernel'][:34]:34s} {str(r['size'])[:22]:22s} {r['median_s'] * 1e3:8.2f}ms "
              f"{thr:>22s} {str(r.get('peer', ''))[:30]:30s} {peer_thr:>12s} {ratio:>7s}")


def plot(rows: list[dict], path: Path) -> None:
    """Time per call against batch size, one line per kernel (rows with ``batch``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kernels: dict[str, list[tuple[int, float]]] = {}
    for r in rows:
        if "batch" in r:
            kernels.setdefault(r["kernel"], []).append((int(r["batch"]), r["median_s"]))
    if not kernels:
        return
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, pts in kernels.items():
        pts.sort()
        ax.loglog([p[0] for p in pts], [p[1] * 1e3 for p in pts], "o-", label=name)
    ax.set_xlabel("batch size")
    ax.set_ylabel("median time per call [ms]")
    ax.set_title(f"dexjax kernels on {jax.devices()[0].device_kind}")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true", help="small sizes, few repeats")
    p.add_argument("--only", default="", help="comma-separated bench names, e.g. env,sac")
    p.add_argument("--out", default=str(HERE / "results"))
    args = p.parse_args(argv)
    names = discover()
    if args.only:
        wanted = args.only.split(",")
        unknown = sorted(set(wanted) - set(names))
        if unknown:
            p.error(f"unknown bench(es) {unknown}; available: {names}")
        names = [n for n in names if n in wanted]
    rows = [matmul_rate(1024 if args.quick else 2048)]
    failed = []
    for name in names:
        t0 = time.perf_counter()
        try:
            mod = importlib.import_module(f"bench.bench_{name}")
            new = mod.run(args.quick)
            for r in new:
                r.setdefault("bench", name)
            rows += new
            print(f"[bench] {name}: {len(new)} rows in {time.perf_counter() - t0:.0f}s",
                  file=sys.stderr)
        except Exception:
            failed.append(name)
            traceback.print_exc()
    print_table(rows)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dev = jax.devices()[0].device_kind.replace(" ", "_")
    stem = f"{dev}-{time.strftime('%Y%m%d-%H%M%S')}{'-quick' if args.quick else ''}"
    (out / f"{stem}.json").write_text(json.dumps(
        {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
         "jax": jax.__version__, "quick": args.quick, "rows": rows}, indent=2, default=str))
    plot(rows, out / f"{stem}.png")
    print(f"wrote {out / (stem + '.json')}")
    if failed:
        print(f"failed benches: {failed}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
