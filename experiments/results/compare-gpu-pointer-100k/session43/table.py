"""Tables of the notes' session 43 section: raw pointer evaluation returns per env step.

Prints, per evaluation, the mean [min, max] over each piece's 5 seeds, then the 10-seed
comparison of SAC against HVAT-SAC 4x (root seeds 0 and 1 pooled) with a bootstrap 95% CI of
the difference in means (20 000 resamples, generator seed 0).

    python experiments/results/compare-gpu-pointer-100k/session43/table.py
"""
import collections
import csv
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
# the pieces' eval csvs are committed in the per-root-seed study folders (a `runs/` folder
# below a study folder is gitignored, so the raw call folders keep only logs and metrics)
STUDY = HERE.parent.parent / "compare-gpu-pointer-100k-5seeds-seed{}/runs/pointer"


def study(root_seed):
    """The committed eval-csv folder of one root seed's pieces."""
    return pathlib.Path(str(STUDY).format(root_seed))
RUNS = {
    "SAC s0 (old, H200 s11)": HERE.parent / "runs/pointer/sac.csv",
    "m4 s0 (old, H200 s11)": HERE.parent / "runs/pointer/hvat_sac_m4.csv",
    "SAC s0": study(0) / "sac.csv",
    "m4 s0": study(0) / "hvat_sac_m4.csv",
    "SAC s1": study(1) / "sac.csv",
    "m4 s1": study(1) / "hvat_sac_m4.csv",
    "h512 s0 (H100)": study(0) / "hvat_sac_angle_chi0_h512_diag.csv",
    "h512 m4 s0": study(0) / "hvat_sac_angle_chi0_h512_m4_diag.csv",
    "DDPG s0 (H100 s42)": HERE.parent / "runs/pointer/ddpg.csv",
}


def load(path):
    """{env_steps: {seed: return}} of one piece's csv."""
    out = collections.defaultdict(dict)
    with open(path) as f:
        for r in csv.DictReader(f):
            out[int(r["env_steps"])][int(r["seed"])] = float(r["return"])
    return out


def per_seed(data, keys, steps):
    """(10,) per-seed mean return over `steps` for the pieces `keys`."""
    return np.array([np.mean([data[k][s][sd] for s in steps]) for k in keys for sd in range(5)])


def diff_ci(a, b, rng, reps=20000):
    """b.mean() - a.mean() and its bootstrap 95% CI (b resampled before a in each rep, the
    order sessions 46-47 used, so their printed numbers are unchanged)."""
    boot = [rng.choice(b, b.size).mean() - rng.choice(a, a.size).mean() for _ in range(reps)]
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return b.mean() - a.mean(), lo, hi


def print_diff(name, window, a, b, rng):
    """One line: the method `name` (returns `b`) against SAC (`a`) over `window`, diff_ci."""
    d, lo, hi = diff_ci(a, b, rng)
    print(f"{name} vs SAC {window}, {a.size} seeds each: SAC {a.mean():.1f}  {name} "
          f"{b.mean():.1f}  difference {d:+.1f}  95% CI [{lo:+.1f}, {hi:+.1f}]")


def main():
    data = {k: load(v) for k, v in RUNS.items()}
    steps = sorted(data["SAC s0"])
    print("| env steps | " + " | ".join(RUNS) + " |")
    for s in steps:
        cells = []
        for k in RUNS:
            v = list(data[k].get(s, {}).values())
            cells.append(f"{np.mean(v):.0f} [{min(v):.0f}, {max(v):.0f}]" if v else "-")
        print(f"| {s:,} | " + " | ".join(cells) + " |")
    rng = np.random.default_rng(0)
    for window in [(104000,), (88000, 96000, 104000)]:
        a = per_seed(data, ["SAC s0", "SAC s1"], window)
        b = per_seed(data, ["m4 s0", "m4 s1"], window)
        boot = [rng.choice(b, 10).mean() - rng.choice(a, 10).mean() for _ in range(20000)]
        lo, hi = np.percentile(boot, [2.5, 97.5])
        print(f"{window}: SAC {a.mean():.1f}  HVAT-SAC 4x {b.mean():.1f}  "
              f"difference {b.mean() - a.mean():.1f}  95% CI [{lo:.1f}, {hi:.1f}]")
    print("10-seed means per evaluation (SAC, HVAT-SAC 4x):")
    for s in steps:
        a = per_seed(data, ["SAC s0", "SAC s1"], (s,))
        b = per_seed(data, ["m4 s0", "m4 s1"], (s,))
        print(f"  {s:>7,}  {a.mean():.0f}  {b.mean():.0f}  ({b.mean() - a.mean():+.0f})")


if __name__ == "__main__":
    main()
