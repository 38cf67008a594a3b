"""Pools one task's comparison over several studies run on different goal sets (root seeds).

A study (``experiments/compare.py --out DIR``) evaluates every method on the goals fixed by its
root seed ``--seed``; the same settings at another root seed are another *goal set* with its
own oracle. This script stacks the seeds of several such studies into one Table 5, with the
goal sets as the strata of rliable's stratified bootstrap (each replicate resamples the seeds
of every goal set separately), so that 3 goal sets x 10 seeds read as one 30-run study
without pretending the goal sets are interchangeable.

Each run is normalised against **its own** study's oracle and random return (from the
study's ``final_<task>.csv``), so only normalised scores are pooled: the raw-return columns of
the pooled tables are NaN (the goal sets' returns live on different scales). Checked before
anything is written: every study has every method's piece, the same evaluation steps, the
same number of seeds and the same budget and env-step count, and no two studies share a
root seed (that would count one goal set twice).

Outputs under ``--out`` in the layout ``experiments/report.py`` reads (``meta.json`` with the
sources and their oracles, ``table5_<task>.csv``, ``final_<task>.csv``, ``target_<task>.csv``,
``fig12_<task>.png``, ``compare.md``); add the folder to ``report --compare``.

Usage::

    python -m experiments pool --task pointer --methods sac,hvat_sac_m4 \\
      --studies experiments/results/A,experiments/results/B --out experiments/results/A-pooled
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shlex
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments import stats  # noqa: E402
from experiments.compare import (LABELS, THRESHOLDS, _fmt, _plot, _target,  # noqa: E402
                                 _write_csv, load_piece)


class PoolError(ValueError):
    """The studies cannot be pooled (the message names the study and what differs)."""


def _study(path: Path, task: str, methods: list[str], random_rtol: float = 1e-3) -> dict:
    """One study's pieces of ``task``: ``{"meta", "oracle", "random", "seed", "ep_len",
    "pieces": {method: (steps [P], returns [seeds, P], random return)}}``; the random
    return of the pieces must agree to ``random_rtol`` (relative; default float rounding),
    each piece is normalised with its own."""
    if not (path / "meta.json").exists():
        raise PoolError(f"{path}: no meta.json (not a compare.py --out folder?)")
    meta = json.loads((path / "meta.json").read_text())
    final_csv = path / f"final_{task}.csv"
    final = list(csv.DictReader(final_csv.read_text().splitlines())) if final_csv.exists() else []
    if not final:
        raise PoolError(f"{path}: no final_{task}.csv rows (aggregate the study first)")
    oracles = {float(r["oracle_return"]) for r in final}
    if len(oracles) != 1:
        raise PoolError(f"{path}: final_{task}.csv has several oracle returns {oracles}")
    out = {"meta": meta, "oracle": oracles.pop(), "pieces": {}, "seed": None, "ep_len": None}
    for m in methods:
        csv_path = path / "runs" / task / f"{m}.csv"
        if not csv_path.exists():
            raise PoolError(f"{path}: no piece {task}/{m} ({csv_path} missing)")
        steps, ret, rnd = load_piece(csv_path)
        cfg = json.loads(csv_path.with_suffix(".json").read_text())["config"]
        seed, ep_len = int(cfg["train"]["seed"]), int(cfg["env"]["episode_length"])
        if out["seed"] is not None and (seed != out["seed"] or abs(rnd - out["random"])
                                        > random_rtol * max(1.0, abs(rnd))):
            raise PoolError(f"{path}: pieces of one study disagree on the root seed / random "
                            f"return ({m}: seed {seed}, random {rnd:.3f}; before: seed "
                            f"{out['seed']}, random {out['random']:.3f}; --random-rtol is "
                            f"{random_rtol:g})")
        out.update(seed=seed, random=rnd, ep_len=ep_len)
        out["pieces"][m] = (steps, ret, rnd)
    return out


def pool(studies: list[Path], task: str, methods: list[str], out: Path, reps: int = 2000,
         argv: list[str] | None = None, hold: int = 1, after: int | None = None,
         random_rtol: float = 1e-3) -> dict:
    """Pools ``methods`` of ``task`` over ``studies`` (one goal set each) into ``out``.

    ``hold > 1`` makes every first crossing a *held* one (``stats.first_crossing``: the level
    kept for ``hold`` consecutive evaluations), recorded in ``meta.json`` and stated in
    ``compare.md`` and RESULTS.md; 1 is the paper's first touch. ``after`` (env steps)
    ignores every evaluation at or before it (e.g. the warm-up, when no update has run), so
    a level touched only by the untrained actor's luck does not count; recorded and stated
    the same way; ``None`` counts every evaluation. ``random_rtol`` is how far (relative)
    the random-policy returns of one study's pieces may differ: 1e-3 (float rounding) by
    default; pieces run by different programs or cards can differ by about 1 % over 500
    chaotic steps (the same goal set: the root seeds must still agree), and each piece is
    normalised with its own random return either way. A larger tolerance is recorded in
    ``meta.json`` and stated in ``compare.md``.

    Returns ``{"table", "final", "target", "norm": {method: [seeds, goal sets, P]}}``; raises
    ``PoolError`` (before writing anything) when the studies do not pool.
    """
    if isinstance(hold, bool) or not isinstance(hold, int) or hold < 1:
        raise PoolError(f"--hold must be an integer >= 1, got {hold!r}")
    if after is not None and (isinstance(after, bool) or not isinstance(after, int) or after < 0):
        raise PoolError(f"--after must be an integer >= 0 (env steps), got {after!r}")
    if not (isinstance(random_rtol, (int, float)) and 0 <= random_rtol < 0.1):
        raise PoolError(f"--random-rtol must be in [0, 0.1), got {random_rtol!r}")
    if len(studies) < 2:
        raise PoolError("pooling needs at least two studies")
    if not methods:
        raise PoolError("no methods to pool")
    loaded = [_study(p, task, methods, random_rtol) for p in studies]
    first, p0 = loaded[0], studies[0]
    for s, p in zip(loaded[1:], studies[1:], strict=True):
        for key in ("budget", "env_steps", "eval_interval"):
            if s["meta"].get(key) != first["meta"].get(key):
                raise PoolError(f"{p}: {key} {s['meta'].get(key)!r} differs from {p0}'s "
                                f"{first['meta'].get(key)!r}")
    seeds = [s["seed"] for s in loaded]
    if len(set(seeds)) != len(seeds):
        raise PoolError(f"two studies share a root seed (seeds {seeds}): one goal set would "
                        "count twice")
    norm, curves, table, final = {}, {}, [], []
    ep_len = first["ep_len"]
    for m in methods:
        steps0, ret0, _ = first["pieces"][m]
        per = []
        for s, p in zip(loaded, studies, strict=True):
            steps, ret, rnd = s["pieces"][m]
            if steps.shape != steps0.shape or np.any(steps != steps0):
                raise PoolError(f"{p}: {task}/{m} is evaluated at other env steps than in {p0}")
            if ret.shape[0] != ret0.shape[0]:
                raise PoolError(f"{p}: {task}/{m} has {ret.shape[0]} seeds, {p0} has "
                                f"{ret0.shape[0]} (the strata must be the same size)")
            per.append(stats.normalized_score(ret, rnd, s["oracle"]))
        n = np.stack(per, axis=1)  # [seeds, goal sets, P]
        norm[m] = n
        curves[m] = (steps0, n, stats.aggregate_curves(n, reps=reps))
        for row in stats.crossing_table(steps0, n, THRESHOLDS, reps=reps, hold=hold,
                                       after=after):
            table.append({"task": task, "method": m, "threshold": row["threshold"],
                          "raw_return_at_threshold": math.nan, "steps_iqm": row["iqm"],
                          "steps_lo": row["lo"], "steps_hi": row["hi"],
                          "episodes_iqm": row["iqm"] / ep_len, "episodes_lo": row["lo"] / ep_len,
                          "episodes_hi": row["hi"] / ep_len, "reached": row["reached"],
                          "seeds": n.shape[0] * n.shape[1]})
        fn = stats.stratified_bootstrap_ci(n[..., -1], reps=reps)
        final.append({"task": task, "method": m, "env_steps": int(steps0[-1]),
                      "return_iqm": math.nan, "return_lo": math.nan, "return_hi": math.nan,
                      "normalized_iqm": fn[0], "normalized_lo": fn[1], "normalized_hi": fn[2],
                      "random_return": math.nan, "oracle_return": math.nan,
                      "seeds": n.shape[0] * n.shape[1]})
    target = _target(task, table)
    out.mkdir(parents=True, exist_ok=True)
    _write_csv(out / f"table5_{task}.csv", table)
    _write_csv(out / f"final_{task}.csv", final)
    _write_csv(out / f"target_{task}.csv", target)
    _plot(curves, LABELS, out / f"fig12_{task}.png",
          f"{task}: normalised score pooled over {len(studies)} goal sets, IQM and 95% CI")
    n_seeds = next(iter(norm.values())).shape[0]
    meta = {"command": "python -m experiments pool " + shlex.join(argv or []),
            "budget": first["meta"].get("budget"), "seeds": n_seeds * len(studies),
            "seeds_per_goal_set": n_seeds, "env_steps": first["meta"].get("env_steps"),
            "eval_interval": first["meta"].get("eval_interval"), "tasks": [task],
            "methods": methods, "hold": hold, "after": after, "random_rtol": random_rtol,
            "sources": [{"study": os.path.relpath(p, out), "seed": s["seed"],
                         "oracle_return": s["oracle"], "random_return": s["random"]}
                        for p, s in zip(studies, loaded, strict=True)]}
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    md = [f"# Pooled comparison: `{task}` over {len(studies)} goal sets "
          f"(root seeds {seeds}), {n_seeds} seeds each", "", f"Command: `{meta['command']}`", "",
          *([f"First crossings **held for {hold} consecutive evaluations** ({hold} x "
             f"{meta['eval_interval']} env steps; the step is the window's first), not the "
             "paper's first touch.", ""] if hold > 1 else []),
          *([f"Evaluations at env steps <= {after} **do not count** (`--after {after}`): a "
             "level is reached at the first evaluation after that, a supplementary reading.",
             ""] if after is not None else []),
          *([f"The random-policy returns of one study's pieces differ by up to "
             f"{_max_random_gap(loaded):.2%} (allowed: `--random-rtol {random_rtol:g}`); each "
             "piece is normalised with its own.", ""] if random_rtol != 1e-3 else []),
          "| method | " + " | ".join(f"steps to {t}" for t in THRESHOLDS) + " | final normalised |",
          "|---|" + "---|" * (len(THRESHOLDS) + 1)]
    for m in methods:
        rows = [r for r in table if r["method"] == m]
        f = next(r for r in final if r["method"] == m)
        md.append(f"| {m} | " + " | ".join(
            _fmt(r["steps_iqm"], r["steps_lo"], r["steps_hi"]) + f" ({r['reached']:.0%})"
            for r in rows) + " | "
            + _fmt(f["normalized_iqm"], f["normalized_lo"], f["normalized_hi"], 3) + " |")
    (out / "compare.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return {"table": table, "final": final, "target": target, "norm": norm}


def _max_random_gap(loaded: list[dict]) -> float:
    """Largest relative gap between two pieces' random returns within one study."""
    gaps = [0.0]
    for s in loaded:
        r = [p[2] for p in s["pieces"].values()]
        gaps.append((max(r) - min(r)) / max(1.0, max(abs(x) for x in r)))
    return max(gaps)


def main(argv=None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--studies", required=True, help="comma list of compare.py --out folders")
    p.add_argument("--task", required=True)
    p.add_argument("--methods", required=True, help="comma list; each study must have them all")
    p.add_argument("--out", required=True)
    p.add_argument("--reps", type=int, default=2000, help="bootstrap replicates")
    p.add_argument("--hold", type=int, default=1,
                   help="consecutive evaluations a level must be held to count as reached "
                        "(1 = the paper's first touch)")
    p.add_argument("--after", type=int, default=None,
                   help="ignore evaluations at env steps <= this (e.g. the warm-up, when no "
                        "update has run); default: count every evaluation")
    p.add_argument("--random-rtol", type=float, default=1e-3,
                   help="relative gap allowed between the random-policy returns of one study's "
                        "pieces (default 1e-3, float rounding; ~0.02 for pieces from different "
                        "programs or cards)")
    a = p.parse_args(argv)
    try:
        return pool([Path(s) for s in a.studies.split(",") if s], a.task,
                    [m for m in a.methods.split(",") if m], Path(a.out), a.reps, argv, a.hold,
                    a.after, a.random_rtol)
    except PoolError as e:
        p.error(str(e))


if __name__ == "__main__":
    main()
