"""``experiments/pool.py``: pooling one task over studies on different goal sets.

Oracle: hand-made studies whose runs are step curves (normalised score 0 before a chosen
env step, 1 from it), with each study's returns on its own raw scale, so the pooled
first-crossing IQM is known by hand and a run normalised against the wrong study's oracle
would miss the upper thresholds.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments import pool, report, stats  # noqa: E402

STEPS = (100, 200, 300, 400)


def _study(root: Path, name: str, seed: int, oracle: float, random: float,
           crossings: dict[str, list[int]], env_steps: int = 400) -> Path:
    """A compare.py-style folder: ``runs/pointer/<m>.csv/json``, ``final_pointer.csv``,
    ``meta.json``; method ``m``'s seed ``i`` scores 0 before ``crossings[m][i]`` and 1 from it."""
    d = root / name
    (d / "runs" / "pointer").mkdir(parents=True)
    for m, cross in crossings.items():
        with open(d / "runs" / "pointer" / f"{m}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["env_steps", "seed", "return", "random_return"])
            for i, c in enumerate(cross):
                for s in STEPS:
                    w.writerow([s, i, oracle if s >= c else random, random])
        (d / "runs" / "pointer" / f"{m}.json").write_text(json.dumps(
            {"task": "pointer", "method": m, "wall_s": 1.0, "device": "cpu",
             "config": {"train": {"seed": seed}, "env": {"episode_length": 100}}}))
    with open(d / "final_pointer.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["method", "oracle_return", "random_return"])
        w.writeheader()
        for m in crossings:
            w.writerow({"method": m, "oracle_return": oracle, "random_return": random})
    (d / "meta.json").write_text(json.dumps(
        {"budget": "cpu-small", "seeds": 4, "env_steps": env_steps, "eval_interval": 100,
         "tasks": ["pointer"], "methods": list(crossings)}))
    return d


@pytest.fixture
def two_studies(tmp_path):
    a = _study(tmp_path, "A", 0, -10.0, -110.0,
               {"sac": [100, 200, 200, 300], "hvat_sac": [100, 100, 100, 200]})
    b = _study(tmp_path, "B", 1, -50.0, -250.0,
               {"sac": [200, 300, 300, 400], "hvat_sac": [100, 100, 200, 200]})
    return a, b


def test_pool_hand_computed_crossings(two_studies, tmp_path):
    a, b = two_studies
    out = tmp_path / "pooled"
    res = pool.pool([a, b], "pointer", ["sac", "hvat_sac"], out, reps=200)
    assert res["norm"]["sac"].shape == (4, 2, 4)  # [seeds, goal sets, eval points]
    by = {(r["method"], r["threshold"]): r for r in res["table"]}
    # sac: 100,200,200,200,300,300,300,400 -> IQM of the middle four = 250, at every
    # threshold (step curves); against A's oracle B's 1.0 would read 0.6 and miss 0.75 / 0.9.
    # hvat_sac: 100 x 5, 200 x 3 -> middle four 100,100,100,200 -> 125.
    for th in (0.25, 0.5, 0.75, 0.9):
        assert by[("sac", th)]["steps_iqm"] == pytest.approx(250.0)
        assert by[("hvat_sac", th)]["steps_iqm"] == pytest.approx(125.0)
        assert by[("sac", th)]["reached"] == 1.0 and by[("sac", th)]["seeds"] == 8
        assert math.isnan(by[("sac", th)]["raw_return_at_threshold"])
    # the CI is the goal-set-stratified bootstrap of the [4, 2] crossings
    x = stats.first_crossing(np.array(STEPS), res["norm"]["sac"], 0.5)
    assert x.shape == (4, 2)
    ci = stats.stratified_bootstrap_ci(x, reps=200)
    assert (by[("sac", 0.5)]["steps_lo"], by[("sac", 0.5)]["steps_hi"]) == ci[1:]
    assert [r["ratio"] for r in res["target"]] == pytest.approx([0.5] * 4)
    assert all(r["ratio_ok"] for r in res["target"])
    for f in ("table5_pointer.csv", "final_pointer.csv", "target_pointer.csv",
              "fig12_pointer.png", "compare.md", "meta.json"):
        assert (out / f).exists(), f
    meta = json.loads((out / "meta.json").read_text())
    assert meta["seeds"] == 8 and [s["seed"] for s in meta["sources"]] == [0, 1]
    assert (out / meta["sources"][1]["study"]).resolve() == b.resolve()


def test_report_reads_a_pooled_study(two_studies, tmp_path):
    a, b = two_studies
    out = tmp_path / "pooled"
    pool.main(["--studies", f"{a},{b}", "--task", "pointer", "--methods", "sac,hvat_sac",
               "--out", str(out), "--reps", "100"])
    text = report.build(out, tmp_path / "no_fig14", tmp_path / "docs" / "RESULTS.md",
                        write=False)
    assert "Command: `python -m experiments pool --studies" in text
    assert "Pooled over 2 goal sets (root seeds 0, 1; 4 seeds each)" in text
    assert "oracle -50.00, random -250.00" in text
    assert "Device(s): cpu" in text
    assert "Raw return at each threshold" not in text and "Oracle return" not in text
    assert "| sac | n/a | 1.000 [1.000, 1.000] |" in text
    assert "| 0.9 | 125 | 250 | 0.50 |" in text


def _dip_studies(tmp_path: Path, dip: str, sac_cross: int) -> list[Path]:
    """Two studies (root seeds 0 and 1, own raw scales): ``sac`` scores 0 before ``sac_cross``
    and 1 from it; ``dip`` scores 1 at every evaluation but 200, where it scores 0."""
    studies = []
    for name, seed, oracle, random in (("A", 0, -10.0, -110.0), ("B", 1, -50.0, -250.0)):
        d = _study(tmp_path, name, seed, oracle, random, {"sac": [sac_cross] * 4, dip: [100] * 4})
        rows = [["env_steps", "seed", "return", "random_return"]] + [
            [s, i, oracle if s != 200 else random, random] for i in range(4) for s in STEPS]
        with open(d / "runs" / "pointer" / f"{dip}.csv", "w", newline="") as f:
            csv.writer(f).writerows(rows)
        studies.append(d)
    return studies


def _assert_rejected(tmp_path: Path, studies: list[Path], method: str, match: str, **bad):
    """``bad`` (one keyword of ``pool.pool``) is refused before anything is written, by the
    function (``PoolError``) and by the command line (argparse exit)."""
    with pytest.raises(pool.PoolError, match=match):
        pool.pool(studies, "pointer", ["sac", method], tmp_path / "bad", reps=10, **bad)
    assert not (tmp_path / "bad").exists()
    (key, value), = bad.items()
    with pytest.raises(SystemExit):
        pool.main(["--studies", ",".join(map(str, studies)), "--task", "pointer", "--methods",
                   f"sac,{method}", "--out", str(tmp_path / "bad"), f"--{key}", str(value)])
    assert not (tmp_path / "bad").exists()


def test_pool_hold_counts_only_held_crossings(tmp_path):
    # "osc" scores 1, 0, 1, 1 in every run (touches every level at 100, holds it for two
    # evaluations from 300, never for three); "sac" scores 1 from 100 on.
    studies = _dip_studies(tmp_path, "osc", 100)
    iqm = {}
    for hold in (1, 2, 3):
        out = tmp_path / f"pooled-hold{hold}"
        res = pool.pool(studies, "pointer", ["sac", "osc"], out, reps=50, hold=hold)
        by = {(r["method"], r["threshold"]): r for r in res["table"]}
        iqm[hold] = (by[("sac", 0.9)]["steps_iqm"], by[("osc", 0.9)]["steps_iqm"],
                     by[("osc", 0.9)]["reached"])
        assert json.loads((out / "meta.json").read_text())["hold"] == hold
        assert ("held for" in (out / "compare.md").read_text()) == (hold > 1)
    assert iqm[1] == (100.0, 100.0, 1.0)
    assert iqm[2] == (100.0, 300.0, 1.0)
    assert iqm[3][:2] == (100.0, math.inf) and iqm[3][2] == 0.0
    text = report.build(tmp_path / "pooled-hold2", tmp_path / "no_fig14", tmp_path / "R.md",
                        write=False)
    assert "**Held crossings**" in text and "`pool --hold 2`" in text
    assert "Held crossings" not in report.build(tmp_path / "pooled-hold1", tmp_path / "nf",
                                                tmp_path / "R.md", write=False)
    _assert_rejected(tmp_path, studies, "osc", "--hold must be an integer >= 1", hold=0)


def test_pool_after_ignores_warmup_touches(tmp_path):
    # "lucky" scores 1 at 100 (the untrained actor's luck in a warm-up that ends at 100), 0 at
    # 200 and 1 from 300 on; "sac" scores 1 from 200 on. First touch favours lucky; --after
    # 100 reads 300 for it and 200 for sac, so the ratio flips from 0.5 to 1.5.
    studies = _dip_studies(tmp_path, "lucky", 200)
    got = {}
    for after in (None, 100):
        out = tmp_path / f"pooled-after{after}"
        res = pool.pool(studies, "pointer", ["sac", "lucky"], out, reps=50, after=after)
        by = {(r["method"], r["threshold"]): r["steps_iqm"] for r in res["table"]}
        got[after] = (by[("sac", 0.9)], by[("lucky", 0.9)])
        assert json.loads((out / "meta.json").read_text())["after"] == after
        assert ("do not count" in (out / "compare.md").read_text()) == (after is not None)
    assert got[None] == (200.0, 100.0) and got[100] == (200.0, 300.0)
    text = report.build(tmp_path / "pooled-after100", tmp_path / "no_fig14", tmp_path / "R.md",
                        write=False)
    assert "Evaluations at env steps <= 100 do not count" in text and "`pool --after 100`" in text
    assert "do not count" not in report.build(tmp_path / "pooled-afterNone", tmp_path / "nf",
                                              tmp_path / "R.md", write=False)
    _assert_rejected(tmp_path, studies, "lucky", "--after must be an integer >= 0", after=-1)


@pytest.mark.parametrize("case, match", [
    ("same_seed", "share a root seed"),
    ("seed_count", "has 3 seeds"),
    ("missing", "no piece pointer/hvat_sac"),
    ("env_steps", "env_steps 800 differs"),
    ("one", "at least two studies"),
])
def test_pool_rejects_studies_that_do_not_pool(tmp_path, case, match):
    a = _study(tmp_path, "A", 0, -10.0, -110.0, {"sac": [100] * 4, "hvat_sac": [100] * 4})
    kw = {"same_seed": dict(seed=0), "seed_count": dict(crossings={
        "sac": [100] * 3, "hvat_sac": [100] * 3}), "missing": dict(crossings={"sac": [100] * 4}),
          "env_steps": dict(env_steps=800), "one": {}}[case]
    args = {"seed": 1, "oracle": -10.0, "random": -110.0,
            "crossings": {"sac": [100] * 4, "hvat_sac": [100] * 4}, **kw}
    b = _study(tmp_path, "B", **args)
    out = tmp_path / "pooled"
    with pytest.raises(pool.PoolError, match=match):
        pool.pool([a] if case == "one" else [a, b], "pointer", ["sac", "hvat_sac"], out, reps=10)
    assert not out.exists()  # nothing written
    with pytest.raises(SystemExit):  # the CLI turns it into a usage error
        pool.main(["--studies", str(a) if case == "one" else f"{a},{b}", "--task", "pointer",
                   "--methods", "sac,hvat_sac", "--out", str(out)])


def test_report_refuses_a_folder_that_is_not_a_study(two_studies, tmp_path):
    a, _ = two_studies
    with pytest.raises(SystemExit):
        report.main(["--compare", f"{a},{tmp_path / 'no-such-study'}", "--out",
                     str(tmp_path / "R.md")])
    assert not (tmp_path / "R.md").exists()


def test_pool_random_rtol_admits_pieces_whose_random_returns_differ(two_studies, tmp_path):
    """Pieces of one goal set run by different programs (cards) measure the random policy ~1 %
    apart; the default tolerance (float rounding) rejects them, ``random_rtol`` admits them,
    and each piece is still normalised with its own random return."""
    a, b = two_studies
    piece = a / "runs" / "pointer" / "hvat_sac.csv"
    piece.write_text(piece.read_text().replace("-110.0", "-111.0"))  # 0.9 % off sac's -110
    with pytest.raises(pool.PoolError, match="random -111.000.*--random-rtol is 0.001"):
        pool.pool([a, b], "pointer", ["sac", "hvat_sac"], tmp_path / "strict", reps=10)
    assert not (tmp_path / "strict").exists()
    out = tmp_path / "loose"
    res = pool.pool([a, b], "pointer", ["sac", "hvat_sac"], out, reps=50, random_rtol=0.02)
    # A's hvat_sac seed 3 sits at its own random return (-111) at step 100: exactly 0 with its
    # own random, -0.01 against sac's -110
    assert res["norm"]["hvat_sac"][3, 0, 0] == 0.0
    assert res["norm"]["hvat_sac"][3, 0, 1] == pytest.approx(1.0)
    assert json.loads((out / "meta.json").read_text())["random_rtol"] == 0.02
    assert "differ by up to 0.90%" in (out / "compare.md").read_text()
    text = report.build(out, tmp_path / "nf", tmp_path / "R.md", write=False)
    assert "`pool --random-rtol 0.02`" in text
    with pytest.raises(pool.PoolError, match="--random-rtol must be in"):
        pool.pool([a, b], "pointer", ["sac", "hvat_sac"], tmp_path / "bad", reps=10,
                  random_rtol=0.5)
