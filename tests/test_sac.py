"""Improved SAC: hand-computed losses, confidence weighting, stop-gradient, tanh-Gaussian,
bootstrapping, jit, and a tiny learning run on a pure-JAX point mass."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dexjax.agents import sac
from dexjax.agents.sac import losses
from dexjax.agents.sac.networks import make_networks, sample_tanh_gaussian
from dexjax.config import Config, SACConfig
from dexjax.types import Transition

L = losses.LossBatch


def _zero(params):
    return jax.tree_util.tree_map(jnp.zeros_like, params)


def _set(params, path, value, head=None):
    """Returns params with the leaf at ``path`` (tuple of keys under 'params') set; ``head``:
    only that index of the leaf's leading axis (the twin critic's stacked heads)."""
    p = jax.tree_util.tree_map(lambda x: x, params)  # copy of the nested dicts
    node = p["params"]
    for k in path[:-1]:
        node = node[k]
    leaf = node[path[-1]]
    if head is None:
        node[path[-1]] = jnp.asarray(value, jnp.float32).reshape(leaf.shape)
    else:
        node[path[-1]] = leaf.at[head].set(jnp.asarray(value, jnp.float32).reshape(leaf.shape[1:]))
    return p


# Tiny networks: one hidden layer of 2 units, 1-D observation and action.
NETS = make_networks((2,), 1)
OBS1, ACT1 = jnp.zeros((1, 1)), jnp.zeros((1, 1))


def _const_critic(q1, q2):
    """Q1 = q1, Q2 = q2 everywhere: all weights 0, final biases q1, q2."""
    p = _zero(NETS.critic_init(jax.random.PRNGKey(0), OBS1, ACT1))
    p = _set(p, ("q", "dense_1", "bias"), [q1], head=0)
    return _set(p, ("q", "dense_1", "bias"), [q2], head=1)


def _linear_critic():
    """Q1(s, a) = a, Q2(s, a) = a + 1, so min Q = a.

    Input x = [obs, action]; hidden h0 = relu(0*obs + 1*a + 10) = a + 10 (a in [-1, 1]);
    Q1 = 1*h0 - 10 = a, Q2 = 1*h0 - 9 = a + 1.
    """
    p = _zero(NETS.critic_init(jax.random.PRNGKey(0), OBS1, ACT1))
    for head, b2 in ((0, -10.0), (1, -9.0)):
        p = _set(p, ("q", "dense_0", "kernel"), [[0.0, 0.0], [1.0, 0.0]], head=head)
        p = _set(p, ("q", "dense_0", "bias"), [10.0, 0.0], head=head)
        p = _set(p, ("q", "dense_1", "kernel"), [[1.0], [0.0]], head=head)
        p = _set(p, ("q", "dense_1", "bias"), [b2], head=head)
    return p


def _const_value(v):
    p = _zero(NETS.value_init(jax.random.PRNGKey(0), OBS1))
    return _set(p, ("v", "dense_1", "bias"), [v])


def _const_actor(mean, log_std):
    p = _zero(NETS.actor_init(jax.random.PRNGKey(0), OBS1))
    p = _set(p, ("mean", "bias"), [mean])
    return _set(p, ("log_std", "bias"), [log_std])


def _batch(reward, terminated, action=None, hvat=None, mask=None, weight=None):
    b = len(reward)
    f = lambda x, d: jnp.asarray(d if x is None else x, jnp.float32)  # noqa: E731
    return L(obs=jnp.zeros((b, 1)), action=f(action, np.zeros(b)).reshape(b, 1),
             reward=f(reward, 0), next_obs=jnp.zeros((b, 1)), terminated=f(terminated, 0),
             hvat=f(hvat, np.zeros(b)), mask=f(mask, np.ones(b)),
             critic_weight=f(weight, np.ones(b)))


def _ref_sample(key, b, mean, log_std):
    """numpy reference of the reparameterised tanh-Gaussian sample and its log-density."""
    eps = np.asarray(jax.random.normal(key, (b, 1)), np.float64)[:, 0]
    u = mean + math.exp(log_std) * eps
    logp = (-0.5 * eps ** 2 - log_std - 0.5 * math.log(2 * math.pi)
            - np.log(1 - np.tanh(u) ** 2))
    return np.tanh(u), logp


CRITIC_CTX = dict(networks=NETS, reward_scale=10.0, discount=0.9)


# ------------------------------------------------------------------ critic (eqs. 19, 20)
def test_critic_loss_hand_computed_and_bootstrapping():
    # Q1 = 1, Q2 = 2, V_target = 3, reward scale 10, discount 0.9.
    # row 0: r = 1, truncated (terminated 0) -> bootstraps: Q_hat = 10*1 + 0.9*3 = 12.7
    #        l0 = 1/2 (1 - 12.7)^2 + 1/2 (2 - 12.7)^2 = 68.445 + 57.245 = 125.69
    # row 1: r = -1, terminated -> no bootstrap: Q_hat = -10
    #        l1 = 1/2 (11)^2 + 1/2 (12)^2 = 60.5 + 72 = 132.5
    # loss = (125.69 + 132.5) / 2 = 129.095
    loss, aux = losses.critic_loss(_const_critic(1.0, 2.0), _batch([1.0, -1.0], [0.0, 1.0]),
                                   None, target_value_params=_const_value(3.0), **CRITIC_CTX)
    np.testing.assert_allclose(loss, 129.095, rtol=1e-5)
    np.testing.assert_allclose(aux["q_target"], (12.7 - 10.0) / 2, rtol=1e-5)


def test_hvat_critic_weighted_by_conf_hand_computed():
    # Same rows twice: rows 0-1 real, rows 2-3 HVAT with conf 0.5 and 0.
    # loss = (125.69 + 132.5 + 0.5 * 125.69 + 0 * 132.5) / 4 = 321.035 / 4 = 80.25875
    b = _batch([1.0, -1.0] * 2, [0.0, 1.0] * 2, hvat=[0, 0, 1, 1],
               weight=[1.0, 1.0, 0.5, 0.0])
    loss, _ = losses.critic_loss(_const_critic(1.0, 2.0), b, None,
                                 target_value_params=_const_value(3.0), **CRITIC_CTX)
    np.testing.assert_allclose(loss, 80.25875, rtol=1e-5)


def _transitions(key, n, conf=1.0, obs=3, act=2):
    ks = jax.random.split(key, 4)
    return Transition(obs=jax.random.normal(ks[0], (n, obs)),
                      action=jax.random.uniform(ks[1], (n, act), minval=-1, maxval=1),
                      reward=jax.random.normal(ks[2], (n,)),
                      next_obs=jax.random.normal(ks[3], (n, obs)),
                      terminated=(jnp.arange(n) % 3 == 0).astype(jnp.float32),
                      truncated=jnp.zeros((n,)), s=jnp.zeros((n, obs)),
                      next_s=jnp.zeros((n, obs)), goal=jnp.zeros((n, 1)),
                      conf=jnp.full((n,), conf))


@pytest.fixture(scope="module")
def small_state():
    cfg = SACConfig(hidden_sizes=(8, 8))
    st = sac.init(jax.random.PRNGKey(0), cfg, 3, 2)
    return sac.update_normalizer(st, jax.random.normal(jax.random.PRNGKey(9), (16, 3)))


def _critic(state, batch):
    nets = make_networks(state.cfg.hidden_sizes, state.action_size)
    return losses.critic_loss(state.critic_params, batch, None,
                              target_value_params=state.target_value_params, networks=nets,
                              reward_scale=10.0, discount=0.99)[0]


def test_conf_one_equals_plain_critic_loss(small_state):
    real = _transitions(jax.random.PRNGKey(1), 6)
    hvat = _transitions(jax.random.PRNGKey(2), 4, conf=1.0)
    both = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), real, hvat)
    with_hvat = _critic(small_state, sac.make_loss_batch(small_state, real, hvat, 1.0))
    plain = _critic(small_state, sac.make_loss_batch(small_state, both, None, 1.0))
    np.testing.assert_allclose(with_hvat, plain, rtol=1e-6)
    # Empty HVAT buffer (hvat_valid = 0): exactly the plain loss on the real rows.
    masked = _critic(small_state, sac.make_loss_batch(small_state, real, hvat, 0.0))
    real_only = _critic(small_state, sac.make_loss_batch(small_state, real, None, 1.0))
    np.testing.assert_allclose(masked, real_only, rtol=1e-6)


def test_conf_zero_gives_sample_zero_gradient(small_state):
    real = _transitions(jax.random.PRNGKey(1), 6)
    hvat = _transitions(jax.random.PRNGKey(2), 2, conf=1.0).replace(conf=jnp.array([1.0, 0.0]))
    batch = sac.make_loss_batch(small_state, real, hvat, 1.0)
    g_row = jax.grad(lambda a: _critic(small_state, batch._replace(action=a)))(batch.action)
    np.testing.assert_array_equal(g_row[-1], 0.0)  # the conf-0 row
    assert np.all(np.abs(g_row[-2]) > 0)  # the conf-1 row does pull
    # Changing the conf-0 row's data leaves the parameter gradient unchanged.
    nets = make_networks(small_state.cfg.hidden_sizes, 2)

    def pgrad(b):
        return jax.grad(lambda p: losses.critic_loss(
            p, b, None, target_value_params=small_state.target_value_params, networks=nets,
            reward_scale=10.0, discount=0.99)[0])(small_state.critic_params)

    other = batch._replace(reward=batch.reward.at[-1].set(1e3),
                           action=batch.action.at[-1].set(0.7))
    for x, y in zip(jax.tree_util.tree_leaves(pgrad(batch)),
                    jax.tree_util.tree_leaves(pgrad(other)), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)
    # Ablation: confidence weighting off ignores conf.
    off = small_state.replace(cfg=SACConfig(hidden_sizes=(8, 8), confidence_weighting=False))
    np.testing.assert_array_equal(sac.make_loss_batch(off, real, hvat, 1.0).critic_weight, 1.0)


def test_confidence_threshold_drops_rows_as_if_not_sampled(small_state):
    """Oracle: with threshold 0.5, a batch with HVAT confs [0.9, 0.2, 0.6] gives exactly the
    losses of the same batch without the 0.2 row (critic weighted by conf, value and policy
    plain), and ``hvat_kept`` = 2/3; threshold 0 (the default) keeps every row."""
    real = _transitions(jax.random.PRNGKey(1), 5)
    hvat = _transitions(jax.random.PRNGKey(2), 3).replace(conf=jnp.array([0.9, 0.2, 0.6]))
    kept = jax.tree_util.tree_map(lambda x: x[jnp.array([0, 2])], hvat)
    thr = small_state.replace(cfg=SACConfig(hidden_sizes=(8, 8), confidence_threshold=0.5))
    b_thr = sac.make_loss_batch(thr, real, hvat, 1.0)
    b_ref = sac.make_loss_batch(small_state, real, kept, 1.0)
    np.testing.assert_array_equal(b_thr.mask, [1, 1, 1, 1, 1, 1, 0, 1])
    np.testing.assert_allclose(b_thr.critic_weight, [1, 1, 1, 1, 1, 0.9, 0, 0.6], rtol=1e-6)
    np.testing.assert_allclose(_critic(thr, b_thr), _critic(small_state, b_ref), rtol=1e-6)
    key = jax.random.PRNGKey(3)
    step = jax.jit(sac.update_step)  # one compile each instead of hundreds of eager ops
    _, m_thr = step(thr, real, hvat, key)
    _, m_ref = step(small_state, real, kept, key)
    # The policy sample differs per row position, so compare what does not depend on it.
    np.testing.assert_allclose(m_thr["critic_loss"], m_ref["critic_loss"], rtol=1e-6)
    np.testing.assert_allclose(m_thr["hvat_kept"], 2 / 3, rtol=1e-6)
    np.testing.assert_allclose(m_ref["hvat_kept"], 1.0)
    # The policy loss gets no gradient through the dropped row's observation.
    nets = make_networks(thr.cfg.hidden_sizes, 2)
    g_obs = jax.grad(lambda o: losses.actor_loss(
        thr.actor_params, b_thr._replace(obs=o), key, critic_params=thr.critic_params,
        log_alpha=thr.log_alpha, networks=nets)[0])(b_thr.obs)
    np.testing.assert_array_equal(g_obs[6], 0.0)
    assert np.all(np.abs(g_obs[5]) > 0) and np.all(np.abs(g_obs[7]) > 0)
    np.testing.assert_array_equal(sac.make_loss_batch(small_state, real, hvat, 1.0).mask, 1.0)
    with pytest.raises(ValueError, match="sac.confidence_threshold"):
        Config(sac=SACConfig(confidence_threshold=1.5)).validate()


_STEP = jax.jit(sac.update_step)


def _step_metrics(state, with_hvat=True, **sac_fields):
    """Metrics of one jitted ``update_step`` from ``state`` under ``SACConfig(hidden_sizes=(8,
    8), **sac_fields)`` on fixed real [5] (+ HVAT [3]) rows and key."""
    real = _transitions(jax.random.PRNGKey(1), 5)
    hvat = _transitions(jax.random.PRNGKey(2), 3) if with_hvat else None
    cfg = SACConfig(hidden_sizes=(8, 8), **sac_fields)
    return _STEP(state.replace(cfg=cfg), real, hvat, jax.random.PRNGKey(3))[1]


def test_hvat_value_mix_reaches_the_update(small_state):
    """``sac.hvat_value_mix`` is the value target's weight on ``Q(s, a_hvat)`` in
    ``update_step`` (the formula itself: ``test_value_loss_hand_computed_real_and_hvat``):
    changing it changes only the value loss, and without HVAT rows it changes nothing."""
    m = {w: _step_metrics(small_state, hvat_value_mix=w) for w in (0.0, 0.5)}
    assert abs(float(m[0.0]["value_loss"]) - float(m[0.5]["value_loss"])) > 1e-6
    np.testing.assert_allclose(m[0.0]["critic_loss"], m[0.5]["critic_loss"], rtol=1e-6)
    np.testing.assert_allclose(m[0.0]["actor_loss"], m[0.5]["actor_loss"], rtol=1e-6)
    no_h = {w: _step_metrics(small_state, with_hvat=False, hvat_value_mix=w)["value_loss"]
            for w in (0.0, 0.5)}
    np.testing.assert_allclose(no_h[0.0], no_h[0.5], rtol=1e-6)
    with pytest.raises(ValueError, match="sac.hvat_value_mix"):
        Config(sac=SACConfig(hvat_value_mix=-0.1)).validate()


# ------------------------------------------------------------------ value (eq. 22) and actor
def test_value_loss_hand_computed_real_and_hvat():
    # min Q(s, a) = a (linear critic); V = 0.5; alpha = 1; actor N(0.2, e^-1) squashed.
    # real row:  V_hat = a' - log pi(a')
    # HVAT row:  V_hat = 1/2 (a' + a_hvat) - log pi(a'),   a_hvat = -0.6
    # loss = mean 1/2 (0.5 - V_hat)^2, with a', log pi from the numpy reference of eq. 27.
    key = jax.random.PRNGKey(3)
    b = _batch([0.0, 0.0], [0.0, 0.0], action=[0.9, -0.6], hvat=[0.0, 1.0])
    loss, _ = losses.value_loss(_const_value(0.5), b, key, actor_params=_const_actor(0.2, -1.0),
                                critic_params=_linear_critic(), log_alpha=jnp.zeros(()),
                                networks=NETS)
    a, logp = _ref_sample(key, 2, 0.2, -1.0)
    v_hat = np.array([a[0] - logp[0], 0.5 * (a[1] - 0.6) - logp[1]])
    np.testing.assert_allclose(loss, np.mean(0.5 * (0.5 - v_hat) ** 2), rtol=1e-5)
    # hvat_value_mix w: V_hat = (1 - w) a' + w a_hvat - log pi(a') on the HVAT row; w = 0 is
    # the plain SAC-v1 target on every row.
    for w in (0.0, 1.0):
        loss_w, _ = losses.value_loss(
            _const_value(0.5), b, key, actor_params=_const_actor(0.2, -1.0),
            critic_params=_linear_critic(), log_alpha=jnp.zeros(()), networks=NETS,
            data_weight=w)
        v_w = np.array([a[0] - logp[0], (1 - w) * a[1] + w * -0.6 - logp[1]])
        np.testing.assert_allclose(loss_w, np.mean(0.5 * (0.5 - v_w) ** 2), rtol=1e-5)


def test_value_loss_from_the_other_losses_outputs_equals_sampling_its_own():
    """``update_step`` feeds the value loss the actor loss's sample (``q_pi``, ``log_pi``)
    and the critic loss's ``min Q(s, a_data)``: for the same key that is the value loss that
    samples by itself, in value and gradient, on real and HVAT rows."""
    key = jax.random.PRNGKey(8)
    b = _batch([0.5, -1.0, 0.2], [0.0, 0.0, 1.0], action=[0.9, -0.6, 0.1], hvat=[0.0, 1.0, 1.0])
    actor, critic = _const_actor(0.2, -1.0), _linear_critic()
    la = jnp.log(0.7)
    _, aux_a = losses.actor_loss(actor, b, key, critic_params=critic, log_alpha=la,
                                 networks=NETS)
    _, aux_c = losses.critic_loss(critic, b, None, target_value_params=_const_value(1.0),
                                  **CRITIC_CTX)
    np.testing.assert_allclose(aux_c["q_data"], [0.9, -0.6, 0.1], atol=1e-6)  # min Q = a
    targets = losses.PolicyTargets(aux_a["q_pi"], aux_a["log_pi"], aux_c["q_data"])
    ctx = dict(actor_params=actor, critic_params=critic, log_alpha=la, networks=NETS)
    for vp in (_const_value(0.5), NETS.value_init(jax.random.PRNGKey(1), OBS1)):
        (l_own, _), g_own = jax.value_and_grad(losses.value_loss, has_aux=True)(
            vp, b, key, **ctx)
        (l_fed, _), g_fed = jax.value_and_grad(losses.value_loss, has_aux=True)(
            vp, b, None, targets=targets, **ctx)
        np.testing.assert_allclose(l_fed, l_own, rtol=1e-6)
        jax.tree_util.tree_map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6,
                                                                       atol=1e-7), g_fed, g_own)


def test_actor_and_temperature_loss_hand_computed():
    # actor loss = mean(alpha log pi(a') - min Q(s, a')) = mean(2 log pi - a'), alpha = 2.
    key = jax.random.PRNGKey(4)
    b = _batch([0.0] * 3, [0.0] * 3, hvat=[0, 0, 1])
    loss, aux = losses.actor_loss(_const_actor(-0.3, -0.5), b, key,
                                  critic_params=_linear_critic(),
                                  log_alpha=jnp.log(2.0), networks=NETS)
    a, logp = _ref_sample(key, 3, -0.3, -0.5)
    np.testing.assert_allclose(loss, np.mean(2 * logp - a), rtol=1e-5)
    np.testing.assert_allclose(aux["entropy"], -logp.mean(), rtol=1e-5)
    # temperature loss = mean(-alpha (log pi + target)) with target -1.
    t_loss, _ = losses.temperature_loss(jnp.log(2.0), b, None, log_pi=aux["log_pi"],
                                        target_entropy=-1.0)
    np.testing.assert_allclose(t_loss, np.mean(-2.0 * (logp - 1.0)), rtol=1e-5)


def test_hvat_imitation_term_hand_computed():
    """``sac.hvat_imitation = lambda`` adds ``lambda * mean|Q| * conf * (tanh(mu) - a_hvat)^2``
    on HVAT rows only (module's combination rule), with ``mean|Q|`` carrying no gradient;
    ``lambda = 0`` or no HVAT rows is eq. 28 exactly."""
    key = jax.random.PRNGKey(4)
    # rows: real (a_data 0.9, ignored), HVAT conf 0.5 (a_hvat -0.6), HVAT dropped (mask 0).
    b = _batch([0.0] * 3, [0.0] * 3, action=[0.9, -0.6, 0.4], hvat=[0, 1, 1],
               mask=[1, 1, 0], weight=[1, 0.5, 0])
    actor, ctx = _const_actor(-0.3, -0.5), dict(critic_params=_linear_critic(),
                                                log_alpha=jnp.log(2.0), networks=NETS)
    a, logp = _ref_sample(key, 3, -0.3, -0.5)
    base = np.sum((2 * logp - a)[:2]) / 2  # min Q(s, a') = a'; the masked row is out
    q_scale = np.sum(np.abs(a[:2])) / 2
    gap2 = (np.tanh(-0.3) + 0.6) ** 2
    for lam in (0.0, 2.5):
        loss, aux = losses.actor_loss(actor, b, key, imitation=lam, **ctx)
        np.testing.assert_allclose(loss, base + lam * q_scale * 0.5 * gap2 / 2, rtol=1e-5)
        np.testing.assert_allclose(aux["imitation"], gap2 if lam else 0.0, rtol=1e-5)
    # Gradient w.r.t. the actor's mean bias: the imitation part is lam * q_scale * 0.5 / 2 *
    # d/dmu (tanh(mu) + 0.6)^2 on top of eq. 28's (q_scale held fixed).
    g = lambda lam: jax.grad(lambda p: losses.actor_loss(p, b, key, imitation=lam, **ctx)[0])(
        actor)["params"]["mean"]["bias"]
    d_gap = 2 * (np.tanh(-0.3) + 0.6) * (1 - np.tanh(-0.3) ** 2)
    np.testing.assert_allclose(g(2.5) - g(0.0), 2.5 * q_scale * 0.5 / 2 * d_gap, rtol=1e-4)
    # Q-filter: the HVAT row is imitated only where Q(s, a_hvat) > min Q(s, a') (= a').
    for q_hvat, on in ((5.0, 1.0), (-5.0, 0.0)):
        loss, _ = losses.actor_loss(actor, b, key, imitation=2.5,
                                    q_data=jnp.array([9.0, q_hvat, 9.0]), **ctx)
        np.testing.assert_allclose(loss, base + on * 2.5 * q_scale * 0.5 * gap2 / 2, rtol=1e-5)
    # No HVAT rows: the term is off whatever lambda.
    plain = b._replace(hvat=None, mask=jnp.ones(3), critic_weight=jnp.ones(3))
    np.testing.assert_allclose(losses.actor_loss(actor, plain, key, imitation=2.5, **ctx)[0],
                               losses.actor_loss(actor, plain, key, **ctx)[0], rtol=1e-6)
    with pytest.raises(ValueError, match="sac.hvat_imitation"):
        Config(sac=SACConfig(hvat_imitation=float("nan"))).validate()
    with pytest.raises(ValueError, match="sac.hvat_imitation"):
        Config(sac=SACConfig(hvat_imitation=-1.0)).validate()
    with pytest.raises(ValueError, match="sac.hvat_imitation_q_filter"):
        Config(sac=SACConfig(hvat_imitation_q_filter=True)).validate()
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="sac.hvat_imitation_decay_steps"):
            Config(sac=SACConfig(hvat_imitation=1.0, hvat_imitation_decay_steps=bad)).validate()
    with pytest.raises(ValueError, match="sac.hvat_imitation_decay_steps.*hvat_imitation > 0"):
        Config(sac=SACConfig(hvat_imitation_decay_steps=10)).validate()


def test_hvat_imitation_reaches_the_update(small_state):
    """``update_step`` passes ``sac.hvat_imitation`` to the actor loss: it changes the actor
    loss and its ``imitation_gap`` metric, and nothing in the critic or value losses."""
    m = {lam: _step_metrics(small_state, hvat_imitation=lam) for lam in (0.0, 1.0)}
    assert float(m[1.0]["actor_loss"]) > float(m[0.0]["actor_loss"])
    assert float(m[1.0]["imitation_gap"]) > 0.0 and float(m[0.0]["imitation_gap"]) == 0.0
    for k in ("critic_loss", "value_loss"):
        np.testing.assert_allclose(m[1.0][k], m[0.0][k], rtol=1e-6)
    # The Q-filter reaches the loss: it can only drop imitated rows, never add any.
    m_qf = _step_metrics(small_state, hvat_imitation=1.0, hvat_imitation_q_filter=True)
    assert float(m[0.0]["actor_loss"]) <= float(m_qf["actor_loss"]) <= float(
        m[1.0]["actor_loss"]) + 1e-6


def test_hvat_imitation_decays_linearly_with_the_sac_step(small_state):
    """``sac.hvat_imitation_decay_steps = D``: the weight is ``lambda (1 - step / D)`` and 0
    from step D on. The term is linear in the weight, so the actor loss at step D/2 is the
    mean of the constant-``lambda`` and imitation-free losses, and at D and after it is the
    imitation-free loss; nothing else moves."""
    d = 8
    const = {lam: _step_metrics(small_state, hvat_imitation=lam) for lam in (0.0, 1.0)}

    def at(step):
        return _step_metrics(small_state.replace(step=jnp.asarray(step, small_state.step.dtype)),
                             hvat_imitation=1.0, hvat_imitation_decay_steps=d)

    np.testing.assert_allclose(at(0)["actor_loss"], const[1.0]["actor_loss"], rtol=1e-6)
    np.testing.assert_allclose(
        at(d // 2)["actor_loss"],
        0.5 * (const[1.0]["actor_loss"] + const[0.0]["actor_loss"]), rtol=1e-5)
    for step in (d, 3 * d):
        m = at(step)
        np.testing.assert_allclose(m["actor_loss"], const[0.0]["actor_loss"], rtol=1e-6)
        # the gap is still measured (a diagnostic) though nothing is imitated
        np.testing.assert_allclose(m["imitation_gap"], const[1.0]["imitation_gap"], rtol=1e-6)
        for k in ("critic_loss", "value_loss"):
            np.testing.assert_allclose(m[k], const[0.0][k], rtol=1e-6)
    assert sac.imitation_weight(SACConfig(hvat_imitation=2.0), 5) == 2.0  # no decay: static
    np.testing.assert_allclose(sac.imitation_weight(
        SACConfig(hvat_imitation=2.0, hvat_imitation_decay_steps=10), 5), 1.0)


def test_targets_carry_no_gradient():
    key = jax.random.PRNGKey(5)
    b = _batch([1.0, -1.0], [0.0, 1.0], action=[0.3, -0.2], hvat=[0.0, 1.0])
    nz = lambda t: sum(float(jnp.sum(jnp.abs(x))) for x in jax.tree_util.tree_leaves(t))  # noqa
    g_target = jax.grad(lambda tp: losses.critic_loss(
        _const_critic(1.0, 2.0), b, None, target_value_params=tp, **CRITIC_CTX)[0])(
        _const_value(3.0))
    assert nz(g_target) == 0.0
    value = lambda ap, cp, la: losses.value_loss(  # noqa: E731
        _const_value(0.5), b, key, actor_params=ap, critic_params=cp, log_alpha=la,
        networks=NETS)[0]
    g = jax.grad(value, argnums=(0, 1, 2))(_const_actor(0.1, -1.0), _linear_critic(),
                                           jnp.zeros(()))
    assert nz(g) == 0.0
    g_alpha = jax.grad(lambda la: losses.actor_loss(
        _const_actor(0.1, -1.0), b, key, critic_params=_linear_critic(), log_alpha=la,
        networks=NETS)[0])(jnp.zeros(()))
    assert float(g_alpha) == 0.0


# ------------------------------------------------------------------ tanh-Gaussian (eq. 27)
def test_tanh_gaussian_log_prob_change_of_variables_and_monte_carlo():
    mean, log_std = jnp.array([0.4]), jnp.array([-0.3])
    keys = jax.random.split(jax.random.PRNGKey(6), 20000)
    a, logp = jax.vmap(lambda k: sample_tanh_gaussian(mean, log_std, k))(keys)
    # Change of variables: p(a) = N(atanh a; m, s) / (1 - a^2).
    a64, s = np.asarray(a, np.float64)[:, 0], math.exp(-0.3)
    u = np.arctanh(a64)
    ref = -0.5 * ((u - 0.4) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi) \
        - np.log(1 - a64 ** 2)
    np.testing.assert_allclose(logp, ref, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(sac.tanh_gaussian_log_prob(mean, log_std, jnp.arctanh(a[:5])),
                               logp[:5], rtol=1e-4, atol=1e-4)
    # The density integrates to 1 on (-1, 1) and P(a < 0.3) matches the sample frequency.
    grid = np.linspace(-1 + 1e-6, 1 - 1e-6, 200001)
    dens = np.exp(np.asarray(sac.tanh_gaussian_log_prob(
        mean, log_std, jnp.arctanh(jnp.asarray(grid, jnp.float32))[:, None]), np.float64))
    np.testing.assert_allclose(np.trapezoid(dens, grid), 1.0, atol=2e-3)
    sel = grid < 0.3
    np.testing.assert_allclose(np.trapezoid(dens[sel], grid[sel]), np.mean(a64 < 0.3), atol=0.015)


def test_actions_in_range_and_finite_when_saturated():
    mean = jnp.array([-50.0, 0.0, 50.0])
    a, logp = sample_tanh_gaussian(mean, jnp.full((3,), 2.0), jax.random.PRNGKey(7))
    assert np.all(np.abs(np.asarray(a)) <= 1.0) and np.isfinite(float(logp))
    st = sac.init(jax.random.PRNGKey(0), SACConfig(hidden_sizes=(8,)), 3, 2)
    obs = 100.0 * jax.random.normal(jax.random.PRNGKey(8), (64, 3))
    for det in (False, True):
        act = sac.act(st, obs, jax.random.PRNGKey(1), deterministic=det)
        assert act.shape == (64, 2) and np.all(np.abs(np.asarray(act)) <= 1.0)
    single = sac.policy_apply(sac.policy_params(st), obs[0], jax.random.PRNGKey(1))
    assert single.shape == (2,)


# ------------------------------------------------------------------ update under jit
def test_update_jit_no_retrace_deterministic_and_finite(small_state):
    traces = []

    def upd(st, r, h, k, v):
        traces.append(1)
        return sac.update(st, r, h, k, hvat_valid=v)

    f = jax.jit(upd)
    g = 3
    real = jax.tree_util.tree_map(lambda x: x.reshape((g, 4) + x.shape[1:]),
                                  _transitions(jax.random.PRNGKey(1), 12))
    hvat = jax.tree_util.tree_map(lambda x: x.reshape((g, 2) + x.shape[1:]),
                                  _transitions(jax.random.PRNGKey(2), 6, conf=0.5))
    s1, m1 = f(small_state, real, hvat, jax.random.PRNGKey(3), jnp.array([0.0, 1.0, 1.0]))
    s2, m2 = f(s1, real, hvat, jax.random.PRNGKey(4), jnp.array([1.0, 1.0, 1.0]))
    assert len(traces) == 1
    assert int(s2.step) == 2 * g
    assert all(np.isfinite(float(v)) for v in m2.values())
    s1b, _ = f(small_state, real, hvat, jax.random.PRNGKey(3), jnp.array([0.0, 1.0, 1.0]))
    for x, y in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s1b), strict=True):
        np.testing.assert_array_equal(x, y)
    # Target V moved by tau towards V, not onto it.
    tv = jax.tree_util.tree_leaves(s1.target_value_params)[0]
    v0 = jax.tree_util.tree_leaves(small_state.value_params)[0]
    v1 = jax.tree_util.tree_leaves(s1.value_params)[0]
    assert not np.allclose(tv, v1) and not np.allclose(tv, v0)
    # Plain SAC path (hvat None) and the learned temperature both run.
    s3, _ = jax.jit(sac.update)(small_state, real, None, jax.random.PRNGKey(5))
    learn = small_state.replace(cfg=SACConfig(hidden_sizes=(8, 8), learn_temperature=True))
    s4, m4 = jax.jit(sac.update)(learn, real, hvat, jax.random.PRNGKey(5))
    assert float(s4.log_alpha) != 0.0 and float(s3.log_alpha) == 0.0


# ------------------------------------------------------------------ learning on a point mass
# 1-D point mass: x' = clip(x + 0.2 a, -2, 2), reward -|x' - g|, 20 steps, x0, g ~ U(-1, 1).
# obs = [x, g]. On the evaluation set below the idle policy (a = 0) scores -14.4 per episode,
# the optimal one (a = clip((g - x) / 0.2)) -1.52; the threshold -3 sits well between.
T_EP, N_ENVS, STEP_SIZE, THRESHOLD = 20, 16, 0.2, -3.0


def _pm_step(x, g, a):
    x1 = jnp.clip(x + STEP_SIZE * a[..., 0], -2.0, 2.0)
    return x1, -jnp.abs(x1 - g)


def _pm_reset(key, n):
    k1, k2 = jax.random.split(key)
    return (jax.random.uniform(k1, (n,), minval=-1, maxval=1),
            jax.random.uniform(k2, (n,), minval=-1, maxval=1))


def _pm_transitions(x, g, a, x1, r, t):
    z = jnp.zeros_like(x)
    obs, nobs = jnp.stack([x, g], -1), jnp.stack([x1, g], -1)
    return Transition(obs=obs, action=a, reward=r, next_obs=nobs, terminated=z,
                      truncated=jnp.asarray(t == T_EP - 1, jnp.float32) + z, s=obs, next_s=nobs,
                      goal=g[:, None], conf=jnp.ones_like(x))


def _optimal_action(x, g):
    return jnp.clip((g - x) / STEP_SIZE, -1.0, 1.0)[:, None]


def _evaluate(policy, key):
    x, g = _pm_reset(key, 64)

    def body(carry, _):
        x, ret = carry
        x1, r = _pm_step(x, g, policy(jnp.stack([x, g], -1)))
        return (x1, ret + r), None

    (_, ret), _ = jax.lax.scan(body, (x, jnp.zeros_like(x)), None, length=T_EP)
    return jnp.mean(ret)


def _make_chunk(cfg, use_hvat, iters, warmup):
    from dexjax import replay

    def one(carry, _):
        st, rb, hb, x, g, t, it, key = carry
        key, k_act, k_rand, k_reset, k_s, k_u, k_h = jax.random.split(key, 7)
        obs = jnp.stack([x, g], -1)
        a = jnp.where(it < warmup, jax.random.uniform(k_rand, (N_ENVS, 1), minval=-1, maxval=1),
                      sac.act(st, obs, k_act))
        x1, r = _pm_step(x, g, a)
        rb = replay.add(rb, _pm_transitions(x, g, a, x1, r, t))
        if use_hvat:  # exact planner: optimal actions from random states, conf 1
            hx, hg = _pm_reset(k_h, N_ENVS)
            ha = _optimal_action(hx, hg)
            hx1, hr = _pm_step(hx, hg, ha)
            hb = replay.add(hb, _pm_transitions(hx, hg, ha, hx1, hr, jnp.zeros(())))
        st = sac.update_normalizer(st, obs)
        real, hv, valid = replay.sample_mixed(rb, hb if use_hvat else None, k_s, 128, 0.25)
        add_g = lambda tr: None if tr is None else jax.tree_util.tree_map(  # noqa: E731
            lambda y: y[None], tr)
        st, _ = sac.update(st, add_g(real), add_g(hv), k_u, hvat_valid=valid)
        done = t == T_EP - 1
        rx, rg = _pm_reset(k_reset, N_ENVS)
        x, g = jnp.where(done, rx, x1), jnp.where(done, rg, g)
        return (st, rb, hb, x, g, (t + 1) % T_EP, it + 1, key), None

    @jax.jit
    def chunk(carry):
        return jax.lax.scan(one, carry, None, length=iters)[0]

    return chunk


def _run(use_hvat, num_chunks, iters=100, warmup=25, seed=0, cfg=None):
    from dexjax import replay

    cfg = cfg or SACConfig(hidden_sizes=(64, 64))
    key = jax.random.PRNGKey(seed)
    k_init, k_env, key = jax.random.split(key, 3)
    st = sac.init(k_init, cfg, 2, 1)
    x, g = _pm_reset(k_env, N_ENVS)
    example = jax.tree_util.tree_map(lambda y: y[0], _pm_transitions(x, g, x[:, None], x, x, 0))
    carry = (st, replay.init(50_000, example), replay.init(50_000, example), x, g,
             jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), key)
    chunk = _make_chunk(cfg, use_hvat, iters, warmup)
    ev = jax.jit(lambda s, k: _evaluate(lambda o: sac.act(s, o, k, deterministic=True), k))
    returns = []
    for _ in range(num_chunks):
        carry = chunk(carry)
        returns.append(float(ev(carry[0], jax.random.PRNGKey(123))))
    return returns


def test_reference_returns_of_point_mass():
    key = jax.random.PRNGKey(123)
    idle = float(_evaluate(lambda o: jnp.zeros_like(o[:, :1]), key))  # a = 0: about -14.4
    best = float(_evaluate(lambda o: _optimal_action(o[:, 0], o[:, 1]), key))  # about -1.52
    assert idle < 4 * THRESHOLD and THRESHOLD / 2 > best > THRESHOLD / 1.5


def test_plain_sac_learns_point_mass():
    returns = _run(use_hvat=False, num_chunks=12)
    print("plain SAC eval returns per 1600 env steps:", returns)
    assert max(returns) > THRESHOLD


@pytest.mark.slow
def test_hvat_needs_no_more_samples():
    plain = _run(use_hvat=False, num_chunks=12)
    hvat = _run(use_hvat=True, num_chunks=12)
    first = lambda rs: next((i for i, r in enumerate(rs) if r > THRESHOLD), len(rs))  # noqa
    print("plain", plain, "hvat", hvat)
    assert first(hvat) <= first(plain) < len(plain)


def test_twin_critic_heads_are_two_independent_mlps():
    """The stacked twin critic equals two separately applied MLPs with its sliced parameters,
    and its two heads are initialised differently (split RNG per head)."""
    from dexjax import nets

    net = nets.TwinQNetwork(hidden_sizes=(8, 8))
    obs, act = jax.random.normal(jax.random.PRNGKey(1), (5, 3)), jnp.ones((5, 2)) * 0.3
    params = net.init(jax.random.PRNGKey(0), obs, act)
    q = net.apply(params, obs, act)
    assert q.shape == (5, 2)
    mlp = nets.MLP((8, 8, 1))
    x = jnp.concatenate([obs, act], -1)
    for k in range(2):
        pk = jax.tree_util.tree_map(lambda a, k=k: a[k], params["params"]["q"])
        np.testing.assert_allclose(q[:, k], mlp.apply({"params": pk}, x)[:, 0], rtol=1e-5,
                                   atol=1e-6)
    k0 = params["params"]["q"]["dense_0"]["kernel"]
    assert k0.shape == (2, 5, 8) and not np.allclose(k0[0], k0[1])
