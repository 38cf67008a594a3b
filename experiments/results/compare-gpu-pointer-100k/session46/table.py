"""Tables of the notes' session 46 section: root seed 3 (SAC, the 512-unit 4x piece) added.

Pooled over root seeds 0-3 (20 seeds a method), the 512-unit 4x piece's final raw return
difference against SAC with a bootstrap 95% CI (20 000 resamples, generator seed 0), as in
`../session44/table.py` (whose runs it reads); HVAT-SAC 4x has no root seed 3 piece (cut by
its limit, `rootseed3/partial-call2/`), so it stays at root seeds 0-2 there. Then each root
seed's final mean, root seed 4's SAC included (its csv waits in `rootseed4/pending_runs/`,
a name git does not ignore, for the root seed 4 study once its HVAT pieces run).

    python experiments/results/compare-gpu-pointer-100k/session46/table.py
"""
import importlib.util
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("s44", HERE.parent / "session44/table.py")
s44 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(s44)
s43 = s44.s43  # the loaders and study paths, as session 44 uses them
RUNS = dict(s44.RUNS)
RUNS["SAC s3"] = s43.study(3) / "sac.csv"
RUNS["h512 m4 s3"] = s43.study(3) / "hvat_sac_angle_chi0_h512_m4_diag.csv"
RUNS["SAC s4"] = HERE / "rootseed4/pending_runs/pointer/sac.csv"
ROOTS = ("s0", "s1", "s2", "s3")


def main():
    data = {k: s43.load(v) for k, v in RUNS.items()}
    rng = np.random.default_rng(0)
    for w in [(104000,), (88000, 96000, 104000)]:
        a = s43.per_seed(data, [f"SAC {r}" for r in ROOTS], w)
        b = s43.per_seed(data, [f"h512 m4 {r}" for r in ROOTS], w)
        s43.print_diff("h512 m4", w, a, b, rng)
    print("per root seed, final (104k) mean of 5 seeds:")
    for r in ROOTS + ("s4",):
        finals = {k: np.mean(list(data[f"{k} {r}"][104000].values()))
                  for k in ("SAC", "m4", "h512 m4") if f"{k} {r}" in data}
        print(f"  {r}  " + "  ".join(f"{k}={v:.0f}" for k, v in finals.items()))


if __name__ == "__main__":
    main()
