"""Experiment scripts end to end at tiny budgets (slow-marked), and ``train_from_config``.

The slow tests write into ``tmp_path`` so they never touch ``experiments/results``; the oracle
cache is pointed there too. Each script must leave its PNG, CSV and Markdown behind.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from test_train import tiny  # noqa: E402

import dexjax  # noqa: E402


# Slow-marked in session 11 (268 s on the 2-core CPU: the default run had grown to ~28 min;
# PPO's update and loss are covered by tests/test_ppo.py; this is the dispatch through train).
@pytest.mark.slow
def test_train_from_config_ppo_tiny(tmp_path, compile_log):
    """``dexjax.train`` dispatches PPO configs: seeds vmapped, the off-policy history format,
    the shared random reference, a run folder with config + metrics; the chunk compiles
    once, on the background thread, and the evaluation episode once."""
    cfg = tiny(**{"train.agent": "ppo", "train.hvat": False, "train.num_seeds": 2,
                  "ppo.rollout_length": 8, "ppo.hidden_sizes": (16, 16),
                  "ppo.num_minibatches": 2, "ppo.num_epochs": 1,
                  "train.run_dir": str(tmp_path)})
    res = dexjax.train(cfg)
    assert [h["env_steps"] for h in res.history] == [32, 64]
    chunk_threads = [th for p, th in compile_log if p == "jit(chunk)"]
    assert len(chunk_threads) == 1, compile_log
    assert chunk_threads[0].startswith("dexjax-compile"), compile_log
    assert [p for p, _ in compile_log].count("jit(episodes)") == 1, compile_log
    last = res.history[-1]
    for k in ("eval/return", "eval/return/seed0", "eval/return/seed1", "eval/random_return",
              "eval/distance_final", "train/episode_return", "train/wall_seconds"):
        assert k in last, k
    assert math.isfinite(last["eval/return"])
    np.testing.assert_allclose(last["eval/return"],
                               (last["eval/return/seed0"] + last["eval/return/seed1"]) / 2,
                               rtol=1e-5)
    assert last["eval/random_return"] == res.random_return
    assert (res.run_dir / "config.json").exists() and (res.run_dir / "metrics.jsonl").exists()
    assert dexjax.Config.from_json((res.run_dir / "config.json").read_text()) == cfg
    # Seed-stacked PPO state.
    import jax
    assert jax.tree_util.tree_leaves(res.state.params)[0].shape[0] == 2


def test_experiments_runner_lists_scripts(capsys):
    from experiments.__main__ import main, scripts

    found = scripts()
    assert {"compare", "oracle", "fig14_pointer", "report"} <= set(found)
    main([])
    assert "compare" in capsys.readouterr().out


@pytest.fixture
def oracle_cache(tmp_path, monkeypatch):
    from experiments import oracle

    monkeypatch.setattr(oracle, "CACHE", tmp_path / "oracle")
    return tmp_path / "oracle"


@pytest.mark.slow
def test_oracle_tiny_is_cached(oracle_cache):
    from experiments import oracle

    res = oracle.main(["--tiny"])
    assert math.isfinite(res["return"]) and len(res["returns"]) == 2
    files = list(oracle_cache.glob("pointer_seed0_E2_L25_H3_it2_*.json"))
    assert len(files) == 1
    assert json.loads(files[0].read_text())["return"] == res["return"]


@pytest.mark.slow
def test_oracle_segments_resume_and_match_one_scan(oracle_cache):
    """The oracle's resumable segments reproduce the single-scan episode, and a run stopped
    after one segment (its partial file kept) then resumed gives the uninterrupted result."""
    import dataclasses

    import jax

    from dexjax import envs
    from dexjax.config import EnvConfig, PlannerConfig
    from dexjax.train import evaluate as ev
    from experiments import oracle

    cfg = dataclasses.replace(EnvConfig(task="reach"), episode_length=6, sim_substeps=2)
    args = dict(env_cfg=cfg, seed=0, episodes=2, length=6, horizon=2, iterations=1, segment=2)
    assert oracle.segment_length(6, 4) == 3 and oracle.segment_length(500, 50) == 50
    assert oracle.oracle(**args, max_segments=1) is None  # stopped after 2 of 6 steps
    part = list(oracle_cache.glob("*.partial.npz"))
    assert len(part) == 1
    resumed = oracle.oracle(**args)
    assert resumed["calls"] == 2 and not part[0].exists() and resumed["device"] == "cpu"
    assert resumed["segment"] == 2 and len(resumed["returns"]) == 2
    env = envs.make("reach", cfg=cfg)
    one = jax.jit(jax.vmap(oracle.make_episode(env, 6, PlannerConfig(horizon=2,
                                                                      max_iterations=1))))
    np.testing.assert_allclose(resumed["returns"], one(ev.eval_keys(0, 2))["return"],
                               rtol=1e-5)
    # a partial file from another configuration is refused by name
    oracle._save_partial(oracle.cache_path(cfg, 0, 2, 6, 2, 1, oracle_cache).with_name(
        "x.partial.npz"), {"a": np.zeros(3)}, {}, 2, 0.0, 1)
    with pytest.raises(ValueError, match="does not match"):
        oracle._load_partial(oracle_cache / "x.partial.npz", {"a": np.zeros(4)})


@pytest.mark.slow
def test_compare_and_report_tiny(tmp_path, oracle_cache):
    from experiments import compare, report

    out = tmp_path / "compare"
    compare.main(["--tiny", "--tasks", "pointer", "--methods", "hvat_sac,sac,ppo",
                  "--ablations", "off", "--out", str(out), "--reps", "200", "--checkpoint"])
    for f in ("fig12_pointer.png", "table5_pointer.csv", "final_pointer.csv",
              "target_pointer.csv", "compare.md", "runs/pointer/ppo.csv"):
        assert (out / f).exists(), f
    rows = (out / "table5_pointer.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 * 4  # header + methods x thresholds
    # wall-clock to each score: every piece records its evaluations' wall stamps
    metas = {m: json.loads((out / f"runs/pointer/{m}.json").read_text())
             for m in ("hvat_sac", "sac", "ppo")}
    for meta in metas.values():
        assert meta["process_age_at_train_s"] > 0
        stamps = meta["eval_wall_s"]
        assert [s for s, _ in stamps] == [int(s) for s in np.unique(
            [int(r["env_steps"]) for r in csv.DictReader(open(
                out / f"runs/pointer/{meta['method']}.csv"))])]  # one stamp an evaluation
        assert all(b[1] > a[1] > 0 for a, b in zip(stamps, stamps[1:]))
    wall = list(csv.DictReader(open(out / "wallclock_pointer.csv")))
    assert len(wall) == 3 * 4
    # the first piece the process trained counts the process's start-up, the later ones
    # only their own (not the earlier pieces' training)
    first = [m for m, meta in metas.items()
             if meta["start_overhead_s"] == meta["process_age_at_train_s"]]
    assert len(first) == 1
    later_ages = [meta["process_age_at_train_s"] for m, meta in metas.items() if m not in first]
    assert min(later_ages) > metas[first[0]]["process_age_at_train_s"]
    assert all(metas[m]["start_overhead_s"] < 5.0 for m in metas if m not in first)
    for r in wall:  # a reached score's seconds lie inside its piece's evaluation stamps
        meta = metas[r["method"]]
        lo = meta["start_overhead_s"] + meta["eval_wall_s"][0][1]
        hi = meta["start_overhead_s"] + meta["eval_wall_s"][-1][1]
        if float(r["reached"]) > 0:
            assert lo - 1e-6 <= float(r["seconds_min"]) <= hi + 1e-6
    assert "Wall-clock to each score" in (out / "compare.md").read_text()
    md = report.build(out, tmp_path / "nofig14", tmp_path / "RESULTS.md")
    assert "Tiny smoke budget" in md and "Table 5" in md
    both = report.build_many([out, out], tmp_path / "nofig14", tmp_path / "R2.md")
    assert "# Study 2 of 2" in both and both.count("### Env steps to first reach") == 2
    # the model probe restores the HVAT-SAC piece's final checkpoint and writes its tables
    from experiments import model_probe

    rows = model_probe.main(["--run", str(out / "train_runs" / "pointer-hvat_sac"), "--seeds",
                             "1", "--updates", "2", "--sensitivity", "4",
                             "--sensitivity-windows", "2", "--out", str(tmp_path / "probe")])
    got = {(r["model"], r["subset"], r["block"]) for r in rows}
    assert {(m, "all", "pointer") for m in model_probe.MODELS} <= got
    assert all(math.isfinite(r["rel_error"]) for r in rows if r["subset"] == "all")
    assert "pointer_moving" in (tmp_path / "probe" / "probe.md").read_text()
    drift = list(csv.DictReader(open(tmp_path / "probe" / "drift.csv")))
    assert {r["model"] for r in drift} == set(model_probe.MODELS) | {"no_change"}
    assert all(math.isfinite(float(r["pointer_angle_gap"])) for r in drift)
    sens = list(csv.DictReader(open(tmp_path / "probe" / "sensitivity.csv")))
    assert {(r["model"], r["scope"]) for r in sens} == {
        (m, s) for m in model_probe.MODELS for s in ("step", "window")}
    assert "Action sensitivity of the pointer angle, window" in (
        tmp_path / "probe" / "probe.md").read_text()
    proxy = list(csv.DictReader(open(tmp_path / "probe" / "proxy.csv")))
    assert [(r["signal"], float(r["threshold"])) for r in proxy] == list(model_probe.PROXIES)
    assert "turn_weight` mark" in (tmp_path / "probe" / "probe.md").read_text()


def test_model_probe_const_velocity_and_relative_errors():
    # A pointer turning at its own velocity is predicted exactly by const_velocity_step; a
    # prediction off by e in one dimension of one block has relative error e / that block's
    # true change, and only the masked rows count.
    import jax
    import jax.numpy as jnp

    from dexjax.envs import hand as H
    from experiments import model_probe

    sl, dt = H.S_POINTER, 0.02
    th = jnp.array([0.3, -2.9, 3.1])
    w = jnp.array([0.5, -1.2, 2.0])  # scaled velocity (x POINTER_VEL_SCALE rad/s)
    s = jnp.zeros((3, H.S_POINTER.stop)).at[:, sl].set(jnp.stack([jnp.cos(th), jnp.sin(th), w], -1))
    th1 = th + w * H.POINTER_VEL_SCALE * dt
    s1 = s.at[:, sl].set(jnp.stack([jnp.cos(th1), jnp.sin(th1), w], -1)).at[:, 0].add(0.1)
    pred = jax.vmap(lambda x: model_probe.const_velocity_step(x, sl, dt, H.POINTER_VEL_SCALE))(s)
    blocks = {"q": H.S_Q, "pointer": sl}
    r = model_probe.relative_errors(pred, s, s1, blocks, jnp.ones(3, bool))
    assert r["pointer"] < 1e-5 and abs(r["q"] - 1.0) < 1e-6  # q moved, predicted unchanged
    e = 0.01
    r = model_probe.relative_errors(pred.at[1, sl.start].add(e), s, s1, blocks,
                                    jnp.array([False, True, False]))
    moved = float(jnp.abs(s1[1, sl] - s[1, sl]).sum())
    np.testing.assert_allclose(r["pointer"], e / moved, rtol=1e-4)


def test_model_probe_drift_windows_against_a_constant_velocity_pointer():
    # Two envs written interleaved (stride 2), each a pointer turning at its own constant
    # velocity, env 0 reset once mid-way: the windows of H steps are exactly the unbroken ones,
    # const_velocity's open-loop end is the real one, and no_change's angle gap is the
    # distance turned in H steps (wrapped).
    import jax
    import jax.numpy as jnp

    from dexjax import replay
    from dexjax.envs import hand as H
    from experiments import model_probe

    sl, dt, T, Hz = H.S_POINTER, 0.02, 12, 4
    step = lambda x, u: model_probe.const_velocity_step(x, sl, dt, H.POINTER_VEL_SCALE)  # noqa
    w = jnp.array([1.5, -0.7])  # scaled velocities of envs 0 and 1
    s = jnp.zeros((2, sl.stop)).at[:, sl].set(jnp.stack([jnp.ones(2), jnp.zeros(2), w], -1))
    S, S1 = [], []
    for t in range(T):
        if t == 6:  # env 0's episode ends: a fresh state in its next row
            s = s.at[0, sl].set(jnp.array([0.0, 1.0, 1.5]))
        s1 = jax.vmap(lambda x: step(x, None))(s)
        S.append(s)
        S1.append(s1)
        s = s1
    S, S1 = jnp.stack(S).reshape(2 * T, -1), jnp.stack(S1).reshape(2 * T, -1)  # row = 2t + e
    A = jnp.zeros((2 * T, 2))
    slots = model_probe.window_slots(np.arange(2 * T), 2, Hz)
    assert slots.shape == (2 * T - 2 * (Hz - 1), Hz) and list(slots[1]) == [1, 3, 5, 7]
    whole = np.asarray(replay.window_mask(S[slots], S1[slots])[:, -1] > 0)
    starts_t = slots[whole, 0] // 2
    env = slots[whole, 0] % 2
    # env 0's windows may not cross the reset between t = 5 and t = 6; env 1's all survive
    assert set(starts_t[env == 0]) == {0, 1, 2, 6, 7, 8} and set(starts_t[env == 1]) == set(
        range(T - Hz + 1))
    slots = slots[whole]
    real_end = S1[slots[:, -1]]
    blocks = {"pointer": sl}
    end = model_probe.open_loop_end(step, S[slots[:, 0]], A[slots])
    r = model_probe.drift_row(end, real_end, blocks)
    assert r["pointer_angle_gap"] < 1e-5 and r["state_gap"] < 1e-5 and r["finite"] == 1.0
    r0 = model_probe.drift_row(model_probe.open_loop_end(lambda x, u: x, S[slots[:, 0]],
                                                         A[slots]), real_end, blocks)
    turned = np.abs(np.asarray(w)[env])
    np.testing.assert_allclose(r0["pointer_angle_gap"],
                               np.mean(turned * H.POINTER_VEL_SCALE * dt * Hz), rtol=1e-4)
    # a NaN end is left out of the means, and counted
    r_nan = model_probe.drift_row(end.at[0].set(jnp.nan), real_end, blocks)
    assert r_nan["finite"] < 1.0 and r_nan["pointer_angle_gap"] < 1e-5


def test_model_probe_sensitivity_of_a_pointer_turned_by_the_first_action():
    # A step that turns the pointer by k u[0] rad: the end angle after H steps has gradient k
    # on every step's first action and 0 elsewhere; against it, a model at half the gain has
    # gain 0.5 and cosine 1, the opposite sign cosine -1, and rows whose reference gradient is
    # ~0 are left out.
    import jax.numpy as jnp

    from dexjax.envs import hand as H
    from experiments import model_probe

    sl, k, Hz = H.S_POINTER, 0.3, 4

    def turn(gain):
        def step(x, u):
            th = model_probe.pointer_angle(x, sl) + gain * u[0]
            return x.at[sl.start].set(jnp.cos(th)).at[sl.start + 1].set(jnp.sin(th))
        return step

    th0 = jnp.array([0.2, 3.0, -2.5])
    s0 = jnp.zeros((3, sl.stop)).at[:, sl.start].set(jnp.cos(th0)).at[:, sl.start + 1].set(
        jnp.sin(th0))
    a = jnp.linspace(-0.9, 0.9, 3 * Hz * 2).reshape(3, Hz, 2)
    g = model_probe.end_angle_grad(turn(k), s0, a, sl)
    want = np.zeros((3, Hz, 2))
    want[..., 0] = k
    np.testing.assert_allclose(g, want, atol=1e-5)
    r = model_probe.sensitivity_row(model_probe.end_angle_grad(turn(k / 2), s0, a, sl), g)
    assert r["rows"] == 1.0 and abs(r["gain"] - 0.5) < 1e-4 and abs(r["cos"] - 1) < 1e-5
    np.testing.assert_allclose(r["ref_norm"], k * np.sqrt(Hz), rtol=1e-5)
    assert abs(model_probe.sensitivity_row(-g, g)["cos"] + 1) < 1e-5
    r = model_probe.sensitivity_row(g, g.at[0].set(0.0))
    assert abs(r["rows"] - 2 / 3) < 1e-6
    assert model_probe.sensitivity_row(g, 0 * g)["rows"] == 0.0
    # with a state-dependent gain (A_k matters) the chained one-step Jacobians equal jacfwd
    # through the whole rollout
    import jax

    def bent(x, u):
        th = model_probe.pointer_angle(x, sl)
        th = th + k * u[0] * (1 + 0.5 * jnp.cos(th)) + 0.2 * u[1] * x[0]
        return x.at[sl.start].set(jnp.cos(th)).at[sl.start + 1].set(jnp.sin(th)).at[0].add(
            0.1 * u[1])

    def direct(x0, u):
        def angle(u):
            x = x0
            for t in range(Hz):
                x = bent(x, u[t])
            return model_probe.pointer_angle(x, sl)
        return jax.jacfwd(angle)(u)

    s0 = s0.at[:, 0].set(jnp.array([0.5, -1.0, 2.0]))
    np.testing.assert_allclose(model_probe.end_angle_grad(bent, s0, a, sl, chunk=5),
                               jax.vmap(direct)(s0, a), rtol=1e-4, atol=1e-6)


def test_model_probe_proxy_rows_score_the_turn_marks():
    # Four pointer transitions at rest speed 0: turns of 0, 2e-3, 5e-3, 0.05 rad, the
    # simulator's gradient nonzero on the last two only. rotation > 1e-3 marks the last three
    # (precision 2/3, recall 1), kick > 1e-2 only the last (precision 1, recall 1/2); with the
    # pointer spinning at the constant-velocity step, rotation marks it and kick does not.
    import jax.numpy as jnp

    from dexjax.envs import hand as H
    from experiments import model_probe

    sl = H.S_POINTER
    ic, is_, iv = sl.start, sl.start + 1, sl.start + 2
    angle = (ic, is_, iv, 0.2)
    th1 = jnp.array([0.0, 2e-3, 5e-3, 0.05])
    s = jnp.zeros((4, sl.stop)).at[:, ic].set(1.0)
    s1 = s.at[:, ic].set(jnp.cos(th1)).at[:, is_].set(jnp.sin(th1))
    ref = jnp.array([[0.0, 0.0], [1e-4, 0.0], [0.0, 0.3], [0.2, 0.1]])
    rows = {(r["signal"], r["threshold"]): r for r in model_probe.proxy_rows(ref, s, s1, angle)}
    r = rows[("rotation", 1e-3)]
    assert r["touch"] == 0.5 and r["marked"] == 0.75
    assert abs(r["precision"] - 2 / 3) < 1e-9 and r["recall"] == 1.0
    r = rows[("kick", 1e-2)]
    assert r["marked"] == 0.25 and r["precision"] == 1.0 and r["recall"] == 0.5
    spin = s.at[:, iv].set(th1 / 0.2)  # the whole turn is the constant-velocity step
    rows = {(r["signal"], r["threshold"]): r for r in model_probe.proxy_rows(ref, spin, s1,
                                                                              angle)}
    assert rows[("rotation", 1e-3)]["marked"] == 0.75
    assert rows[("kick", 1e-3)]["marked"] == 0.0 and np.isnan(rows[("kick", 1e-3)]["precision"])


@pytest.mark.slow
def test_fig14_pointer_tiny(tmp_path):
    from experiments import fig14_pointer

    res = fig14_pointer.main(["--tiny", "--out", str(tmp_path)])
    for f in ("fig14_pointer.png", "fig14_angles.csv", "fig14.md"):
        assert (tmp_path / f).exists(), f
    assert math.isfinite(res["final_abs_error_deg"])


def test_report_verdict_from_ci_rows():
    """HVAT-SAC is 'faster'/'slower' only when the first-crossing CIs do not overlap."""
    from experiments import report

    def r(iqm, lo, hi):
        return {"steps_iqm": str(iqm), "steps_lo": str(lo), "steps_hi": str(hi)}

    assert report.verdict(r(100, 80, 120), r(300, 200, 400)) == "faster"
    assert report.verdict(r(300, 200, 400), r(100, 80, 120)) == "slower"
    assert report.verdict(r(100, 80, 250), r(300, 200, 400)) == "tie"
    assert report.verdict(r("inf", "inf", "inf"), r("inf", 300, "inf")) == "neither"
    assert report.verdict(r(100, 80, 120), r("inf", 500, "inf")) == "faster"
    assert report.verdict(None, r(1, 1, 1)) == ""
    rows = [{"method": m, "threshold": t, **r(*v)} for m, t, v in [
        ("hvat_sac", "0.25", (1, 1, 1)), ("hvat_sac", "0.5", (5, 4, 6)),
        ("sac", "0.25", (2, 2, 2)), ("sac", "0.5", (5, 3, 7))]]
    md = "\n".join(report.claims("reach", rows))
    assert "| sac | faster | tie |" in md


def _overview_study(root, name, steps, final, pieces):
    """A study folder with only what ``report.overview`` reads: meta.json, a Table 5 CSV of
    ``steps`` ({method: [(iqm, lo, hi)] * 4 thresholds}), a final CSV of ``final``
    ({method: (iqm, lo, hi)}) and piece JSONs (``pieces``: {method: (run_dir, wall_s)})."""
    import csv
    import json

    d = root / name
    (d / "runs" / "reach").mkdir(parents=True)
    (d / "meta.json").write_text(json.dumps({"tasks": ["reach"]}))
    with open(d / "table5_reach.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "method", "threshold", "steps_iqm", "steps_lo", "steps_hi"])
        for m, cells in steps.items():
            for t, c in zip(("0.25", "0.5", "0.75", "0.9"), cells):
                w.writerow(["reach", m, t, *c])
    with open(d / "final_reach.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "method", "normalized_iqm", "normalized_lo", "normalized_hi"])
        for m, c in final.items():
            w.writerow(["reach", m, *c])
    for m, (run, wall) in pieces.items():
        (d / "runs" / "reach" / f"{m}.json").write_text(json.dumps(
            {"run_dir": run, "wall_s": wall}))
    return d


def test_report_overview_ratios_verdicts_and_copied_pieces(tmp_path):
    """The at-a-glance table: ratios of IQM first-crossing steps (HVAT / SAC), bold where
    faster with the CIs apart, "(slower)" where slower with them apart, "never" cells, the
    final-score verdict, the target (<= 0.6 everywhere and faster at the two hardest), and a
    pair of runs copied into a later study counted once."""
    from experiments import report

    inf = ("inf", "inf", "inf")
    sac = [(100, 90, 110), (200, 180, 220), (400, 380, 420), (1000, 900, 1100)]
    a = _overview_study(tmp_path, "a", {
        "sac": sac,
        # 0.5x / 0.5x (CIs overlap SAC's) / 0.5x apart / 0.5x apart -> target met
        "hvat_sac": [(50, 40, 95), (100, 50, 190), (200, 150, 250), (500, 400, 600)],
        # slower with CIs apart at 0.25; never reaches 0.9
        "hvat_sac_x": [(150, 130, 170), (200, 180, 220), (300, 200, 500), inf],
        "ppo": sac},  # not an HVAT variant: no row
        {"sac": (0.90, 0.88, 0.92), "hvat_sac": (0.95, 0.93, 0.97),
         "hvat_sac_x": (0.80, 0.70, 0.85)},
        {"sac": ("runs/sac", 1.5), "hvat_sac": ("runs/h", 2.5), "hvat_sac_x": ("runs/x", 3.5)})
    b = _overview_study(tmp_path, "b", {  # hvat_sac copied from a; a new hvat_sac_y
        "sac": sac, "hvat_sac": sac, "hvat_sac_y": [inf, inf, inf, inf]},
        {"sac": (0.9, 0.8, 1.0), "hvat_sac": (0.9, 0.8, 1.0), "hvat_sac_y": (0.9, 0.8, 1.0)},
        {"sac": ("runs/sac", 1.5), "hvat_sac": ("runs/h", 2.5), "hvat_sac_y": ("runs/y", 4.5)})
    md = "\n".join(report.overview([a, b]))
    assert ("| 1. `a` | reach | `hvat_sac` | 0.50 | 0.50 | **0.50** | **0.50** | "
            "**0.950 vs 0.900, higher** | **yes** |") in md
    assert ("| 1. `a` | reach | `hvat_sac_x` | 1.50 (slower) | 1.00 | 0.75 | HVAT never | "
            "0.800 vs 0.900, lower | no |") in md
    assert "| 2. `b` | reach | `hvat_sac_y` | HVAT never | HVAT never | HVAT never | " \
           "HVAT never | 0.900 vs 0.900 | no |" in md
    assert "`b` | reach | `hvat_sac` |" not in md  # the copied pair is listed once
    assert "`ppo`" not in md
    assert "met in **1 of 3** rows" in md
    assert "faster in 1, slower in 2" in md  # "HVAT never" against a finite SAC CI: slower
    assert "1 more rows would repeat" in md
    # Pooled studies (no pieces of their own) are identified by their sources' pieces: a
    # second pool of the same sources and method is left out, a pool of others is not.
    import json

    pools = []
    for name, srcs in (("p1", ["a", "b"]), ("p2", ["a", "b"]), ("p3", ["a"])):
        p = _overview_study(tmp_path, name, {"sac": sac, "hvat_sac": sac},
                            {"sac": (0.9, 0.8, 1.0), "hvat_sac": (0.9, 0.8, 1.0)}, {})
        (p / "meta.json").write_text(json.dumps(
            {"tasks": ["reach"], "sources": [{"study": f"../{s}"} for s in srcs]}))
        pools.append(p)
    md = "\n".join(report.overview(pools))
    assert "`p1` | reach | `hvat_sac`" in md and "`p3` | reach | `hvat_sac`" in md
    assert "`p2`" not in md and "1 more rows would repeat" in md
    # A tiny-budget study is listed as a smoke test and counts for nothing.
    (a / "meta.json").write_text(json.dumps({"tasks": ["reach"], "budget": "tiny"}))
    md = "\n".join(report.overview([a]))
    assert "`a` (tiny smoke budget) | reach | `hvat_sac` |" in md and "| n/a |" in md
    assert "met in **0 of 0** rows" in md
    # A variant sharing a SAC variant's setting (suffix) is compared with that SAC.
    w = _overview_study(tmp_path, "w", {
        "sac": sac, "sac_w400": [(50, 40, 60)] * 4, "hvat_sac_w400": [(25, 20, 30)] * 4},
        {"sac": (0.9, 0.8, 1.0), "sac_w400": (0.5, 0.4, 0.6), "hvat_sac_w400": (0.7, 0.65, 0.8)},
        {"sac": ("runs/sac", 1.5), "sac_w400": ("runs/s4", 1.6), "hvat_sac_w400": ("runs/h4", 2)})
    md = "\n".join(report.overview([w]))
    assert ("| 1. `w` | reach | `hvat_sac_w400` (vs `sac_w400`) | **0.50** | **0.50** | **0.50** "
            "| **0.50** | **0.700 vs 0.500, higher** | **yes** |") in md


def test_compare_variant_configs(tmp_path):
    # The two non-paper HVAT-SAC variants change exactly what they say, relative to hvat_sac.
    from experiments import compare as C

    def cfg(method):
        return C.method_config(method, "reach", C.DEFAULT, 2, 3200, 0, tmp_path)

    base, dense, paper = cfg("hvat_sac"), cfg(C.DENSE), cfg(C.PAPER_PLANNER)
    assert (base.dynamics.hidden_size, base.planner.horizon, base.planner.max_iterations) == \
        (64, 10, 5)
    default = dexjax.Config()
    assert paper.dynamics == dataclasses.replace(base.dynamics,
                                                 hidden_size=default.dynamics.hidden_size)
    assert paper.dynamics.hidden_size == 256
    assert (paper.planner.horizon, paper.planner.max_iterations) == (15, 20)
    unnamed = lambda c: dataclasses.replace(c.train, run_name="")  # noqa: E731
    assert unnamed(paper) == unnamed(base)
    assert paper.sac == base.sac and paper.replay == base.replay
    assert dense.train.plan_every == max(1, base.train.plan_every // 4)
    assert dense.train.plan_batch == 2 * base.train.plan_batch
    assert dense.replay.hvat_fraction == 0.5 and dense.planner == base.planner


def test_target_uses_the_studys_hvat_variant():
    """``_target`` compares ``hvat_sac`` with ``sac``, or the study's ``hvat_sac_*`` variant
    when ``hvat_sac`` was not run; ratios and CI separation by hand."""
    from experiments import compare

    def row(m, th, iqm, lo, hi):
        return {"method": m, "threshold": th, "steps_iqm": iqm, "steps_lo": lo, "steps_hi": hi}

    table = [row("sac", th, 1000.0, 900.0, 1100.0) for th in compare.THRESHOLDS]
    table += [row("hvat_sac_paper_planner", th, 500.0, 400.0, 950.0)
              for th in compare.THRESHOLDS]
    t = compare._target("reach", table)
    assert [r["hvat_method"] for r in t] == ["hvat_sac_paper_planner"] * len(compare.THRESHOLDS)
    assert all(r["ratio"] == 0.5 and r["ratio_ok"] and not r["ci_non_overlapping"] for r in t)
    table += [row("hvat_sac", th, 800.0, 700.0, 850.0) for th in compare.THRESHOLDS]
    t = compare._target("reach", table)
    assert all(r["hvat_method"] == "hvat_sac" and r["ratio"] == 0.8 and not r["ratio_ok"]
               and r["ci_non_overlapping"] and r["sac_method"] == "sac" for r in t)


def test_sac_baseline_is_like_for_like():
    """An HVAT-SAC variant whose name ends with a SAC variant's suffix (a setting both share,
    e.g. a shorter warm-up) is judged against that SAC, the longest suffix winning; everything
    else against ``sac``; ``_target`` uses it (ratios by hand)."""
    from experiments import compare

    methods = ["sac", "sac_w400", "sac_lr_w400", "hvat_sac_p25_w400", "hvat_sac_lr_w400",
               "hvat_sac", "hvat_sac_w4000"]
    assert compare.sac_baseline("hvat_sac_p25_w400", methods) == "sac_w400"
    assert compare.sac_baseline("hvat_sac_lr_w400", methods) == "sac_lr_w400"
    assert compare.sac_baseline("hvat_sac", methods) == "sac"
    assert compare.sac_baseline("hvat_sac_w4000", methods) == "sac"  # not "_w400"
    assert compare.sac_baseline("hvat_sac_p25_w400", ["sac"]) == "sac"

    def row(m, th, iqm):
        return {"method": m, "threshold": th, "steps_iqm": iqm, "steps_lo": iqm - 10.0,
                "steps_hi": iqm + 10.0}

    table = [row(m, th, v) for m, v in (("sac", 1000.0), ("sac_w400", 400.0),
                                        ("hvat_sac_p25_w400", 200.0))
             for th in compare.THRESHOLDS]
    t = compare._target("reach", table)
    assert all(r["sac_method"] == "sac_w400" and r["ratio"] == 0.5 and r["ratio_ok"]
               and r["sac_steps"] == 400.0 for r in t)


def test_committed_results_md_regenerates_from_the_committed_studies(tmp_path):
    """docs/RESULTS.md is generated: rebuilding it from the study folders it lists (and the
    committed fig14 folder) gives the committed text byte for byte, device and wall-time lines
    included (they come from each study's committed ``runs/<task>/<method>.json``)."""
    import re

    from experiments import report

    committed = (ROOT / "docs" / "RESULTS.md").read_text()
    names = re.findall(r"^\d+\. `\.\./experiments/results/([^`]+)`$", committed, re.M)
    assert names, "RESULTS.md lists no study"
    res = tmp_path / "experiments" / "results"
    res.mkdir(parents=True)
    for n in names + ["fig14"]:  # same relative paths as from docs/
        (res / n).symlink_to(ROOT / "experiments" / "results" / n)
    text = report.build_many([res / n for n in names], res / "fig14",
                             tmp_path / "docs" / "RESULTS.md",
                             headline=ROOT / "docs" / "RESULTS_HEADLINE.md")
    assert "Device(s): ?" not in text
    assert text == committed
    # the hand-written verdict sits between the title and the study list
    head = (ROOT / "docs" / "RESULTS_HEADLINE.md").read_text().strip()
    assert committed.index(head) < committed.index("1. `../experiments/results/")
    with pytest.raises(FileNotFoundError, match="headline file .* does not exist"):
        report.build_many([res / n for n in names[:2]], res / "fig14", tmp_path / "R.md",
                          headline=tmp_path / "missing.md")


def test_compare_train_only_skips_the_oracle_and_tables(tmp_path, monkeypatch):
    """``--train-only`` trains the pieces and returns before any oracle or table (a device call
    must not spend its time on the oracle); combined with ``--aggregate-only`` it is an error."""
    from experiments import compare

    trained = []
    monkeypatch.setattr(compare, "run_piece", lambda t, m, *a: trained.append((t, m)))

    def no(*a, **k):
        raise AssertionError("aggregation ran under --train-only")

    monkeypatch.setattr(compare, "aggregate", no)
    monkeypatch.setattr(compare, "oracle_for", no)
    out = tmp_path / "c"
    assert compare.main(["--tiny", "--tasks", "reach", "--methods", "sac,hvat_sac",
                         "--train-only", "--out", str(out)]) == {}
    assert trained == [("reach", "sac"), ("reach", "hvat_sac")]
    assert not (out / "compare.md").exists()
    with pytest.raises(SystemExit):
        compare.main(["--tiny", "--train-only", "--aggregate-only", "--out", str(out)])


def test_compare_variant_overrides_after_the_budget(tmp_path, monkeypatch):
    """``--variant NAME=BASE:KEY=VALUE,...`` defines a method: BASE's config with the overrides
    applied after the budget's (the cpu-small planner.horizon 10 becomes 3), JSON values
    (lists -> tuples), and clear errors for a malformed spec or an unknown base."""
    from experiments import compare as C

    name = C.register_variant("hvat_sac_h3=hvat_sac:planner.horizon=3,"
                              "train.hvat_diagnostics=true,sac.hidden_sizes=[32, 32]")
    try:
        v = C.method_config(name, "reach", C.DEFAULT, 2, 3200, 0, tmp_path)
        base = C.method_config("hvat_sac", "reach", C.DEFAULT, 2, 3200, 0, tmp_path)
        assert (v.planner.horizon, base.planner.horizon) == (3, 10)
        assert v.train.hvat_diagnostics and not base.train.hvat_diagnostics
        assert v.sac.hidden_sizes == (32, 32)
        assert v.dynamics == base.dynamics and v.replay == base.replay
        assert "planner.horizon=3" in C.LABELS[name]
        assert C.LABELS[name].startswith("hvat_sac_h3: ")  # the name tells the curves apart
        for bad, match in [("x=nosuch:planner.horizon=3", "unknown base"),
                           ("x=hvat_sac", "expected NAME=BASE"),
                           ("sac=hvat_sac:planner.horizon=3", "already a method"),
                           ("x=hvat_sac:horizon=3", "SECTION.FIELD")]:
            with pytest.raises(ValueError, match=match):
                C.parse_variant(bad)
        trained = []
        monkeypatch.setattr(C, "run_piece", lambda t, m, *a: trained.append((t, m)))
        C.main(["--tiny", "--tasks", "reach", "--methods", "sac,hvat_sac_h5", "--train-only",
                "--variant", "hvat_sac_h5=hvat_sac:planner.horizon=5", "--out",
                str(tmp_path / "c")])
        assert trained == [("reach", "sac"), ("reach", "hvat_sac_h5")]
        with pytest.raises(SystemExit):
            C.main(["--tiny", "--variant", "bad", "--out", str(tmp_path / "c")])
    finally:
        for n in ("hvat_sac_h3", "hvat_sac_h5"):
            C.METHODS.pop(n, None), C.LABELS.pop(n, None), C.VARIANTS.pop(n, None)
            C.ABLATION_LABELS.pop(n, None)


def test_wallclock_rows_on_hand_made_curves():
    """Seconds to a score: the first crossing's evaluation stamp plus the offset; the median
    seed counts a seed that never reaches as infinitely slow."""
    from experiments import compare

    steps = np.array([100, 200, 300])
    norm = np.array([[0.3, 0.6, 0.95],   # 0.25 at 100, 0.5 at 200, 0.9 at 300
                     [0.1, 0.3, 0.55],   # 0.25 at 200, 0.5 at 300, never 0.9
                     [0.5, 0.2, 0.92]])  # 0.25 and 0.5 at 100 (later dip ignored), 0.9 at 300
    eval_wall = [[100, 10.0], [200, 25.0], [300, 40.0]]
    rows = {r["threshold"]: r for r in compare.wallclock_rows(
        steps, norm, eval_wall, (0.25, 0.5, 0.9), offset=5.0)}
    assert rows[0.25] == {"threshold": 0.25, "seconds_median": 15.0, "seconds_min": 15.0,
                          "seconds_max": 30.0, "reached": 1.0}
    assert rows[0.5]["seconds_median"] == 30.0 and rows[0.5]["seconds_max"] == 45.0
    r9 = rows[0.9]
    assert (r9["seconds_median"], r9["seconds_min"], r9["seconds_max"]) == (45.0, 45.0, math.inf)
    assert r9["reached"] == 2 / 3
    # two of three never reaching: the median seed never does
    assert compare.wallclock_rows(steps, norm[1:2].repeat(2, 0).tolist() + [norm[0].tolist()],
                                  eval_wall, (0.9,))[0]["seconds_median"] == math.inf


def test_run_piece_records_eval_wall_stamps_and_start_overhead(tmp_path, monkeypatch):
    """A piece's JSON keeps one wall stamp per evaluation row; the first piece a process
    trains counts the process's age as its start-up, a later one only its own start (not the
    earlier piece's training, here a 0.3 s sleep)."""
    import argparse
    import time as _time

    from experiments import compare

    def fake_train(cfg):
        _time.sleep(0.3)
        hist = [{"env_steps": 8, "eval/return/seed0": -5.0, "eval/return": -5.0,
                 "train/wall_seconds": 0.1},
                {"env_steps": 16, "train/wall_seconds": 0.2},  # a chunk without evaluation
                {"env_steps": 24, "eval/return/seed0": -4.0, "eval/return": -4.0,
                 "train/wall_seconds": 0.3}]
        return type("R", (), {"history": hist, "random_return": -9.0,
                              "run_dir": tmp_path / "run"})()

    monkeypatch.setattr(dexjax, "train", fake_train)
    monkeypatch.setattr(compare, "_TRAINED_IN_PROCESS", [])
    args = argparse.Namespace(seeds=1, env_steps=24, seed=0, checkpoint=False, force=False)
    metas = []
    for m in ("sac", "ddpg"):
        path = compare.run_piece("reach", m, args, compare.TINY, tmp_path / "out")
        metas.append(json.loads(path.with_suffix(".json").read_text()))
    for meta in metas:
        assert meta["eval_wall_s"] == [[8, 0.1], [24, 0.3]]
    assert metas[0]["start_overhead_s"] == metas[0]["process_age_at_train_s"]
    # /proc counts in clock ticks (10 ms), so two readings 0.3 s apart can differ by 0.29 s
    assert metas[1]["process_age_at_train_s"] >= metas[0]["process_age_at_train_s"] + 0.28
    assert metas[1]["start_overhead_s"] < 0.25


def test_process_age_of_a_fresh_process():
    """A child that sleeps 1 s before asking is at least 1 s old and no older than the
    parent's own clock around the child's whole life (0.02 s for /proc's 10 ms ticks)."""
    import subprocess
    import time as _time

    code = ("import time; time.sleep(1.0); from experiments.compare import process_age_s; "
            "print(process_age_s())")
    t0 = _time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).parent.parent).stdout
    lifetime = _time.perf_counter() - t0
    age = float(out)  # "None" (no /proc) fails here
    assert age >= 1.0, f"a child that slept 1 s reports an age of {age} s"
    assert age <= lifetime + 0.02, f"age {age} s exceeds the child's whole life {lifetime} s " \
                                   "(e.g. the machine's uptime, not the process's age)"


def test_write_diagnostics_keeps_only_rows_with_hvat_diag(tmp_path):
    from experiments import compare as C

    path = tmp_path / "d.csv"
    assert not C.write_diagnostics([{"env_steps": 10, "eval/return": 1.0}], path)
    assert not path.exists()
    hist = [{"env_steps": 10, "hvat_diag/one_step_error": 0.5, "hvat_diag/drift_final": 2.0},
            {"env_steps": 20, "eval/return": 3.0},
            {"env_steps": 30, "hvat_diag/one_step_error": 0.25, "hvat_diag/drift_final": 1.0}]
    assert C.write_diagnostics(hist, path)
    assert path.read_text().splitlines() == ["env_steps,drift_final,one_step_error",
                                             "10,2.0,0.5", "30,1.0,0.25"]


def test_compare_oracle_only_computes_the_oracle_and_nothing_else(tmp_path, monkeypatch):
    """``--oracle-only`` asks for the oracle of each task with the budget's evaluation
    settings (the config aggregation would use) and trains nothing."""
    from experiments import compare

    asked = []

    def fake_oracle(task, budget, args, cfg):
        asked.append((task, budget.name, cfg.train.eval_episodes, cfg.env.episode_length))
        return {"return": -1.0, "random_return": -2.0}

    def no(*a, **k):
        raise AssertionError("trained or aggregated under --oracle-only")

    monkeypatch.setattr(compare, "oracle_for", fake_oracle)
    monkeypatch.setattr(compare, "run_piece", no)
    monkeypatch.setattr(compare, "aggregate", no)
    res = compare.main(["--gpu-sized", "--tasks", "reach,pointer", "--oracle-only", "--out",
                        str(tmp_path / "c")])
    assert asked == [("reach", "gpu", 16, 500), ("pointer", "gpu", 16, 500)]
    assert set(res) == {"reach", "pointer"}
    with pytest.raises(SystemExit):
        compare.main(["--tiny", "--oracle-only", "--train-only", "--out", str(tmp_path / "c")])


def test_set_aside_keeps_an_earlier_piece(tmp_path):
    """A piece trained again (killed earlier, or ``--force``) moves the old folder to
    ``<name>.old-<n>`` instead of mixing logs with it or deleting it."""
    from experiments.compare import set_aside

    run = tmp_path / "reach-sac"
    assert set_aside(run) is None
    for n in (1, 2):
        run.mkdir()
        (run / "metrics.jsonl").write_text(f"try {n}\n")
        assert set_aside(run) == tmp_path / f"reach-sac.old-{n}" and not run.exists()
    assert (tmp_path / "reach-sac.old-2" / "metrics.jsonl").read_text() == "try 2\n"
