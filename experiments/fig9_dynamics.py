"""Fig. 9 reproduction: short- and long-span errors of the GAN (χ = 0.4) and no-GAN (χ = 0)
dynamics models on the hand's data (paper Section 3.1, eqs. 31-33; issue 3).

Per seed: collect ``--transitions`` (10,000) transitions on ``dexjax.envs.make(--task)`` with a
fixed smooth random policy (clipped AR(1) noise, the same for both models), train the GAN and
the no-GAN ensembles from the same initial key for the same number of updates, and after each
round record both errors (eq. 31 teacher forced, eqs. 32-33 open loop) as the mean over
``--evals`` (5) held-out trajectories of ``--horizon`` steps. Writes, under ``--out``
(default ``experiments/results/fig9/``): ``fig9.png`` (a: errors against updates, mean and
spread over seeds; b: real and open-loop predicted states of one held-out trajectory),
``fig9.csv`` and ``summary.md`` (long-span ratio no-GAN / GAN with its spread).

Usage: ``python experiments/fig9_dynamics.py [--tiny] [--seeds 3] [--rounds 20] ...``
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from dexjax import dynamics as dyn  # noqa: E402
from dexjax import envs  # noqa: E402
from dexjax.config import DynamicsConfig  # noqa: E402


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tiny", action="store_true", help="seconds-long smoke run")
    p.add_argument("--task", default="reach")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--updates-per-round", type=int, default=50)
    p.add_argument("--transitions", type=int, default=10_000)
    p.add_argument("--envs", type=int, default=20, help="parallel episodes for collection")
    p.add_argument("--horizon", type=int, default=100, help="steps of each evaluation trajectory")
    p.add_argument("--evals", type=int, default=5, help="evaluations averaged per round")
    p.add_argument("--chi", type=float, default=0.4)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--out", default=str(ROOT / "experiments" / "results" / "fig9"))
    a = p.parse_args(argv)
    if a.tiny:
        a.seeds, a.rounds, a.updates_per_round = 2, 2, 3
        a.transitions, a.envs, a.horizon, a.evals, a.hidden, a.batch = 200, 4, 10, 2, 16, 32
    return a


_COLLECTORS: dict = {}


def collect(env, key, n_envs: int, steps: int):
    """Rolls ``n_envs`` episodes of ``steps`` steps with the fixed AR(1) random policy.

    Compiled once per ``(n_envs, steps)`` (MJX compile time dominates on CPU).
    Returns ``S [n_envs, steps+1, n]``, ``A [n_envs, steps, m]``.
    """
    if (n_envs, steps) not in _COLLECTORS:
        def episode(k_r, k_p):
            st = env.reset(k_r)

            def body(carry, k):
                st, a_prev = carry
                a = jnp.clip(0.8 * a_prev + 0.5 * jax.random.normal(k, a_prev.shape), -1.0, 1.0)
                st = env.step(st, a)
                return (st, a), (st.s, a)

            _, (S, A) = jax.lax.scan(body, (st, jnp.zeros(env.action_size)),
                                     jax.random.split(k_p, steps))
            return jnp.concatenate([st.s[None], S], 0), A

        def run(key):
            k_reset, k_pol = jax.random.split(key)
            return jax.vmap(episode)(jax.random.split(k_reset, n_envs),
                                     jax.random.split(k_pol, n_envs))

        _COLLECTORS[(n_envs, steps)] = jax.jit(run)
    return _COLLECTORS[(n_envs, steps)](key)


def make_round(updates: int, batch: int):
    @jax.jit
    def train_round(state, s, a, s1, key):
        def body(st, k):
            k_idx, k_up = jax.random.split(k)
            idx = jax.random.randint(k_idx, (batch,), 0, s.shape[0])
            mb = _Batch(s[idx], a[idx], s1[idx])
            st, m = dyn.update(st, mb, k_up)
            return st, (m["reg_loss"], m["d_fake"])
        return jax.lax.scan(body, state, jax.random.split(key, updates))
    return train_round


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class _Batch:
    s: jax.Array
    action: jax.Array
    next_s: jax.Array


def run_seed(args, env, seed: int, train_round):
    k_data, k_eval, k_model, k_train = jax.random.split(jax.random.key(seed), 4)
    steps = max(1, args.transitions // args.envs)
    S, A = collect(env, k_data, args.envs, steps)
    s, a, s1 = (S[:, :-1].reshape(-1, S.shape[-1]), A.reshape(-1, A.shape[-1]),
                S[:, 1:].reshape(-1, S.shape[-1]))
    S_ev, A_ev = collect(env, k_eval, args.evals, args.horizon)
    rows, rollouts = [], {}
    for name, chi in (("GAN", args.chi), ("no-GAN", 0.0)):
        cfg = DynamicsConfig(chi=chi, hidden_size=args.hidden, batch_size=args.batch)
        state = dyn.init(k_model, cfg, env.state_size, env.action_size)
        keys = jax.random.split(k_train, args.rounds)
        for r in range(args.rounds):
            state, (reg, d_fake) = train_round(state, s, a, s1, keys[r])
            short = float(jnp.mean(dyn.short_span_errors(state.params, S_ev, A_ev)))
            long_ = float(jnp.mean(dyn.long_span_errors(state.params, S_ev, A_ev)))
            rows.append(dict(seed=seed, model=name, round=r + 1,
                             updates=(r + 1) * args.updates_per_round, short_span=short,
                             long_span=long_, reg_loss=float(reg[-1]),
                             d_fake=float(d_fake[-1])))
        rollouts[name] = np.asarray(dyn.long_span_rollout(state.params, S_ev[0, 0], A_ev[0]))
        print(f"seed {seed} {name}: short {rows[-1]['short_span']:.4g} "
              f"long {rows[-1]['long_span']:.4g}", flush=True)
    rollouts["real"] = np.asarray(S_ev[0])
    return rows, rollouts


def plot(rows, rollouts, path: pathlib.Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 8))
    for j, key in enumerate(("short_span", "long_span")):
        ax = fig.add_subplot(2, 2, j + 1)
        for name, color in (("GAN", "tab:red"), ("no-GAN", "tab:blue")):
            rs = [r for r in rows if r["model"] == name]
            ups = sorted({r["updates"] for r in rs})
            v = np.array([[r[key] for r in rs if r["updates"] == u] for u in ups])
            m, lo, hi = v.mean(1), v.min(1), v.max(1)
            ax.plot(ups, m, color=color, label=f"{name} (mean over seeds)")
            ax.fill_between(ups, lo, hi, color=color, alpha=0.2)
        ax.set_yscale("log")
        ax.set_xlabel("model updates")
        ax.set_ylabel(key.replace("_", "-") + " error (eq. 31)" if j == 0 else
                      "long-span error (eqs. 32-33)")
        ax.set_title("(a) " + key.replace("_", "-") + " prediction error")
        ax.legend()
    real = rollouts["real"]
    dims = [0, 1, 2]
    for j, name in enumerate(("GAN", "no-GAN")):
        ax = fig.add_subplot(2, 2, 3 + j)
        for d in dims:
            ax.plot(real[:, d], color="tab:red", lw=1)
            ax.plot(rollouts[name][:, d], color="tab:blue", lw=1, ls="--")
        ax.set_title(f"(b) {name}: real (red) vs open-loop predicted (blue), dims {dims}")
        ax.set_xlabel("step")
        ax.set_ylabel("state")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summarise(rows, args, seconds: float) -> str:
    last = max(r["round"] for r in rows)
    seeds = sorted({r["seed"] for r in rows})
    fin = {(r["seed"], r["model"]): r for r in rows if r["round"] == last}
    ratio_l = np.array([fin[(s, "no-GAN")]["long_span"] / fin[(s, "GAN")]["long_span"]
                        for s in seeds])
    ratio_s = np.array([fin[(s, "no-GAN")]["short_span"] / fin[(s, "GAN")]["short_span"]
                        for s in seeds])
    lines = [
        "# Fig. 9 reproduction: GAN vs no-GAN dynamics model", "",
        f"Task `{args.task}`, {args.transitions} transitions per seed (fixed AR(1) random "
        f"policy), {len(seeds)} seeds, {last} rounds x {args.updates_per_round} updates "
        f"(batch {args.batch}, hidden {args.hidden}, chi {args.chi}); errors are means over "
        f"{args.evals} held-out trajectories of {args.horizon} steps. Wall time {seconds:.0f} s.",
        "", "| seed | GAN short | no-GAN short | GAN long | no-GAN long | long ratio no-GAN/GAN |",
        "|---|---|---|---|---|---|"]
    for s, rl in zip(seeds, ratio_l):
        g, n = fin[(s, "GAN")], fin[(s, "no-GAN")]
        lines.append(f"| {s} | {g['short_span']:.4g} | {n['short_span']:.4g} | "
                     f"{g['long_span']:.4g} | {n['long_span']:.4g} | {rl:.3g} |")
    gm = float(np.exp(np.mean(np.log(ratio_l))))
    lines += ["", f"**Long-span ratio no-GAN / GAN** after the last round: mean "
              f"{ratio_l.mean():.3g} ± {ratio_l.std(ddof=1) if len(seeds) > 1 else 0.0:.2g} "
              f"(sd over seeds), geometric mean {gm:.3g}, range [{ratio_l.min():.3g}, "
              f"{ratio_l.max():.3g}]. A ratio > 1 means the GAN model drifts less open loop "
              f"(the paper's claim).",
              f"Short-span ratio no-GAN / GAN: mean {ratio_s.mean():.3g} "
              f"(range [{ratio_s.min():.3g}, {ratio_s.max():.3g}]); the paper reports the "
              f"no-GAN model slightly better here (ratio slightly < 1).", ""]
    return "\n".join(lines)


def main(argv=None):
    args = parse(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = envs.make(args.task)
    train_round = make_round(args.updates_per_round, args.batch)
    t0 = time.time()
    rows, rollouts = [], None
    for seed in range(args.seeds):
        r, ro = run_seed(args, env, seed, train_round)
        rows += r
        rollouts = rollouts or ro
    with open(out / "fig9.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    plot(rows, rollouts, out / "fig9.png")
    text = summarise(rows, args, time.time() - t0)
    (out / "summary.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
