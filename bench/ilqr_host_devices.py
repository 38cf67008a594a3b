"""Child process of ``bench_ilqr.host_devices_rows``: the CPU iLQR bench row on every core.

Started with ``XLA_FLAGS=--xla_force_host_platform_device_count=D`` (jax fixes the device
count when it starts); prints one JSON row: ``planner.batch_solver(..., "map", mesh)`` over the
bench's batch, each of the D host devices mapping over its ``B / D`` problems, with the FLOP
rate against the parent's matmul figure ``--peak`` and its reference peer ``--ref``.

Usage: ``python -m bench.ilqr_host_devices --batch 256 --peak GFLOPS --ref JSON [--quick]``.
"""

from __future__ import annotations

import argparse
import json


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.ilqr_host_devices")
    ap.add_argument("--batch", type=int, required=True)
    ap.add_argument("--peak", type=float, required=True, help="the parent's matmul GFLOP/s")
    ap.add_argument("--ref", required=True, help="the parent's reference peer (JSON)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)

    import jax
    import numpy as np

    from bench import bench_ilqr as b

    if jax.device_count() < 2:
        raise SystemExit(f"bench.ilqr_host_devices: {jax.device_count()} device; start it with "
                         "XLA_FLAGS=--xla_force_host_platform_device_count=D")
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("data",))
    p, X0, U0, G = b._problem(args.batch)
    r = b.variant_row(p, X0, U0, G, "parallel", "map", args.peak, json.loads(args.ref),
                      args.quick, mesh=mesh)
    print(json.dumps(r))


if __name__ == "__main__":
    main()
