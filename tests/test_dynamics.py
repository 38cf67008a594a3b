"""Tests of dexjax.dynamics (GAN-trained ensemble) and the polar layers of dexjax.nets.

Tiny sizes (hidden 32, batch 64) on a synthetic linear system ``s' = A s + B a``; the trained
state is shared by a module-scoped fixture so it compiles and trains once.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dexjax import dynamics as dyn
from dexjax.config import DynamicsConfig
from dexjax.dynamics import gan
from dexjax.nets import POLAR_INIT_STDDEV, PolarBlock, PolarNet, fold_polar_net
from dexjax.types import Transition

N, M = 4, 2
CFG = DynamicsConfig(hidden_size=32, polar_channels=8, batch_size=64, learning_rate=1e-3)
A_MAT = jnp.array([[0.95, 0.05, 0.0, 0.0], [0.0, 0.9, 0.1, 0.0],
                   [0.0, 0.0, 0.95, 0.05], [0.05, 0.0, 0.0, 0.9]])
B_MAT = jnp.array([[0.1, 0.0], [0.0, 0.1], [0.05, 0.05], [0.1, -0.1]])


def true_step(s, a):
    return A_MAT @ s + B_MAT @ a


def make_batch(key, size=256, scale=1.0):
    ks, ka = jax.random.split(key)
    s = scale * jax.random.normal(ks, (size, N))
    a = jax.random.uniform(ka, (size, M), minval=-1.0, maxval=1.0)
    z = jnp.zeros(size)
    return Transition(obs=s, action=a, reward=z, next_obs=s, terminated=z, truncated=z, s=s,
                      next_s=jax.vmap(true_step)(s, a), goal=jnp.zeros((size, 1)), conf=z + 1)


@pytest.fixture(scope="module")
def data():
    return make_batch(jax.random.key(0), 1024)


@pytest.fixture(scope="module")
def trained(data):
    """400 updates, scanned, on the linear system."""
    state = dyn.init(jax.random.key(1), CFG, N, M)

    @jax.jit
    def train(state, key):
        def body(st, k):
            st, m = dyn.update(st, data, k)
            return st, m["reg_loss"]
        return jax.lax.scan(body, state, jax.random.split(key, 400))

    return train(state, jax.random.key(2))


def test_polar_block_shapes_and_init():
    x = jnp.ones((5, 7))
    blk = PolarBlock(channels=16, hidden=8)
    p = blk.init(jax.random.key(0), x)
    assert blk.apply(p, x).shape == (5, 8)
    assert p["params"]["conv"]["kernel"].shape == (1, 16)
    big = PolarBlock(channels=4096, hidden=1).init(jax.random.key(1), x)
    # literal reading of Section 2.1: variance sqrt(1/8)
    assert abs(float(jnp.var(big["params"]["conv"]["kernel"])) - math.sqrt(1 / 8)) < 0.03
    assert abs(POLAR_INIT_STDDEV**2 - math.sqrt(1 / 8)) < 1e-12
    net = PolarNet(out_size=3, hidden=8, channels=4)
    assert net.apply(net.init(jax.random.key(2), x), x).shape == (5, 3)


def _polar_block_unfolded(p, x):
    """Oracle: the block as Section 2.1 describes it, conv features then Dense + ReLU."""
    feat = x[..., None] * p["conv"]["kernel"][0] + p["conv"]["bias"]        # [..., d, C]
    flat = feat.reshape(*x.shape[:-1], -1)                                   # [..., d C]
    return jax.nn.relu(flat @ p["dense"]["kernel"] + p["dense"]["bias"])


def test_polar_block_folded_equals_conv_then_dense():
    x = jax.random.normal(jax.random.key(0), (6, 7))
    blk = PolarBlock(channels=16, hidden=8)
    p = blk.init(jax.random.key(1), x)
    np.testing.assert_allclose(blk.apply(p, x), _polar_block_unfolded(p["params"], x),
                               rtol=1e-5, atol=1e-6)
    # Same function of the same parameters -> the same gradients (training is unchanged).
    loss_f = lambda q: jnp.sum(blk.apply(q, x) ** 2)  # noqa: E731
    loss_u = lambda q: jnp.sum(_polar_block_unfolded(q["params"], x) ** 2)  # noqa: E731
    for a, b in zip(jax.tree.leaves(jax.grad(loss_f)(p)), jax.tree.leaves(jax.grad(loss_u)(p))):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    # The parameters are those of an nn.Dense pair: same tree, shapes and initial values.
    import flax.linen as nn

    class DensePair(nn.Module):
        @nn.compact
        def __call__(self, x):
            init = nn.initializers.normal(stddev=POLAR_INIT_STDDEV)
            f = nn.Dense(16, kernel_init=init, name="conv")(x[..., None])
            return nn.Dense(8, name="dense")(f.reshape(*x.shape[:-1], -1))

    ref = DensePair().init(jax.random.key(1), x)
    assert jax.tree.structure(ref) == jax.tree.structure(p)
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(p)):
        np.testing.assert_array_equal(a, b)


def test_fold_keeps_every_prediction(trained, data):
    net = PolarNet(out_size=3, hidden=8, channels=4)
    x = jax.random.normal(jax.random.key(3), (5, 7))
    q = net.init(jax.random.key(4), x)
    fnet, fq = fold_polar_net(net, q)
    np.testing.assert_allclose(fnet.apply(fq, x), net.apply(q, x), rtol=1e-5, atol=1e-6)
    p = trained[0].params
    f = dyn.fold(p)
    assert dyn.fold(f) is f
    s, a = data.s[:32], data.action[:32]
    for fn in (dyn.predict, dyn.predict_members, dyn.uncertainty, dyn.confidence):
        np.testing.assert_allclose(jax.vmap(lambda s_, a_: fn(f, s_, a_))(s, a),
                                   jax.vmap(lambda s_, a_: fn(p, s_, a_))(s, a),
                                   rtol=1e-4, atol=1e-6)
    # Jacobians (what the planner linearises) agree too.
    jf = jax.jacfwd(dyn.predict, argnums=(1, 2))(f, s[0], a[0])
    jp = jax.jacfwd(dyn.predict, argnums=(1, 2))(p, s[0], a[0])
    for a_, b_ in zip(jf, jp):
        np.testing.assert_allclose(a_, b_, rtol=1e-4, atol=1e-6)


def test_init_update_predict_shapes_finite(data):
    state = dyn.init(jax.random.key(0), CFG, N, M)
    for leaf in jax.tree.leaves(state.params.gen) + jax.tree.leaves(state.disc):
        assert leaf.shape[0] == CFG.ensemble_size
    state, metrics = dyn.update(state, data, jax.random.key(1))
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert int(state.step) == 1
    p, s, a = state.params, data.s[0], data.action[0]
    assert dyn.predict(p, s, a).shape == (N,)
    assert dyn.predict_members(p, s, a).shape == (CFG.ensemble_size, N)
    assert dyn.uncertainty(p, s, a).shape == ()
    c = dyn.confidence(p, s, a)
    assert c.shape == () and 0.0 <= float(c) <= 1.0
    S = jnp.zeros((3, 6, N))
    A = jnp.zeros((3, 5, M))
    assert dyn.short_span_errors(p, S, A).shape == (3,)
    assert dyn.long_span_errors(p, S, A).shape == (3,)


def test_conditional_discriminator_runs(data):
    cfg = dataclasses.replace(CFG, conditional_discriminator=True)
    state = dyn.init(jax.random.key(0), cfg, N, M)
    state, metrics = dyn.update(state, data, jax.random.key(1))
    assert all(np.isfinite(float(v)) for v in metrics.values())


def test_no_retrace_and_determinism(data):
    state = dyn.init(jax.random.key(0), CFG, N, M)
    s1, _ = dyn.update(state, data, jax.random.key(1))
    n_traces = gan.trace_count()
    s2, _ = dyn.update(s1, data, jax.random.key(2))
    s2b, _ = dyn.update(s1, data, jax.random.key(2))
    assert gan.trace_count() == n_traces
    for x, y in zip(jax.tree.leaves(s2), jax.tree.leaves(s2b)):
        np.testing.assert_array_equal(x, y)


def test_single_equals_vmapped(data):
    state = dyn.init(jax.random.key(0), CFG, N, M)
    state, _ = dyn.update(state, data, jax.random.key(1))
    p = state.params
    batched = jax.vmap(dyn.predict, in_axes=(None, 0, 0))(p, data.s[:4], data.action[:4])
    for i in range(4):
        np.testing.assert_allclose(batched[i], dyn.predict(p, data.s[i], data.action[i]),
                                   rtol=1e-5, atol=1e-6)
    # The vmapped ensemble update == each member stepped on its own with its own key.
    key = jax.random.key(3)
    new, _ = dyn.update(state, data, key)
    norm = p.norm.update(jnp.concatenate([data.s, data.action], -1), data.next_s - data.s)
    keys = jax.random.split(key, CFG.ensemble_size)
    sel = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    for i in range(CFG.ensemble_size):
        g, d, _, _, _ = gan._member_step(state, norm, (data.s, data.action, data.next_s),
                                         sel(p.gen, i), sel(state.disc, i),
                                         sel(state.gen_opt, i), sel(state.disc_opt, i), keys[i])
        for x, y in zip(jax.tree.leaves(g), jax.tree.leaves(sel(new.params.gen, i))):
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)
        for x, y in zip(jax.tree.leaves(d), jax.tree.leaves(sel(new.disc, i))):
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)


def test_hand_computed_losses():
    # D = sigmoid(logit): logit 0 -> 1/2, logit ln 3 -> 3/4.
    l3 = math.log(3.0)
    logit_fake = jnp.array([0.0, l3])   # D(fake) = [1/2, 3/4]
    logit_real = jnp.array([l3, 0.0])   # D(real) = [3/4, 1/2]
    dn_true = jnp.array([[1.0, 0.0], [0.0, 2.0]])
    dn_pred = jnp.zeros((2, 2))
    # reg = mean of squared errors = (1 + 0 + 0 + 4) / 4 = 1.25
    # adv = mean log(1 - D(fake)) = (ln 1/2 + ln 1/4) / 2 = -1.5 ln 2 = -1.039721
    # L_Dyn = 0.4 * (-1.039721) + 0.6 * 1.25 = -0.415888 + 0.75 = 0.334112
    g = dyn.generator_objective(logit_fake, dn_pred, dn_true, 0.4)
    np.testing.assert_allclose(g, 0.4 * (-1.5 * math.log(2)) + 0.6 * 1.25, rtol=1e-6)
    np.testing.assert_allclose(g, 0.334112, rtol=1e-5)
    # L_Disc = -mean[log D(real) + log(1 - D(fake))]
    #        = -[(ln 3/4 + ln 1/2) + (ln 1/2 + ln 1/4)] / 2 = (0.980829 + 2.079442) / 2 = 1.530135
    d = dyn.discriminator_objective(logit_real, logit_fake)
    np.testing.assert_allclose(d, 1.530135, rtol=1e-5)
    # chi = 0: exactly the regression term
    np.testing.assert_allclose(dyn.generator_objective(logit_fake, dn_pred, dn_true, 0.0), 1.25)


def _gen_loss_setup(chi, data):
    cfg = dataclasses.replace(CFG, chi=chi)
    state = dyn.init(jax.random.key(0), cfg, N, M)
    p = state.params
    norm = p.norm.update(jnp.concatenate([data.s, data.action], -1), data.next_s - data.s)
    gen0 = jax.tree.map(lambda x: x[0], p.gen)
    disc0 = jax.tree.map(lambda x: x[0], state.disc)
    batch = (data.s[:32], data.action[:32], data.next_s[:32])
    loss = lambda g, d: gan.generator_loss(g, d, batch, norm, p.gen_def, state.disc_def,  # noqa
                                           cfg)[0]
    reg = lambda g: gan.generator_loss(g, disc0, batch, norm, p.gen_def, state.disc_def,  # noqa
                                       dataclasses.replace(cfg, chi=0.0))[1]["reg_loss"]
    return loss, reg, gen0, disc0, norm, p, batch


def test_chi_zero_is_pure_regression(data):
    loss, reg, gen0, disc0, norm, p, (s, a, s1) = _gen_loss_setup(0.0, data)
    dn_pred = jax.vmap(lambda s_, a_: p.gen_def.apply(
        gen0, (jnp.concatenate([s_, a_]) - norm.in_mean) / norm.in_std))(s, a)
    mse = jnp.mean(((s1 - s - norm.out_mean) / norm.out_std - dn_pred) ** 2)
    np.testing.assert_allclose(loss(gen0, disc0), mse, rtol=1e-5)
    # no dependence on the discriminator at all
    g_disc = jax.grad(loss, argnums=1)(gen0, disc0)
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree.leaves(g_disc))


def test_gradient_through_discriminator_only_when_chi_positive(data):
    for chi in (0.0, 0.4):
        loss, reg, gen0, disc0, *_ = _gen_loss_setup(chi, data)
        g_full = jax.grad(loss)(gen0, disc0)
        g_reg = jax.grad(reg)(gen0)
        # the part of the generator gradient that is not (1 - chi) * regression gradient
        diff = max(float(jnp.max(jnp.abs(x - (1 - chi) * y)))
                   for x, y in zip(jax.tree.leaves(g_full), jax.tree.leaves(g_reg)))
        g_disc = max(float(jnp.max(jnp.abs(x)))
                     for x in jax.tree.leaves(jax.grad(loss, argnums=1)(gen0, disc0)))
        if chi == 0.0:
            assert diff < 1e-7 and g_disc == 0.0
        else:
            assert diff > 1e-5 and g_disc > 1e-6


def test_learns_linear_system(trained):
    state, reg_losses = trained
    assert float(reg_losses[-1]) < 0.1 * float(reg_losses[0])
    test = make_batch(jax.random.key(10), 256)
    pred = jax.vmap(dyn.predict, in_axes=(None, 0, 0))(state.params, test.s, test.action)
    err = float(jnp.mean(jnp.abs(pred - test.next_s)))
    ds = float(jnp.mean(jnp.abs(test.next_s - test.s)))
    assert err < 0.15 * ds, (err, ds)   # one-step error small against the size of Δs


def test_span_errors_exact_and_offset_model():
    S = [jax.random.normal(jax.random.key(0), (N,))]
    A = jax.random.uniform(jax.random.key(1), (7, M), minval=-1, maxval=1)
    for a in A:
        S.append(true_step(S[-1], a))
    S = jnp.stack(S)
    assert float(dyn.long_span_error_fn(true_step, S, A)) < 1e-5
    assert float(dyn.short_span_error_fn(true_step, S, A)) < 1e-5
    # constant-offset model c on top of the true step, identity dynamics: one-step errors are
    # c each (sum T c); open loop the offset accumulates, i c at step i (sum c T (T+1) / 2).
    c, T = 0.01, 7
    S_id = jnp.zeros((T + 1, N))
    off = lambda s, a: s + c  # noqa: E731
    np.testing.assert_allclose(dyn.short_span_error_fn(off, S_id, A), c * T, rtol=1e-5)
    np.testing.assert_allclose(dyn.long_span_error_fn(off, S_id, A), c * T * (T + 1) / 2,
                               rtol=1e-5)


def test_members_differ_and_uncertainty_off_distribution(trained):
    state, _ = trained
    p = state.params
    test = make_batch(jax.random.key(11), 128)
    members = jax.vmap(dyn.predict_members, in_axes=(None, 0, 0))(p, test.s, test.action)
    assert float(jnp.max(jnp.abs(members[:, 0] - members[:, 1]))) > 1e-4
    u_on = jax.vmap(dyn.uncertainty, in_axes=(None, 0, 0))(p, test.s, test.action)
    off = make_batch(jax.random.key(11), 128, scale=10.0)
    u_off = jax.vmap(dyn.uncertainty, in_axes=(None, 0, 0))(p, off.s, off.action)
    assert float(jnp.mean(u_off)) > 3.0 * float(jnp.mean(u_on))
    c_on = jax.vmap(dyn.confidence, in_axes=(None, 0, 0))(p, test.s, test.action)
    c_off = jax.vmap(dyn.confidence, in_axes=(None, 0, 0))(p, off.s, off.action)
    assert float(jnp.mean(c_off)) < float(jnp.mean(c_on))
    assert float(p.u_ref) > 0.0
    np.testing.assert_allclose(dyn.confidence_from_uncertainty(jnp.array(2.0), 1.0), 0.5)
    np.testing.assert_allclose(dyn.confidence_from_uncertainty(jnp.array(0.5), 1.0), 1.0)


def test_jacobian_matches_finite_differences(trained):
    state, _ = trained
    p = state.params
    s = jnp.array([0.3, -0.2, 0.5, 0.1])
    a = jnp.array([0.2, -0.4])
    js, ja = jax.jacfwd(dyn.predict, argnums=(1, 2))(p, s, a)
    assert js.shape == (N, N) and ja.shape == (N, M)
    eps = 1e-2

    def fd(f, x):
        cols = [(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in jnp.eye(x.shape[0])]
        return jnp.stack(cols, -1)

    fd_s = fd(lambda x: dyn.predict(p, x, a), s)
    fd_a = fd(lambda x: dyn.predict(p, s, x), a)
    np.testing.assert_allclose(js, fd_s, atol=2e-2)
    np.testing.assert_allclose(ja, fd_a, atol=2e-2)
    # and the learnt Jacobian is close to the true (A, B)
    np.testing.assert_allclose(js, A_MAT, atol=0.15)


@pytest.mark.slow
def test_fig9_experiment_tiny(tmp_path):
    root = pathlib.Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "experiments" / "fig9_dynamics.py"),
                          "--tiny", "--out", str(tmp_path)], cwd=root, capture_output=True,
                         text=True, timeout=1800)
    assert out.returncode == 0, out.stderr[-3000:]
    for name in ("fig9.png", "fig9.csv", "summary.md"):
        assert (tmp_path / name).exists()


HINGE = (1, 2, 3, 0.2)  # state [x, cos θ, sin θ, v]: θ turns by 0.2 v a step


def hinge_step(s, a):
    """A damped hinge pushed by a0 plus a linear x, semi-implicit like MuJoCo: θ turns by the
    NEW velocity, so the prior θ + 0.2 v is off by 0.2 (v' - v) and the net must learn that."""
    v = 0.95 * s[3] + 0.3 * a[0]
    th = jnp.arctan2(s[2], s[1]) + 0.2 * v
    return jnp.stack([0.9 * s[0] + 0.1 * a[1], jnp.cos(th), jnp.sin(th), v])


def hinge_batch(key, size):
    k_th, k_v, k_x, k_a = jax.random.split(key, 4)
    th = jax.random.uniform(k_th, (size,), minval=-jnp.pi, maxval=jnp.pi)
    s = jnp.stack([jax.random.normal(k_x, (size,)), jnp.cos(th), jnp.sin(th),
                   jax.random.normal(k_v, (size,))], -1)
    a = jax.random.uniform(k_a, (size, M), minval=-1.0, maxval=1.0)
    z = jnp.zeros(size)
    return Transition(obs=s, action=a, reward=z, next_obs=s, terminated=z, truncated=z, s=s,
                      next_s=jax.vmap(hinge_step)(s, a), goal=jnp.zeros((size, 1)), conf=z + 1)


def test_angle_prior_encode_decode_round_trip():
    # decode(encode(s, s1)) = s1 for any hinge angles (wrapping across ±π included); a free
    # spin θ' = θ + k v encodes to 0 in the hinge's angle entries; without the prior the
    # target is eq. 2's plain Δs.
    b = hinge_batch(jax.random.key(3), 64)
    th1 = jnp.arange(64.0)  # every angle, wrapped
    s1 = b.next_s.at[:, 1:3].set(jnp.stack([jnp.cos(th1), jnp.sin(th1)], -1))
    y = dyn.encode_delta(HINGE, b.s, s1)
    np.testing.assert_allclose(dyn.decode_delta(HINGE, b.s, y), s1, atol=1e-5)
    np.testing.assert_array_equal(dyn.encode_delta(None, b.s, s1), s1 - b.s)
    np.testing.assert_allclose(dyn.decode_delta(None, b.s, s1 - b.s), s1, atol=1e-6)
    th = jnp.arctan2(b.s[:, 2], b.s[:, 1]) + 0.2 * b.s[:, 3]
    free = b.s.at[:, 1].set(jnp.cos(th)).at[:, 2].set(jnp.sin(th))  # constant velocity
    y = dyn.encode_delta(HINGE, b.s, free)
    np.testing.assert_allclose(y[:, 1:], 0.0, atol=1e-5)
    y = dyn.encode_delta(HINGE, b.s, b.next_s)  # the residual is 0.2 (v' - v)
    np.testing.assert_allclose(y[:, 1], 0.2 * (b.next_s[:, 3] - b.s[:, 3]), atol=1e-5)


def test_angle_prior_learns_the_hinge_better():
    # The same ensemble, updates and data: with the prior the hinge's next (cos, sin) stay on
    # the unit circle and their one-step error is well below the plain model's.
    train, test = hinge_batch(jax.random.key(4), 2048), hinge_batch(jax.random.key(5), 512)

    def fit(angle):
        state = dyn.init(jax.random.key(1), CFG, N, M, angle)

        @jax.jit
        def run(state, key):
            return jax.lax.scan(lambda st, k: (dyn.update(st, train, k)[0], None), state,
                                jax.random.split(key, 400))[0]

        p = run(state, jax.random.key(2)).params
        pred = jax.vmap(dyn.predict, in_axes=(None, 0, 0))(p, test.s, test.action)
        return pred, float(jnp.abs(pred - test.next_s)[:, 1:3].mean())

    pred, err_prior = fit(HINGE)
    _, err_plain = fit(None)
    np.testing.assert_allclose(jnp.linalg.norm(pred[:, 1:3], axis=-1), 1.0, atol=1e-5)
    assert err_prior < 0.5 * err_plain, (err_prior, err_plain)
    with pytest.raises(ValueError, match="angle_prior"):
        from dexjax.config import Config

        Config().replace(**{"dynamics.angle_prior": True, "env.task": "reach"}).validate()


def _hinge_windows(key, size, k):
    """``size`` windows of ``k`` consecutive hinge_step transitions: ``(s, a, s1)`` each
    ``[size, k, ...]``."""
    b = hinge_batch(key, size)
    acts = jax.random.uniform(jax.random.fold_in(key, 1), (size, k, M), minval=-1.0, maxval=1.0)

    def roll(s, a):
        s1 = jax.vmap(hinge_step)(s, a)
        return s1, (s, s1)

    _, (s, s1) = jax.lax.scan(roll, b.s, jnp.swapaxes(acts, 0, 1))
    return jnp.swapaxes(s, 0, 1), acts, jnp.swapaxes(s1, 0, 1)


@pytest.mark.parametrize("angle", [None, HINGE])
def test_rollout_regression_equals_a_hand_rollout(angle):
    # The multi-step term is, for every window, the member's own open-loop rollout
    # ŝ_{k+1} = decode(ŝ_k, Dyn(ŝ_k, a_k)) scored per step of drift, (error / (k+1))², masked;
    # its value AND its gradient (through ŝ, not only the last step) equal a plain Python
    # loop's; a broken window's NaN target never leaks; K = 1 is eq. 3's one-step term.
    K, B = 3, 16
    s, a, s1 = _hinge_windows(jax.random.key(7), B, K)
    valid = jnp.ones((B, K)).at[0, 2].set(0.0).at[1, 1:].set(0.0)
    s1_bad = s1.at[0, 2].set(jnp.nan)  # garbage where a window is broken never leaks
    state = dyn.init(jax.random.key(0), CFG, N, M, angle)
    p = state.params
    norm = p.norm.update(jnp.concatenate([s[:, 0], a[:, 0]], -1),
                         dyn.encode_delta(angle, s[:, 0], s1[:, 0]))
    gen0 = jax.tree.map(lambda x: x[0], p.gen)

    def hand(g):
        total, count, s_hat = 0.0, 0.0, s[:, 0]
        for k in range(K):
            dn = p.gen_def.apply(g, (jnp.concatenate([s_hat, a[:, k]], -1) - norm.in_mean)
                                 / norm.in_std)
            target = (dyn.encode_delta(angle, s_hat, s1[:, k]) - norm.out_mean) / norm.out_std
            err = jnp.mean((target - dn) ** 2, -1) / (k + 1) ** 2
            total += jnp.sum(jnp.where(valid[:, k] > 0, err, 0.0))
            count += jnp.sum(valid[:, k])
            s_hat = dyn.decode_delta(angle, s_hat, dn * norm.out_std + norm.out_mean)
        return total / count

    ours = lambda g: gan.rollout_regression(g, norm, p.gen_def, s[:, 0], a,  # noqa: E731
                                            s1_bad, valid, angle)
    v, g = jax.value_and_grad(ours)(gen0)
    v_hand, g_hand = jax.value_and_grad(hand)(gen0)
    assert np.isfinite(float(v)) and all(np.isfinite(x).all() for x in jax.tree.leaves(g))
    np.testing.assert_allclose(v, v_hand, rtol=1e-5)
    for x, y in zip(jax.tree.leaves(g), jax.tree.leaves(g_hand)):
        np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-7)
    # Cutting the gradient through ŝ changes it: the term trains the drift, not only steps.
    def detached(g_):
        def step(s_hat, xs):
            ak, s1k = xs
            s_hat = jax.lax.stop_gradient(s_hat)
            dn = p.gen_def.apply(g_, (jnp.concatenate([s_hat, ak], -1) - norm.in_mean)
                                 / norm.in_std)
            t = (dyn.encode_delta(angle, s_hat, s1k) - norm.out_mean) / norm.out_std
            return dyn.decode_delta(angle, s_hat, dn * norm.out_std + norm.out_mean), (t - dn)
        _, e = jax.lax.scan(step, s[:, 0], (jnp.swapaxes(a, 0, 1), jnp.swapaxes(s1, 0, 1)))
        e = jnp.mean(e ** 2, -1) / (jnp.arange(1.0, K + 1)[:, None] ** 2)
        return jnp.sum(jnp.where(valid.T > 0, e, 0.0)) / jnp.sum(valid)
    g_det = jax.grad(detached)(gen0)
    assert max(float(jnp.max(jnp.abs(x - y))) for x, y in
               zip(jax.tree.leaves(g), jax.tree.leaves(g_det))) > 1e-4
    # K = 1 windows: the one-step loss exactly (value, with the adversarial term, chi = 0.4)
    disc0 = jax.tree.map(lambda x: x[0], state.disc)
    one = gan.generator_loss(gen0, disc0, (s[:, 0], a[:, 0], s1[:, 0]), norm, p.gen_def,
                             state.disc_def, CFG, angle)
    win = gan.generator_loss(gen0, disc0, (s[:, :1], a[:, :1], s1[:, :1], jnp.ones((B, 1))),
                             norm, p.gen_def, state.disc_def, CFG, angle)
    np.testing.assert_allclose(win[0], one[0], rtol=1e-6)
    np.testing.assert_allclose(win[1]["rollout_loss"], one[1]["reg_loss"], rtol=1e-6)
    np.testing.assert_array_equal(win[1]["s_hat"], one[1]["s_hat"])


def test_rollout_update_takes_windows_and_rejects_rows():
    # rollout_steps = K: update trains on [B, K] windows (finite metrics, the parameters move,
    # deterministic) and names the mismatch when given rows, or a one-step model windows.
    K, B = 3, 64
    s, a, s1 = _hinge_windows(jax.random.key(8), B, K)
    z = jnp.zeros((B, K))
    win = Transition(obs=s, action=a, reward=z, next_obs=s, terminated=z, truncated=z, s=s,
                     next_s=s1, goal=z, conf=z)
    cfg = dataclasses.replace(CFG, rollout_steps=K)
    state = dyn.init(jax.random.key(0), cfg, N, M, HINGE)
    new, m = dyn.update(state, win, jax.random.key(1), jnp.ones((B, K)))
    again, _ = dyn.update(state, win, jax.random.key(1), jnp.ones((B, K)))
    assert all(np.isfinite(float(v)) for v in m.values())
    assert float(m["rollout_loss"]) != float(m["reg_loss"])
    for x, y in zip(jax.tree.leaves(new), jax.tree.leaves(again)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(jax.tree.leaves(new.params.gen)[0]),
                              np.asarray(jax.tree.leaves(state.params.gen)[0]))
    rows = jax.tree.map(lambda x: x[:, 0], win)
    with pytest.raises(ValueError, match=r"rollout_steps=3 takes windows s \[B, 3, n\]"):
        dyn.update(state, rows, jax.random.key(1))
    with pytest.raises(ValueError, match="rollout_steps=3"):
        dyn.update(state, win, jax.random.key(1))  # no mask
    one = dyn.init(jax.random.key(0), CFG, N, M)
    with pytest.raises(ValueError, match="rollout_steps=1 takes rows"):
        dyn.update(one, win, jax.random.key(1), jnp.ones((B, K)))
    from dexjax.config import Config

    with pytest.raises(ValueError, match="dynamics.rollout_steps"):
        Config().replace(**{"dynamics.rollout_steps": 0}).validate()
    with pytest.raises(ValueError, match="one window of every env"):
        Config().replace(**{"dynamics.rollout_steps": 10, "train.num_envs": 64,
                            "replay.capacity": 512, "sac.batch_size": 256,
                            "dynamics.batch_size": 256}).validate()


def test_turn_weight_is_a_weighted_eq3_mean():
    # turn_weights: w where the hinge turns by more than the threshold (wrapped), 1 elsewhere,
    # None at w = 1 or without a hinge; the one-step and the multi-step regression become the
    # hand-computed weighted means; w = 1 is eq. 3 exactly; bad settings are rejected.
    K, B, thr, w = 3, 32, 0.1, 4.0
    s, a, s1 = _hinge_windows(jax.random.key(11), B, K)
    cfg = dataclasses.replace(CFG, chi=0.0, turn_weight=w, turn_threshold=thr)
    th0 = np.arctan2(np.asarray(s[..., 2]), np.asarray(s[..., 1]))
    th1 = np.arctan2(np.asarray(s1[..., 2]), np.asarray(s1[..., 1]))
    turned = np.abs(np.angle(np.exp(1j * (th1 - th0))))
    want = np.where(turned > thr, w, 1.0)
    assert 0 < (want == w).mean() < 1  # both kinds of rows present
    np.testing.assert_array_equal(gan.turn_weights(HINGE, cfg, s, s1), want)
    # "kick": the turn beyond the constant-velocity step (the angle prior's target), here
    # 0.2 (v' - v) by construction of hinge_step
    kick = np.abs(np.angle(np.exp(1j * (th1 - th0))) - 0.2 * np.asarray(s[..., 3]))
    np.testing.assert_allclose(kick, 0.2 * np.abs(np.asarray(s1[..., 3] - s[..., 3])),
                               atol=1e-5)
    want_kick = np.where(kick > thr / 4, w, 1.0)
    assert (want_kick != want).any() and 0 < (want_kick == w).mean() < 1
    kcfg = dataclasses.replace(cfg, turn_signal="kick", turn_threshold=thr / 4)
    np.testing.assert_array_equal(gan.turn_weights(HINGE, kcfg, s, s1), want_kick)
    assert gan.turn_weights(None, cfg, s, s1) is None
    assert gan.turn_weights(HINGE, dataclasses.replace(cfg, turn_weight=1.0), s, s1) is None

    state = dyn.init(jax.random.key(0), cfg, N, M, HINGE)
    p = state.params
    norm = p.norm.update(jnp.concatenate([s[:, 0], a[:, 0]], -1),
                         dyn.encode_delta(HINGE, s[:, 0], s1[:, 0]))
    gen0, disc0 = (jax.tree.map(lambda x: x[0], t) for t in (p.gen, state.disc))

    def row_err(s_, a_, s1_):
        dn = p.gen_def.apply(gen0, (jnp.concatenate([s_, a_], -1) - norm.in_mean) / norm.in_std)
        t = (dyn.encode_delta(HINGE, s_, s1_) - norm.out_mean) / norm.out_std
        return np.asarray(jnp.mean((t - dn) ** 2, -1))

    e0 = row_err(s[:, 0], a[:, 0], s1[:, 0])
    for c, expect in ((cfg, np.sum(want[:, 0] * e0) / np.sum(want[:, 0])),
                      (dataclasses.replace(cfg, turn_weight=1.0), e0.mean())):
        loss, aux = gan.generator_loss(gen0, disc0, (s[:, 0], a[:, 0], s1[:, 0]), norm,
                                       p.gen_def, state.disc_def, c, HINGE)
        np.testing.assert_allclose(loss, expect, rtol=1e-5)
        np.testing.assert_allclose(aux["reg_loss"], expect, rtol=1e-5)
    # windows: every (b, k) of the member's own rollout weighted by its real transition
    valid = jnp.ones((B, K)).at[0, 2].set(0.0)
    s_hat, total, count = s[:, 0], 0.0, 0.0
    for k in range(K):
        e = row_err(s_hat, a[:, k], s1[:, k]) / (k + 1) ** 2
        wk = want[:, k] * np.asarray(valid[:, k])
        total, count = total + np.sum(wk * e), count + np.sum(wk)
        dn = p.gen_def.apply(gen0, (jnp.concatenate([s_hat, a[:, k]], -1) - norm.in_mean)
                             / norm.in_std)
        s_hat = dyn.decode_delta(HINGE, s_hat, dn * norm.out_std + norm.out_mean)
    wcfg = dataclasses.replace(cfg, rollout_steps=K)
    _, aux = gan.generator_loss(gen0, disc0, (s, a, s1, valid), norm, p.gen_def,
                                state.disc_def, wcfg, HINGE)
    np.testing.assert_allclose(aux["rollout_loss"], total / count, rtol=1e-5)

    from dexjax.config import Config

    ptr = {"env.task": "pointer", "dynamics.angle_prior": True}
    Config().replace(**ptr, **{"dynamics.turn_weight": 4.0}).validate()
    with pytest.raises(ValueError, match="turn_weight .*needs dynamics.angle_prior"):
        Config().replace(**{"env.task": "pointer", "dynamics.turn_weight": 4.0}).validate()
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="dynamics.turn_weight must be > 0"):
            Config().replace(**ptr, **{"dynamics.turn_weight": bad}).validate()
    with pytest.raises(ValueError, match="dynamics.turn_signal"):
        Config().replace(**ptr, **{"dynamics.turn_signal": "spin"}).validate()
    with pytest.raises(ValueError, match="dynamics.turn_threshold"):
        Config().replace(**ptr, **{"dynamics.turn_threshold": -1e-3}).validate()


def test_turn_weight_schedule_holds_then_decays_linearly():
    # turn_weight_at: 16 until update 10, then linear to 1 over 30 updates, 1 after (hand
    # values); turn_weights follows it; dyn.update passes state.step to generator_loss, so a
    # state past the decay trains exactly as the constant w = 1 one and unlike itself at step 0.
    sched = dataclasses.replace(CFG, chi=0.0, turn_weight=16.0, turn_threshold=0.05,
                                turn_weight_final=1.0, turn_weight_decay_begin=10,
                                turn_weight_decay_steps=30)
    for step, want in ((0, 16.0), (10, 16.0), (16, 13.0), (25, 8.5), (40, 1.0), (99, 1.0)):
        np.testing.assert_allclose(gan.turn_weight_at(sched, jnp.int32(step)), want,
                                   rtol=1e-6)
    assert gan.turn_weight_at(sched) == 16.0  # no step: the initial weight
    assert gan.turn_weight_at(dataclasses.replace(CFG, turn_weight=4.0), 7) == 4.0
    up = dataclasses.replace(sched, turn_weight=1.0, turn_weight_final=9.0)  # ramps up too
    np.testing.assert_allclose(gan.turn_weight_at(up, 25), 5.0, rtol=1e-6)
    assert gan.turn_weights(HINGE, up, *_hinge_windows(jax.random.key(3), 4, 1)[::2]) \
        is not None  # w = 1 now but not throughout

    s, a, s1 = (x[:, 0] for x in _hinge_windows(jax.random.key(12), 64, 1))
    marked = np.asarray(gan.turn_weights(HINGE, sched, s, s1)) == 16.0
    assert 0 < marked.mean() < 1
    np.testing.assert_allclose(gan.turn_weights(HINGE, sched, s, s1, 25),
                               np.where(marked, 8.5, 1.0), rtol=1e-6)
    state = dyn.init(jax.random.key(0), sched, N, M, HINGE)
    data = Transition(obs=s, action=a, reward=s[:, 0], next_obs=s1, terminated=s[:, 0],
                      truncated=s[:, 0], s=s, next_s=s1, goal=s[:, :1], conf=s[:, 0])
    past = state.replace(step=jnp.int32(50))
    const1 = past.replace(cfg=dataclasses.replace(sched, turn_weight=1.0,
                                                  turn_weight_decay_begin=0,
                                                  turn_weight_decay_steps=0))
    key = jax.random.key(5)
    gen = lambda st: jax.tree.leaves(dyn.update(st, data, key)[0].params.gen)  # noqa: E731
    for x, y in zip(gen(past), gen(const1)):  # past the decay: eq. 3's plain mean
        np.testing.assert_array_equal(x, y)
    # the same state at step 0 (weight 16) trains differently: the update reads state.step
    assert any(not np.array_equal(x, y) for x, y in zip(gen(past), gen(state)))

    from dexjax.config import Config

    ptr = {"env.task": "pointer", "dynamics.angle_prior": True,
           "dynamics.turn_weight": 16.0}
    Config().replace(**ptr, **{"dynamics.turn_weight_decay_steps": 100,
                               "dynamics.turn_weight_decay_begin": 50}).validate()
    with pytest.raises(ValueError, match="need dynamics.turn_weight_decay_steps > 0"):
        Config().replace(**ptr, **{"dynamics.turn_weight_final": 2.0}).validate()
    with pytest.raises(ValueError, match="need dynamics.turn_weight_decay_steps > 0"):
        Config().replace(**ptr, **{"dynamics.turn_weight_decay_begin": 5}).validate()
    with pytest.raises(ValueError, match="decays nothing"):
        Config().replace(**ptr, **{"dynamics.turn_weight_decay_steps": 10,
                                   "dynamics.turn_weight_final": 16.0}).validate()
    with pytest.raises(ValueError, match="dynamics.turn_weight_final must be > 0"):
        Config().replace(**ptr, **{"dynamics.turn_weight_decay_steps": 10,
                                   "dynamics.turn_weight_final": 0.0}).validate()
    with pytest.raises(ValueError, match="dynamics.turn_weight_decay_steps must be >= 0"):
        Config().replace(**ptr, **{"dynamics.turn_weight_decay_steps": -1}).validate()
    with pytest.raises(ValueError, match="needs dynamics.angle_prior"):
        Config().replace(**{"env.task": "pointer", "dynamics.turn_weight_decay_steps": 10,
                            "dynamics.turn_weight_final": 4.0}).validate()
