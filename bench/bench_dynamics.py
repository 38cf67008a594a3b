"""Dynamics ensemble update throughput (issue 3): updates/s of one GAN step of all ES members.

Rows (default Table 2 sizes, state 24 / action 6, batch 256, updates fused in a jitted
``lax.scan``):

* ``dynamics.update`` (χ = 0.4, members vmapped) against the regression-only update (χ = 0,
  the no-GAN ablation: generator loss without the discriminator; the discriminator still
  trains), and against the same GAN step with the ES members stepped one after another
  (unrolled, no vmap).
* the multi-step regression (``rollout_steps = 5``, χ = 0.4, windows of 5 transitions: the
  generator's forward and backward pass along a 5-step rollout) against the one-step update.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from bench.common import row, time_fn
from dexjax import dynamics as dyn
from dexjax.config import DynamicsConfig
from dexjax.dynamics import gan
from dexjax.types import Transition

STATE, ACTION, BATCH = 24, 6, 256


def _batch(key, size):
    ks, ka = jax.random.split(key)
    s = jax.random.normal(ks, (size, STATE))
    a = jax.random.uniform(ka, (size, ACTION), minval=-1.0, maxval=1.0)
    z = jnp.zeros(size)
    return Transition(obs=s, action=a, reward=z, next_obs=s, terminated=z, truncated=z, s=s,
                      next_s=s + 0.01 * jnp.tanh(s), goal=jnp.zeros((size, 1)), conf=z + 1)


def _unvmapped_update(state, batch, key):
    """The same GAN step, members stepped one by one (Python-unrolled inside the trace)."""
    p = state.params
    data = (batch.s, batch.action, batch.next_s)
    norm = p.norm.update(jnp.concatenate([batch.s, batch.action], -1), batch.next_s - batch.s)
    keys = jax.random.split(key, state.cfg.ensemble_size)
    sel = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    outs = [gan._member_step(state, norm, data, sel(p.gen, i), sel(state.disc, i),
                             sel(state.gen_opt, i), sel(state.disc_opt, i), keys[i])
            for i in range(state.cfg.ensemble_size)]
    stack = lambda j: jax.tree.map(lambda *xs: jnp.stack(xs), *[o[j] for o in outs])  # noqa
    new = state.replace(params=p.replace(gen=stack(0), norm=norm), disc=stack(1),
                        gen_opt=stack(2), disc_opt=stack(3), step=state.step + 1)
    return new, {k: jnp.mean(v) for k, v in stack(4).items()}


def _scanned(update_fn, length):
    @jax.jit
    def run(state, batch, key):
        def body(st, k):
            st, m = update_fn(st, batch, k)
            return st, m["gen_loss"]
        return jax.lax.scan(body, state, jax.random.split(key, length))
    return run


def _windows(key, size, k):
    """``size`` windows of ``k`` transitions of the bench's system, every step valid."""
    rows = _batch(key, size * k)
    return jax.tree.map(lambda x: x.reshape((size, k) + x.shape[1:]), rows)


def _time(cfg, update_fn, length, repeats):
    state = dyn.init(jax.random.key(0), cfg, STATE, ACTION)
    k = cfg.rollout_steps
    if k == 1:
        batch = _batch(jax.random.key(1), BATCH)
    else:
        batch = _windows(jax.random.key(1), BATCH, k)
        valid = jnp.ones((BATCH, k))
        update_fn = lambda st, b, key, f=update_fn: f(st, b, key, valid)  # noqa: E731
    f = _scanned(update_fn, length)
    t = time_fn(lambda: f(state, batch, jax.random.key(2)), warmup=1, repeats=repeats)
    return t["median_s"], length / t["median_s"]


def run(quick: bool) -> list[dict]:
    length, repeats = (4, 3) if quick else (32, 5)
    cfg = DynamicsConfig()
    size = f"ES{cfg.ensemble_size} B{BATCH} n{STATE} m{ACTION}"
    med, thr = _time(cfg, dyn.update, length, repeats)
    _, thr_reg = _time(dataclasses.replace(cfg, chi=0.0), dyn.update, length, repeats)
    _, thr_seq = _time(cfg, _unvmapped_update, length, repeats)
    med_k, thr_k = _time(dataclasses.replace(cfg, rollout_steps=5), dyn.update, length, repeats)
    return [
        row("dynamics.update rollout_steps=5", size, med_k / length, thr_k, "updates/s",
            peer="one-step dynamics.update", peer_throughput=thr, scan_length=length),
        row("dynamics.update GAN (vmap ES)", size, med / length, thr, "updates/s",
            peer="chi=0 regression-only update", peer_throughput=thr_reg, scan_length=length),
        row("dynamics.update GAN (vmap ES)", size, med / length, thr, "updates/s",
            peer="same step, members unvmapped x3", peer_throughput=thr_seq,
            scan_length=length),
    ]


if __name__ == "__main__":
    from bench.__main__ import print_table

    print_table(run(quick=True))
