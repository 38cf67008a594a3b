"""SAC updates per second, fused: G gradient steps in one jitted ``lax.scan``, each step
sampling its minibatch on device from a replay buffer (batch 256, 256x256 networks, obs 30,
act 6; buffer 1M rows unless ``quick``).

Rows: the improved SAC without HVAT (plain) and with ``hvat_fraction = 0.25``; the peer is a
minimal fused SAC-v2 written here (twin Q + target twin Q + actor + learned temperature, Adam,
no value network), timed in the same process. Issue 5's anchor: about 9,500 updates/s for such
a minimal SAC on an H200; target ours >= 7,500 updates/s there.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from bench.common import row, time_fn
from dexjax import nets, replay
from dexjax.agents import sac
from dexjax.agents.sac.networks import sample_tanh_gaussian
from dexjax.config import SACConfig
from dexjax.types import Transition

OBS, ACT, BATCH = 30, 6, 256


def _filled_buffer(key, capacity: int) -> replay.ReplayBuffer:
    ks = jax.random.split(key, 4)
    n = capacity
    z = jnp.zeros((n,))
    data = Transition(obs=jax.random.normal(ks[0], (n, OBS)),
                      action=jax.random.uniform(ks[1], (n, ACT), minval=-1, maxval=1),
                      reward=jax.random.normal(ks[2], (n,)),
                      next_obs=jax.random.normal(ks[3], (n, OBS)), terminated=z, truncated=z,
                      s=jnp.zeros((n, OBS)), next_s=jnp.zeros((n, OBS)), goal=jnp.zeros((n, 3)),
                      conf=jnp.ones((n,)))
    return replay.ReplayBuffer(data=data, insert_index=jnp.zeros((), jnp.int32),
                               size=jnp.asarray(n, jnp.int32))


def _ours(g: int, hvat_fraction: float):
    def fused(state, key, real_buf, hvat_buf):
        def body(st, k):
            k_s, k_u = jax.random.split(k)
            real, hv, valid = replay.sample_mixed(
                real_buf, hvat_buf if hvat_fraction > 0 else None, k_s, BATCH, hvat_fraction)
            return sac.update_step(st, real, hv, k_u, valid)

        state, m = jax.lax.scan(body, state, jax.random.split(key, g))
        return state, m["critic_loss"][-1]

    return jax.jit(fused)


# ---------------------------------------------------------------- peer: minimal SAC-v2
def _peer(g: int, lr: float = 3e-4, gamma: float = 0.99, tau: float = 0.005):
    hidden = (256, 256)
    actor = nets.TanhGaussianActor(action_size=ACT, hidden_sizes=hidden)
    critic = nets.TwinQNetwork(hidden_sizes=hidden)
    adam = optax.adam(lr)

    def init(key):
        ka, kc = jax.random.split(key)
        ap = actor.init(ka, jnp.zeros((1, OBS)))
        cp = critic.init(kc, jnp.zeros((1, OBS)), jnp.zeros((1, ACT)))
        la = jnp.zeros(())
        return dict(ap=ap, cp=cp, tp=cp, la=la, aos=adam.init(ap), cos=adam.init(cp),
                    los=adam.init(la))

    def step(s, b, key):
        k1, k2 = jax.random.split(key)
        alpha = jnp.exp(s["la"])

        def critic_loss(cp):
            m, ls = actor.apply(s["ap"], b.next_obs)
            a2, lp2 = sample_tanh_gaussian(m, ls, k1)
            qn = jnp.min(critic.apply(s["tp"], b.next_obs, a2), -1) - alpha * lp2
            y = jax.lax.stop_gradient(b.reward + gamma * (1 - b.terminated) * qn)
            return jnp.mean(jnp.sum((critic.apply(cp, b.obs, b.action) - y[:, None]) ** 2, -1))

        def actor_loss(ap):
            m, ls = actor.apply(ap, b.obs)
            a, lp = sample_tanh_gaussian(m, ls, k2)
            return jnp.mean(alpha * lp - jnp.min(critic.apply(s["cp"], b.obs, a), -1)), lp

        lc, gc = jax.value_and_grad(critic_loss)(s["cp"])
        (la_, lp), ga = jax.value_and_grad(actor_loss, has_aux=True)(s["ap"])
        gl = jax.grad(lambda la: -jnp.mean(jnp.exp(la) * jax.lax.stop_gradient(lp - ACT)))(s["la"])
        uc, cos = adam.update(gc, s["cos"])
        ua, aos = adam.update(ga, s["aos"])
        ul, los = adam.update(gl, s["los"])
        cp = optax.apply_updates(s["cp"], uc)
        return dict(ap=optax.apply_updates(s["ap"], ua), cp=cp,
                    tp=optax.incremental_update(cp, s["tp"], tau),
                    la=optax.apply_updates(s["la"], ul), aos=aos, cos=cos, los=los), lc

    def fused(s, key, buf):
        def body(st, k):
            k_s, k_u = jax.random.split(k)
            return step(st, replay.sample(buf, k_s, BATCH), k_u)

        s, lc = jax.lax.scan(body, s, jax.random.split(key, g))
        return s, lc[-1]

    return init, jax.jit(fused)


def run(quick: bool) -> list[dict]:
    on_gpu = jax.devices()[0].platform == "gpu"
    capacity = 50_000 if quick else 1_000_000
    g = 10 if quick else (1000 if on_gpu else 50)
    warmup, repeats = (1, 3) if quick else (2, 5)
    key = jax.random.PRNGKey(0)
    k_real, k_hvat, k_init, k_run = jax.random.split(key, 4)
    real_buf = _filled_buffer(k_real, capacity)
    hvat_buf = _filled_buffer(k_hvat, min(capacity, 200_000))

    peer_init, peer_fn = _peer(g)
    ps = peer_init(k_init)
    t_peer = time_fn(lambda: peer_fn(ps, k_run, real_buf), warmup=warmup, repeats=repeats)
    peer_thr = g / t_peer["median_s"]

    state = sac.init(k_init, SACConfig(), OBS, ACT)
    rows = [row("sac update minimal SAC-v2 (peer)", f"B{BATCH} 256x256 G{g}", t_peer["median_s"],
                peer_thr, "updates/s", batch=BATCH, updates_per_call=g, capacity=capacity)]
    for name, frac in (("plain", 0.0), ("hvat 0.25", 0.25)):
        fn = _ours(g, frac)
        t = time_fn(lambda fn=fn: fn(state, k_run, real_buf, hvat_buf), warmup=warmup,
                    repeats=repeats)
        rows.append(row(f"sac update ({name})", f"B{BATCH} 256x256 G{g}", t["median_s"],
                        g / t["median_s"], "updates/s", peer="minimal SAC-v2 (no V net)",
                        peer_throughput=peer_thr, batch=BATCH, updates_per_call=g,
                        capacity=capacity))
    return rows


if __name__ == "__main__":
    for r in run(quick=True):
        print(r)
