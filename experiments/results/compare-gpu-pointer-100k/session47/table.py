"""Tables of the notes' session 47 section: the registered 5-goal-set pool's return reading.

Pooled over root seeds 0-4 (25 seeds a method), each HVAT variant's final raw return
difference against SAC with a bootstrap 95% CI (20 000 resamples, generator seed 0), at the
last evaluation (104k env steps) and over the last three (88k-104k), as
`../session44/table.py` and `../session46/table.py` do; then each root seed's final mean.
All csvs are the committed `compare-gpu-pointer-100k-5seeds-seed{0..4}/runs/pointer/` ones.

    python experiments/results/compare-gpu-pointer-100k/session47/table.py
"""
import importlib.util
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("s43", HERE.parent / "session43/table.py")
s43 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(s43)
ROOTS = (0, 1, 2, 3, 4)
METHODS = {"SAC": "sac", "m4": "hvat_sac_m4", "h512 m4": "hvat_sac_angle_chi0_h512_m4_diag"}


def main():
    data = {f"{k} s{r}": s43.load(s43.study(r) / f"{m}.csv")
            for k, m in METHODS.items() for r in ROOTS}
    rng = np.random.default_rng(0)
    for name in ("m4", "h512 m4"):
        for w in [(104000,), (88000, 96000, 104000)]:
            a = s43.per_seed(data, [f"SAC s{r}" for r in ROOTS], w)
            b = s43.per_seed(data, [f"{name} s{r}" for r in ROOTS], w)
            s43.print_diff(name, w, a, b, rng)
    print("per root seed, final (104k) mean of 5 seeds:")
    for r in ROOTS:
        print(f"  s{r}  " + "  ".join(
            f"{k}={np.mean(list(data[f'{k} s{r}'][104000].values())):.0f}" for k in METHODS))


if __name__ == "__main__":
    main()
