"""The trainer: no retrace, determinism, scan == loop, resume == uninterrupted, bad configs,
switch smoke runs, HVAT buffer contents. Tiny sizes: compile time dominates on CPU, so the
compiled step of the default tiny config is shared through module-scoped fixtures."""

from __future__ import annotations

import importlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dexjax
from dexjax import planner
from dexjax.config import Config
from dexjax.envs.wrappers import AutoReset
from dexjax.train import loop as train_loop
from dexjax.train import step as step_lib
from dexjax.types import Transition


def tiny(**over) -> Config:
    """A config small enough to compile and run in seconds on 2 CPU cores."""
    base = {
        "env.episode_length": 20, "env.sim_substeps": 2,
        "dynamics.hidden_size": 16, "dynamics.polar_channels": 4, "dynamics.batch_size": 16,
        "planner.horizon": 3, "planner.max_iterations": 2,
        "sac.hidden_sizes": (16, 16), "sac.batch_size": 16,
        "replay.capacity": 512, "replay.hvat_capacity": 256,
        "train.num_envs": 4, "train.warmup_steps": 16, "train.sac_updates_per_step": 1,
        "train.model_update_every": 2, "train.model_updates_per_round": 1,
        "train.plan_every": 3, "train.plan_batch": 4, "train.chunk_length": 8,
        "train.total_env_steps": 64, "train.eval_episodes": 2, "train.eval_episode_length": 10,
        "train.checkpoint_every": 1, "train.tensorboard": False, "train.progress": False,
    }
    base.update(over)
    return Config().replace(**base).validate()


@pytest.fixture(scope="module")
def built():
    """The trainer's own build of ``tiny()`` (``loop._build``): the same train step object,
    placement and chunk length that ``dexjax.train`` uses, so the chunk compiled here is the
    one the resume test's three ``dexjax.train`` calls reuse (in-process jit cache)."""
    cfg = tiny()
    b = train_loop._build(cfg)
    from dexjax.train import sharding

    init = lambda key: sharding.init_sharded(b.init, key, b.shardings)  # noqa: E731
    return cfg, b, init, b.train_step


def _chunk(state, train_step, n):
    # The trainer's chunk: the state keeps its placement, so no chunk after the first makes
    # a second run_chunk cache entry (test_no_retrace_and_determinism).
    placement = jax.tree.map(lambda x: x.sharding, state)
    return train_loop.run_chunk_placed(state, train_step, n, placement)


def _rounds_per_step(m) -> np.ndarray:
    """HVAT rounds run at each train step of a chunk's metrics, summed over seeds: ``[T]``."""
    return np.asarray(m["hvat/rounds"]).sum(axis=-1)


def _variant_state(cfg: Config, **over):
    """``(train_step, state)`` of ``cfg`` with ``over`` applied, built as the trainer builds
    it and initialised from PRNGKey(0) (a second compile of the tiny step: slow tests only)."""
    from dexjax.train import sharding

    b = train_loop._build(cfg.replace(**over).validate())
    return b.train_step, sharding.init_sharded(b.init, jax.random.PRNGKey(0), b.shardings)


def test_no_retrace_and_determinism(built):
    cfg, _, init, train_step = built
    n = cfg.train.chunk_length
    s = init(jax.random.PRNGKey(0))
    s, m1 = _chunk(s, train_step, n)
    compiled = step_lib.run_chunk._cache_size()
    s, m2 = _chunk(s, train_step, n)
    assert step_lib.run_chunk._cache_size() == compiled, "second chunk retraced the train step"
    # Same seed -> bit-identical metrics; different seed -> different.
    s_b = init(jax.random.PRNGKey(0))
    s_b, m1b = _chunk(s_b, train_step, n)
    assert step_lib.run_chunk._cache_size() == compiled, "a fresh state retraced the step"
    for k in m1:
        np.testing.assert_array_equal(np.asarray(m1[k]), np.asarray(m1b[k]), err_msg=k)
    s_c = init(jax.random.PRNGKey(1))
    _, m1c = _chunk(s_c, train_step, n)
    assert not np.array_equal(np.asarray(m1["env/reward"]), np.asarray(m1c["env/reward"]))


# Slow-marked in session 12 (60-95 s: its own single-step compile) for CI's 15 minutes; the
# resume test still checks a run split across chunks against an uninterrupted one.
@pytest.mark.slow
def test_scan_equals_python_loop(built):
    cfg, _, init, train_step = built
    s_scan, m_scan = _chunk(init(jax.random.PRNGKey(3)), train_step, 8)
    step = jax.jit(train_step)
    s = init(jax.random.PRNGKey(3))
    rewards = []
    for _ in range(8):
        s, m = step(s)
        rewards.append(np.asarray(m["env/reward"]))
    np.testing.assert_allclose(np.stack(rewards), np.asarray(m_scan["env/reward"]),
                               rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree.leaves(s_scan.seeds.agent), jax.tree.leaves(s.seeds.agent)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_hvat_writes_finite_confident_transitions(built):
    cfg, _, init, train_step = built
    s = init(jax.random.PRNGKey(0))
    s, m = _chunk(s, train_step, 8)
    s, m = _chunk(s, train_step, 8)
    hv = s.seeds.hvat
    size = int(hv.size[0])
    assert size > 0, "no HVAT transitions were written"
    conf = np.asarray(hv.data.conf[0, :size])
    assert np.isfinite(conf).all() and (conf >= 0).all() and (conf <= 1).all()
    assert np.isfinite(np.asarray(hv.data.obs[0, :size])).all()
    assert float(np.asarray(m["hvat/rounds"]).sum()) > 0
    # the solver's effort (round-weighted means over the chunk): every iteration of a problem
    # runs at least one backward pass, the batch's slowest problem at least the mean, and a
    # pass runs at most one search of num_parallel_alphas rollouts (or the sequential grid)
    red = train_loop.reduce_chunk(m)
    p = cfg.planner
    ilqr_mod = importlib.import_module("dexjax.planner.ilqr")  # planner.ilqr is the solver
    chunk = ilqr_mod._chunk_size(p)
    per_search = (p.num_parallel_alphas if p.line_search == "parallel"
                  else -(-ilqr_mod._num_alphas(p) // chunk) * chunk)
    assert red["hvat/iterations"] > 0
    assert red["hvat/backward_passes"] >= red["hvat/iterations"], red
    assert red["hvat/backward_passes_max"] >= red["hvat/backward_passes"], red
    assert 0 < red["hvat/rollouts"] <= red["hvat/backward_passes"] * per_search, red


# Slow-marked in session 19 (~100 s: a second compile of the tiny HVAT step; test_train.py is
# the default run's longest file); the switch's validation is in test_config.py.
@pytest.mark.slow
def test_hvat_start_steps_delays_the_first_round(built):
    # train.hvat_start_steps=40 with 4 envs: no HVAT round before train step 10 (the default
    # plans from step 6 on, every 3 steps once learning and the model has had a round); the
    # HVAT buffer stays empty until then, and rounds run after it.
    cfg, _, init, train_step = built
    s, m = _chunk(init(jax.random.PRNGKey(0)), train_step, 8)
    assert int(s.seeds.hvat.size[0]) > 0 and _rounds_per_step(m)[6] > 0  # the default: at 6
    step_l, s_l = _variant_state(cfg, **{"train.hvat_start_steps": 40})
    s_l, m1 = _chunk(s_l, step_l, 8)
    assert int(s_l.seeds.hvat.size[0]) == 0 and _rounds_per_step(m1).sum() == 0
    s_l, m2 = _chunk(s_l, step_l, 8)  # steps 8-15: rounds at 12 and 15 only
    np.testing.assert_array_equal(np.flatnonzero(_rounds_per_step(m2)) + 8, [12, 15])
    assert int(s_l.seeds.hvat.size[0]) == 2 * cfg.train.plan_batch * cfg.planner.horizon


def test_round_schedule_counts_from_the_first_update():
    # The cpu-small budget at warm-up 80: 16 envs and sac.batch_size 256, so learning waits
    # for 256 rows, i.e. train step 15 (16 rows a step), not step 5; with plan_every 25 the
    # default's first round is step 25 (10 SAC-only updates), the option's step 15.
    f = step_lib.first_learning_step(80, 16, 256)
    assert f == 15
    assert step_lib.first_learning_step(1600, 16, 256) == 100  # the warm-up binds
    assert step_lib.first_learning_step(16, 4, 16) == 4  # tiny(): warm-up 4 steps
    assert step_lib.first_learning_step(0, 4, 16) == 3  # 16 rows after step 3
    assert step_lib.first_learning_step(0, 4, 18) == 4  # a partial step rounds up
    learning = range(f, 100)
    assert [s for s in learning if step_lib.round_due(s, 25, 0)] == [25, 50, 75]
    assert [s for s in learning if step_lib.round_due(s, 25, f)] == [15, 40, 65, 90]
    due = jax.jit(lambda s: step_lib.round_due(s, 25, 15))
    assert bool(due(jnp.int32(40))) and not bool(due(jnp.int32(25)))


# Slow-marked when written (session 43: a second compile of the tiny HVAT step, ~100 s, as the
# test above); the schedule itself is tested on plain ints just above.
@pytest.mark.slow
def test_rounds_at_first_update_plans_at_the_first_update(built):
    # tiny(): learning from train step 4 (warm-up 16 rows / 4 envs), model every 2, plan every
    # 3. Default: model rounds at 4, 6, ..., plans at 6 (the first multiple of 3 once the model
    # has had a round). With the option the first plan is at step 4 and then every 3.
    cfg, _, init, train_step = built
    _, m = _chunk(init(jax.random.PRNGKey(0)), train_step, 8)
    np.testing.assert_array_equal(np.flatnonzero(_rounds_per_step(m)), [6])
    step_a, s_a = _variant_state(cfg, **{"train.rounds_at_first_update": True})
    s_a, m_a = _chunk(s_a, step_a, 8)
    np.testing.assert_array_equal(np.flatnonzero(_rounds_per_step(m_a)), [4, 7])
    model_steps = np.asarray(s_a.seeds.dynamics.step)
    assert (model_steps == 2 * cfg.train.model_updates_per_round).all()  # rounds at 4 and 6
    assert int(s_a.seeds.hvat.size[0]) == 2 * cfg.train.plan_batch * cfg.planner.horizon


# Slow-marked in session 11 (335 s: the iLQR through MJX compiles on CPU; a diagnostic mode,
# train.hvat_dynamics="true"; kept out of the default run for its 15-minute budget).
@pytest.mark.slow
def test_hvat_solver_on_the_true_simulator_lowers_cost():
    # train.hvat_dynamics="true": the planning solve the train step calls, run on the
    # simulator itself; its plan must be the simulator's rollout of its controls and must
    # lower the cost of the policy's initial trajectory.
    cfg = tiny(**{"train.hvat_dynamics": "true", "planner.max_iterations": 3})
    env = dexjax.envs.make(cfg.env.task, cfg=cfg.env)
    agent = step_lib.make_agent(cfg, env.observation_size, env.action_size)
    k_reset, k_goal, k_agent, k_solve = jax.random.split(jax.random.key(0), 4)
    s0 = jax.vmap(env.reset)(jax.random.split(k_reset, 2)).s
    goals = jax.vmap(env.sample_goal)(jax.random.split(k_goal, 2))
    pol = agent.policy_params(agent.init(k_agent))
    solve = jax.jit(step_lib.make_hvat_solver(cfg, env, agent, env.true_model_step))
    X, U, info = solve((), pol, s0, goals, k_solve)
    assert X.shape == (2, cfg.planner.horizon + 1, env.state_size)
    assert np.all(np.asarray(info.cost_final) < np.asarray(info.cost_initial))
    roll = jax.vmap(lambda x0, u: planner.rollout(env.true_model_step, (), x0, u))(X[:, 0], U)
    np.testing.assert_allclose(roll, X, atol=1e-4)


@pytest.mark.slow
def test_hvat_on_the_true_simulator_stores_true_transitions():
    # The whole step with train.hvat_dynamics="true": no model, confidence 1, and every stored
    # HVAT transition is the simulator's (it would not be if the learned model planned).
    cfg = tiny(**{"train.hvat_dynamics": "true"})
    env = AutoReset(dexjax.envs.make(cfg.env.task, cfg=cfg.env))
    init, train_step = step_lib.make(cfg, env)
    s = jax.jit(init)(jax.random.PRNGKey(0))
    assert s.seeds.dynamics is None
    s, m = _chunk(s, train_step, 8)
    s, m = _chunk(s, train_step, 8)
    hv = s.seeds.hvat
    n = int(hv.size[0])
    assert n > 0 and float(np.asarray(m["hvat/rounds"]).sum()) > 0
    d = jax.tree.map(lambda x: x[0, :n], hv.data)
    np.testing.assert_array_equal(np.asarray(d.conf), 1.0)
    pred = jax.vmap(lambda a, b: env.true_model_step((), a, b))(d.s, d.action)
    np.testing.assert_allclose(pred, d.next_s, atol=1e-4)


def test_hvat_diagnostics_oracle():
    # An exact plan (the reference dynamics' own rollout) has zero error everywhere; moving
    # only its last state by d gives one-step error d / H (one transition of H wrong by d),
    # drift d at H and 0 at H // 2, a reward error equal to the cost change, and a confidence
    # that is lower exactly on the wrong transition correlates -1 with the error. The
    # function only needs env.true_model_step and env.cost, so a linear stand-in keeps this
    # test free of MJX compiles (the whole step with the simulator: the slow test below).
    import types

    cfg = tiny(**{"planner.horizon": 4})
    A_mat = jnp.array([[0.9, 0.1, 0.0], [0.0, 0.8, 0.2], [0.1, 0.0, 0.95]])
    B_mat = jnp.array([[0.1, 0.0], [0.0, 0.2], [0.05, 0.05]])
    env = types.SimpleNamespace(
        true_model_step=lambda p, x, u: A_mat @ x + B_mat @ jnp.clip(u, -1, 1),
        cost=lambda x, u, g: jnp.sum((x - g) ** 2) + 0.1 * jnp.sum(u**2),
        state_size=3, action_size=2)
    k_s0, k_goal, k_u, k_dyn = jax.random.split(jax.random.key(0), 4)
    B, H = 2, cfg.planner.horizon
    s0 = jax.random.normal(k_s0, (B, env.state_size))
    goals = jax.random.normal(k_goal, (B, env.state_size))
    d = 0.01
    U = jax.random.uniform(k_u, (B, H, env.action_size), minval=-0.5, maxval=0.5)
    X = jax.vmap(lambda x0, u: planner.rollout(env.true_model_step, (), x0, u))(s0, U)
    dstate = dexjax.dynamics.init(k_dyn, cfg.dynamics, env.state_size, env.action_size)
    real_s = X[:, :-1].reshape(B * H, -1)
    real_a = U.reshape(B * H, -1)
    pred = jax.vmap(lambda x, u: dexjax.dynamics.predict(dstate.params, x, u))(real_s, real_a)
    real = Transition(obs=None, action=real_a, reward=None, next_obs=None, terminated=None,
                      truncated=None, s=real_s, next_s=pred + 0.02, goal=None, conf=None)
    conf = jnp.ones((B * H,))
    diag = jax.jit(lambda X, c: step_lib.hvat_diagnostics(env, dstate.params, X, U, goals,
                                                          c, real))
    m = {k: float(v) for k, v in diag(X, conf).items()}
    for k in ("one_step_error", "relative_error", "reward_error", "reward_bias", "drift_mid",
              "drift_final", "conf_error_corr", "one_step_error_p95", "one_step_error_max"):
        assert abs(m[f"hvat_diag/{k}"]) < 2e-5, (k, m)
    # planned next states X[:, 1:H] are real states; only the final ones X[:, H] can be outside
    assert m["hvat_diag/outside_real_range"] <= 1 / H + 1e-6
    np.testing.assert_allclose(m["hvat_diag/one_step_error_real"], 0.02, rtol=1e-3)
    np.testing.assert_allclose(m["hvat_diag/relative_error_real"],
                               0.02 * real_s.size / float(jnp.abs(pred + 0.02 - real_s).sum()),
                               rtol=1e-3)
    X_bad = X.at[:, H].add(d)
    last = (jnp.arange(B * H) % H) == H - 1
    m = {k: float(v) for k, v in diag(X_bad, jnp.where(last, 0.5, 1.0)).items()}
    np.testing.assert_allclose(m["hvat_diag/one_step_error"], d / H, rtol=1e-3)
    np.testing.assert_allclose(m["hvat_diag/drift_final"], d, rtol=1e-3)
    assert abs(m["hvat_diag/drift_mid"]) < 2e-5
    dr = -(jax.vmap(env.cost)(X_bad[:, H], U[:, -1], goals)
           - jax.vmap(env.cost)(X[:, H], U[:, -1], goals))
    np.testing.assert_allclose(m["hvat_diag/reward_bias"], float(dr.sum()) / (B * H),
                               rtol=1e-3, atol=1e-7)
    np.testing.assert_allclose(m["hvat_diag/reward_error"], float(jnp.abs(dr).sum()) / (B * H),
                               rtol=1e-3, atol=1e-7)
    np.testing.assert_allclose(m["hvat_diag/conf_error_corr"], -1.0, atol=1e-4)
    # the tail: 2 of the 8 transitions are wrong by d in every component
    np.testing.assert_allclose(m["hvat_diag/one_step_error_max"], d, rtol=1e-3)
    np.testing.assert_allclose(m["hvat_diag/one_step_error_p95"], d, rtol=1e-3)
    m = {k: float(v) for k, v in diag(X.at[:, H].add(100.0), conf).items()}
    np.testing.assert_allclose(m["hvat_diag/outside_real_range"], 1 / H, rtol=1e-6)
    np.testing.assert_allclose(m["hvat_diag/one_step_error_max"], 100.0, rtol=1e-4)


def test_hvat_diagnostics_by_block_and_pointer_angle():
    # A stand-in pointer whose state is one block (cos, sin, theta_dot) turned by 0.1 u0 a step:
    # an exact plan has zero error in the block and the angle; turning every final planned
    # state by d more gives an angle error d / H per transition and d at H, the angle change
    # is the mean |0.1 u0|, and the block's relative error is its error over its true change.
    import types

    def turn(x, u):
        th = jnp.arctan2(x[1], x[0]) + 0.1 * jnp.clip(u[0], -1, 1)
        return jnp.stack([jnp.cos(th), jnp.sin(th), u[0]])

    env = types.SimpleNamespace(true_model_step=lambda p, x, u: turn(x, u),
                                cost=lambda x, u, g: jnp.sum((x[:2] - g) ** 2),
                                state_size=3, action_size=2,
                                state_blocks={"pointer": slice(0, 3)})
    cfg = tiny(**{"planner.horizon": 4})
    k_th, k_u, k_dyn = jax.random.split(jax.random.key(1), 3)
    B, H, d = 3, cfg.planner.horizon, 0.05
    th0 = jax.random.uniform(k_th, (B,), minval=-3.0, maxval=3.0)
    s0 = jnp.stack([jnp.cos(th0), jnp.sin(th0), jnp.zeros(B)], -1)
    U = jax.random.uniform(k_u, (B, H, env.action_size), minval=-1.0, maxval=1.0)
    X = jax.vmap(lambda x0, u: planner.rollout(env.true_model_step, (), x0, u))(s0, U)
    dstate = dexjax.dynamics.init(k_dyn, cfg.dynamics, env.state_size, env.action_size)
    flat_s, flat_a = X[:, :-1].reshape(B * H, -1), U.reshape(B * H, -1)
    real = Transition(obs=None, action=flat_a, reward=None, next_obs=None, terminated=None,
                      truncated=None, s=flat_s, next_s=X[:, 1:].reshape(B * H, -1), goal=None,
                      conf=None)
    goals = jnp.zeros((B, 2))
    diag = jax.jit(lambda X: step_lib.hvat_diagnostics(env, dstate.params, X, U, goals,
                                                       jnp.ones(B * H), real))
    m = {k: float(v) for k, v in diag(X).items()}
    for k in ("relative_error_pointer", "pointer_angle_error", "pointer_angle_drift_final"):
        assert abs(m[f"hvat_diag/{k}"]) < 2e-5, (k, m)
    np.testing.assert_allclose(m["hvat_diag/pointer_angle_change"],
                               float(jnp.abs(0.1 * U[..., 0]).mean()), rtol=1e-4)
    th_end = jnp.arctan2(X[:, H, 1], X[:, H, 0]) + d
    X_bad = X.at[:, H, 0].set(jnp.cos(th_end)).at[:, H, 1].set(jnp.sin(th_end))
    m = {k: float(v) for k, v in diag(X_bad).items()}
    np.testing.assert_allclose(m["hvat_diag/pointer_angle_error"], d / H, rtol=1e-3)
    np.testing.assert_allclose(m["hvat_diag/pointer_angle_drift_final"], d, rtol=1e-3)
    moved = float(jnp.abs(X[:, 1:] - X[:, :-1]).sum())
    wrong = float(jnp.abs(X_bad[:, H] - X[:, H]).sum())
    np.testing.assert_allclose(m["hvat_diag/relative_error_pointer"], wrong / moved, rtol=1e-3)
    # the real sample's error is the untrained model's own, so only its finiteness is checked
    assert np.isfinite(m["hvat_diag/relative_error_pointer_real"])
    # Real windows (here the simulator's own plans as logged trajectories, the second one
    # broken at its last step): the model's open-loop gap at H on the unbroken ones only.
    rows = Transition(obs=None, action=U, reward=None, next_obs=None, terminated=None,
                      truncated=None, s=X[:, :-1], next_s=X[:, 1:], goal=None, conf=None)
    valid = jnp.ones((B, H)).at[1, H - 1].set(0.0)
    m = jax.jit(lambda X: step_lib.hvat_diagnostics(env, dstate.params, X, U, goals,
                                                    jnp.ones(B * H), real, (rows, valid)))(X)
    ends = []
    for b in (0, 2):
        x = X[b, 0]
        for k in range(H):
            x = dexjax.dynamics.predict(dstate.params, x, U[b, k])
        ends.append(x)
    ends = jnp.stack(ends)
    true_end = X[jnp.array([0, 2]), H]
    np.testing.assert_allclose(m["hvat_diag/drift_final_real"],
                               float(jnp.abs(ends - true_end).mean()), rtol=1e-4)
    np.testing.assert_allclose(m["hvat_diag/real_windows_used"], 2 / 3, rtol=1e-6)
    th_m, th_t = jnp.arctan2(ends[:, 1], ends[:, 0]), jnp.arctan2(true_end[:, 1], true_end[:, 0])
    np.testing.assert_allclose(m["hvat_diag/pointer_angle_drift_final_real"],
                               float(jnp.abs(jnp.angle(jnp.exp(1j * (th_m - th_t)))).mean()),
                               rtol=1e-3)


@pytest.mark.slow  # a second compile of the whole HVAT step with the simulator inside (~200 s)
def test_hvat_diagnostics_leave_training_unchanged(built):
    # train.hvat_diagnostics only measures: the state after two chunks is bit-identical to
    # the plain step's, and the diagnostics are finite and averaged over planning steps only.
    from dexjax.train import sharding

    cfg, _, init, train_step = built
    cfg_d = cfg.replace(**{"train.hvat_diagnostics": True}).validate()
    b_d = train_loop._build(cfg_d)
    step_d = b_d.train_step
    s = init(jax.random.PRNGKey(0))
    s_d = sharding.init_sharded(b_d.init, jax.random.PRNGKey(0), b_d.shardings)
    for _ in range(2):
        s, m = _chunk(s, train_step, 8)
        s_d, m_d = _chunk(s_d, step_d, 8)
    for a, b in zip(jax.tree.leaves(s), jax.tree.leaves(s_d)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    diag = {k: v for k, v in m_d.items() if k.startswith("hvat_diag/")}
    blocks = b_d.eval_env.state_blocks  # reach: 5 blocks, a planned and a real error each
    assert len(diag) == 14 + 2 * len(blocks) and not any(k.startswith("hvat_diag/") for k in m)
    red = train_loop.reduce_chunk(m_d)
    assert float(np.asarray(m_d["hvat/rounds"]).sum()) > 0
    assert all(np.isfinite(red[k]) for k in diag)
    assert red["hvat_diag/one_step_error"] > 0 and red["hvat_diag/one_step_error_real"] > 0


def test_rollout_steps_trains_the_model_on_windows():
    # dynamics.rollout_steps = 3: the model round draws windows of one env's consecutive steps
    # (rows num_envs apart) and fits the multi-step term; the step runs, plans, and its model
    # metrics are finite, with the rollout term distinct from the one-step one.
    cfg = tiny(**{"dynamics.rollout_steps": 3, "dynamics.chi": 0.0})
    b = train_loop._build(cfg)
    from dexjax.train import sharding

    s = sharding.init_sharded(b.init, jax.random.PRNGKey(0), b.shardings)
    for _ in range(3):
        s, m = _chunk(s, b.train_step, 8)
    red = train_loop.reduce_chunk(m)
    assert float(np.asarray(m["hvat/rounds"]).sum()) > 0
    assert np.isfinite(red["dynamics/rollout_loss"]) and np.isfinite(red["dynamics/reg_loss"])
    assert red["dynamics/rollout_loss"] != red["dynamics/reg_loss"]
    assert int(np.asarray(s.seeds.dynamics.step).min()) > 0


def test_per_seed_squeeze_equals_vmap():
    # One seed runs unbatched (no size-1 batch axis); it must equal the vmap it replaces.
    def fn(tree, scale):
        return {"y": tree["a"] @ tree["b"] * scale}, jnp.sum(tree["a"])

    key_a, key_b = jax.random.split(jax.random.key(0))
    tree = {"a": jax.random.normal(key_a, (1, 3, 4)), "b": jax.random.normal(key_b, (1, 4, 2))}
    got = step_lib._per_seed(fn, 1, in_axes=(0, None))(tree, 2.0)
    want = jax.vmap(fn, in_axes=(0, None))(tree, 2.0)
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-6)
    # Seeds in turn (lax.map, used for planning on the simulator) equal the vmap too.
    tree3 = jax.tree.map(lambda x: jnp.concatenate([x, 2 * x, -x]), tree)
    got = step_lib._per_seed(lambda t: fn(t, 2.0), 3, sequential=True)(tree3)
    want = jax.vmap(lambda t: fn(t, 2.0))(tree3)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-6)


def test_step_envs_flat_vmap_equals_the_nested_vmap():
    """``step_envs`` steps the [S, N] envs as one flat vmap; every (seed, env) pair must get
    its own state and action back in place (S != N so a transposed or mis-tiled flattening
    shows), empty leaves (MJX's contact arrays) included."""

    class Env:
        @staticmethod
        def step(state, action):
            return {"x": state["x"] * 2.0 + action.sum(), "e": state["e"],
                    "i": state["i"] + jnp.arange(3)}

    S, N = 2, 5
    key_x, key_a = jax.random.split(jax.random.key(1))
    states = {"x": jax.random.normal(key_x, (S, N, 4)), "e": jnp.zeros((S, N, 0)),
              "i": jnp.arange(S * N * 3).reshape(S, N, 3)}
    action = jax.random.normal(key_a, (S, N, 2))
    got = step_lib.step_envs(Env, states, action)
    want = jax.vmap(jax.vmap(Env.step))(states, action)
    for k in want:
        assert got[k].shape == want[k].shape, (k, got[k].shape)
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]), err_msg=k)


def test_bad_config_raises_before_compiling(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("compiled/built something before validating")

    monkeypatch.setattr(step_lib, "make", boom)
    with pytest.raises(ValueError, match="train.num_envs"):
        dexjax.train(Config().replace(**{"train.num_envs": 0}))
    with pytest.raises(ValueError, match="replay.hvat_fraction"):
        dexjax.train(Config().replace(**{"replay.hvat_fraction": 2.0}))


def test_fresh_run_never_mixes_with_an_old_one(tmp_path, monkeypatch):
    """A fresh run into a named folder that already holds a run is refused before anything is
    built (its metrics.jsonl would interleave with the old one's); unnamed runs started in the
    same second get distinct folders."""
    def boom(*a, **k):
        raise AssertionError("built something before checking the run folder")

    monkeypatch.setattr(step_lib, "make", boom)
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "metrics.jsonl").write_text('{"step": 1}\n')
    cfg = Config().replace(**{"train.run_dir": str(tmp_path), "train.run_name": "taken"})
    with pytest.raises(FileExistsError, match="already holds a run.*resume="):
        dexjax.train(cfg)
    assert (tmp_path / "taken" / "metrics.jsonl").read_text() == '{"step": 1}\n'
    from dexjax.train import loop

    monkeypatch.setattr(loop.time, "strftime", lambda fmt: "20261216-000000")
    unnamed = Config().replace(**{"train.run_dir": str(tmp_path)})
    dirs = [loop._make_run_dir(unnamed, None) for _ in range(3)]
    assert [d.name for d in dirs] == ["20261216-000000", "20261216-000000-2",
                                      "20261216-000000-3"]


# The GAN-off run is slow-marked: it is one more full HVAT compile (~80 s of the CPU suite's
# 15-minute budget), and chi = 0 itself is covered by test_dynamics (chi 0 == regression).
@pytest.mark.parametrize("hvat, chi, seeds", [
    (False, 0.4, 2), pytest.param(True, 0.0, 1, marks=pytest.mark.slow)])
def test_switch_smoke(tmp_path, hvat, chi, seeds, compile_log):
    # HVAT off (plain SAC, here with 2 seeds vmapped in one jit and a video) and GAN off.
    cfg = tiny(**{"train.hvat": hvat, "dynamics.chi": chi, "train.run_dir": str(tmp_path),
                  "train.checkpoint_every": 0, "train.total_env_steps": 32,
                  "train.num_seeds": seeds, "train.video_every": 1 if seeds > 1 else 0,
                  "sac.confidence_weighting": hvat})
    res = dexjax.train(cfg)
    # The chunk compiles once, ahead of time on the background thread
    # (loop.schedule_compiles), and its later calls reuse that executable; the evaluation
    # episode compiles once, at its first call.
    chunk_threads = [th for p, th in compile_log if p == "jit(run_chunk)"]
    assert len(chunk_threads) == 1, compile_log
    assert chunk_threads[0].startswith("dexjax-compile"), compile_log
    assert [p for p, _ in compile_log].count("jit(episodes)") == 1, compile_log
    last = res.history[-1]
    assert np.isfinite(last["eval/return"])
    assert all(np.isfinite(v) for k, v in last.items() if k.startswith("agent/"))
    # wall-clock to each row (issue 8's time-to-score): grows, and covers the chunks' own time
    wall = [h["train/wall_seconds"] for h in res.history]
    assert all(b > a for a, b in zip(wall, wall[1:]))
    assert all(w >= c for w, c in zip(wall, np.cumsum([h["train/chunk_seconds"]
                                                        for h in res.history])))
    assert (res.run_dir / "metrics.jsonl").exists() and (res.run_dir / "config.json").exists()
    assert (res.run_dir / "learning_curve.png").exists()
    assert res.state.seeds.episode_return.shape == (seeds, cfg.train.num_envs)
    # The evaluator (compiled once per build) returns what the video renders: each seed's
    # first episode's qpos [S, T, nq], beside the metrics the last row logged.
    b = train_loop._build(cfg)
    metrics, qpos = b.evaluate(res.state.seeds.agent)
    assert qpos.shape == (seeds, cfg.train.eval_episode_length, b.eval_env.mj_model.nq)
    assert np.isfinite(np.asarray(qpos)).all()
    np.testing.assert_allclose(float(np.mean(metrics["return"])), last["eval/return"], rtol=1e-6)
    if seeds > 1:
        # Independent seeds: different per-seed parameters and evaluation returns.
        w = jax.tree.leaves(res.state.seeds.agent)[0]
        assert not np.array_equal(np.asarray(w[0]), np.asarray(w[1]))
        assert last["eval/return/seed0"] != last["eval/return/seed1"]
        videos = list((res.run_dir / "videos").glob("*.gif"))
        if not videos:
            pytest.skip("no headless GL backend on this machine: video not written")
        assert videos[0].stat().st_size > 0


_BEFORE_TRACE = """
import json, sys, traceback
import jax
from jax._src import monitoring
compiles = []

def span(event, start, end, **kw):
    if "backend_compile" in event:
        frames = [f for f in traceback.extract_stack() if "/dexjax/" in f.filename]
        compiles.append([kw.get("fun_name"), frames[-1].line if frames else ""])

monitoring.register_event_time_span_listener(span)
from tests.test_train import tiny
from dexjax import autotune
from dexjax.train import loop
seeded = []
autotune.seed_for_run = lambda *a: seeded.append([list(a), len(compiles)]) or 0

def stop(*a, **k):
    print(json.dumps({"compiles": compiles, "orbax": "orbax.checkpoint" in sys.modules,
                      "seeded": seeded}))
    sys.exit(0)

loop.schedule_compiles = stop
import dexjax
dexjax.train(tiny(**{"train.run_dir": sys.argv[1]}))
"""


def test_no_eager_device_op_before_the_chunk_trace_but_mjx_setup(tmp_path):
    """Between ``dexjax.train``'s start and the chunk's trace nothing runs on the device but
    MJX's own model and data set-up: every eager op there is a small compile on the cold
    start's longest path (session 52: the evaluation keys, ``PRNGKey``, the hand's constants
    and the replay example took 18 of them), and orbax is not imported yet. A fresh process,
    so no earlier test's eager compile is cached; fails when any of those comes back."""
    import json
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run([sys.executable, "-c", _BEFORE_TRACE, str(tmp_path)], cwd=root,
                       capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": root})
    assert r.returncode == 0, r.stderr[-3000:]
    seen = json.loads(r.stdout.strip().splitlines()[-1])
    compiles = seen["compiles"]
    # orbax's import (~0.4 s) waits until the chunk is compiling too
    assert not seen["orbax"], "orbax was imported before the chunk's trace"
    allowed = ("put_model(", "make_data(")
    stray = [c for c in compiles if not any(a in c[1] for a in allowed)]
    assert not stray, f"eager compiles before the chunk's trace: {stray}"
    # the shipped autotune table is offered once, before any compile (train.autotune_table)
    assert seen["seeded"] == [[[True, "cpu"], 0]], seen["seeded"]


def test_lowered_schedule_compiles_each_program_once_in_the_background(tmp_path, monkeypatch,
                                                                       compile_log):
    """``PRECOMPILE = "lowered"`` through ``dexjax.train``: the chunk and the evaluation
    episode each compile exactly once, on background threads (the calls reuse those
    executables), while the initialiser compiles on the caller's thread."""
    monkeypatch.setattr(train_loop, "PRECOMPILE", "lowered")
    cfg = tiny(**{"train.hvat": False, "train.seed": 51, "train.run_dir": str(tmp_path),
                  "train.checkpoint_every": 0, "train.total_env_steps": 64})
    res = dexjax.train(cfg)
    assert len(res.history) == 2 and np.isfinite(res.history[-1]["eval/return"]), res.history
    for program in ("jit(run_chunk)", "jit(episodes)"):
        threads = [th for p, th in compile_log if p == program]
        assert len(threads) == 1, (program, compile_log)
        assert threads[0].startswith("dexjax-compile"), (program, compile_log)
    assert [th for p, th in compile_log if p == "jit(init)"] == ["MainThread"], compile_log


_ALL = ({"chunk", "episodes"}, "dexjax-compile")


@pytest.mark.parametrize("mode,background,lower_thread", [
    ("chunk", {"chunk"}, "MainThread"), ("all", *_ALL), (False, set(), None),
    ("lowered", {"chunk", "episodes"}, "MainThread"),
    ("auto", *_ALL), (True, *_ALL)])  # "auto" (True) is "all" on the CPU backend
def test_schedule_compiles_modes(monkeypatch, mode, background, lower_thread):
    """``loop.PRECOMPILE``'s schedules: ``"chunk"`` lowers the chunk on the caller's thread
    (its trace first and alone) and compiles it in the background; ``"lowered"`` lowers the
    chunk and then the episode on the caller's thread and compiles each in the background,
    the chunk's compile started before the episode is lowered; ``"all"`` lowers and
    compiles both programs on background threads, and is what ``"auto"`` / True pick on the
    CPU; False starts nothing; anything else is rejected before anything is lowered."""
    assert jax.default_backend() == "cpu"
    import threading

    lowered_on, compile_started = {}, {}
    chunk_compiling = threading.Event()

    class Lowered:  # a jax Lowered that says when its compile starts
        def __init__(self, name, lowered):
            self.name, self.lowered = name, lowered

        def compile(self):
            if self.name == "chunk":
                chunk_compiling.set()
            return self.lowered.compile()

    def lowering(name, fn):
        def thunk():
            lowered_on[name] = threading.current_thread().name
            compile_started[name] = chunk_compiling.wait(5.0) if name == "episodes" else None
            return Lowered(name, fn.lower(jnp.ones(3)))
        return thunk

    chunk, episodes = jax.jit(lambda x: x + 1), jax.jit(lambda x: x * 2)
    monkeypatch.setattr(train_loop, "PRECOMPILE", mode)
    got = train_loop.schedule_compiles(lowering("chunk", chunk), lowering("episodes", episodes))
    assert set(got) == background, got
    outs = {k: f.result()(jnp.ones(3)) for k, f in got.items()}
    for name in outs:
        np.testing.assert_allclose(outs[name], 2.0)
        assert lowered_on[name].startswith(lower_thread), (name, lowered_on)
    assert set(lowered_on) == background, lowered_on
    if mode == "lowered":  # the chunk compiles while the episode is lowered
        assert compile_started["episodes"], "the chunk's compile had not started"
    monkeypatch.setattr(train_loop, "PRECOMPILE", "sometimes")
    with pytest.raises(ValueError, match="PRECOMPILE"):
        train_loop.schedule_compiles(lowering("x", chunk), lowering("y", episodes))
    assert "x" not in lowered_on and "y" not in lowered_on, lowered_on


def test_cond_or_zeros_traces_its_branch_once_and_zeroes_the_skip():
    """``step._cond_or_zeros`` runs ``fn`` or returns its first argument with zero metrics;
    ``fn`` is traced once, not once for the skip branch's shapes and again for the cond (the
    chunk's trace paid that for every round kind)."""
    traces = []

    def fn(x, y):
        traces.append(1)
        return x + y, {"m": (x * y).sum(), "n": jnp.ones((2,), jnp.int32)}

    run = jax.jit(lambda p, x, y: step_lib._cond_or_zeros(p, fn, x, y))
    x, y = jnp.arange(3.0), jnp.full((3,), 2.0)
    out, m = run(True, x, y)
    assert len(traces) == 1, f"fn traced {len(traces)} times"
    np.testing.assert_allclose(out, x + y)
    np.testing.assert_allclose(m["m"], 6.0)
    np.testing.assert_array_equal(m["n"], [1, 1])
    out, m = run(False, x, y)
    np.testing.assert_allclose(out, x)
    np.testing.assert_allclose(m["m"], 0.0)
    np.testing.assert_array_equal(m["n"], [0, 0])
    assert m["n"].dtype == jnp.int32, m["n"].dtype


def test_batched_episodes_equal_the_per_episode_scan():
    """``make_batched_episodes`` (the time loop outside the vmaps) gives the episodes of
    ``make_episode`` vmapped over episodes and seeds (the scan inside, the form it replaced):
    a policy that depends on its seed's parameters, the step key and the observation, so a
    wrong axis, key or episode-0 record shows up. A 2-D point env with the raw env's
    interface (``obs``, ``reward``, ``metrics["distance"]``) keeps it to seconds; the
    evaluator's own use on the hand env is the smoke and random-reference tests'."""
    from flax import struct

    from dexjax.train import evaluate as ev

    @struct.dataclass
    class St:
        obs: jax.Array
        reward: jax.Array
        metrics: dict

    class Env:
        action_size = 2

        def reset(self, key):
            pos = jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0)
            return St(obs=pos, reward=jnp.zeros(()), metrics={"distance": jnp.linalg.norm(pos)})

        def step(self, st, a):
            pos = st.obs + 0.2 * a
            d = jnp.linalg.norm(pos)
            return St(obs=pos, reward=1.0 - d, metrics={"distance": d})

    env, length = Env(), 6
    keys = ev.eval_keys(3, 3)
    act_keys = jax.random.split(jax.random.PRNGKey(7), 3)
    gains = jnp.array([0.3, -0.7])                                  # S = 2 "policies"

    def act(policy, obs, k):
        g, flip = policy
        a = jnp.tanh(g * obs[:env.action_size] + 0.1 * jax.random.normal(k, (env.action_size,)))
        return jnp.where(flip, -a, a)

    record = lambda st: st.obs  # noqa: E731
    one = ev.make_episode(env, length, act, record=record)
    ref_m, ref_q = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0, 0)),
                                    in_axes=((0, None), None, None)))(
        (gains, jnp.asarray(True)), keys, act_keys)                # [S, E], [S, E, T, 2]
    run = ev.make_batched_episodes(env, length, act, record=record)
    got_m, got_q = jax.jit(lambda g: run((g, jnp.asarray(True)), (0, None), 2, keys,
                                         act_keys))(gains)
    for name in ("return", "distance_mean", "distance_final"):
        assert got_m[name].shape == (2, 3), (name, got_m[name].shape)
        np.testing.assert_allclose(got_m[name], ref_m[name], rtol=1e-5, atol=1e-6,
                                   err_msg=name)
    assert got_q.shape == (2, length, 2), got_q.shape
    np.testing.assert_allclose(got_q, ref_q[:, 0], rtol=1e-5, atol=1e-6)
    assert not np.allclose(got_m["return"][0], got_m["return"][1]), "seeds must differ"


def test_random_reference_reuses_the_policy_evaluation(built):
    """``evaluate_random(agent_states)`` runs evaluate's compiled episode program (no new
    trace) and gives the random-only program's returns; it is not the policy's evaluation."""
    cfg, b, init, _ = built
    agent = init(jax.random.PRNGKey(0)).seeds.agent
    policy_metrics, _ = b.evaluate(agent)  # compiles the one episode program
    traces = []

    def listener(event, duration, **kw):
        if event == "/jax/core/compile/jaxpr_trace_duration":
            traces.append(kw.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        rnd = jax.device_get(b.evaluate_random(agent))
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    # (taking seed 0's row is a tiny eager op that may trace; the episodes must not)
    assert not {"episodes", "random_only"} & set(traces), traces
    ref = jax.device_get(b.evaluate_random())  # random-only program (what the oracle uses)
    assert rnd["return"].shape == ref["return"].shape == (cfg.train.eval_episodes,)
    np.testing.assert_allclose(rnd["return"], ref["return"], rtol=1e-5, atol=1e-5)
    assert not np.allclose(rnd["return"], np.asarray(policy_metrics["return"])[0])


def test_compiler_options_reach_every_program_of_a_run(built):
    """``train.triton_gemm=False`` -> ``xla_gpu_enable_triton_gemm=False`` for the run's
    programs, and each entry point (the chunk, the initialiser, the evaluation episode)
    really compiles with what it is given: an option XLA does not know fails each compile,
    naming it (the oracle that the options are not dropped on the way)."""
    cfg, b, _, train_step = built
    assert step_lib.compiler_options(cfg) is None
    opts = step_lib.compiler_options(cfg.replace(**{"train.triton_gemm": False}))
    assert opts == {"xla_gpu_enable_triton_gemm": False}, opts
    assert step_lib.chunk_runner(None) is step_lib.run_chunk
    assert step_lib.chunk_runner(opts) is step_lib.chunk_runner(dict(opts)), "one twin per set"
    assert step_lib.chunk_runner(opts) is not step_lib.run_chunk
    from dexjax.train import evaluate as ev
    from dexjax.train import sharding

    bogus = {"dexjax_no_such_xla_option": True}
    key = jax.random.PRNGKey(0)
    abstract = jax.eval_shape(b.init, key)
    with pytest.raises(Exception, match="dexjax_no_such_xla_option"):
        step_lib.chunk_runner(bogus).lower(abstract, train_step, 2).compile()
    with pytest.raises(Exception, match="dexjax_no_such_xla_option"):
        sharding.init_sharded(b.init, key, b.shardings, bogus)
    evaluate, _ = ev.make_evaluator(b.eval_env, b.agent, 1, 2, 0, bogus)
    with pytest.raises(Exception, match="dexjax_no_such_xla_option"):
        evaluate(abstract.seeds.agent)


def test_triton_gemm_off_trains_bit_identically_on_cpu(built, tmp_path):
    """A run with ``train.triton_gemm=False`` goes through its own jitted chunk (one compile)
    and, on the CPU (no Triton there), reaches the same state bit for bit as the default
    chunk from the same key."""
    cfg, _, init, train_step = built
    off = tiny(**{"train.triton_gemm": False, "train.total_env_steps": 32,
                  "train.checkpoint_every": 0, "train.run_dir": str(tmp_path)})
    res = dexjax.train(off)
    runner = train_loop._build(off).run_chunk
    assert runner is step_lib.chunk_runner(step_lib.compiler_options(off))
    assert runner is not step_lib.run_chunk
    assert runner._cache_size() == 1, runner._cache_size()
    ref, _ = _chunk(init(jax.random.PRNGKey(off.train.seed)), train_step, cfg.train.chunk_length)
    for a, b in zip(jax.tree.leaves(res.state), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_resume_equals_uninterrupted_and_corrupt_fallback(tmp_path):
    # 2 chunks uninterrupted vs 1 chunk, stop, resume for the second: bit-identical on CPU.
    full = tiny(**{"train.run_dir": str(tmp_path), "train.run_name": "full"})
    res_full = dexjax.train(full)
    half = tiny(**{"train.run_dir": str(tmp_path), "train.run_name": "half",
                   "train.total_env_steps": 32})
    dexjax.train(half)
    res_resumed = dexjax.train(full.replace(**{"train.run_name": "half"}),
                               resume=str(tmp_path / "half"))
    for a, b in zip(jax.tree.leaves(res_full.state), jax.tree.leaves(res_resumed.state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # The three calls differ only in host-loop fields: one build (one compile) serves all.
    from dexjax.train import loop

    assert loop._build(half) is loop._build(full)
    assert [h["env_steps"] for h in res_resumed.history] == [32, 64]
    assert res_full.history[-1]["eval/return"] == res_resumed.history[-1]["eval/return"]
    # A config that differs in more than the budget is refused on resume, naming the field.
    with pytest.raises(ValueError, match="sac.learning_rate"):
        dexjax.train(full.replace(**{"train.run_name": "half", "sac.learning_rate": 1e-3}),
                     resume=str(tmp_path / "half"))

    # Corruption: cut the newest checkpoint's largest file in half (a write interrupted
    # mid-way); it is detected, naming the step, and the previous checkpoint is used.
    ckpt_dir = res_full.run_dir / "checkpoints"
    steps = sorted(int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit())
    assert len(steps) >= 2
    files = [f for f in (ckpt_dir / str(steps[-1])).rglob("*") if f.is_file()]
    victim = max(files, key=lambda f: f.stat().st_size)
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    from dexjax.checkpoint import Checkpointer

    mgr = Checkpointer(ckpt_dir, max_to_keep=full.train.max_checkpoints)
    with pytest.raises(Exception, match=f"step {steps[-1]}"):
        mgr.restore(res_full.state, step=steps[-1])
    _, _, extra = mgr.restore(res_full.state)
    assert int(extra["chunk"]) == steps[-2]
    shutil.rmtree(tmp_path, ignore_errors=True)


@pytest.mark.slow
def test_tiny_learning_run_beats_random(tmp_path):
    cfg = Config().replace(**{
        "train.run_dir": str(tmp_path), "train.hvat": False, "train.total_env_steps": 20_000,
        "train.num_envs": 8, "train.warmup_steps": 1000, "train.chunk_length": 250,
        "sac.hidden_sizes": (64, 64), "env.episode_length": 100, "train.eval_episodes": 8,
        "train.eval_episode_length": 100, "train.checkpoint_every": 0,
        "train.tensorboard": False, "train.progress": False}).validate()
    res = dexjax.train(cfg)
    final = res.history[-1]["eval/return"]
    assert final > res.random_return + 0.3 * abs(res.random_return), (final, res.random_return)
