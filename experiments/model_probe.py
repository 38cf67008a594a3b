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
- ``const_velocity`` (pointer only, no learning): the hand blocks unchanged and the pointer
  turned by its own velocity, ``θ' = θ + θ̇ ctrl_dt``, ``θ̇' = θ̇`` (how predictable the
  pointer is from the state alone).

Writes ``probe.csv`` (seed, model, subset, block, relative error) and ``probe.md`` (seed
medians) under ``--out``. Usage::

    python -m experiments model_probe --run RUN_DIR [--seeds 3] [--updates 5000] --out DIR
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

MODELS = ("checkpoint", "continued", "fresh", "fresh_chi0", "fresh_h256", "fresh_angle",
          "fresh_angle_chi0", "const_velocity")


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="a dexjax.train run folder with checkpoints/")
    p.add_argument("--seeds", type=int, default=3, help="first seeds of the run probed")
    p.add_argument("--updates", type=int, default=5000, help="updates of the trained models")
    p.add_argument("--holdout", type=float, default=0.2, help="newest fraction held out")
    p.add_argument("--moving", type=float, default=1e-3, help="rad a step: the pointer turns")
    p.add_argument("--models", default=",".join(MODELS))
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    a.models = [m for m in a.models.split(",") if m]
    bad = sorted(set(a.models) - set(MODELS))
    if bad:
        p.error(f"unknown --models {bad}; choose from {list(MODELS)}")
    if not 0.0 < a.holdout < 1.0:
        p.error(f"--holdout must be in (0, 1), got {a.holdout}")
    if a.seeds < 1 or a.updates < 0:
        p.error("--seeds must be >= 1 and --updates >= 0")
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


def train_model(state, s, a, s1, updates: int, batch_size: int, key: jax.Array):
    """``updates`` ensemble updates (``dexjax.dynamics.update``) on batches drawn from the
    rows ``s, a, s1 [R, ...]``; returns the new ``DynamicsState``."""
    from dexjax import dynamics as dyn
    from dexjax.types import Transition

    if updates == 0:
        return state

    @jax.jit
    def run(state, key):
        def one(st, k):
            k_i, k_u = jax.random.split(k)
            idx = jax.random.randint(k_i, (batch_size,), 0, s.shape[0])
            batch = Transition(obs=None, action=a[idx], reward=None, next_obs=None,
                               terminated=None, truncated=None, s=s[idx], next_s=s1[idx],
                               goal=None, conf=None)
            st, _ = dyn.update(st, batch, k_u)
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


def probe_seed(cfg, env, seed_state, args, key: jax.Array) -> list[dict]:
    """The rows of ``probe.csv`` for one seed's ``SeedState``."""
    from dexjax import dynamics as dyn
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
        dth = jnp.abs(jnp.angle(jnp.exp(1j * (pointer_angle(s1_ho, sl) - pointer_angle(s_ho, sl)))))
        subsets["pointer_moving"] = dth > args.moving
        subsets["pointer_at_rest"] = dth <= args.moving
    dcfg = seed_state.dynamics.cfg
    k_cont, k_fresh, k_chi0, k_h256, k_init = jax.random.split(key, 5)

    def fresh(dc, k, angle=None):
        st = dyn.init(jax.random.fold_in(k_init, 0), dc, env.state_size, env.action_size,
                      angle)
        return train_model(st, s_tr, a_tr, s1_tr, args.updates, dc.batch_size, k)

    preds = {}
    for name in args.models:
        t0 = time.perf_counter()
        if name in ("const_velocity", "fresh_angle", "fresh_angle_chi0") and \
                "pointer" not in blocks:
            continue
        if name == "const_velocity":
            f = lambda x: const_velocity_step(x, blocks["pointer"], cfg.env.ctrl_dt,  # noqa
                                              H.POINTER_VEL_SCALE)
            preds[name] = jax.vmap(f)(s_ho)
            continue
        if name == "checkpoint":
            st = seed_state.dynamics
        elif name == "continued":
            st = train_model(seed_state.dynamics, s_tr, a_tr, s1_tr, args.updates,
                             dcfg.batch_size, k_cont)
        elif name == "fresh":
            st = fresh(dcfg, k_fresh)
        elif name == "fresh_chi0":
            st = fresh(dataclasses.replace(dcfg, chi=0.0), k_chi0)
        elif name == "fresh_h256":
            st = fresh(dataclasses.replace(dcfg, hidden_size=256), k_h256)
        elif name == "fresh_angle":
            st = fresh(dcfg, k_fresh, env.model_angle)
        else:  # fresh_angle_chi0
            st = fresh(dataclasses.replace(dcfg, chi=0.0), k_chi0, env.model_angle)
        preds[name] = jax.vmap(lambda x, u: dyn.predict(st.params, x, u))(s_ho, a_ho)
        print(f"[probe] {name}: {time.perf_counter() - t0:.1f} s", flush=True)
    rows = []
    for name, pred in preds.items():
        for sub, mask in subsets.items():
            for block, v in relative_errors(pred, s_ho, s1_ho, blocks, mask).items():
                rows.append({"model": name, "subset": sub, "block": block, "rel_error": v})
    frac = {k: float(m.mean()) for k, m in subsets.items()}
    for r in rows:
        r["subset_fraction"] = frac[r["subset"]]
    return rows


def write(rows: list[dict], out: Path, meta: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    keys = ["seed", "model", "subset", "subset_fraction", "block", "rel_error"]
    with open(out / "probe.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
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
    (out / "probe.md").write_text("\n".join(lines))
    (out / "meta.json").write_text(json.dumps(meta, indent=1))


def main(argv=None):
    from dexjax.train.state import unstack_seed

    args = parse(argv)
    run, out = Path(args.run), Path(args.out)
    cfg, env, state = load_run(run)
    rows = []
    for i in range(min(args.seeds, cfg.train.num_seeds)):
        ss = unstack_seed(state.seeds, i) if cfg.train.num_seeds > 1 else state.seeds
        for r in probe_seed(cfg, env, ss, args, jax.random.fold_in(jax.random.key(0), i)):
            rows.append({"seed": i, **r})
        print(f"[probe] seed {i} done", flush=True)
    meta = {"run": str(run), "seeds": min(args.seeds, cfg.train.num_seeds),
            "updates": args.updates, "holdout": args.holdout, "moving": args.moving,
            "env_steps": int(state.env_steps), "argv": list(argv) if argv else None}
    write(rows, out, meta)
    print((out / "probe.md").read_text())
    return rows


if __name__ == "__main__":
    main()
