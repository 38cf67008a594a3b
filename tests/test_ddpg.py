"""DDPG: hand-computed losses on tiny networks, no gradient through targets, scan == loop,
and a short learning run on a point-mass task."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dexjax import replay
from dexjax.agents import ddpg
from dexjax.config import DDPGConfig
from dexjax.types import Transition


# ----------------------------------------------------------------------------- point mass env
from point_mass import PointMass, PointState  # noqa: E402,F401


def _transitions(obs, action, reward, next_obs, terminated, truncated):
    b = reward.shape
    return Transition(obs=obs, action=action, reward=reward, next_obs=next_obs,
                      terminated=terminated, truncated=truncated, s=obs, next_s=next_obs,
                      goal=jnp.zeros(b + (1,)), conf=jnp.ones(b))


# ----------------------------------------------------------------------------- losses
def _zero(params):
    return jax.tree_util.tree_map(jnp.zeros_like, params)


def _tiny():
    """obs 1, act 1, hidden (2,). Returns a state whose networks are set by hand."""
    cfg = DDPGConfig(hidden_sizes=(2,), discount=0.5, reward_scale=2.0, tau=0.1)
    state = ddpg.init(jax.random.PRNGKey(0), cfg, obs_size=1, action_size=1)
    actor = _zero(state.actor_params)
    actor["params"]["mlp"]["dense_1"]["bias"] = jnp.array([np.arctanh(0.5)])  # mu(s) = 0.5
    # critic: input [obs, a]; h = relu([a + 1, 0]); Q = 3 * h_0 = 3 * relu(a + 1)
    critic = _zero(state.critic_params)
    critic["params"]["mlp"]["dense_0"]["kernel"] = jnp.array([[0.0, 0.0], [1.0, 0.0]])
    critic["params"]["mlp"]["dense_0"]["bias"] = jnp.array([1.0, 0.0])
    critic["params"]["mlp"]["dense_1"]["kernel"] = jnp.array([[3.0], [0.0]])
    # target critic: constant 4
    target = _zero(state.critic_params)
    target["params"]["mlp"]["dense_1"]["bias"] = jnp.array([4.0])
    return state.replace(actor_params=actor, critic_params=critic, target_actor_params=actor,
                         target_critic_params=target)


def _tiny_batch():
    # step 0 plain, step 1 terminated (no bootstrap), step 2 truncated (bootstraps)
    return _transitions(obs=jnp.zeros((3, 1)), action=jnp.array([[0.0], [-1.0], [1.0]]),
                        reward=jnp.array([1.0, 2.0, -1.0]), next_obs=jnp.zeros((3, 1)),
                        terminated=jnp.array([0.0, 1.0, 0.0]),
                        truncated=jnp.array([0.0, 0.0, 1.0]))


def _critic_loss(state, critic_params, target_actor=None, target_critic=None):
    return ddpg.critic_loss(critic_params, _tiny_batch(), None, cfg=state.cfg, action_size=1,
                            target_actor_params=target_actor or state.target_actor_params,
                            target_critic_params=target_critic or state.target_critic_params)


def test_critic_loss_hand_computed():
    state = _tiny()
    loss, aux = _critic_loss(state, state.critic_params)
    # y = 2 r + .5 (1 - term) 4 = [2 + 2, 4 + 0, -2 + 2] = [4, 4, 0]
    # Q = 3 relu(a + 1) = [3, 0, 6];  loss = mean(1, 16, 36) = 53 / 3
    np.testing.assert_allclose(aux["target_q"], 8 / 3, rtol=1e-6)
    np.testing.assert_allclose(aux["q"], 3.0, rtol=1e-6)
    np.testing.assert_allclose(loss, 53 / 3, rtol=1e-6)


def test_actor_loss_hand_computed():
    state = _tiny()
    batch = _tiny_batch()
    f = functools.partial(ddpg.actor_loss, batch=batch, key=None, cfg=state.cfg, action_size=1,
                          critic_params=state.critic_params)
    loss, _ = f(state.actor_params)
    # mu = .5: Q = 3 * 1.5 = 4.5 -> loss -4.5
    np.testing.assert_allclose(loss, -4.5, rtol=1e-6)
    # d loss / d bias = -dQ/da * tanh'(b) = -3 * (1 - .5^2) = -2.25
    g = jax.grad(lambda p: f(p)[0])(state.actor_params)
    np.testing.assert_allclose(g["params"]["mlp"]["dense_1"]["bias"], [-2.25], rtol=1e-5)


def test_targets_carry_no_gradient():
    state = _tiny()
    g_ta, g_tc = jax.grad(lambda ta, tc: _critic_loss(state, state.critic_params, ta, tc)[0],
                          argnums=(0, 1))(state.target_actor_params, state.target_critic_params)
    for g in jax.tree_util.tree_leaves((g_ta, g_tc)):
        np.testing.assert_array_equal(g, jnp.zeros_like(g))
    g_c = jax.grad(lambda c: ddpg.actor_loss(state.actor_params, _tiny_batch(), None,
                                             cfg=state.cfg, action_size=1,
                                             critic_params=c)[0])(state.critic_params)
    for g in jax.tree_util.tree_leaves(g_c):
        np.testing.assert_array_equal(g, jnp.zeros_like(g))


# ----------------------------------------------------------------------------- update / act
def _random_batch(key, shape, obs=2, act=2):
    k = jax.random.split(key, 5)
    return _transitions(obs=jax.random.normal(k[0], shape + (obs,)),
                        action=jax.random.uniform(k[1], shape + (act,), minval=-1, maxval=1),
                        reward=jax.random.normal(k[2], shape),
                        next_obs=jax.random.normal(k[3], shape + (obs,)),
                        terminated=(jax.random.uniform(k[4], shape) < 0.2).astype(jnp.float32),
                        truncated=jnp.zeros(shape))


def test_update_scan_equals_loop_and_is_deterministic():
    cfg = DDPGConfig(hidden_sizes=(8,), batch_size=4)
    state = ddpg.init(jax.random.PRNGKey(0), cfg, 2, 2)
    batch = _random_batch(jax.random.PRNGKey(1), (3, 4))  # [G=3, B=4]
    upd = jax.jit(ddpg.update)
    s_scan, metrics = upd(state, batch, jax.random.PRNGKey(2))
    s_again, _ = upd(state, batch, jax.random.PRNGKey(2))
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    s_loop, firsts = state, []
    for g in range(3):
        s_loop, _ = upd(s_loop, jax.tree_util.tree_map(lambda x, g=g: x[g:g + 1], batch),
                        keys[g])  # DDPG losses ignore the key
        firsts.append(s_loop)
    assert int(s_scan.step) == 3
    assert set(metrics) >= {"critic_loss", "actor_loss", "q", "target_q"}
    for a, b, c in zip(jax.tree_util.tree_leaves(s_scan), jax.tree_util.tree_leaves(s_again),
                       jax.tree_util.tree_leaves(s_loop), strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-6)
    # targets start equal to the online nets, then move by tau: t1 = tau c1 + (1 - tau) c0
    s1, tau = firsts[0], cfg.tau
    jax.tree_util.tree_map(
        lambda t1, c1, c0: np.testing.assert_allclose(t1, tau * c1 + (1 - tau) * c0, rtol=1e-5,
                                                      atol=1e-7),
        s1.target_critic_params, s1.critic_params, state.critic_params)


def test_act_range_and_determinism():
    state = ddpg.init(jax.random.PRNGKey(0), DDPGConfig(hidden_sizes=(8,),
                                                        exploration_noise=5.0), 2, 2)
    obs = jax.random.normal(jax.random.PRNGKey(1), (64, 2))
    a = ddpg.act(state, obs, jax.random.PRNGKey(2))
    assert a.shape == (64, 2) and float(jnp.max(jnp.abs(a))) <= 1.0
    mu = ddpg.act(state, obs, jax.random.PRNGKey(2), deterministic=True)
    np.testing.assert_array_equal(mu, ddpg.act(state, obs, jax.random.PRNGKey(3), True))
    assert float(jnp.max(jnp.abs(a - mu))) > 0.1


# ----------------------------------------------------------------------------- learning
def _train(env, cfg, num_envs, iterations, updates_per_iter, seed=0):
    """Minimal off-policy loop: step all envs, add to a replay ring, G gradient steps."""
    k_agent, k_env, k_loop = jax.random.split(jax.random.PRNGKey(seed), 3)
    state = ddpg.init(k_agent, cfg, env.observation_size, env.action_size)
    env_state = jax.vmap(env.reset)(jax.random.split(k_env, num_envs))
    example = jax.tree_util.tree_map(lambda x: x[0], _random_batch(k_loop, (1,)))
    buf = replay.init(num_envs * iterations, example)

    def iteration(carry, _):
        state, env_state, buf, key = carry
        key, k_act, k_sample, k_upd = jax.random.split(key, 4)
        a = ddpg.act(state, env_state.obs, k_act)
        nxt = jax.vmap(env.step)(env_state, a)
        buf = replay.add(buf, _transitions(env_state.obs, a, nxt.reward,
                                           nxt.info["final_obs"], nxt.terminated,
                                           nxt.truncated))
        batch = replay.sample(buf, k_sample, updates_per_iter * cfg.batch_size)
        batch = jax.tree_util.tree_map(
            lambda x: x.reshape((updates_per_iter, cfg.batch_size) + x.shape[1:]), batch)
        state, metrics = ddpg.update(state, batch, k_upd)
        return (state, nxt, buf, key), metrics

    run = jax.jit(lambda c: jax.lax.scan(iteration, c, None, length=iterations))
    (state, _, _, _), metrics = run((state, env_state, buf, k_loop))
    return state, metrics


def _eval(env, state, num_episodes=32):
    starts = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(123), num_episodes))

    def step(s, _):
        nxt = jax.vmap(env.step)(s, ddpg.act(state, s.obs, None, deterministic=True))
        return nxt, nxt.reward

    _, rewards = jax.lax.scan(step, starts, None, length=env.episode_length)
    return float(jnp.mean(jnp.sum(rewards, axis=0)))


def test_learns_point_mass():
    # Deterministic 20-step return: standing still ~4.6, straight to the origin ~18.7.
    # Measured (seed 0): 16k env steps / 1000 gradient steps -> 17.6; 300 steps were too few.
    env = PointMass(episode_length=20)
    cfg = DDPGConfig(hidden_sizes=(64, 64), actor_learning_rate=1e-3,
                     critic_learning_rate=1e-3, discount=0.9, batch_size=64, tau=0.01,
                     exploration_noise=0.3)
    untrained = _eval(env, ddpg.init(jax.random.PRNGKey(7), cfg, 2, 2))
    state, metrics = _train(env, cfg, num_envs=16, iterations=1000, updates_per_iter=1)
    trained = _eval(env, state)
    assert np.all(np.isfinite(metrics["critic_loss"]))
    assert untrained < 12.0, untrained
    assert trained > 15.0, (untrained, trained)
