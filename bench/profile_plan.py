"""GPU diagnostic for the HVAT planning round (issue 8): what one round costs, and where.

The round is ``dexjax.train.step.make_hvat_solver`` (the function the train step calls), on
parameters from a real run, so the solver's iteration counts are those of training:

* ``python -m bench.profile_plan export --run runs/<dir> --out bench/data/plan_state.pkl``
  (any machine): restores the run's last checkpoint, folds seed 0's dynamics ensemble, and
  pickles it with the policy parameters, ``--batch`` start states from its real buffer and
  as many goals (numpy only, a few MB).
* ``python -m bench.profile_plan run --state bench/data/plan_state.pkl --out DIR``: for each
  variant (line search, batch, unroll; ``--variants``), compile time, median of 5 solves
  and the solver's counts (iterations, backward passes, rollouts: their means and maxima,
  since a batched loop runs to its slowest problem); then one profiled solve of the first
  variant, summarised from the trace with ``jax.profiler.ProfileData``: kernels launched,
  GPU busy time against wall time, the kernels and host calls that dominate. One JSON line a
  row as it is measured; everything to ``DIR/profile_plan.json``.

``XLA_FLAGS`` is read at process start, so a flag comparison is two ``run`` processes (see
``bench/gpu.sh``'s header); ``--tag`` names the rows of each.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import pickle
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import time_fn


def _env_agent(cfg):
    from dexjax import envs
    from dexjax.train import step as step_lib

    env = envs.make(cfg.env.task, cfg=cfg.env)
    return env, step_lib.make_agent(cfg, env.observation_size, env.action_size)


def export(run: str, out: str, batch: int, seed: int = 0) -> dict:
    """Restores ``run``'s newest checkpoint and pickles what one planning round needs."""
    from dexjax import dynamics as dyn
    from dexjax import replay
    from dexjax.checkpoint import Checkpointer
    from dexjax.config import Config
    from dexjax.envs.wrappers import AutoReset
    from dexjax.train import step as step_lib
    from dexjax.train.state import unstack_seed

    run_dir = Path(run)
    cfg = Config.from_json((run_dir / "config.json").read_text())
    if not cfg.train.hvat:
        raise ValueError(f"{run}: not an HVAT run (train.hvat is False): no dynamics model")
    env = AutoReset(_env_agent(cfg)[0])
    init, _ = step_lib.make(cfg, env)
    target = jax.eval_shape(init, jax.random.PRNGKey(cfg.train.seed))
    ckpt = Checkpointer(run_dir / "checkpoints")
    state, _, _ = ckpt.restore(target)
    ckpt.close()
    ss = unstack_seed(state.seeds, seed)
    agent = step_lib.make_agent(cfg, env.observation_size, env.action_size)
    k_start, k_goal = jax.random.split(jax.random.PRNGKey(1))
    starts = replay.sample(ss.real, k_start, batch).s
    goals = jax.vmap(env.sample_goal)(jax.random.split(k_goal, batch))
    blob = {"config": cfg.to_json(), "run": str(run_dir), "step": int(state.step),
            "dyn": jax.tree.map(np.asarray, dyn.fold(ss.dynamics.params)),
            "pol": jax.tree.map(np.asarray, agent.policy_params(ss.agent)),
            "starts": np.asarray(starts), "goals": np.asarray(goals)}
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as f:
        pickle.dump(blob, f)
    return {"out": out, "bytes": os.path.getsize(out), "train_step": blob["step"],
            "batch": batch}


# ---------------------------------------------------------------------- trace summary
def summarize_trace(trace_dir: str, wall_s: float, top: int = 15) -> dict:
    """Kernel counts and busy time of every device plane, top host calls by count."""
    from jax.profiler import ProfileData

    files = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
    if not files:
        return {"error": f"no .xplane.pb under {trace_dir}"}
    pd = ProfileData.from_file(files[0])
    out = {"wall_s": wall_s, "planes": {}}
    for plane in pd.planes:
        lines = {}
        for line in plane.lines:
            evs = list(line.events)
            if not evs:
                continue
            by_name = collections.defaultdict(lambda: [0, 0.0])
            for e in evs:
                by_name[e.name][0] += 1
                by_name[e.name][1] += e.duration_ns * 1e-9
            busy = sum(e.duration_ns for e in evs) * 1e-9
            span = (max(e.end_ns for e in evs) - min(e.start_ns for e in evs)) * 1e-9
            ranked = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
            by_count = sorted(by_name.items(), key=lambda kv: -kv[1][0])[:top]
            lines[line.name] = {
                "events": len(evs), "distinct": len(by_name), "busy_s": busy, "span_s": span,
                "top_by_time": [{"name": k[:120], "count": v[0], "total_s": v[1]}
                                for k, v in ranked],
                "top_by_count": [{"name": k[:120], "count": v[0], "total_s": v[1]}
                                 for k, v in by_count]}
        if lines:
            out["planes"][plane.name] = lines
    return out


# ---------------------------------------------------------------------- timing
def _v(line_search: str, batch: int, **planner_over) -> dict:
    """Config overrides of one variant: search, planning batch, ``planner.*`` extras."""
    return {"planner.line_search": line_search, "train.plan_batch": batch,
            **{f"planner.{k}": v for k, v in planner_over.items()}}


VARIANTS = {
    "seq256": _v("sequential", 256),
    "par256": _v("parallel", 256),
    "par1024": _v("parallel", 1024),
    "seq1024": _v("sequential", 1024),
    "par256u15": _v("parallel", 256, scan_unroll=15),
    "par256rev": _v("parallel", 256, jacobian="reverse"),
    "par256tf32": _v("parallel", 256, jacobian_precision="tensorfloat32"),
    "par256hi": _v("parallel", 256, jacobian_precision="highest"),
    "par256bf16": _v("parallel", 256, jacobian_precision="bfloat16"),
    "seq256tf32": _v("sequential", 256, jacobian_precision="tensorfloat32"),
    "par1024tf32": _v("parallel", 1024, jacobian_precision="tensorfloat32"),
    "cpu8": _v("sequential", 8, max_iterations=3),  # a CPU smoke size
    "cpu8hi": _v("sequential", 8, max_iterations=3, jacobian_precision="highest"),
    # the paper's sequential search with its whole step-size grid in one rollout (the same
    # accepted step as the chunk loop of 8; no chunk loop to run to the slowest problem)
    "seq256c0": _v("sequential", 256, line_search_chunk=0),
    # session 9: fp32 Jacobians on the default (sequential) search
    "seq256hi": _v("sequential", 256, jacobian_precision="highest"),
    "seq256i5": _v("sequential", 256, max_iterations=5),
    # session 7: the session-6 defaults (chunk loop of 8, Riccati pass at the backend's
    # default precision, TF32 on a GPU) against the new ones (auto chunk, fp32 Riccati)
    "seq256c8tf": _v("sequential", 256, line_search_chunk=8, riccati_precision="default"),
    "seq256c0tf": _v("sequential", 256, line_search_chunk=0, riccati_precision="default"),
    "seq256c8": _v("sequential", 256, line_search_chunk=8),
    "par256tf": _v("parallel", 256, riccati_precision="default"),
    "seq1024tf": _v("sequential", 1024, line_search_chunk=8, riccati_precision="default"),
    # CPU (the train step's map mode): the chunk of the sequential search
    "cpu16c1": _v("sequential", 16, line_search_chunk=1),
    "cpu16c4": _v("sequential", 16, line_search_chunk=4),
    "cpu16c8": _v("sequential", 16, line_search_chunk=8),
}


def _stats(info) -> dict:
    d = {}
    for k in ("iterations", "num_backward_passes", "num_rollouts"):
        v = np.asarray(getattr(info, k))
        d[f"{k}_mean"], d[f"{k}_max"] = float(v.mean()), int(v.max())
    d["cost_initial_mean"] = float(np.mean(np.asarray(info.cost_initial)))
    d["cost_final_mean"] = float(np.mean(np.asarray(info.cost_final)))
    return d


def model_rows(dyn_p, starts, action_size: int, emit, sizes=(2048, 16384)) -> None:
    """One ensemble-mean model step on ``rows`` states at each matmul precision: the kernel a
    rollout step of the search runs (``B x alphas`` rows), its FLOP rate from XLA's count."""
    from dexjax import dynamics as dyn

    n = starts.shape[-1]
    for rows in sizes:
        s = jnp.asarray(np.resize(starts, (rows, n)))
        a = jnp.zeros((rows, action_size))
        for prec in ("default", "highest", "tensorfloat32", "bfloat16"):
            def f(s, a, prec=prec):
                if prec == "default":
                    return jax.vmap(lambda x, u: dyn.predict(dyn_p, x, u))(s, a)
                with jax.default_matmul_precision(prec):
                    return jax.vmap(lambda x, u: dyn.predict(dyn_p, x, u))(s, a)
            c = jax.jit(f).lower(s, a).compile()
            flops = (c.cost_analysis() or {}).get("flops", float("nan"))
            t = time_fn(lambda: c(s, a), warmup=2, repeats=20)
            emit({"piece": "model step", "rows": rows, "precision": prec, **t,
                  "tflops": flops / t["median_s"] / 1e12})


def run(state_path: str, out: str, variants: list[str], trace: bool, tag: str,
        trace_variant: str = "", dump_hlo: bool = False, model: bool = False) -> list[dict]:
    from dexjax.config import Config
    from dexjax.train import step as step_lib

    with open(state_path, "rb") as f:
        blob = pickle.load(f)
    base = Config.from_json(blob["config"])
    # The exported run's config holds the planner defaults of its day; the variants are
    # relative to this checkout's defaults for the fields they study.
    fresh = Config().planner
    base = base.replace(**{f"planner.{k}": getattr(fresh, k)
                           for k in ("line_search_chunk", "riccati_precision")})
    dyn_p = jax.tree.map(jnp.asarray, blob["dyn"])
    pol_p = jax.tree.map(jnp.asarray, blob["pol"])
    outdir = Path(out)
    outdir.mkdir(parents=True, exist_ok=True)
    dev = jax.devices()[0].device_kind
    rows = []

    def emit(r):
        r = {"device": dev, "tag": tag, "xla_flags": os.environ.get("XLA_FLAGS", ""), **r}
        rows.append(r)
        print(json.dumps(r), flush=True)

    if model:
        model_rows(dyn_p, blob["starts"], _env_agent(base)[0].action_size, emit)
    solvers, finals = {}, {}
    for name in variants:
        over = VARIANTS[name]
        cfg = base.replace(**over)
        B = cfg.train.plan_batch
        if B > blob["starts"].shape[0]:
            emit({"variant": name, "error": f"batch {B} > exported {blob['starts'].shape[0]}"})
            continue
        env, agent = _env_agent(cfg)
        solve = jax.jit(step_lib.make_hvat_solver(cfg, env, agent))
        args = (dyn_p, pol_p, jnp.asarray(blob["starts"][:B]), jnp.asarray(blob["goals"][:B]),
                jax.random.PRNGKey(0))
        t0 = time.perf_counter()
        compiled = solve.lower(*args).compile()
        compile_s = time.perf_counter() - t0
        if dump_hlo:
            (outdir / f"hlo-{name}.txt").write_text(compiled.as_text())
        t = time_fn(lambda: compiled(*args), warmup=1, repeats=5)
        _, _, info = compiled(*args)
        final = np.asarray(info.cost_final)
        finals[name] = final
        # Against the same variant at default settings (name without its suffix), if run:
        # the relative change of each problem's final cost (quality of the rougher setting).
        ref = next((finals[k] for k in finals if k != name and name.startswith(k)
                    and finals[k].shape == final.shape), None)
        cmp = {}
        if ref is not None:
            rel = (final - ref) / np.maximum(np.abs(ref), 1e-12)
            cmp = {"median_rel_final_cost_vs_base": float(np.median(rel)),
                   "p95_abs_rel_final_cost_vs_base": float(np.percentile(np.abs(rel), 95))}
        emit({"variant": name, "overrides": over, "batch": B, "compile_s": compile_s, **t,
              "problems_per_s": B / t["median_s"], **_stats(info), **cmp})
        solvers[name] = (compiled, args)
    if trace and solvers:
        name = trace_variant if trace_variant in solvers else next(iter(solvers))
        compiled, args = solvers[name]
        with tempfile.TemporaryDirectory() as d:
            jax.block_until_ready(compiled(*args))
            with jax.profiler.trace(d):
                t0 = time.perf_counter()
                jax.block_until_ready(compiled(*args))
                wall = time.perf_counter() - t0
            emit({"variant": name, "trace": summarize_trace(d, wall)})
    (outdir / f"profile_plan{('-' + tag) if tag else ''}.json").write_text(
        json.dumps(rows, indent=1))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export")
    e.add_argument("--run", required=True)
    e.add_argument("--out", default="bench/data/plan_state.pkl")
    e.add_argument("--batch", type=int, default=1024)
    r = sub.add_parser("run")
    r.add_argument("--state", default="bench/data/plan_state.pkl")
    r.add_argument("--out", default="bench/results")
    r.add_argument("--variants", default="seq256,par256,par1024")
    r.add_argument("--no-trace", action="store_true")
    r.add_argument("--tag", default="")
    r.add_argument("--trace-variant", default="", help="the variant profiled (default: first)")
    r.add_argument("--dump-hlo", action="store_true", help="compiled HLO text per variant")
    r.add_argument("--model", action="store_true",
                   help="also time one batched model step at each matmul precision")
    a = ap.parse_args(argv)
    if a.cmd == "export":
        print(json.dumps(export(a.run, a.out, a.batch)))
        return 0
    names = [v for v in a.variants.split(",") if v]
    bad = [v for v in names if v not in VARIANTS]
    if bad:
        ap.error(f"unknown variants {bad}; known: {sorted(VARIANTS)}")
    run(a.state, a.out, names, trace=not a.no_trace, tag=a.tag, trace_variant=a.trace_variant,
        dump_hlo=a.dump_hlo, model=a.model)
    return 0


if __name__ == "__main__":
    sys.exit(main())
