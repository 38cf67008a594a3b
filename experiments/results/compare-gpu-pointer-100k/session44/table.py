"""Tables of the notes' session 44 section: the 512-unit 4x piece on three root seeds.

Prints the raw pointer evaluation returns (mean [min, max] over 5 seeds) of every root seed's
SAC, HVAT-SAC 4x and 512-unit 4x pieces, then, pooled over root seeds 0-2 (15 seeds a method),
each HVAT piece's final-return difference against SAC with a bootstrap 95% CI (20 000
resamples, generator seed 0). Root seeds 0 and 1 of SAC / HVAT-SAC 4x and root seed 0 of the
512-unit piece are session 43's (`../session43/`).

    python experiments/results/compare-gpu-pointer-100k/session44/table.py
"""
import importlib.util
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("s43", HERE.parent / "session43/table.py")
s43 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(s43)

RUNS = {
    "SAC s0": s43.study(0) / "sac.csv",
    "SAC s1": s43.study(1) / "sac.csv",
    "SAC s2": s43.study(2) / "sac.csv",
    "m4 s0": s43.study(0) / "hvat_sac_m4.csv",
    "m4 s1": s43.study(1) / "hvat_sac_m4.csv",
    "m4 s2": s43.study(2) / "hvat_sac_m4.csv",
    "h512 m4 s0": s43.study(0) / "hvat_sac_angle_chi0_h512_m4_diag.csv",
    "h512 m4 s1": s43.study(1) / "hvat_sac_angle_chi0_h512_m4_diag.csv",
    "h512 m4 s2": s43.study(2) / "hvat_sac_angle_chi0_h512_m4_diag.csv",
}
ROOTS = ("s0", "s1", "s2")


def main():
    data = {k: s43.load(v) for k, v in RUNS.items()}
    steps = sorted(data["SAC s0"])
    print("| env steps | " + " | ".join(RUNS) + " |")
    for s in steps:
        cells = [f"{np.mean(list(data[k][s].values())):.0f}" for k in RUNS]
        print(f"| {s:,} | " + " | ".join(cells) + " |")
    rng = np.random.default_rng(0)
    sac = {w: s43.per_seed(data, [f"SAC {r}" for r in ROOTS], w)
           for w in [(104000,), (88000, 96000, 104000)]}
    for name in ("m4", "h512 m4"):
        for w, a in sac.items():
            b = s43.per_seed(data, [f"{name} {r}" for r in ROOTS], w)
            boot = [rng.choice(b, b.size).mean() - rng.choice(a, a.size).mean()
                    for _ in range(20000)]
            lo, hi = np.percentile(boot, [2.5, 97.5])
            print(f"{name} vs SAC {w}: SAC {a.mean():.1f}  {name} {b.mean():.1f}  "
                  f"difference {b.mean() - a.mean():+.1f}  95% CI [{lo:+.1f}, {hi:+.1f}]")
    print("per root seed, final (104k) mean of 5 seeds:")
    for r in ROOTS:
        finals = {k: np.mean(list(data[f"{k} {r}"][104000].values()))
                  for k in ("SAC", "m4", "h512 m4")}
        print(f"  {r}  " + "  ".join(f"{k}={v:.0f}" for k, v in finals.items()))

if __name__ == "__main__":
    main()
