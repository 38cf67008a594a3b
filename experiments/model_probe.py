"""Model probe: what the learned dynamics model gets wrong, block by block, on a run's own data.

A diagnostic for issue 7 (the pointer's learned-model gap). It restores the last checkpoint of
a train run (``dexjax.train``'s run folder, e.g. ``compare --train-only``'s
``train_runs/<task>-<method>``), splits each seed's real replay buffer into the older 80 %
(training rows) and the newest 20 % (held out: the data the latest policy sees), and reports
on the held-out rows the relative one-step error ``sum |s'_model - s'| / sum |s' - s|`` of each
state block (``HandEnv.state_blocks``; 1 = no better than predicting no change), on all rows
and, with a pointer, separately on the rows where the pointer turns (``|Δθ| > --moving`` rad
a step) and where it is at rest. Models compared (every one an ensemble of
``dynamics.ensemble_size`` members, trained with ``dexjax.dynamics.update`` on batches of
``dynamics.batch_size`` rows drawn from the training rows):

- ``checkpoint``: the run's own model at its last checkpoint;
- ``continued``: that model after ``--updates`` more updates;
- ``fresh``: a new model of the run's config trained ``--updates`` updates;
- ``fresh_chi0``: the same without the adversarial term (eq. 3 with χ = 0);
- ``fresh_h256``: the same at the paper's width (hidden 256);
- ``fresh_angle`` / ``fresh_angle_chi0`` (pointer only): ``fresh`` / ``fresh_chi0`` with the
  pointer's kinematic prior (``dynamics.angle_prior``, ``dexjax.dynamics.encode_delta``);
- ``fresh_angle_chi0_h128`` / ``fresh_angle_chi0_h256`` / ``fresh_angle_chi0_h512``:
  ``fresh_angle_chi0`` 2x / 4x / 8x wider (does model capacity close the pointer's gap?);
- ``fresh_angle_chi0_turn4`` / ``fresh_angle_chi0_turn16``: ``fresh_angle_chi0`` with the
  turning transitions weighted 4x / 16x in the regression (``dynamics.turn_weight``);
  ``..._kick4`` / ``..._kick16`` the same for the transitions whose rotation beyond the
  constant-velocity step exceeds 3e-3 rad (``dynamics.turn_signal = "kick"``);
- ``fresh_angle_chi0_r5`` / ``fresh_angle_chi0_h256_r5``: the same trained on 5-step
  windows of the training rows (``dynamics.rollout_steps = 5``, the multi-step regression);
- ``const_velocity`` (pointer only, no learning): the hand blocks unchanged and the pointer
  turned by its own velocity, ``θ' = θ + θ̇ ctrl_dt``, ``θ̇' = θ̇`` (how predictable the
  pointer is from the state alone); ``no_change`` (drift table only): ``s`` kept.

Besides the one-step errors, every model is rolled out open loop along the logged actions
of the held-out windows of ``--horizon`` (default the planner's ``H``) consecutive control
steps of one env (unbroken: no episode end inside), and its gap to the real end state is
reported: the mean |.| over the state dimensions and, with a pointer, the wrapped angle
(rad): the drift an HVAT plan of that length carries on real data (the same quantity as the
train step's ``hvat_diag/pointer_angle_drift_final_real``, here for any model on fixed data).

With a pointer, every model's action sensitivity is set against the simulator's
(``--sensitivity`` held-out rows and ``--sensitivity-windows`` windows, 0 to skip): the
gradient of the pointer angle after one control step
(``scope = step``: the pointer row of the linearised ``B = ∂s'/∂a`` the iLQR backward pass
uses, in angle form) and after the ``--horizon``-step open-loop rollout along the logged
actions (``scope = window``: ``∂θ_H/∂a_{0:H}``, what a plan's pointer motion answers to), both
from the one-step Jacobians along the rollout (``end_angle_grad``); the reference is
``HandEnv.true_model_step`` (the planner's true-dynamics mode).
Reported on the rows where the reference gradient is not ~0 (the fingers can move the pointer):
the median gradient norm, its median ratio to the reference's (``gain``: < 1, the model sees
its actions turn the pointer less than they do) and the median cosine to it.

Writes ``probe.csv`` (seed, model, subset, block, relative error), ``drift.csv`` (seed,
model, horizon, windows, state gap, pointer angle gap), ``sensitivity.csv`` and ``probe.md``
(seed medians) under ``--out``. Usage::

    python -m experiments model_probe --run RUN_DIR [--seeds 3] [--updates 5000] --out DIR
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import os
import time
from pathlib import Path

# Single-threaded Eigen on XLA's CPU backend, as this probe's committed results ran (session 36).
# It was set against a wedge (0 % CPU in ``block_until_ready`` for good) on a ``jacfwd``
# through a whole vmapped MJX rollout, the cure PyAutoLabs/PyAutoFit#1530 reports for such
# wedges on vmap graphs; here the wedge came back with the flag set, and what avoids it is
# ``end_angle_grad``'s chained one-step Jacobians. It only takes effect when jax's backend
# starts after this import (the command line), not inside a running process (the tests).
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""),
                                        "--xla_cpu_multi_thread_eigen=false"]).strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

# Fresh models: name -> (DynamicsConfig overrides, pointer angle prior, training key name).
FRESH = {
    "fresh": ({}, False, "fresh"),
    "fresh_chi0": ({"chi": 0.0}, False, "chi0"),
    "fresh_h256": ({"hidden_size": 256}, False, "h256"),
    "fresh_angle": ({}, True, "fresh"),
    "fresh_angle_chi0": ({"chi": 0.0}, True, "chi0"),
    "fresh_angle_chi0_h128": ({"chi": 0.0, "hidden_size": 128}, True, "chi0"),
    "fresh_angle_chi0_h256": ({"chi": 0.0, "hidden_size": 256}, True, "chi0"),
    "fresh_angle_chi0_h512": ({"chi": 0.0, "hidden_size": 512}, True, "chi0"),
    "fresh_angle_chi0_turn4": ({"chi": 0.0, "turn_weight": 4.0}, True, "chi0"),
    "fresh_angle_chi0_turn16": ({"chi": 0.0, "turn_weight": 16.0}, True, "chi0"),
    "fresh_angle_chi0_kick4": ({"chi": 0.0, "turn_weight": 4.0, "turn_signal": "kick",
                                "turn_threshold": 3e-3}, True, "chi0"),
    "fresh_angle_chi0_kick16": ({"chi": 0.0, "turn_weight": 16.0, "turn_signal": "kick",
                                 "turn_threshold": 3e-3}, True, "chi0"),
    "fresh_angle_chi0_r5": ({"chi": 0.0, "rollout_steps": 5}, True, "chi0"),
    "fresh_angle_chi0_h256_r5": ({"chi": 0.0, "hidden_size": 256, "rollout_steps": 5}, True,
                                 "chi0"),
}
POINTER_ONLY = ("const_velocity",) + tuple(k for k, v in FRESH.items() if v[1])
MODELS = ("checkpoint", "continued") + tuple(FRESH) + ("const_velocity",)


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="a dexjax.train run folder with checkpoints/")
    p.add_argument("--seeds", type=int, default=3, help="first seeds of the run probed")
    p.add_argument("--updates", type=int, default=5000, help="updates of the trained models")
    p.add_argument("--holdout", type=float, default=0.2, help="newest fraction held out")
    p.add_argument("--moving", type=float, default=1e-3, help="rad a step: the pointer turns")
    p.add_argument("--horizon", type=int, default=0,
                   help="open-loop drift windows, control steps (0: the run's planner.horizon)")
    p.add_argument("--sensitivity", type=int, default=128,
                   help="held-out rows whose one-step action gradients are compared (0: none)")
    p.add_argument("--sensitivity-windows", type=int, default=16,
                   help="held-out windows whose horizon action gradients are compared (0: "
                        "none; the simulator's cost ~H x (state + action size) MJX step "
                        "tangents a window)")
    p.add_argument("--models", default=",".join(MODELS))
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    a.models = [m for m in a.models.split(",") if m]
    bad = sorted(set(a.models) - set(MODELS))
    if bad:
        p.error(f"unknown --models {bad}; choose from {list(MODELS)}")
    if not 0.0 < a.holdout < 1.0:
        p.error(f"--holdout must be in (0, 1), got {a.holdout}")
    if a.seeds < 1 or min(a.updates, a.horizon, a.sensitivity, a.sensitivity_windows) < 0:
        p.error("--seeds must be >= 1, --updates, --horizon, --sensitivity and "
                "--sensitivity-windows >= 0")
    return a


def pointer_angle(s: jax.Array, sl: slice) -> jax.Array:
    """``[...]`` the pointer angle of states ``s [..., n]`` from their (cos, sin) entries."""
    p = s[..., sl]
    return jnp.arctan2(p[..., 1], p[..., 0])


def const_velocity_step(s: jax.Array, sl: slice, ctrl_dt: float, vel_scale: float) -> jax.Array:
    """``s [n] -> [n]``: the hand unchanged, the pointer turned by its own velocity: the angle
    prior's ``decode_delta`` with nothing learnt (``y = 0``)."""
    from dexjax.dynamics import decode_delta

    angle = (sl.start, sl.start + 1, sl.start + 2, vel_scale * ctrl_dt)
    return decode_delta(angle, s, jnp.zeros_like(s))


def relative_errors(pred: jax.Array, s: jax.Array, s1: jax.Array, blocks: dict,
                    mask: jax.Array) -> dict[str, float]:
    """``{block: sum |pred - s1| / sum |s1 - s|}`` over the rows where ``mask [R]`` is set,
    plus ``all`` over every dimension. ``pred``, ``s``, ``s1``: ``[R, n]``."""
    m = mask.astype(jnp.float32)[:, None]
    err, moved = jnp.abs(pred - s1) * m, jnp.abs(s1 - s) * m
    out = {name: float(err[:, sl].sum() / jnp.maximum(moved[:, sl].sum(), 1e-12))
           for name, sl in blocks.items()}
    out["all"] = float(err.sum() / jnp.maximum(moved.sum(), 1e-12))
    return out


def window_slots(order: np.ndarray, stride: int, length: int) -> np.ndarray:
    """``[W, length]`` buffer slots of every window of ``length`` consecutive control steps of
    one env inside ``order`` (slots, oldest first, written ``stride`` = ``num_envs`` rows a
    step): window ``j`` is ``order[j + k stride]``, ``k < length``. Whether a window is one
    unbroken trajectory is ``dexjax.replay.window_mask``'s business."""
    w = len(order) - stride * (length - 1)
    if w <= 0:
        return np.zeros((0, length), np.int64)
    return order[np.arange(w)[:, None] + stride * np.arange(length)[None, :]]


def angle_gap(x: jax.Array, y: jax.Array, sl: slice) -> jax.Array:
    """``[...]`` wrapped |angle| (rad) between the pointers of states ``x, y [..., n]``."""
    d = pointer_angle(x, sl) - pointer_angle(y, sl)
    return jnp.abs(jnp.arctan2(jnp.sin(d), jnp.cos(d)))


def open_loop_end(step, s0: jax.Array, a: jax.Array) -> jax.Array:
    """``[W, n]``: ``step(x, u) -> x'`` iterated from ``s0 [W, n]`` along ``a [W, H, m]``
    (the planner's ``rollout``, its last state)."""
    from dexjax import planner

    def one(x0, u):
        return planner.rollout(lambda _, x, uk: step(x, uk), None, x0, u)[-1]

    return jax.jit(jax.vmap(one))(s0, a)


def drift_row(end: jax.Array, real_end: jax.Array, blocks: dict) -> dict[str, float]:
    """The gaps of open-loop ends ``end`` to the real ``real_end [W, n]``: mean |.| over the
    state and, with a pointer, the mean wrapped angle; non-finite ends are left out."""
    ok = jnp.isfinite(end).all(-1)
    n_ok = jnp.maximum(ok.sum(), 1)
    gap = jnp.where(ok, jnp.mean(jnp.abs(jnp.where(ok[:, None], end, 0.0) - real_end), -1), 0.0)
    row = {"finite": float(ok.mean()), "state_gap": float(gap.sum() / n_ok)}
    if "pointer" in blocks:
        ang = angle_gap(jnp.where(ok[:, None], end, real_end), real_end, blocks["pointer"])
        row["pointer_angle_gap"] = float(jnp.where(ok, ang, 0.0).sum() / n_ok)
    return row


def end_angle_grad(step, s0: jax.Array, a: jax.Array, sl: slice, chunk: int = 32) -> jax.Array:
    """``[W, H, m]``: the gradient of the pointer angle at the end of the open-loop rollout of
    ``step`` from ``s0 [W, n]`` along ``a [W, H, m]`` with respect to those actions (``H = 1``:
    the angle row of the one-step ``B = ∂s'/∂a``).

    Computed as the iLQR backward pass sees it: the rollout's one-step Jacobians ``A_k``,
    ``B_k`` (``jax.jacfwd``, vmapped over ``chunk`` points at a time, never through the
    rollout's scan) chained backwards, ``∂θ_H/∂a_k = ∇θ(s_H)ᵀ A_{H-1} ... A_{k+1} B_k``. Exact
    for any differentiable ``step``; a ``jacfwd`` through the whole rollout of the MJX step,
    vmapped over 16 windows, wedged XLA's CPU runtime (0 % CPU for good) in session 36."""
    from dexjax import planner

    w, hz, m = a.shape
    xs = jax.jit(jax.vmap(lambda x0, u: planner.rollout(lambda _, x, uk: step(x, uk), None, x0,
                                                        u)))(s0, a)  # [W, H+1, n]
    n = xs.shape[-1]
    px, pu = xs[:, :-1].reshape(w * hz, n), a.reshape(w * hz, m)
    pad = -len(px) % chunk
    px = jnp.concatenate([px, jnp.repeat(px[-1:], pad, 0)])
    pu = jnp.concatenate([pu, jnp.repeat(pu[-1:], pad, 0)])
    jac = jax.jit(jax.vmap(jax.jacfwd(step, argnums=(0, 1))))
    parts = [jac(px[i:i + chunk], pu[i:i + chunk]) for i in range(0, len(px), chunk)]
    big_a = jnp.concatenate([p[0] for p in parts])[:w * hz].reshape(w, hz, n, n)
    big_b = jnp.concatenate([p[1] for p in parts])[:w * hz].reshape(w, hz, n, m)
    g = jax.vmap(jax.grad(lambda x: pointer_angle(x, sl)))(xs[:, -1])  # [W, n]
    grads = []
    for k in reversed(range(hz)):
        grads.append(jnp.einsum("wn,wnm->wm", g, big_b[:, k]))
        g = jnp.einsum("wn,wnj->wj", g, big_a[:, k])
    return jnp.stack(grads[::-1], 1)


def sensitivity_row(g: jax.Array, ref: jax.Array, floor: float = 1e-3) -> dict[str, float]:
    """A model's action gradients ``g [W, ...]`` against the reference ``ref [W, ...]``, on the
    rows where both are finite and ``|ref| > floor``: medians of ``|g|``, ``|ref|``, the
    ratio ``|g| / |ref|`` (``gain``) and the cosine; ``rows``: the fraction of rows used."""
    g, ref = np.asarray(g).reshape(len(g), -1), np.asarray(ref).reshape(len(ref), -1)
    n, n_ref = np.linalg.norm(g, axis=1), np.linalg.norm(ref, axis=1)
    ok = np.isfinite(n) & np.isfinite(n_ref) & (n_ref > floor)
    if not ok.any():
        return {"rows": 0.0, "grad_norm": np.nan, "ref_norm": np.nan, "gain": np.nan,
                "cos": np.nan}
    cos = (g[ok] * ref[ok]).sum(1) / np.maximum(n[ok] * n_ref[ok], 1e-12)
    return {"rows": float(ok.mean()), "grad_norm": float(np.median(n[ok])),
            "ref_norm": float(np.median(n_ref[ok])), "gain": float(np.median(n[ok] / n_ref[ok])),
            "cos": float(np.median(cos))}


PROXIES = (("rotation", 1e-3), ("kick", 1e-3), ("kick", 3e-3), ("kick", 1e-2))
"""``(dynamics.turn_signal, turn_threshold)`` pairs scored by ``proxy_rows``."""


def proxy_rows(ref: jax.Array, s: jax.Array, s1: jax.Array,
               angle: tuple[int, int, int, float], floor: float = 1e-3,
               proxies=PROXIES) -> list[dict]:
    """How well ``dynamics.turn_weight``'s marks (``gan.turn_weights``, one row per
    ``(turn_signal, turn_threshold)`` of ``proxies``) find the transitions ``s -> s1 [R, n]``
    whose simulator gradient ``ref [R, ...]`` has norm above ``floor`` (the fingers can turn
    the pointer): ``marked`` the fraction of rows marked, ``precision`` the fraction of marked
    rows that are such, ``recall`` the fraction of such rows marked (NaN with none)."""
    from dexjax.config import DynamicsConfig
    from dexjax.dynamics import gan

    ref = np.asarray(ref).reshape(len(ref), -1)
    touch = np.linalg.norm(ref, axis=1) > floor
    out = []
    for signal, thr in proxies:
        cfg = DynamicsConfig(turn_weight=2.0, turn_signal=signal, turn_threshold=thr)
        mark = np.asarray(gan.turn_weights(angle, cfg, s, s1)) == 2.0
        both = float((mark & touch).sum())
        out.append({"signal": signal, "threshold": thr, "n": len(ref),
                    "touch": float(touch.mean()), "marked": float(mark.mean()),
                    "precision": both / mark.sum() if mark.any() else np.nan,
                    "recall": both / touch.sum() if touch.any() else np.nan})
    return out


def train_model(state, data: tuple, updates: int, batch_size: int, key: jax.Array,
                valid: jax.Array | None = None):
    """``updates`` ensemble updates (``dexjax.dynamics.update``) on batches drawn from
    ``data = (s, a, s1)``: rows ``[R, ...]``, or with ``valid [R, K]`` windows ``[R, K, ...]``
    for ``rollout_steps = K``; returns the new ``DynamicsState``."""
    from dexjax import dynamics as dyn
    from dexjax.types import Transition

    if updates == 0:
        return state
    s, a, s1 = data

    @jax.jit
    def run(state, key):
        def one(st, k):
            k_i, k_u = jax.random.split(k)
            idx = jax.random.randint(k_i, (batch_size,), 0, s.shape[0])
            batch = Transition(obs=None, action=a[idx], reward=None, next_obs=None,
                               terminated=None, truncated=None, s=s[idx], next_s=s1[idx],
                               goal=None, conf=None)
            st, _ = dyn.update(st, batch, k_u, None if valid is None else valid[idx])
            return st, None

        return jax.lax.scan(one, state, jax.random.split(key, updates))[0]

    return run(state, key)


def load_run(run: Path):
    """``(cfg, env, state)``: the run's config, its env and its last valid checkpoint."""
    from dexjax.checkpoint import Checkpointer
    from dexjax.config import Config
    from dexjax.train import loop, sharding

    cfg = Config.from_json((run / "config.json").read_text())
    built = loop._build(cfg)
    target = sharding.init_sharded(built.init, jax.random.PRNGKey(cfg.train.seed),
                                   built.shardings)
    state, _, _ = Checkpointer(run / "checkpoints").restore(target)
    return cfg, built.eval_env, state


def probe_seed(cfg, env, seed_state, args, key: jax.Array
               ) -> tuple[list[dict], list[dict], list[dict], list[dict]]:
    """The rows of ``probe.csv``, ``drift.csv``, ``sensitivity.csv`` and ``proxy.csv`` for
    one seed's ``SeedState``."""
    from dexjax import dynamics as dyn
    from dexjax import replay
    from dexjax.envs import hand as H

    real = seed_state.real
    size, cap, ins = int(real.size), real.capacity, int(real.insert_index)
    order = (ins - size + np.arange(size)) % cap  # oldest first
    n_hold = max(1, int(round(args.holdout * size)))
    tr, ho = order[:-n_hold], order[-n_hold:]
    d = real.data
    s_tr, a_tr, s1_tr = d.s[tr], d.action[tr], d.next_s[tr]
    s_ho, a_ho, s1_ho = d.s[ho], d.action[ho], d.next_s[ho]
    blocks = env.state_blocks
    subsets = {"all": jnp.ones(len(ho), bool)}
    if "pointer" in blocks:
        sl = blocks["pointer"]
        dth = angle_gap(s1_ho, s_ho, sl)
        subsets["pointer_moving"] = dth > args.moving
        subsets["pointer_at_rest"] = dth <= args.moving
    stride, horizon = cfg.train.num_envs, args.horizon or cfg.planner.horizon
    w_ho = window_slots(ho, stride, horizon)
    whole = np.asarray(replay.window_mask(d.s[w_ho], d.next_s[w_ho])[:, -1] > 0) \
        if len(w_ho) else np.zeros(0, bool)
    w_ho = w_ho[whole]  # unbroken held-out windows [W, H]
    dcfg = seed_state.dynamics.cfg
    k_cont, k_fresh, k_chi0, k_h256, k_init = jax.random.split(key, 5)
    fresh_keys = {"fresh": k_fresh, "chi0": k_chi0, "h256": k_h256}
    train_windows = {}  # rollout_steps -> (s, a, s1, valid) windows of the training rows

    def fresh(name):
        over, use_angle, key_name = FRESH[name]
        dc = dataclasses.replace(dcfg, **over)
        st = dyn.init(jax.random.fold_in(k_init, 0), dc, env.state_size, env.action_size,
                      env.model_angle if use_angle else None)
        if dc.rollout_steps == 1:
            return train_model(st, (s_tr, a_tr, s1_tr), args.updates, dc.batch_size,
                               fresh_keys[key_name])
        if dc.rollout_steps not in train_windows:
            w = window_slots(tr, stride, dc.rollout_steps)
            train_windows[dc.rollout_steps] = (d.s[w], d.action[w], d.next_s[w],
                                               replay.window_mask(d.s[w], d.next_s[w]))
        *data, valid = train_windows[dc.rollout_steps]
        return train_model(st, tuple(data), args.updates, dc.batch_size, fresh_keys[key_name],
                           valid)

    preds, steps = {}, {}
    for name in args.models:
        t0 = time.perf_counter()
        if name in POINTER_ONLY and "pointer" not in blocks:
            continue
        if name == "const_velocity":
            steps[name] = lambda x, u: const_velocity_step(  # noqa: E731
                x, blocks["pointer"], cfg.env.ctrl_dt, H.POINTER_VEL_SCALE)
        else:
            if name == "checkpoint":
                st = seed_state.dynamics
            elif name == "continued":
                st = train_model(seed_state.dynamics, (s_tr, a_tr, s1_tr), args.updates,
                                 dcfg.batch_size, k_cont)
            else:
                st = fresh(name)
            steps[name] = functools.partial(dyn.predict, st.params)
        preds[name] = jax.vmap(steps[name])(s_ho, a_ho)
        print(f"[probe] {name}: {time.perf_counter() - t0:.1f} s", flush=True)
    rows = []
    for name, pred in preds.items():
        for sub, mask in subsets.items():
            for block, v in relative_errors(pred, s_ho, s1_ho, blocks, mask).items():
                rows.append({"model": name, "subset": sub, "block": block, "rel_error": v})
    frac = {k: float(m.mean()) for k, m in subsets.items()}
    for r in rows:
        r["subset_fraction"] = frac[r["subset"]]
    drift = []
    if len(w_ho):
        real_end = d.next_s[w_ho[:, -1]]
        steps["no_change"] = lambda x, u: x  # noqa: E731
        for name, step in steps.items():
            end = open_loop_end(step, d.s[w_ho[:, 0]], d.action[w_ho])
            drift.append({"model": name, "horizon": horizon, "windows": len(w_ho),
                          **drift_row(end, real_end, blocks)})
    sens, proxy = [], []
    if (args.sensitivity or args.sensitivity_windows) and "pointer" in blocks:
        sl = blocks["pointer"]
        steps.pop("no_change", None)
        scopes = {}
        if args.sensitivity:
            n_row = min(args.sensitivity, len(ho))
            r_idx = np.linspace(0, len(ho) - 1, n_row).round().astype(np.int64)
            scopes["step"] = (s_ho[r_idx], a_ho[r_idx][:, None])
            s1_step = s1_ho[r_idx]
        if args.sensitivity_windows and len(w_ho):
            w_idx = np.linspace(0, len(w_ho) - 1, min(args.sensitivity_windows, len(w_ho)))
            w_sel = w_ho[w_idx.round().astype(np.int64)]
            scopes["window"] = (d.s[w_sel[:, 0]], d.action[w_sel])
        true_step = functools.partial(env.true_model_step, ())
        for scope, (s0, a) in scopes.items():
            t0 = time.perf_counter()
            ref = jax.block_until_ready(end_angle_grad(true_step, s0, a, sl))
            print(f"[probe] simulator's {scope} gradients: {time.perf_counter() - t0:.1f} s",
                  flush=True)
            if scope == "step":
                proxy = proxy_rows(ref, s0, s1_step, env.model_angle)
            for name, step in steps.items():
                sens.append({"model": name, "scope": scope, "horizon": a.shape[1],
                             "n": len(s0), **sensitivity_row(end_angle_grad(step, s0, a, sl),
                                                            ref)})
            print(f"[probe] sensitivity {scope}: {time.perf_counter() - t0:.1f} s", flush=True)
    return rows, drift, sens, proxy


SENS_KEYS = ("rows", "grad_norm", "ref_norm", "gain", "cos")


def median_table(rows: list[dict], keys) -> list[str]:
    """Markdown lines of a table: one row a model, the median over seeds (NaNs left out) of
    each of ``keys`` in ``rows``."""
    out = ["| model | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    for model in dict.fromkeys(r["model"] for r in rows):
        vals = [np.nanmedian([r[k] for r in rows if r["model"] == model]) for k in keys]
        out.append(f"| {model} | " + " | ".join(f"{v:.4f}" for v in vals) + " |")
    return out


def write(rows: list[dict], out: Path, meta: dict, drift: list[dict] = (),
          sens: list[dict] = (), proxy: list[dict] = ()) -> None:
    out.mkdir(parents=True, exist_ok=True)
    dkeys = ["seed", "model", "horizon", "windows", "finite", "state_gap", "pointer_angle_gap"]
    with open(out / "drift.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=dkeys, restval="")
        w.writeheader()
        w.writerows(drift)
    keys = ["seed", "model", "subset", "subset_fraction", "block", "rel_error"]
    with open(out / "probe.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    with open(out / "sensitivity.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["seed", "model", "scope", "horizon", "n", *SENS_KEYS])
        w.writeheader()
        w.writerows(sens)
    blocks = list(dict.fromkeys(r["block"] for r in rows))
    lines = [f"# Model probe of `{meta['run']}`", "",
             f"Relative one-step error on the newest {meta['holdout']:.0%} of each seed's real "
             f"buffer (median over {meta['seeds']} seeds; 1 = no better than no change). "
             f"Trained models: {meta['updates']} updates.", ""]
    for sub in dict.fromkeys(r["subset"] for r in rows):
        fr = np.median([r["subset_fraction"] for r in rows if r["subset"] == sub])
        lines += [f"## {sub} ({fr:.1%} of rows)", "", "| model | " + " | ".join(blocks) + " |",
                  "|---|" + "---|" * len(blocks)]
        for model in dict.fromkeys(r["model"] for r in rows):
            vals = [np.median([r["rel_error"] for r in rows if r["subset"] == sub
                               and r["model"] == model and r["block"] == b]) for b in blocks]
            lines.append(f"| {model} | " + " | ".join(f"{v:.3f}" for v in vals) + " |")
        lines.append("")
    if drift:
        gaps = [k for k in ("state_gap", "pointer_angle_gap") if k in drift[0]]
        lines += [f"## Open-loop drift over {drift[0]['horizon']} control steps (held-out "
                  f"windows, median {int(np.median([r['windows'] for r in drift]))} a seed)", "",
                  "Each model rolled out along the logged actions from the window's first "
                  "real state; gap to the real state at the end (state: mean |.|; pointer: "
                  "wrapped angle, rad). `no_change` is the real motion itself.", "",
                  *median_table(drift, gaps), ""]
    for scope in dict.fromkeys(r["scope"] for r in sens):
        sub = [r for r in sens if r["scope"] == scope]
        lines += [f"## Action sensitivity of the pointer angle, {scope} "
                  f"({sub[0]['horizon']} control step(s), {sub[0]['n']} held-out rows a seed)", "",
                  "Gradient of the pointer angle at the end with respect to the actions "
                  "(rad per unit action), against the simulator's (`ref_norm`), on the rows "
                  "where that is not ~0 (`rows`: their fraction). `gain` = |model| / |sim|, "
                  "`cos`: cosine to the simulator's gradient (medians; seed medians).", "",
                  *median_table(sub, SENS_KEYS), ""]
    if proxy:
        pk = ("marked", "precision", "recall")
        with open(out / "proxy.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["seed", "signal", "threshold", "n", "touch", *pk])
            w.writeheader()
            w.writerows(proxy)
        named = [{**r, "model": f"{r['signal']} > {r['threshold']:g}"} for r in proxy]
        lines += [f"## Which transitions does `dynamics.turn_weight` mark? ({proxy[0]['n']} "
                  "held-out rows a seed)", "",
                  "Rows marked by each `dynamics.turn_signal` > `turn_threshold` (rad), against "
                  "the rows where the simulator's one-step action gradient of the pointer angle "
                  f"is not ~0 ({np.median([r['touch'] for r in proxy]):.1%} of rows, seed "
                  "median): `precision` the fraction of marked rows that are such, `recall` "
                  "the fraction of such rows marked (seed medians).", "",
                  *median_table(named, pk), ""]
    (out / "probe.md").write_text("\n".join(lines))
    (out / "meta.json").write_text(json.dumps(meta, indent=1))


def main(argv=None):
    from dexjax.train.state import unstack_seed

    args = parse(argv)
    run, out = Path(args.run), Path(args.out)
    cfg, env, state = load_run(run)
    rows, drift, sens, proxy = [], [], [], []
    for i in range(min(args.seeds, cfg.train.num_seeds)):
        ss = unstack_seed(state.seeds, i) if cfg.train.num_seeds > 1 else state.seeds
        r_i, d_i, s_i, p_i = probe_seed(cfg, env, ss, args,
                                        jax.random.fold_in(jax.random.key(0), i))
        proxy += [{"seed": i, **r} for r in p_i]
        rows += [{"seed": i, **r} for r in r_i]
        drift += [{"seed": i, **r} for r in d_i]
        sens += [{"seed": i, **r} for r in s_i]
        print(f"[probe] seed {i} done", flush=True)
    meta = {"run": str(run), "seeds": min(args.seeds, cfg.train.num_seeds),
            "updates": args.updates, "holdout": args.holdout, "moving": args.moving,
            "horizon": args.horizon or cfg.planner.horizon, "sensitivity": args.sensitivity,
            "sensitivity_windows": args.sensitivity_windows,
            "env_steps": int(state.env_steps), "argv": list(argv) if argv else None}
    write(rows, out, meta, drift, sens, proxy)
    print((out / "probe.md").read_text())
    return rows


if __name__ == "__main__":
    main()
