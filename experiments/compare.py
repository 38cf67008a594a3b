"""Fig. 12 / Table 5: HVAT-SAC against SAC, PPO, DDPG, A2C and PG, plus the pointer ablations.

For each task every method trains on the same env-step budget, with ``--seeds`` seeds (vmapped
in one jit for every method: ``train.num_seeds``), evaluated every ``eval_interval`` env steps
on the same fixed goals (``dexjax.train.evaluate``; goals from ``train.seed``, shared by all
methods). The normalised score is ``(return - random) / (oracle - random)``: 0 = the uniform
random policy (``eval/random_return``), 1 = iLQR-MPC on the true MJX dynamics on the same
episodes (``experiments/oracle.py``, cached). Outputs under ``--out``
(``experiments/results/compare/``):

- ``runs/<task>/<method>.csv`` long-format curves (``env_steps, seed, return,
  normalized``) and ``runs/<task>/<method>.json`` (config, wall time, device). A piece
  already on disk is reused unless ``--force``, so the study can run in pieces
  (one ``--tasks X --methods Y`` call each) and be aggregated by a final call.
- ``table5_<task>.csv``: env steps and episodes (env steps / ``env.episode_length``, per seed)
  to first reach normalised 0.25 / 0.5 / 0.75 / 0.9, IQM + 95 % stratified-bootstrap CI over
  seeds (rliable), ``inf`` = not reached by the IQM, ``reached`` = fraction of seeds; plus the raw
  return each threshold corresponds to.
- ``final_<task>.csv``: final raw return and normalised score, IQM + CI.
- ``target_<task>.csv``: the issue's target check, HVAT-SAC / SAC step ratio per threshold
  and whether the CIs overlap.
- ``wallclock_<task>.csv`` (pieces trained since session 47, whose JSON has
  ``eval_wall_s``): seconds from each piece's start (its process's start for the first piece
  a process trains, as in ``experiments/gpu_pieces.sh``) to each seed's first evaluation at
  or above each score, median seed / fastest / slowest, with the card; issue 8's
  "reach to 0.9 in <= 60 s, pointer in <= 5 min" read off a study directly.
- ``fig12_<task>.png`` (IQM learning curves with 95 % CI bands) and, on pointer,
  ``ablation_pointer.png`` / ``table5_ablation_pointer.csv`` for HVAT off (= plain SAC),
  GAN off (``dynamics.chi = 0``) and confidence weighting off.
- ``compare.md``, the human-readable summary; ``experiments/report.py`` turns the CSVs into
  ``docs/RESULTS.md``.

Budgets (``--tiny`` < default < ``--gpu-sized``); ``--env-steps`` overrides the budget:

- ``--tiny``: CPU smoke test. Episodes of 25 steps, 2 sub-steps, nets of 16, 4 envs, eval every
  200 env steps on 2 episodes, 2 000 env steps, oracle horizon 3 / 2 iterations. Numbers mean
  nothing; it checks the pipeline.
- default: a small CPU study (episodes of 100 steps, 16 envs, 20 000 env steps, eval every
  1 600 steps on 4 episodes, oracle horizon 10 / 10 iterations).
- ``--gpu-sized``: the real study. Paper-sized networks (Table 1: 2 x 256; PPO 2 x 64),
  500-step episodes (Section 3.1), 32 envs for the off-policy agents with 16 SAC updates per
  train step (update-to-data ratio 0.5), warm-up 10 000 steps, planner horizon 15 / 20
  iterations (Table 3), HVAT every 25 train steps on 128 start states; on-policy agents 32 envs x
  50-step rollouts (5 updates per eval interval); 400 000 env steps per method and task
  (= 800 episodes of 500 steps; the paper's Table 5 needs <= 250 episodes), evaluation every
  8 000 env steps on 16 episodes of 500 steps; oracle horizon 10 (the paper's MPC experiment),
  20 iterations. Wall time on the GPU is not measured yet: run one (task, method) per command
  and lower ``--env-steps`` if a piece exceeds the device's per-command limit.

Usage::

    python -m experiments compare --tiny --tasks pointer --seeds 2
    python -m experiments compare --gpu-sized --tasks reach --methods hvat_sac --seeds 5
    python -m experiments compare --gpu-sized --tasks reach,pointer --oracle-only
    python -m experiments compare --gpu-sized --tasks reach,pointer --aggregate-only
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import shlex
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments import stats  # noqa: E402

THRESHOLDS = (0.25, 0.5, 0.75, 0.9)
OUT = ROOT / "experiments" / "results" / "compare"

METHODS: dict[str, dict] = {
    "hvat_sac": {"train.agent": "sac", "train.hvat": True},
    "sac": {"train.agent": "sac", "train.hvat": False},
    "ppo": {"train.agent": "ppo", "train.hvat": False, "ppo.algorithm": "ppo"},
    "ddpg": {"train.agent": "ddpg", "train.hvat": False},
    "a2c": {"train.agent": "ppo", "train.hvat": False, "ppo.algorithm": "a2c"},
    "pg": {"train.agent": "ppo", "train.hvat": False, "ppo.algorithm": "pg"},
    "hvat_sac_no_gan": {"train.agent": "sac", "train.hvat": True, "dynamics.chi": 0.0},
    "hvat_sac_no_conf": {"train.agent": "sac", "train.hvat": True,
                         "sac.confidence_weighting": False},
    # Not one of the paper's methods: HVAT-SAC with 4x the planning rounds, 2x the start
    # states and half of every minibatch from the HVAT buffer (scaled from the budget's
    # settings in ``method_config``), to see whether more HVAT data changes the answer.
    "hvat_sac_dense": {"train.agent": "sac", "train.hvat": True},
    # Not one of the paper's methods either: HVAT-SAC with the paper's dynamics model and
    # planner (Tables 2-3: hidden 256, horizon 15, 20 iterations) where the budget shrinks
    # them (cpu-small: 64, 10, 5), to see whether the shrunken model/planner explain a null
    # result. Affordable on CPU since the polar layers are computed folded.
    "hvat_sac_paper_planner": {"train.agent": "sac", "train.hvat": True},
    # Not one of the paper's methods: HVAT-SAC whose planner runs on the MJX simulator itself
    # instead of the learned ensemble (confidence 1, no model rounds), to separate what
    # planned data can give from what model error takes away.
    "hvat_sac_true_dynamics": {"train.agent": "sac", "train.hvat": True,
                               "train.hvat_dynamics": "true"},
}
DENSE = "hvat_sac_dense"
PAPER_PLANNER = "hvat_sac_paper_planner"
# Fields that PAPER_PLANNER takes from the paper's defaults instead of the budget.
PAPER_PLANNER_FIELDS = ("dynamics.hidden_size", "dynamics.polar_channels", "planner.horizon",
                        "planner.max_iterations")
MAIN = ("hvat_sac", "sac", "ppo", "ddpg", "a2c", "pg")
ABLATIONS = ("hvat_sac", "sac", "hvat_sac_no_gan", "hvat_sac_no_conf")
LABELS = {"hvat_sac": "HVAT-SAC (ours)", "sac": "SAC", "ppo": "PPO", "ddpg": "DDPG",
          "a2c": "A2C", "pg": "PG", "hvat_sac_no_gan": "HVAT-SAC, GAN off (chi=0)",
          "hvat_sac_no_conf": "HVAT-SAC, confidence weighting off",
          "hvat_sac_dense": "HVAT-SAC, 4x planning, 50% HVAT batches",
          "hvat_sac_paper_planner": "HVAT-SAC, paper-sized model and planner",
          "hvat_sac_true_dynamics": "HVAT-SAC, planning on the true simulator"}
ABLATION_LABELS = {**LABELS, "sac": "HVAT off (plain SAC)"}
# Methods defined on the command line (``--variant NAME=BASE:KEY=VALUE,...``): their base
# method and the config overrides applied after the budget's.
VARIANTS: dict[str, tuple[str, dict]] = {}


def parse_variant(spec: str) -> tuple[str, str, dict]:
    """``"NAME=BASE:KEY=VALUE,KEY=VALUE"`` -> ``(NAME, BASE, {KEY: value})``; each value is
    read as JSON (``5``, ``true``, ``[64, 64]`` -> a tuple), else kept as a string. Raises
    ``ValueError`` naming what is wrong (unknown base, missing parts, a name already taken)."""
    import re

    name, sep, rest = spec.partition("=")
    base, sep2, body = rest.partition(":")
    if not (sep and sep2 and name and base and body):
        raise ValueError(f"--variant {spec!r}: expected NAME=BASE:KEY=VALUE[,KEY=VALUE...]")
    if not re.fullmatch(r"[A-Za-z0-9_]+", name):
        raise ValueError(f"--variant {spec!r}: the name must be letters, digits and _")
    if name in METHODS and name not in VARIANTS:
        raise ValueError(f"--variant {spec!r}: {name!r} is already a method")
    if base not in METHODS:
        raise ValueError(f"--variant {spec!r}: unknown base method {base!r}; "
                         f"choose from {list(METHODS)}")
    over = {}
    for item in re.split(r",(?=\s*[A-Za-z_][\w.]*=)", body):
        key, eq, val = item.strip().partition("=")
        if not eq or "." not in key:
            raise ValueError(f"--variant {spec!r}: {item!r} is not SECTION.FIELD=VALUE")
        try:
            v = json.loads(val)
        except json.JSONDecodeError:
            v = val
        over[key] = tuple(v) if isinstance(v, list) else v
    return name, base, over


def register_variant(spec: str) -> str:
    """Adds a ``--variant`` method to ``METHODS`` / ``LABELS`` (a variant of the same name
    is replaced); returns its name."""
    name, base, over = parse_variant(spec)
    VARIANTS[name] = (base, over)
    METHODS[name] = dict(METHODS[base])
    desc = ", ".join(f"{k}={v}" for k, v in over.items())
    # The variant's name first: it is what tells apart the curves of one figure.
    LABELS[name] = ABLATION_LABELS[name] = f"{name}: {LABELS[base]}; {desc}"
    return name


@dataclasses.dataclass(frozen=True)
class Budget:
    """One budget level; ``common`` applies to every method, the others by agent family."""

    name: str
    env_steps: int
    eval_interval: int          # env steps between evaluations (same for every method)
    offpolicy_envs: int
    onpolicy_envs: int
    common: dict
    offpolicy: dict
    onpolicy: dict
    oracle_horizon: int
    oracle_iterations: int


TINY = Budget(
    "tiny", 2_000, 200, 4, 4,
    common={"env.episode_length": 25, "env.sim_substeps": 2, "train.eval_episodes": 2,
            "train.eval_episode_length": 25},
    offpolicy={"dynamics.hidden_size": 16, "dynamics.polar_channels": 4,
               "dynamics.batch_size": 16, "planner.horizon": 3, "planner.max_iterations": 2,
               "sac.hidden_sizes": (16, 16), "sac.batch_size": 16,
               "ddpg.hidden_sizes": (16, 16), "ddpg.batch_size": 16,
               "replay.capacity": 2048, "replay.hvat_capacity": 256,
               "train.warmup_steps": 100, "train.sac_updates_per_step": 1,
               "train.model_update_every": 5, "train.model_updates_per_round": 2,
               "train.plan_every": 10, "train.plan_batch": 4},
    onpolicy={"ppo.hidden_sizes": (16, 16), "ppo.rollout_length": 25,
              "ppo.num_minibatches": 2, "ppo.num_epochs": 2},
    oracle_horizon=3, oracle_iterations=2)

DEFAULT = Budget(
    "cpu-small", 20_000, 1_600, 16, 16,
    common={"env.episode_length": 100, "train.eval_episodes": 4,
            "train.eval_episode_length": 100},
    offpolicy={"dynamics.hidden_size": 64, "sac.hidden_sizes": (64, 64),
               "ddpg.hidden_sizes": (64, 64), "planner.horizon": 10,
               "planner.max_iterations": 5, "replay.capacity": 50_000,
               "replay.hvat_capacity": 20_000, "train.warmup_steps": 1_600,
               "train.sac_updates_per_step": 4},
    onpolicy={"ppo.rollout_length": 50},
    oracle_horizon=10, oracle_iterations=10)

GPU = Budget(
    "gpu", 400_000, 8_000, 32, 32,
    common={"env.episode_length": 500, "train.eval_episodes": 16,
            "train.eval_episode_length": 500},
    offpolicy={"train.sac_updates_per_step": 16, "train.warmup_steps": 10_000,
               "train.model_update_every": 25, "train.model_updates_per_round": 50,
               "train.plan_every": 25, "train.plan_batch": 128,
               "replay.capacity": 1_000_000, "replay.hvat_capacity": 200_000},
    onpolicy={"ppo.rollout_length": 50, "ppo.num_minibatches": 8, "ppo.num_epochs": 4},
    oracle_horizon=10, oracle_iterations=20)


def method_config(method: str, task: str, budget: Budget, seeds: int, env_steps: int,
                  seed: int, run_dir: Path, checkpoint: bool = False):
    """The validated ``Config`` of one (task, method) piece (``checkpoint``: save the final
    off-policy state, e.g. for ``fig14_pointer.py --run-dir``)."""
    from dexjax.config import Config

    over = dict(METHODS[method])
    base, extra = VARIANTS.get(method, (method, {}))
    on = over["train.agent"] == "ppo"
    envs = budget.onpolicy_envs if on else budget.offpolicy_envs
    if budget.eval_interval % envs:
        raise ValueError(f"eval interval {budget.eval_interval} is not a multiple of {envs} envs")
    chunk = budget.eval_interval // envs
    over.update(budget.common)
    over.update(budget.onpolicy if on else budget.offpolicy)
    if base == DENSE:
        defaults = Config()
        pe = over.get("train.plan_every", defaults.train.plan_every)
        pb = over.get("train.plan_batch", defaults.train.plan_batch)
        over.update({"train.plan_every": max(1, pe // 4), "train.plan_batch": 2 * pb,
                     "replay.hvat_fraction": 0.5})
    if base == PAPER_PLANNER:
        for field in PAPER_PLANNER_FIELDS:
            over.pop(field, None)
    over.update(extra)
    if on and chunk % over.get("ppo.rollout_length", 64):
        raise ValueError(f"chunk {chunk} is not a multiple of ppo.rollout_length")
    over.update({"env.task": task, "train.num_envs": envs, "train.chunk_length": chunk,
                 "train.num_seeds": seeds, "train.seed": seed,
                 "train.total_env_steps": env_steps, "train.eval_every": 1,
                 "train.checkpoint_every": 10**9 if checkpoint and not on else 0,
                 "train.tensorboard": False, "train.progress": False, "train.run_dir": str(run_dir),
                 "train.run_name": f"{task}-{method}"})
    if not over["train.hvat"]:
        over.pop("dynamics.chi", None)
    return Config().replace(**over).validate()


# ---------------------------------------------------------------------- running pieces
def set_aside(run_dir: Path) -> Path | None:
    """Renames an existing ``run_dir`` (an earlier, unfinished or superseded training of the
    same piece) to ``<name>.old-<n>`` so the new training starts a fresh folder and nothing
    is lost; returns the new name (None when there was nothing to move)."""
    if not run_dir.exists():
        return None
    n = 1
    while (old := run_dir.with_name(f"{run_dir.name}.old-{n}")).exists():
        n += 1
    run_dir.rename(old)
    print(f"[compare] kept the earlier {run_dir} as {old}")
    return old


def run_piece(task: str, method: str, args, budget: Budget, out: Path) -> Path:
    """Trains one (task, method) over all seeds; writes its long-format CSV and meta JSON."""
    import jax

    import dexjax

    piece_start = time.perf_counter()
    csv_path = out / "runs" / task / f"{method}.csv"
    if csv_path.exists() and not args.force:
        print(f"[compare] {task}/{method}: reusing {csv_path}")
        return csv_path
    cfg = method_config(method, task, budget, args.seeds, args.env_steps, args.seed,
                        out / "train_runs", checkpoint=args.checkpoint)
    set_aside(Path(cfg.train.run_dir) / cfg.train.run_name)  # a killed or --force'd earlier try
    print(f"[compare] {task}/{method}: training {args.seeds} seeds x {args.env_steps} env steps")
    # Seconds before training: the first piece a process trains pays the process's start-up
    # (imports, reading the oracle file); a later piece of the same process (one `compare`
    # call training several methods) counts from its own start, not from the earlier pieces.
    age = process_age_s()
    overhead = age if not _TRAINED_IN_PROCESS else time.perf_counter() - piece_start
    _TRAINED_IN_PROCESS.append(method)
    t0 = time.perf_counter()
    res = dexjax.train(cfg)
    wall = time.perf_counter() - t0
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_steps", "seed", "return", "random_return"])
        for row in res.history:
            for i in range(args.seeds):
                r = row.get(f"eval/return/seed{i}", row.get("eval/return") if args.seeds == 1
                            else None)
                if r is not None:
                    w.writerow([row["env_steps"], i, r, res.random_return])
    write_diagnostics(res.history, csv_path.with_suffix(".diag.csv"))
    meta = {"task": task, "method": method, "seeds": args.seeds, "env_steps": args.env_steps,
            "budget": budget.name, "wall_s": wall, "device": jax.devices()[0].device_kind,
            "run_dir": str(res.run_dir), "config": cfg.to_dict(),
            # the wall-clock to each evaluation: the seconds before dexjax.train started plus
            # its train/wall_seconds there (wallclock_rows turns them into seconds to a score)
            "process_age_at_train_s": age, "start_overhead_s": overhead,
            "eval_wall_s": [[int(r["env_steps"]), float(r["train/wall_seconds"])]
                            for r in res.history
                            if "eval/return" in r and "train/wall_seconds" in r]}
    csv_path.with_suffix(".json").write_text(json.dumps(meta, indent=2, default=str))
    return csv_path


def write_diagnostics(history: list[dict], path: Path) -> bool:
    """Writes the ``hvat_diag/*`` metrics (``train.hvat_diagnostics``; seed means of the
    planning rounds of each chunk) of a run's ``history`` as ``env_steps, <metric>...`` rows
    to ``path``; nothing (False) when the run recorded none."""
    rows = [r for r in history if any(k.startswith("hvat_diag/") for k in r)]
    if not rows:
        return False
    keys = sorted({k for r in rows for k in r if k.startswith("hvat_diag/")})
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_steps"] + [k.split("/", 1)[1] for k in keys])
        for r in rows:
            w.writerow([int(r["env_steps"])] + [r.get(k, "") for k in keys])
    return True


_TRAINED_IN_PROCESS: list[str] = []  # methods run_piece has trained in this process


def process_age_s() -> float | None:
    """Seconds since this process started (Linux ``/proc``; None where that is missing)."""
    try:
        # field 22 of /proc/self/stat (start time in clock ticks after boot); the fields
        # after the ")" that closes the command name start at field 3
        start = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return uptime - start / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def wallclock_rows(steps, norm, eval_wall, thresholds, offset: float = 0.0) -> list[dict]:
    """Wall-clock seconds for each seed to first reach each normalised score.

    Args:
      steps: ``[P]`` env steps of the evaluations; norm: ``[seeds, P]`` normalised scores.
      eval_wall: ``[[env_steps, seconds], ...]``, the seconds from ``dexjax.train``'s start
        to the end of each evaluation (``train/wall_seconds``); offset: seconds before it (the
        process's age when training started), added to every figure.
      thresholds: scores to reach.

    Returns:
      One dict a threshold: ``seconds_median`` (the median seed, a seed that never reaches
      the score counting as infinitely slow, so it is ``inf`` when half or more never do),
      ``seconds_min`` / ``seconds_max`` (fastest and slowest seed; ``inf`` max when any seed
      never reaches it) and ``reached`` (fraction of seeds).
    """
    at = {int(s): float(w) for s, w in eval_wall}
    rows = []
    for th in thresholds:
        first = stats.first_crossing(np.asarray(steps), np.asarray(norm), th)
        secs = np.array([offset + at[int(f)] if math.isfinite(f) and int(f) in at else np.inf
                         for f in first])
        hit = secs[np.isfinite(secs)]
        rows.append({"threshold": th, "seconds_median": float(np.median(secs)),
                     "seconds_min": float(hit.min()) if hit.size else math.inf,
                     "seconds_max": float(secs.max()), "reached": hit.size / secs.size})
    return rows


def load_piece(path: Path) -> tuple[np.ndarray, np.ndarray, float]:
    """``(steps [P], returns [seeds, P], random_return)`` of one piece's CSV."""
    with open(path) as f:
        rows = list(csv.DictReader(f))
    steps = np.array(sorted({int(r["env_steps"]) for r in rows}))
    seeds = sorted({int(r["seed"]) for r in rows})
    ret = np.full((len(seeds), len(steps)), np.nan)
    for r in rows:
        ret[seeds.index(int(r["seed"])), np.searchsorted(steps, int(r["env_steps"]))] = \
            float(r["return"])
    return steps, ret, float(rows[0]["random_return"])


def oracle_for(task: str, budget: Budget, args, out_cfg) -> dict:
    from experiments.oracle import oracle

    t = out_cfg.train
    return oracle(out_cfg.env, t.seed, t.eval_episodes, t.eval_episode_length,
                  budget.oracle_horizon, budget.oracle_iterations, force=args.force_oracle)


# ---------------------------------------------------------------------- aggregation
def _fmt(point: float, lo: float, hi: float, digits: int = 0) -> str:
    if not math.isfinite(point):
        return "not reached"
    f = (lambda v: "inf" if not math.isfinite(v) else f"{v:.{digits}f}")
    return f"{f(point)} [{f(lo)}, {f(hi)}]"


def aggregate(task: str, methods, args, budget: Budget, out: Path, tag: str = "") -> dict:
    """Tables and figure of one task over the ``methods`` whose pieces exist."""
    pieces = {m: out / "runs" / task / f"{m}.csv" for m in methods}
    pieces = {m: p for m, p in pieces.items() if p.exists()}
    if not pieces:
        print(f"[compare] {task}: no pieces yet for {list(methods)}")
        return {}
    cfg0 = method_config("sac", task, budget, args.seeds, args.env_steps, args.seed, out)
    orc = oracle_for(task, budget, args, cfg0)
    ep_len = cfg0.env.episode_length
    curves, table, final, wallclock = {}, [], [], []
    for m, p in pieces.items():
        steps, ret, rnd = load_piece(p)
        meta_path = p.with_suffix(".json")
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        if abs(rnd - orc["random_return"]) > 1e-3 * max(1.0, abs(rnd)):
            print(f"[compare] warning: {task}/{m} random return {rnd:.3f} != oracle file's "
                  f"{orc['random_return']:.3f} (different eval episodes?)")
        norm = stats.normalized_score(ret, rnd, orc["return"])
        curves[m] = (steps, norm, stats.aggregate_curves(norm, reps=args.reps))
        for row in stats.crossing_table(steps, norm, THRESHOLDS, reps=args.reps):
            raw = rnd + row["threshold"] * (orc["return"] - rnd)
            table.append({"task": task, "method": m, "threshold": row["threshold"],
                          "raw_return_at_threshold": raw, "steps_iqm": row["iqm"],
                          "steps_lo": row["lo"], "steps_hi": row["hi"],
                          "episodes_iqm": row["iqm"] / ep_len, "episodes_lo": row["lo"] / ep_len,
                          "episodes_hi": row["hi"] / ep_len, "reached": row["reached"],
                          "seeds": norm.shape[0]})
        if meta.get("eval_wall_s"):  # pieces trained since session 47
            wallclock += [{"task": task, "method": m, **r, "device": meta.get("device", "?")}
                          for r in wallclock_rows(steps, norm, meta["eval_wall_s"], THRESHOLDS,
                                                  meta.get("start_overhead_s") or 0.0)]
        fr = stats.stratified_bootstrap_ci(ret[:, -1], reps=args.reps)
        fn = stats.stratified_bootstrap_ci(norm[:, -1], reps=args.reps)
        final.append({"task": task, "method": m, "env_steps": int(steps[-1]),
                      "return_iqm": fr[0], "return_lo": fr[1], "return_hi": fr[2],
                      "normalized_iqm": fn[0], "normalized_lo": fn[1], "normalized_hi": fn[2],
                      "random_return": rnd, "oracle_return": orc["return"],
                      "seeds": norm.shape[0]})
    name = f"{tag}{task}"
    _write_csv(out / f"table5_{name}.csv", table)
    _write_csv(out / f"final_{name}.csv", final)
    labels = ABLATION_LABELS if tag else LABELS
    _plot(curves, labels, out / (f"ablation_{task}.png" if tag else f"fig12_{task}.png"),
          f"{task}: normalised score (0 = random, 1 = iLQR-MPC oracle), IQM and 95% CI")
    target = _target(task, table) if not tag else []
    if target:
        _write_csv(out / f"target_{task}.csv", target)
    if wallclock:
        _write_csv(out / f"wallclock_{name}.csv", wallclock)
    return {"table": table, "final": final, "target": target, "oracle": orc,
            "wallclock": wallclock}


def hvat_method(methods) -> str | None:
    """The study's HVAT-SAC method: ``hvat_sac`` when it was run, else the first
    ``hvat_sac_*`` variant among ``methods`` (in order), else None."""
    methods = list(methods)
    if "hvat_sac" in methods:
        return "hvat_sac"
    return next((m for m in methods if m.startswith("hvat_sac")), None)


def sac_baseline(method: str, methods) -> str:
    """The SAC run an HVAT-SAC ``method`` is judged against: like for like.

    ``sac_<suffix>`` when the study ran one and ``method`` ends with ``_<suffix>`` (a setting
    the two share that is not HVAT's own, e.g. ``_w400`` for ``train.warmup_steps=400``:
    ``hvat_sac_..._w400`` is compared with ``sac_w400``, not with the budget's SAC), the
    longest such suffix when several match; else ``sac``."""
    matches = [b for b in methods if b.startswith("sac_") and method.endswith(b[3:])]
    return max(matches, key=len, default="sac")


def _target(task: str, table: list[dict]) -> list[dict]:
    """The issue's target: HVAT-SAC steps <= 0.6x SAC's, CIs apart at the two hardest levels.

    The HVAT-SAC method is ``hvat_sac`` when the study ran it, else its first ``hvat_sac_*``
    variant (e.g. a study of ``sac`` and ``hvat_sac_paper_planner`` only), named in the rows;
    its SAC is ``sac_baseline``'s (``sac`` unless a ``sac_<suffix>`` shares its setting).
    """
    by = {(r["method"], r["threshold"]): r for r in table}
    methods = list(dict.fromkeys(r["method"] for r in table))
    hv = hvat_method(methods)
    base = sac_baseline(hv, methods) if hv else "sac"
    rows = []
    for th in THRESHOLDS:
        h, s = by.get((hv, th)), by.get((base, th))
        if h is None or s is None:
            continue
        ratio = (h["steps_iqm"] / s["steps_iqm"]
                 if math.isfinite(h["steps_iqm"]) and math.isfinite(s["steps_iqm"])
                 else float("nan"))
        apart = h["steps_hi"] < s["steps_lo"]
        rows.append({"task": task, "threshold": th, "hvat_method": hv,
                     "hvat_sac_steps": h["steps_iqm"],
                     "sac_steps": s["steps_iqm"], "ratio": ratio,
                     "ratio_ok": bool(math.isfinite(ratio) and ratio <= 0.6),
                     "ci_non_overlapping": bool(apart), "sac_method": base})
    return rows


def _write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        return
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _plot(curves: dict, labels: dict, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for m, (steps, _, agg) in curves.items():
        # Variant labels carry their overrides: wrapped, and the legend goes below the axes.
        label = textwrap.fill(labels.get(m, m), 110, subsequent_indent="    ")
        (line,) = ax.plot(steps, agg["point"], label=label, lw=2.5 if m == "hvat_sac" else 1.5)
        lo, hi = np.nan_to_num(agg["lo"], posinf=np.nan), np.nan_to_num(agg["hi"], posinf=np.nan)
        ax.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.2)
    for th in THRESHOLDS:
        ax.axhline(th, color="grey", lw=0.5, ls=":")
    ax.set_xlabel("env steps (per seed)")
    ax.set_ylabel("normalised score")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()  # before the legend, which savefig's tight box then takes in below
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14))
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _threshold_cells(by_threshold: dict, point: str, lo: str, hi: str) -> str:
    """One table row's cells: ``point [lo, hi] (reached %)`` at each of ``THRESHOLDS``."""
    return " | ".join(_fmt(by_threshold[t][point], by_threshold[t][lo], by_threshold[t][hi])
                      + f" ({by_threshold[t]['reached']:.0%})" for t in THRESHOLDS)


def write_markdown(results: dict, args, budget: Budget, out: Path) -> None:
    import jax

    trained_on = ", ".join(sorted({json.loads(m.read_text()).get("device", "?")
                                   for m in out.glob("runs/*/*.json")})) or "?"

    md = [f"# Comparison (Fig. 12 / Table 5): budget `{budget.name}`", "",
          f"Command: `python -m experiments compare {shlex.join(args.argv)}`  ",
          f"Device (training, from the pieces' meta JSON): {trained_on}; tables made on "
          f"{jax.devices()[0].device_kind}; seeds: {args.seeds}; env steps per method "
          f"and seed: {args.env_steps}; eval every {budget.eval_interval} env steps.", ""]
    if budget.name == "tiny":
        md += ["**Tiny smoke budget: these numbers say nothing about the paper's claim.**", ""]
    for key, res in results.items():
        if not res:
            continue
        orc = res["oracle"]
        md += [f"## {key}", "", f"Oracle (iLQR-MPC, true dynamics, horizon {orc['horizon']}, "
               f"{orc['iterations']} it.) return {orc['return']:.2f}; random "
               f"{orc['random_return']:.2f}.", "",
               "| method | " + " | ".join(f"steps to {t}" for t in THRESHOLDS) + " |",
               "|---|" + "---|" * len(THRESHOLDS)]
        rows = {}
        for r in res["table"]:
            rows.setdefault(r["method"], {})[r["threshold"]] = r
        for m, rr in rows.items():
            md.append(f"| {m} | {_threshold_cells(rr, 'steps_iqm', 'steps_lo', 'steps_hi')} |")
        md += ["", "| method | final return IQM [95% CI] | final normalised |", "|---|---|---|"]
        for r in res["final"]:
            ret = _fmt(r["return_iqm"], r["return_lo"], r["return_hi"], 2)
            nrm = _fmt(r["normalized_iqm"], r["normalized_lo"], r["normalized_hi"], 3)
            md.append(f"| {r['method']} | {ret} | {nrm} |")
        if res.get("wallclock"):
            md += ["", "Wall-clock to each score, seconds from the piece's start (the process's "
                   "start for a process's first piece; training, evaluations and compiles "
                   "included): median seed [fastest, "
                   "slowest]; a timing of the card named, not of the method.", "",
                   "| method | card | " + " | ".join(f"to {t}" for t in THRESHOLDS) + " |",
                   "|---|---|" + "---|" * len(THRESHOLDS)]
            bym = {}
            for r in res["wallclock"]:
                bym.setdefault((r["method"], r["device"]), {})[r["threshold"]] = r
            for (m, dev), rr in bym.items():
                cells = _threshold_cells(rr, "seconds_median", "seconds_min", "seconds_max")
                md.append(f"| {m} | {dev} | {cells} |")
        md.append("")
    (out / "compare.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


# ---------------------------------------------------------------------- CLI
def main(argv=None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="reach,pointer")
    p.add_argument("--methods", default=",".join(MAIN),
                   help=f"comma list from {list(METHODS)}")
    p.add_argument("--ablations", default="on", choices=("on", "off"),
                   help="also run the pointer ablations when pointer is among --tasks")
    p.add_argument("--variant", action="append", default=[],
                   metavar="NAME=BASE:KEY=VALUE,...",
                   help="define a method NAME as BASE with config overrides applied after the "
                        "budget's (values read as JSON), then name it in --methods; e.g. "
                        "hvat_sac_h3=hvat_sac:planner.horizon=3 (repeatable)")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="root seed (also fixes the eval goals)")
    p.add_argument("--env-steps", type=int, default=None)
    p.add_argument("--eval-interval", type=int, default=None,
                   help="env steps between evaluations (default: the budget's); a multiple of "
                        "the budget's env count (and of the PPO rollout for on-policy methods)."
                        " Only the chunk length (when the host evaluates) changes; training is "
                        "the same up to the float rounding of a differently compiled chunk")
    p.add_argument("--tiny", action="store_true")
    p.add_argument("--gpu-sized", action="store_true")
    p.add_argument("--out", default=str(OUT))
    p.add_argument("--reps", type=int, default=2000, help="bootstrap replicates")
    p.add_argument("--force", action="store_true", help="retrain pieces already on disk")
    p.add_argument("--force-oracle", action="store_true")
    p.add_argument("--checkpoint", action="store_true",
                   help="checkpoint the final state of off-policy pieces (for fig14 --run-dir)")
    p.add_argument("--aggregate-only", action="store_true", help="no training; tables + plots")
    p.add_argument("--oracle-only", action="store_true",
                   help="compute (and cache under experiments/results/oracle/) the oracle of "
                        "each task at this budget, then stop: no training, no tables (e.g. a "
                        "device call for the --gpu-sized oracle)")
    p.add_argument("--train-only", action="store_true",
                   help="train the missing pieces, then stop: no oracle, tables or plots (for "
                        "a device call that must not spend its time on the oracle; aggregate "
                        "later with --aggregate-only)")
    args = p.parse_args(argv)
    args.argv = argv
    if args.tiny and args.gpu_sized:
        p.error("--tiny and --gpu-sized exclude each other")
    if sum((args.train_only, args.aggregate_only, args.oracle_only)) > 1:
        p.error("--train-only, --aggregate-only and --oracle-only exclude each other")
    budget = TINY if args.tiny else GPU if args.gpu_sized else DEFAULT
    if args.eval_interval is not None:
        if args.eval_interval <= 0:
            p.error(f"--eval-interval must be positive, got {args.eval_interval}")
        budget = dataclasses.replace(budget, eval_interval=args.eval_interval)
    if args.env_steps is None:
        args.env_steps = budget.env_steps
    if args.tiny and "--seeds" not in argv:
        args.seeds = 2
    if args.tiny and "--tasks" not in argv:
        args.tasks = "pointer"
    for spec in args.variant:
        try:
            register_variant(spec)
        except ValueError as e:
            p.error(str(e))
    tasks = [t for t in args.tasks.split(",") if t]
    methods = [m for m in args.methods.split(",") if m]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        p.error(f"unknown methods {unknown}; choose from {list(METHODS)}")
    ablations = args.ablations == "on"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    todo = [(t, m) for t in tasks for m in methods]
    if ablations and "pointer" in tasks:
        todo += [("pointer", m) for m in ABLATIONS if ("pointer", m) not in todo]
    if args.oracle_only:
        from experiments.oracle import cache_path

        res = {}
        for t in tasks:
            cfg0 = method_config("sac", t, budget, args.seeds, args.env_steps, args.seed, out)
            res[t] = oracle_for(t, budget, args, cfg0)
            tc = cfg0.train
            path = cache_path(cfg0.env, tc.seed, tc.eval_episodes, tc.eval_episode_length,
                              budget.oracle_horizon, budget.oracle_iterations)
            print(f"[compare] {t}: oracle {res[t]['return']:.2f}, random "
                  f"{res[t]['random_return']:.2f} -> {path}")
        return res
    if not args.aggregate_only:
        for t, m in todo:
            run_piece(t, m, args, budget, out)
    if args.train_only:
        return {}
    results = {}
    for t in tasks:
        results[t] = aggregate(t, methods, args, budget, out)
    if "pointer" in tasks and ablations:
        results["pointer (ablations)"] = aggregate("pointer", ABLATIONS, args, budget, out,
                                                   tag="ablation_")
    (out / "meta.json").write_text(json.dumps(
        {"argv": argv, "budget": budget.name, "seeds": args.seeds, "env_steps": args.env_steps,
         "eval_interval": budget.eval_interval, "tasks": tasks, "methods": methods},
        indent=2))
    write_markdown(results, args, budget, out)
    return results


if __name__ == "__main__":
    main()
