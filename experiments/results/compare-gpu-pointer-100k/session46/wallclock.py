"""Wall-clock to a normalised score on the card (issue 8: "reach to 0.9 in <= 60 s, pointer in
<= 5 min").

For every complete `--gpu-sized` pointer piece of sessions 43-46 whose root seed has an
oracle (root seeds 0-3), or with `--task reach` every HVAT-SAC piece of
`compare-gpu-reach-100k` that kept its metrics (sessions 10-11, root seed 0), and for each of
its 5 vmapped seeds, the first evaluation at or above the score (normalised with the root
seed's oracle, computed on the CPU for pointer, and the piece's own random return) and the
wall time to it, bracketed: **low** = the training chunks' own seconds up to
and including that chunk (`train/chunk_seconds`: the first chunk includes the train step's
compile, evaluations excluded); **high** = low + everything else the piece spent (its wall in
the call's `card*.txt` minus all its chunk seconds: process start, imports, the random-policy
and every evaluation with their compiles), as if all of it came before the crossing. The
true wall to the crossing lies in between. Pieces run with code of session 47 or later record
`train/wall_seconds` (seconds from `dexjax.train`'s start to the end of each row, evaluations
included): for them low = that value at the crossing, high = low + the piece's wall outside
`dexjax.train` (process start, imports, writing csvs), a much tighter bracket. Pieces that
shared the card ran slower than alone.

    python experiments/results/compare-gpu-pointer-100k/session46/wallclock.py \
        [--task reach|pointer] [--score 0.9]
"""
import argparse
import json
import pathlib
import re

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
ORACLES = ROOT.parent / "oracle"
H512 = "hvat_sac_angle_chi0_h512_m4_diag"
REACH = ROOT.parent / "compare-gpu-reach-100k/train_metrics"
REACH_PIECES = [(0, m, REACH) for m in ("hvat_sac_m4", "hvat_sac_diag", "hvat_sac_hf10")] + [
    # session 47: the same HVAT-SAC 4x piece at a 24 000-step budget, run twice on one
    # H200 with a fresh compile cache: cold, then warm (every program from the cache)
    (0, "hvat_sac_m4", REACH.parent / f"session47/{t}") for t in ("cold", "warm")]
PIECES = [  # (root seed, method, folder holding the run and its card files)
    (0, "sac", ROOT / "session43/rootseed0/train_metrics"),
    (0, "hvat_sac_m4", ROOT / "session43/rootseed0/train_metrics"),
    (0, H512, ROOT / "session43/rootseed0/train_metrics"),
    (1, "sac", ROOT / "session43/rootseed1/train_metrics"),
    (1, "hvat_sac_m4", ROOT / "session43/rootseed1/train_metrics"),
    (1, H512, ROOT / "session44/rootseed1"),
    (2, "sac", ROOT / "session44/rootseed2"),
    (2, "hvat_sac_m4", ROOT / "session44/rootseed2"),
    (2, H512, ROOT / "session44/rootseed2"),
    (3, "sac", ROOT / "session46/rootseed3"),
    (3, H512, ROOT / "session46/rootseed3"),
    (3, "hvat_sac_m4", ROOT / "session47/rootseed3"),  # session 47: H200, alone, cold cache
    (4, "hvat_sac_m4", ROOT / "session47/rootseed4/call2-hvat_sac_m4"),  # warm cache
    (4, H512, ROOT / "session47/rootseed4/call3-h512"),  # cache warm from the 4x pieces only
]


def metrics_path(folder, method, task="pointer"):
    flat = folder / f"train_runs__{task}-{method}__metrics.jsonl"  # sessions 10-11, 43
    return flat if flat.exists() else folder / f"train_runs/{task}-{method}/metrics.jsonl"


def card_wall(folder, method, task="pointer"):
    """The piece's wall (s) and card from the last finished (rc=0) line of its card files."""
    wall, card = None, None
    for f in sorted(folder.glob("card*.txt")):
        for line in f.read_text().splitlines():
            if line.startswith("NVIDIA"):
                name = line
            m = re.fullmatch(rf"{task} {re.escape(method)} rc=0 wall=(\d+)s", line)
            if m:
                wall, card = float(m.group(1)), name
    return wall, card


def oracle_return(root_seed, task="pointer"):
    (path,) = ORACLES.glob(f"{task}_seed{root_seed}_E16_L500_H10_it20_*.json")
    return json.loads(path.read_text())["return"]


def crossings(rows, oracle, score):
    """Per seed: (env steps, chunk seconds up to it, ``train/wall_seconds`` there or None)
    of the first evaluation >= score."""
    seeds = sorted(k for k in rows[-1] if k.startswith("eval/return/seed"))
    out, elapsed = {}, 0.0
    for r in rows:
        elapsed += r["train/chunk_seconds"]
        for k in seeds:
            if k in r and k not in out:
                norm = (r[k] - r["eval/random_return"]) / (oracle - r["eval/random_return"])
                if norm >= score:
                    out[k] = (r["env_steps"], elapsed, r.get("train/wall_seconds"))
    return [out.get(k) for k in seeds]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--score", type=float, default=0.9)
    ap.add_argument("--task", choices=("pointer", "reach"), default="pointer")
    args = ap.parse_args()
    score, task = args.score, args.task
    print(f"| root seed | method | card, piece wall | seeds reaching {score} | env steps "
          "(median) | wall to it, low-high (median over those seeds) | max over seeds, high |")
    print("|---|---|---|---|---|---|---|")
    for root, method, folder in (REACH_PIECES if task == "reach" else PIECES):
        rows = [json.loads(line) for line in metrics_path(folder, method, task).open()]
        wall, card = card_wall(folder, method, task)
        hits = [c for c in crossings(rows, oracle_return(root, task), score) if c is not None]
        if "train/wall_seconds" in rows[-1]:  # session 47 on: the wall inside train itself
            overhead = wall - rows[-1]["train/wall_seconds"]
            hits = [(h[0], h[2]) for h in hits]
        else:
            overhead = wall - sum(r["train/chunk_seconds"] for r in rows)
        if not hits:
            print(f"| {root} | {method} | {card}, {wall:.0f} s | 0 of 5 | - | - | - |")
            continue
        steps = np.median([h[0] for h in hits])
        low = np.median([h[1] for h in hits])
        print(f"| {root} | {method} | {card}, {wall:.0f} s | {len(hits)} of 5 | {steps:.0f} | "
              f"{low:.0f}-{low + overhead:.0f} s | {max(h[1] for h in hits) + overhead:.0f} s |")


if __name__ == "__main__":
    main()
