"""PPO / A2C / PG: GAE against hand-computed references, hand-computed losses on a tiny
network, no gradient through targets, and short learning runs on a point-mass task."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dexjax.agents import ppo
from dexjax.config import Config, PPOConfig

LOG2PI = float(np.log(2 * np.pi))


# ----------------------------------------------------------------------------- point mass env
from point_mass import PointMass, PointState  # noqa: E402,F401


def make_eval(env, act_fn, num_episodes=32):
    """Mean deterministic return from fixed start states (same for every call)."""
    starts = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(123), num_episodes))

    @jax.jit
    def evaluate(agent):
        def step(s, _):
            nxt = jax.vmap(env.step)(s, act_fn(agent, s.obs))
            return nxt, nxt.reward

        _, rewards = jax.lax.scan(step, starts, None, length=env.episode_length)
        return jnp.mean(jnp.sum(rewards, axis=0))

    return evaluate


def ppo_eval_fn(env):
    ev = make_eval(env, lambda a, o: ppo.env_action(
        ppo.act(a, o, jax.random.PRNGKey(0), deterministic=True)[0]))
    return lambda agent: {"eval_return": float(ev(agent))}


# ----------------------------------------------------------------------------- GAE
def test_gae_hand_computed_truncation_and_termination():
    # gamma = lam = 0.5, so gamma * lam = 0.25. Step 1 is truncated (bootstraps with the value
    # 4.0 of its final observation, trace cut), step 3 terminated (no bootstrap).
    r = jnp.array([1.0, 2.0, 3.0, 4.0])
    v = jnp.array([0.5, 1.0, 2.0, 1.5])
    nv = jnp.array([1.0, 4.0, 1.5, 3.0])
    term = jnp.array([0.0, 0.0, 0.0, 1.0])
    trunc = jnp.array([0.0, 1.0, 0.0, 0.0])
    out = ppo.gae(r, v, nv, term, trunc, 0.5, 0.5)
    # deltas: 1 + .5*1 - .5 = 1;  2 + .5*4 - 1 = 3;  3 + .5*1.5 - 2 = 1.75;  4 + 0 - 1.5 = 2.5
    # A3 = 2.5; A2 = 1.75 + .25*2.5 = 2.375; A1 = 3 (done: trace cut); A0 = 1 + .25*3 = 1.75
    np.testing.assert_allclose(out.advantages, [1.75, 3.0, 2.375, 2.5], rtol=1e-6)
    np.testing.assert_allclose(out.returns, [2.25, 4.0, 4.375, 4.0], rtol=1e-6)


def test_gae_lambda_one_is_monte_carlo_with_rollout_end_bootstrap():
    # values 0, last next value 8 (the rollout cut bootstraps), gamma .5, lam 1:
    # G2 = 1 + .5*8 = 5; G1 = 1 + .5*5 = 3.5; G0 = 1 + .5*3.5 = 2.75
    z = jnp.zeros(3)
    out = ppo.gae(jnp.ones(3), z, jnp.array([0.0, 0.0, 8.0]), z, z, 0.5, 1.0)
    np.testing.assert_allclose(out.advantages, [2.75, 3.5, 5.0], rtol=1e-6)


def test_gae_matches_python_loop_over_envs():
    rng = np.random.default_rng(0)
    T, N, g, lam = 7, 3, 0.9, 0.8
    r, v, nv = (rng.normal(size=(T, N)).astype(np.float32) for _ in range(3))
    term = (rng.random((T, N)) < 0.2).astype(np.float32)
    trunc = ((rng.random((T, N)) < 0.2) * (1 - term)).astype(np.float32)
    ref = np.zeros((T, N), np.float32)
    nxt = np.zeros(N, np.float32)
    for t in reversed(range(T)):
        delta = r[t] + g * (1 - term[t]) * nv[t] - v[t]
        nxt = delta + g * lam * (1 - np.maximum(term[t], trunc[t])) * nxt
        ref[t] = nxt
    out = jax.jit(ppo.gae, static_argnums=(5, 6))(r, v, nv, term, trunc, g, lam)
    np.testing.assert_allclose(out.advantages, ref, rtol=1e-5, atol=1e-5)


# ----------------------------------------------------------------------------- losses
def _tiny_state(algorithm, **kw):
    """hidden (2,), act 1: all kernels and hidden biases 0 -> mean = policy bias (0), value =
    value bias (1), log_std = 0 (std 1), whatever the observation."""
    cfg = PPOConfig(algorithm=algorithm, hidden_sizes=(2,), clip_epsilon=0.2, value_coef=0.5,
                    entropy_coef=0.01, normalize_advantages=False, **kw)
    state = ppo.init(jax.random.PRNGKey(0), cfg, obs_size=3, action_size=1)
    params = jax.tree_util.tree_map(jnp.zeros_like, state.params)
    params["params"]["value"]["dense_1"]["bias"] = jnp.array([1.0])
    return state.replace(params=params)


def _tiny_batch():
    # logp(a=+-1 | mean 0, std 1) = -0.5 - 0.5 log(2 pi); old log-probs set so that the
    # ratios are 1.5 and 0.5.
    lp = -0.5 - 0.5 * LOG2PI
    return {"obs": jnp.ones((2, 3)), "action": jnp.array([[1.0], [-1.0]]),
            "log_prob": jnp.array([lp - np.log(1.5), lp - np.log(0.5)]),
            "advantages": jnp.array([2.0, -1.0]), "returns": jnp.array([3.0, 0.0])}


ENTROPY = 0.5 * (1 + LOG2PI)  # log_std 0, one action dimension
VALUE_LOSS = 0.5 * ((1 - 3) ** 2 + (1 - 0) ** 2) / 2  # 0.5 * mean(4, 1) = 1.25


@pytest.mark.parametrize("algorithm,policy_loss,value_coef", [
    # ppo: min(1.5*2, 1.2*2) = 2.4; min(.5*-1, .8*-1) = -.8; -mean = -0.8
    ("ppo", -0.8, 0.5),
    # a2c: no clip: -mean(1.5*2, .5*-1) = -mean(3, -.5) = -1.25
    ("a2c", -1.25, 0.5),
    # pg without baseline: same surrogate, value loss switched off
    ("pg", -1.25, 0.0),
])
def test_loss_hand_computed(algorithm, policy_loss, value_coef):
    state = _tiny_state(algorithm)
    loss, aux = ppo.loss(state.params, _tiny_batch(), jax.random.PRNGKey(0), cfg=state.cfg,
                         action_size=1)
    np.testing.assert_allclose(aux["policy_loss"], policy_loss, rtol=1e-5)
    np.testing.assert_allclose(aux["value_loss"], VALUE_LOSS, rtol=1e-5)
    np.testing.assert_allclose(aux["entropy"], ENTROPY, rtol=1e-5)
    # ppo: -0.8 + 0.5 * 1.25 - 0.01 * 1.4189 = -0.18919
    expected = policy_loss + value_coef * VALUE_LOSS - 0.01 * ENTROPY
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    if algorithm == "ppo":
        assert float(aux["clip_fraction"]) == 1.0  # both ratios are outside [0.8, 1.2]


def test_targets_carry_no_gradient():
    state = _tiny_state("ppo")
    batch = _tiny_batch()
    for name in ("advantages", "returns", "log_prob"):
        def f(x, name=name):
            return ppo.loss(state.params, {**batch, name: x}, None, cfg=state.cfg,
                            action_size=1)[0]
        g = jax.grad(f)(batch[name])
        np.testing.assert_array_equal(g, jnp.zeros_like(g))


def test_a2c_gradient_is_reinforce_at_behaviour_policy():
    # At ratio 1 the unclipped surrogate's gradient equals d/dtheta -mean(log pi(a|s) * A).
    state = _tiny_state("a2c")
    b = _tiny_batch()
    mean, log_std, _ = ppo.network(state.cfg, 1).apply(state.params, b["obs"])
    b = {**b, "log_prob": ppo.agent.losses.gaussian_log_prob(mean, log_std, b["action"])}
    g = jax.grad(lambda p: ppo.loss(p, b, None, cfg=state.cfg, action_size=1)[0])(state.params)

    def reinforce(p):
        m, ls, v = ppo.network(state.cfg, 1).apply(p, b["obs"])
        lp = ppo.agent.losses.gaussian_log_prob(m, ls, b["action"])
        return (-jnp.mean(lp * b["advantages"]) + 0.5 * 0.5 * jnp.mean((v - b["returns"]) ** 2)
                - 0.01 * jnp.mean(jnp.sum(ls, -1)))

    g_ref = jax.grad(reinforce)(state.params)
    jax.tree_util.tree_map(lambda a, c: np.testing.assert_allclose(a, c, atol=1e-6), g, g_ref)


def test_settings_table_and_config_validation():
    assert ppo.settings(PPOConfig(algorithm="a2c"))["clip"] is None
    assert ppo.settings(PPOConfig(algorithm="a2c"))["num_epochs"] == 1
    assert ppo.settings(PPOConfig(algorithm="pg"))["lam"] == 1.0
    assert ppo.settings(PPOConfig(algorithm="pg", pg_baseline=True))["baseline"]
    Config().validate()
    bad = dataclasses.replace(Config(), ppo=PPOConfig(algorithm="trpo"))
    with pytest.raises(ValueError, match="ppo.algorithm"):
        bad.validate()


# ----------------------------------------------------------------------------- update + loop
def test_update_shapes_and_determinism():
    cfg = PPOConfig(hidden_sizes=(8,), num_epochs=2, num_minibatches=2)
    state = ppo.init(jax.random.PRNGKey(0), cfg, 2, 2)
    T, N = 4, 3
    k = jax.random.split(jax.random.PRNGKey(1), 3)
    obs = jax.random.normal(k[0], (T, N, 2))
    action, log_prob, value = ppo.act(state, obs, k[1])
    assert action.shape == (T, N, 2) and log_prob.shape == (T, N) and value.shape == (T, N)
    z = jnp.zeros((T, N))
    rollout = ppo.Rollout(obs=obs, action=action, reward=jax.random.normal(k[2], (T, N)),
                          terminated=z, truncated=z, log_prob=log_prob, value=value,
                          next_obs=obs[::-1])
    upd = jax.jit(ppo.update)
    s1, m1 = upd(state, rollout, jax.random.PRNGKey(2))
    s2, m2 = upd(state, rollout, jax.random.PRNGKey(2))
    assert int(s1.step) == 1
    jax.tree_util.tree_map(np.testing.assert_array_equal, s1.params, s2.params)
    assert all(np.isfinite(float(v)) for v in m1.values())
    # first minibatch of the first epoch is on-policy: its ratio is 1, so KL starts near 0
    assert float(m1["approx_kl"]) < 0.1


def test_observation_normalization_is_refreshed_after_update():
    cfg = PPOConfig(hidden_sizes=(4,), num_epochs=1, num_minibatches=1,
                    normalize_observations=True)
    state = ppo.init(jax.random.PRNGKey(0), cfg, 2, 1)
    obs = 3.0 + 2.0 * jax.random.normal(jax.random.PRNGKey(1), (5, 4, 2))
    z = jnp.zeros((5, 4))
    action, log_prob, value = ppo.act(state, obs, jax.random.PRNGKey(2))
    rollout = ppo.Rollout(obs=obs, action=action, reward=z, terminated=z, truncated=z,
                          log_prob=log_prob, value=value, next_obs=obs)
    new, metrics = ppo.update(state, rollout, jax.random.PRNGKey(3))
    assert float(new.obs_stats.count) == 20.0
    np.testing.assert_allclose(new.obs_stats.mean, obs.reshape(20, 2).mean(0), rtol=1e-5)
    # the update used the stats the rollout was collected with (empty = identity): ratio 1
    assert float(metrics["approx_kl"]) < 1e-6


def _train(algorithm, total_env_steps, **kw):
    from dexjax.train.onpolicy import train_onpolicy

    env = PointMass(episode_length=20)
    cfg = PPOConfig(algorithm=algorithm, hidden_sizes=(32, 32), rollout_length=20,
                    learning_rate=3e-3, **kw)
    eval_fn = ppo_eval_fn(env)
    untrained = eval_fn(ppo.init(jax.random.PRNGKey(7), cfg, 2, 2))["eval_return"]
    _, history = train_onpolicy(env, cfg, num_envs=16, total_env_steps=total_env_steps, seed=0,
                                eval_fn=eval_fn, updates_per_chunk=10)
    return untrained, history


# Deterministic 20-step eval return: standing still scores about 20 * (1 - 0.77) = 4.6 (an
# untrained policy ~ that), driving straight to the origin about 18.7. Measured at 9.6k env
# steps (30 updates, seed 0): ppo 18.2, a2c 16.9, pg 18.0.
@pytest.mark.parametrize("algorithm,kw", [
    ("ppo", {}),
    ("a2c", {"gae_lambda": 0.9}),
    ("pg", {}),
])
def test_learns_point_mass(algorithm, kw):
    untrained, history = _train(algorithm, 9_600, **kw)
    assert history[-1]["env_steps"] == 9_600
    evals = [h["eval_return"] for h in history]
    assert untrained < 8.0, untrained
    assert evals[-1] > 15.0, (untrained, evals)
