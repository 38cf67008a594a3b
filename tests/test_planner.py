"""Adaptive iLQR kernel: Riccati oracle, monotone line search, μ growth, NaN rejection,
vmap == loop, no retrace, pendulum swing-up, MPC, and the MJX reach task (slow).

Float64 is switched on per test with ``jax.enable_x64(True)`` (a context manager), so it
does not leak into other test files. Dynamics and costs are module-level functions: the
solver's jit cache keys on them, so tests reuse compiled programs.
"""

import dataclasses
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dexjax import planner
from dexjax.config import PlannerConfig
from dexjax.planner import costs

H_LQ, N_LQ, M_LQ = 12, 4, 2


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


# ---------------------------------------------------------------------- linear-quadratic oracle
def linear(p, x, u):
    A, B = p
    return A @ x + B @ u


def quadratic(p, x, u, t):
    Q, R, Qf = p
    return jnp.where(t == H_LQ, x @ Qf @ x, x @ Q @ x + u @ R @ u)


def _lq_problem(seed):
    rng = np.random.default_rng(seed)
    A = np.eye(N_LQ) + 0.2 * rng.normal(size=(N_LQ, N_LQ))
    B = rng.normal(size=(N_LQ, M_LQ))
    Q = np.diag(rng.uniform(0.5, 2.0, N_LQ))
    R = np.diag(rng.uniform(0.05, 0.5, M_LQ))
    Qf = 5.0 * np.eye(N_LQ)
    return A, B, Q, R, Qf, rng.normal(size=N_LQ)


def _riccati(A, B, Q, R, Qf, x0, H):
    """Finite-horizon discrete LQR for J = sum x'Qx + u'Ru + x_H' Qf x_H (numpy oracle)."""
    P, gains = Qf, []
    for _ in range(H):
        K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A + B @ K)
        gains.append(K)
    x, U, J = x0, [], 0.0
    for K in reversed(gains):
        u = K @ x
        J += x @ Q @ x + u @ R @ u
        U.append(u)
        x = A @ x + B @ u
    return np.array(U), J + x @ Qf @ x


@pytest.mark.parametrize("line_search,regularization,second_order", [
    ("sequential", "state", False), ("parallel", "state", False),
    ("sequential", "control", True)])
def test_lq_matches_riccati(x64, line_search, regularization, second_order):
    A, B, Q, R, Qf, x0 = _lq_problem(0)
    U_star, J_star = _riccati(A, B, Q, R, Qf, x0, H_LQ)
    cfg = PlannerConfig(horizon=H_LQ, max_iterations=50, tolerance=1e-13,
                        line_search=line_search, regularization=regularization,
                        second_order=second_order)
    X, U, info = planner.ilqr(linear, quadratic, jnp.asarray(x0), jnp.zeros((H_LQ, M_LQ)), cfg,
                              (jnp.asarray(A), jnp.asarray(B)),
                              (jnp.asarray(Q), jnp.asarray(R), jnp.asarray(Qf)))
    assert X.shape == (H_LQ + 1, N_LQ) and U.dtype == jnp.float64
    np.testing.assert_allclose(U, U_star, atol=1e-5)
    np.testing.assert_allclose(info.cost_final, J_star, rtol=1e-8)
    assert bool(info.converged) and int(info.num_backward_failures) == 0
    assert float(info.alpha) == 1.0  # exact Newton steps on an LQ problem


def test_indefinite_cost_raises_mu_without_nan(x64):
    """Negative curvature in u (l_uu = -2 I) makes Q_uu indefinite: the backward pass fails,
    μ grows until μ_max and the initial (best) trajectory comes back, finite."""
    A, B, Q, R, Qf, x0 = _lq_problem(1)
    for reg in ("state", "control"):
        cfg = PlannerConfig(horizon=H_LQ, regularization=reg)
        U0 = 0.1 * jnp.ones((H_LQ, M_LQ))
        X, U, info = planner.ilqr(linear, quadratic, jnp.asarray(x0), U0, cfg,
                                  (jnp.asarray(A), 0.01 * jnp.asarray(B)),
                                  (jnp.asarray(Q), -jnp.eye(M_LQ), jnp.asarray(Qf)))
        assert int(info.num_backward_failures) >= 1
        assert float(info.mu) > cfg.mu_max and not bool(info.converged)
        assert np.all(np.isfinite(X)) and np.all(np.isfinite(U))
        assert float(info.cost_final) <= float(info.cost_initial)


def test_max_retries_caps_the_lm_retries_of_an_iteration(x64):
    """``max_retries = k``: an iteration takes at most 1 + k backward passes, then the problem
    gives up as past μ_max (the indefinite problem above: its first pass fails, so it stops
    after exactly 1 + k passes in its first iteration, with the initial trajectory); a cap
    above the schedule's own count changes nothing."""
    A, B, Q, R, Qf, x0 = _lq_problem(1)
    args = (linear, quadratic, jnp.asarray(x0), 0.1 * jnp.ones((H_LQ, M_LQ)))
    params = ((jnp.asarray(A), 0.01 * jnp.asarray(B)),
              (jnp.asarray(Q), -jnp.eye(M_LQ), jnp.asarray(Qf)))
    ref_cfg = PlannerConfig(horizon=H_LQ)
    X0, U0, i0 = planner.ilqr(*args, ref_cfg, *params)
    assert int(i0.num_backward_passes) == 4, i0  # at mu0 = 0.1, 0.18, 0.49, 1.97; then 12.0
    for k in (0, 2):
        X, U, info = planner.ilqr(*args, dataclasses.replace(ref_cfg, max_retries=k), *params)
        assert int(info.num_backward_passes) == 1 + k and int(info.iterations) == 1, (k, info)
        assert not bool(info.converged) and float(info.mu) <= ref_cfg.mu_max
        np.testing.assert_array_equal(U, args[3])
        assert float(info.cost_final) == float(info.cost_initial)
    for k in (3, 50):  # 3 retries after the first pass: the schedule's own count here
        X, U, info = planner.ilqr(*args, dataclasses.replace(ref_cfg, max_retries=k), *params)
        for a, b in zip(jax.tree.leaves((X, U, info)), jax.tree.leaves((X0, U0, i0))):
            np.testing.assert_array_equal(a, b)


# ---------------------------------------------------------------------- random nonlinear problems
N_NL, M_NL, HID = 3, 2, 8


def mlp_dynamics(p, x, u):
    h = jnp.tanh(p["W1"] @ jnp.concatenate([x, u]) + p["b1"])
    return x + 0.3 * jnp.tanh(p["W2"] @ h)


def goal_cost(goal, x, u, t):
    d = jnp.sum(costs.smooth_distance(x - goal))
    return jnp.where(t == 10, 5.0 * d, d + 0.1 * jnp.sum(costs.u_shaped(u)))


def _mlp_params(key, scale=1.5):
    k1, k2, k3 = jax.random.split(key, 3)
    return {"W1": scale * jax.random.normal(k1, (HID, N_NL + M_NL)),
            "b1": jax.random.normal(k2, (HID,)),
            "W2": scale * jax.random.normal(k3, (N_NL, HID))}


def _batch(cfg, params, X0, U0, goals):
    return jax.vmap(lambda x0, U, g: planner.ilqr(mlp_dynamics, goal_cost, x0, U, cfg, params, g))(
        X0, U0, goals)


@pytest.mark.parametrize("line_search", ["sequential", "parallel"])
def test_line_search_never_increases_cost(x64, line_search):
    cfg = PlannerConfig(horizon=10, line_search=line_search)
    key = jax.random.PRNGKey(0)
    for _ in range(3):
        kp, kx, ku, kg, key = jax.random.split(key, 5)
        params = _mlp_params(kp)
        X0 = jax.random.normal(kx, (16, N_NL))
        U0 = jax.random.normal(ku, (16, 10, M_NL))
        goals = 2.0 * jax.random.normal(kg, (16, N_NL))
        X, U, info = _batch(cfg, params, X0, U0, goals)
        assert np.all(np.asarray(info.cost_final) <= np.asarray(info.cost_initial))
        assert np.mean(np.asarray(info.cost_final) < np.asarray(info.cost_initial)) > 0.9
        # The returned trajectory is the rollout of the returned controls, at the reported cost.
        Xr = jax.vmap(lambda x0, U: planner.rollout(mlp_dynamics, params, x0, U))(X0, U)
        np.testing.assert_allclose(X, Xr, atol=1e-10)
        Jr = jax.vmap(lambda g, X, U: planner.trajectory_cost(goal_cost, g, X, U))(goals, X, U)
        np.testing.assert_allclose(info.cost_final, Jr, rtol=1e-10)


def test_vmap_equals_python_loop(x64):
    # Few iterations: on these non-convex problems with mu -> 0, batched vs unbatched matmul
    # rounding (1e-16) grows ~10x every couple of iterations (measured: 3e-10 after 8).
    cfg = PlannerConfig(horizon=10, max_iterations=6)
    kp, kx, kg = jax.random.split(jax.random.PRNGKey(1), 3)
    params = _mlp_params(kp)
    X0 = jax.random.normal(kx, (4, N_NL))
    U0 = jnp.zeros((4, 10, M_NL))
    goals = jax.random.normal(kg, (4, N_NL))
    Xb, Ub, infob = _batch(cfg, params, X0, U0, goals)
    for i in range(4):
        X, U, info = planner.ilqr(mlp_dynamics, goal_cost, X0[i], U0[i], cfg, params, goals[i])
        np.testing.assert_allclose(Ub[i], U, atol=1e-8)
        np.testing.assert_allclose(Xb[i], X, atol=1e-8)
        assert int(infob.iterations[i]) == int(info.iterations)
        np.testing.assert_allclose(infob.cost_final[i], info.cost_final, rtol=1e-10)


TRACES = []


def counted_dynamics(p, x, u):
    TRACES.append(1)  # runs only while tracing
    return mlp_dynamics(p, x, u)


def test_new_params_do_not_retrace():
    cfg = PlannerConfig(horizon=10, max_iterations=3)
    x0, U0, g = jnp.zeros(N_NL), jnp.zeros((10, M_NL)), jnp.ones(N_NL)
    planner.ilqr(counted_dynamics, goal_cost, x0, U0, cfg, _mlp_params(jax.random.PRNGKey(2)), g)
    n = len(TRACES)
    assert n > 0
    _, _, info = planner.ilqr(counted_dynamics, goal_cost, x0, U0, cfg,
                              _mlp_params(jax.random.PRNGKey(3)), 2.0 * g)
    assert len(TRACES) == n and int(info.iterations) >= 1


def nan_region_dynamics(p, x, u):
    """Linear dynamics that return NaN once x[0] > 0.5 (a 'hole' in a learned model)."""
    xn = x + 0.2 * jnp.concatenate([u, u[:1]])
    return jnp.where(xn[0] > 0.5, jnp.nan, xn)


@pytest.mark.parametrize("line_search", ["sequential", "parallel"])
def test_nan_dynamics_are_rejected(x64, line_search):
    cfg = PlannerConfig(horizon=10, line_search=line_search)
    goal = jnp.array([2.0, 1.0, 1.0])  # beyond the NaN boundary: full steps hit it
    X, U, info = planner.ilqr(nan_region_dynamics, goal_cost, jnp.zeros(N_NL),
                              jnp.zeros((10, M_NL)), cfg, (), goal)
    assert np.all(np.isfinite(X)) and np.all(np.isfinite(U))
    assert np.isfinite(float(info.cost_final))
    assert float(info.cost_final) < float(info.cost_initial)
    assert float(X[:, 0].max()) <= 0.5


def test_nan_initial_trajectory_is_not_propagated(x64):
    """An initial plan that already enters the NaN region costs +inf; the solver returns it
    unchanged (its linearisation is NaN, so every backward pass fails) and never NaN costs."""
    cfg = PlannerConfig(horizon=10)
    _, _, info = planner.ilqr(nan_region_dynamics, goal_cost, jnp.zeros(N_NL),
                              jnp.ones((10, M_NL)), cfg, (), jnp.zeros(N_NL))
    assert float(info.cost_initial) == np.inf and not np.isnan(float(info.cost_final))


# ---------------------------------------------------------------------- a nonlinear goal
DT, H_PEND = 0.05, 60


def pendulum(p, x, u):
    th, w = x
    w2 = w + DT * (-9.81 * jnp.sin(th) - 0.1 * w + 6.0 * jnp.tanh(u[0]))
    return jnp.array([th + DT * w2, w2])


def swingup_cost(goal, x, u, t):
    return jnp.where(t == H_PEND, 50.0 * jnp.sum(costs.smooth_distance(x - goal)),
                     0.01 * jnp.sum(costs.u_shaped(u)))


@pytest.mark.parametrize("line_search", ["sequential", "parallel"])
def test_pendulum_swing_up_reaches_goal(x64, line_search):
    """Torque limit 6 < m g l = 9.81: the planner must pump energy to swing up."""
    cfg = PlannerConfig(horizon=H_PEND, max_iterations=100, tolerance=1e-8,
                        line_search=line_search)
    X, U, info = planner.ilqr(pendulum, swingup_cost, jnp.zeros(2), jnp.zeros((H_PEND, 1)), cfg,
                              (), jnp.array([jnp.pi, 0.0]))
    assert abs(float(X[-1, 0]) - np.pi) < 0.1 and abs(float(X[-1, 1])) < 0.2
    assert float(info.cost_final) < 0.1 * float(info.cost_initial)


def random_policy(p, x, key):
    return p * jax.random.normal(key, (M_LQ,))


def test_policy_rollout_and_mpc(x64):
    """Policy rollout gives a valid initial trajectory; MPC with shifted warm starts drives the
    linear system to the origin and its executed trajectory is the system's rollout."""
    A, B, Q, R, Qf, x0 = _lq_problem(2)
    dp = (jnp.asarray(0.9 * A / np.abs(np.linalg.eigvals(A)).max()), jnp.asarray(B))
    cp = (jnp.asarray(Q), jnp.asarray(R), jnp.asarray(Qf))
    X, U = planner.policy_rollout(linear, dp, random_policy, 0.1, jnp.asarray(x0), H_LQ,
                                  jax.random.PRNGKey(0))
    assert X.shape == (H_LQ + 1, N_LQ) and U.shape == (H_LQ, M_LQ)
    np.testing.assert_allclose(X, planner.rollout(linear, dp, jnp.asarray(x0), U), atol=1e-12)
    cfg = PlannerConfig(horizon=H_LQ)
    res = planner.mpc(linear, quadratic, jnp.asarray(x0), U, cfg, 20, dp, cp)
    assert res.X.shape == (21, N_LQ) and res.info.iterations.shape == (20,)
    assert float(jnp.linalg.norm(res.X[-1])) < 1e-2 * float(jnp.linalg.norm(res.X[0]))
    np.testing.assert_allclose(res.X, planner.rollout(linear, dp, jnp.asarray(x0), res.U),
                               atol=1e-10)
    np.testing.assert_allclose(planner.shift_plan(U)[-2:], U[-1:].repeat(2, 0))


def test_config_validation_of_planner_fields():
    from dexjax.config import Config

    with pytest.raises(ValueError, match="line_search"):
        Config(planner=PlannerConfig(line_search="bogus")).validate()
    Config(planner=dataclasses.replace(PlannerConfig(), line_search="parallel")).validate()


# ---------------------------------------------------------------------- MJX reach task (slow)
@pytest.mark.slow
def test_ilqr_through_mjx_reach_lowers_cost():
    envs = pytest.importorskip("dexjax.envs")
    if not hasattr(envs, "make"):
        pytest.skip("dexjax.envs.make not available yet")
    env = envs.make("reach")
    if not all(hasattr(env, a) for a in ("physics_state", "physics_dynamics", "physics_to_s")):
        pytest.skip("reach env has no physics_* planner hooks yet")
    state = env.reset(jax.random.PRNGKey(0))
    x0 = env.physics_state(state)
    goal = state.goal if hasattr(state, "goal") else state.info["goal"]
    H = 5

    def cost_fn(g, x, u, t):
        return env.cost(env.physics_to_s(x, u), u, g)

    cfg = PlannerConfig(horizon=H, max_iterations=3)
    dyn_params = getattr(env, "physics_params", ())
    X, U, info = planner.ilqr(env.physics_dynamics, cost_fn, x0, jnp.zeros((H, env.action_size)),
                              cfg, dyn_params, goal)
    assert np.all(np.isfinite(np.asarray(X)))
    assert float(info.cost_final) < float(info.cost_initial)


@pytest.mark.slow
def test_fig10_tiny_runs(tmp_path):
    pytest.importorskip("dexjax.envs")
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "experiments" / "fig10_mpc.py"), "--tiny",
                          "--part", "both", "--out", str(tmp_path)], capture_output=True,
                         text=True, timeout=3000)
    if out.returncode == 3:  # the script's "env not ready" exit code
        pytest.skip(out.stderr[-300:])
    assert out.returncode == 0, out.stderr[-2000:]
    for f in ("fig10a_paths.png", "fig10a_errors.csv", "fig10b_paths.png", "fig10b_errors.csv",
              "fig10b.md"):
        assert (tmp_path / f).exists(), f
    rows = (tmp_path / "fig10b_errors.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 1 * 2   # header + stages x targets x fingers
    assert rows[1].startswith("1,") and rows[-1].startswith("3,")   # 1 update, then 3 total


@pytest.mark.parametrize("chunk", [0, 8])
def test_chunked_sequential_search_equals_one_at_a_time(x64, chunk):
    """The sequential search evaluates its α grid C at a time and takes the FIRST decreasing α:
    that is the α the one-at-a-time loop (C = 1, the paper's α /= 1.1) accepts, so whole
    solves agree (same iterations, μ, backward passes; trajectories to rounding)."""
    kp, kx, ku, kg = jax.random.split(jax.random.PRNGKey(5), 4)
    params = _mlp_params(kp)
    X0 = jax.random.normal(kx, (8, N_NL))
    U0 = jax.random.normal(ku, (8, 10, M_NL))
    goals = 2.0 * jax.random.normal(kg, (8, N_NL))
    ref_cfg = PlannerConfig(horizon=10, max_iterations=6, line_search_chunk=1)
    cfg = dataclasses.replace(ref_cfg, line_search_chunk=chunk)
    _, Ur, ir = _batch(ref_cfg, params, X0, U0, goals)
    _, Uc, ic = _batch(cfg, params, X0, U0, goals)
    np.testing.assert_allclose(Uc, Ur, atol=1e-8)
    np.testing.assert_allclose(ic.cost_final, ir.cost_final, rtol=1e-10)
    np.testing.assert_array_equal(ic.iterations, ir.iterations)
    np.testing.assert_array_equal(ic.num_backward_passes, ir.num_backward_passes)
    np.testing.assert_array_equal(ic.alpha, ir.alpha)
    assert np.all(np.asarray(ic.num_rollouts) >= np.asarray(ir.num_rollouts))


def test_max_retries_bounds_a_batched_solve(x64):
    """On a vmapped batch of random nonlinear problems: with ``max_retries = 1`` every
    problem runs at most 2 passes an iteration, never costs more than its start, and the
    batch as a whole runs no more passes than the uncapped solve; a cap of 50 equals it."""
    kp, kx, ku, kg = jax.random.split(jax.random.PRNGKey(5), 4)
    params = _mlp_params(kp)
    X0 = jax.random.normal(kx, (8, N_NL))
    U0 = jax.random.normal(ku, (8, 10, M_NL))
    goals = 2.0 * jax.random.normal(kg, (8, N_NL))
    ref_cfg = PlannerConfig(horizon=10, max_iterations=6)
    _, Ur, ir = _batch(ref_cfg, params, X0, U0, goals)
    assert np.any(np.asarray(ir.num_backward_passes) > np.asarray(ir.iterations)), \
        "no retries in the reference batch: the test would not test the cap"
    _, Uc, ic = _batch(dataclasses.replace(ref_cfg, max_retries=1), params, X0, U0, goals)
    assert np.all(np.asarray(ic.num_backward_passes) <= 2 * np.asarray(ic.iterations))
    assert np.all(np.asarray(ic.cost_final) <= np.asarray(ic.cost_initial))
    assert int(np.sum(ic.num_backward_passes)) <= int(np.sum(ir.num_backward_passes))
    _, Ub, ib = _batch(dataclasses.replace(ref_cfg, max_retries=50), params, X0, U0, goals)
    np.testing.assert_array_equal(Ub, Ur)
    np.testing.assert_array_equal(ib.num_backward_passes, ir.num_backward_passes)


@pytest.mark.parametrize("over", [{"scan_unroll": 10}, {"scan_unroll": 3},
                                  {"linearize_chunk": 4}, {"jacobian": "forward"},
                                  {"jacobian": "reverse"}])
def test_unroll_and_linearize_chunk_do_not_change_the_solve(x64, over):
    """``scan_unroll``, ``linearize_chunk`` and ``jacobian`` are speed settings only: the whole
    batched solve (iterations, backward passes, controls, costs) equals the default one."""
    kp, kx, ku, kg = jax.random.split(jax.random.PRNGKey(7), 4)
    params = _mlp_params(kp)
    X0 = jax.random.normal(kx, (4, N_NL))
    U0 = jax.random.normal(ku, (4, 10, M_NL))
    goals = 2.0 * jax.random.normal(kg, (4, N_NL))
    ref_cfg = PlannerConfig(horizon=10, max_iterations=6, line_search="parallel")
    _, Ur, ir = _batch(ref_cfg, params, X0, U0, goals)
    _, Uc, ic = _batch(dataclasses.replace(ref_cfg, **over), params, X0, U0, goals)
    np.testing.assert_allclose(Uc, Ur, atol=1e-9)
    np.testing.assert_allclose(ic.cost_final, ir.cost_final, rtol=1e-10)
    np.testing.assert_array_equal(ic.iterations, ir.iterations)
    np.testing.assert_array_equal(ic.num_backward_passes, ir.num_backward_passes)
    assert np.all(np.asarray(ic.cost_final) < np.asarray(ic.cost_initial))


def _dynamic_loop(p, x, u):
    """A differentiable step whose ``while_loop`` (trip count from the data) jacrev rejects."""
    n = jnp.minimum(jnp.floor(jnp.abs(x[0])).astype(jnp.int32), 3)
    y = jax.lax.fori_loop(0, n, lambda i, y: 0.9 * y, x)
    return y + jnp.tanh(jnp.concatenate([u, u])[: x.shape[0]])


def test_jacobian_modes_agree_and_auto_falls_back(x64):
    """``linearize``'s forward and reverse Jacobians agree (finite differences as the oracle
    for one entry); ``"auto"`` is reverse for a reverse-differentiable model on CPU and
    forward for one jacrev cannot trace (a data-dependent loop, as in MJX's physics step)."""
    from dexjax.planner import lqr

    kp, kx, ku, kg = jax.random.split(jax.random.PRNGKey(3), 4)
    params = _mlp_params(kp)
    X = jax.random.normal(kx, (7, N_NL))
    U = jax.random.normal(ku, (6, M_NL))
    goal = jax.random.normal(kg, (N_NL,))
    lin = jax.jit(planner.linearize, static_argnums=(0, 1), static_argnames=("jacobian",))
    lf = lin(mlp_dynamics, goal_cost, params, goal, X, U, jacobian="forward")
    lr = lin(mlp_dynamics, goal_cost, params, goal, X, U, jacobian="reverse")
    np.testing.assert_allclose(lr.fx, lf.fx, atol=1e-12)
    np.testing.assert_allclose(lr.fu, lf.fu, atol=1e-12)
    eps, e0 = 1e-6, jnp.zeros(M_NL).at[0].set(1.0)
    f2 = lambda u: mlp_dynamics(params, X[2], u)  # noqa: E731
    fd = (f2(U[2] + eps * e0) - f2(U[2] - eps * e0)) / (2 * eps)
    np.testing.assert_allclose(lr.fu[2][:, 0], fd, rtol=1e-6, atol=1e-8)

    f_mlp = lambda x, u: mlp_dynamics(params, x, u)  # noqa: E731
    f_loop = lambda x, u: _dynamic_loop(None, x, u)  # noqa: E731
    expect = "reverse" if jax.default_backend() == "cpu" else "forward"
    assert lqr.resolve_jacobian("auto", f_mlp, X[0], U[0]) == expect
    assert lqr.resolve_jacobian("auto", f_loop, X[0], U[0]) == "forward"
    assert lqr.resolve_jacobian("reverse", f_loop, X[0], U[0]) == "reverse"
    with pytest.raises(ValueError, match="jacobian"):
        lqr.resolve_jacobian("central")
    Xl = jnp.concatenate([2.5 * jnp.ones((7, 1)), X[:, 1:]], axis=1)
    la = lin(_dynamic_loop, goal_cost, None, goal, Xl, U, jacobian="auto")
    lfl = lin(_dynamic_loop, goal_cost, None, goal, Xl, U, jacobian="forward")
    np.testing.assert_allclose(la.fx, lfl.fx)
    with pytest.raises(ValueError, match="while_loop|fori_loop"):
        lin(_dynamic_loop, goal_cost, None, goal, Xl, U, jacobian="reverse")


def test_jacobian_precision_reaches_the_jacobian_dots():
    """``precision`` sets the matmul precision of every dynamics-Jacobian dot (checked on the
    jaxpr; ``"default"`` sets none), and at fp32 the values do not change on CPU."""
    import re

    kp, kx, ku, kg = jax.random.split(jax.random.PRNGKey(4), 4)
    params = _mlp_params(kp)
    X, U = jax.random.normal(kx, (5, N_NL)), jax.random.normal(ku, (4, M_NL))
    goal = jax.random.normal(kg, (N_NL,))

    def jaxpr(precision):
        return str(jax.make_jaxpr(lambda X, U: planner.linearize(
            mlp_dynamics, goal_cost, params, goal, X, U, jacobian="forward",
            precision=precision))(X, U))

    assert "Precision.HIGHEST" not in jaxpr("default")
    hi = jaxpr("highest")
    # goal_cost has no matmul, so every dot of the linearisation is a Jacobian dot.
    n_dots = hi.count("dot_general[")
    assert n_dots > 0 and len(re.findall(r"precision=\(Precision\.HIGHEST", hi)) == n_dots
    base = planner.linearize(mlp_dynamics, goal_cost, params, goal, X, U, jacobian="forward")
    high = planner.linearize(mlp_dynamics, goal_cost, params, goal, X, U, jacobian="forward",
                             precision="highest")
    np.testing.assert_allclose(high.fx, base.fx, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(high.lxx, base.lxx)


def test_riccati_precision_reaches_the_lqr_dots_and_not_the_model():
    """``riccati_precision`` sets the precision of every dot of the backward pass and of the
    rollouts' feedback ``K (x - X)``, and of no model dot, checked on the jaxpr of a whole
    solve: the model's dots are the ones a model that forces its own matmuls to HIGHEST marks
    (the jaxprs are the same program up to precision, dot for dot). On CPU, where f32 matmuls
    are full fp32 either way, the solve is unchanged."""
    import re

    kp, kx, ku, kg = jax.random.split(jax.random.PRNGKey(6), 4)
    params = _mlp_params(kp)
    x0, U0 = jax.random.normal(kx, (N_NL,)), jax.random.normal(ku, (10, M_NL))
    goal = jax.random.normal(kg, (N_NL,))
    X = planner.rollout(mlp_dynamics, params, x0, U0)
    lin = planner.linearize(mlp_dynamics, goal_cost, params, goal, X, U0)

    bwd = str(jax.make_jaxpr(lambda lin: planner.backward_pass(
        lin, 0.1, "state", precision="highest"))(lin))
    n_dots = bwd.count("dot_general[")
    assert n_dots > 0 and len(re.findall(r"precision=\(Precision\.HIGHEST", bwd)) == n_dots
    assert "Precision.HIGHEST" not in str(jax.make_jaxpr(
        lambda lin: planner.backward_pass(lin, 0.1, "state"))(lin))

    def fp32_model(p, x, u):
        with jax.default_matmul_precision("highest"):
            return mlp_dynamics(p, x, u)

    def solve(ric, f=mlp_dynamics):
        cfg = PlannerConfig(horizon=10, max_iterations=4, riccati_precision=ric)
        return lambda x0, U0: planner.ilqr(f, goal_cost, x0, U0, cfg, params, goal)

    def highest(fn):  # is each dot_general of fn's jaxpr at HIGHEST, in program order
        jaxpr = str(jax.make_jaxpr(fn)(x0, U0))
        return [("HIGHEST" in m) for m in re.findall(r"= dot_general\[(.*?)preferred_element",
                                                      jaxpr, re.DOTALL)]

    is_model = highest(solve("default", fp32_model))
    ric = highest(solve("highest"))
    assert len(ric) == len(is_model) and any(is_model) and not all(is_model)
    assert ric == [not m for m in is_model]
    assert not any(highest(solve("default")))
    a, b = solve("highest")(x0, U0), solve("default")(x0, U0)
    np.testing.assert_allclose(a[1], b[1], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(a[2].iterations, b[2].iterations)


def test_auto_line_search_chunk(monkeypatch):
    """``line_search_chunk = -1``: the whole grid (0) for a vmapped batch on an accelerator,
    8 otherwise; an explicit chunk is never changed; the solver itself reads -1 as 8."""
    import importlib

    ilqr_mod = importlib.import_module("dexjax.planner.ilqr")

    auto = PlannerConfig()
    assert auto.line_search_chunk == -1
    for mode in ("map", "vmap"):  # this CPU backend
        assert planner.resolve_line_search_chunk(auto, mode).line_search_chunk == 8
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert planner.resolve_line_search_chunk(auto, "vmap").line_search_chunk == 0
    assert planner.resolve_line_search_chunk(auto, "map").line_search_chunk == 8
    fixed = dataclasses.replace(auto, line_search_chunk=4)
    assert planner.resolve_line_search_chunk(fixed, "vmap") is fixed
    assert ilqr_mod._chunk_size(auto) == ilqr_mod._chunk_size(
        dataclasses.replace(auto, line_search_chunk=8)) == 8


@pytest.mark.parametrize("line_search", ["sequential", "parallel"])
def test_vmapped_solve_keeps_the_model_weights_unbatched(line_search):
    """Under ``vmap`` no model weight may gain the problem axis: a ``lax.cond`` with a batched
    predicate broadcast every operand (weights included) to the batch, so each problem ran
    on its own weight copy (85% of an H100 planning round). Oracle: the jaxpr holds no
    ``[B, h2, h1]`` array, the shape of the inner weight with the batch in front (Jacobian
    and activation intermediates are ``[B, ., h]``-shaped, never ``[B, h2, h1]``)."""
    B, h1, h2 = 7, 6, 9
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(5), 3)
    params = {"W1": jax.random.normal(k1, (h1, N_NL + M_NL)),
              "W2": jax.random.normal(k2, (h2, h1)) / 3.0,
              "W3": jax.random.normal(k3, (N_NL, h2)) / 3.0}

    def model(p, x, u):
        h = jnp.tanh(p["W2"] @ jnp.tanh(p["W1"] @ jnp.concatenate([x, u])))
        return x + 0.3 * jnp.tanh(p["W3"] @ h)

    cfg = PlannerConfig(horizon=4, max_iterations=3, line_search=line_search)
    X0 = jax.random.normal(jax.random.PRNGKey(6), (B, N_NL))
    U0 = jnp.zeros((B, 4, M_NL))
    goal = jnp.zeros((N_NL,))
    txt = str(jax.make_jaxpr(jax.vmap(
        lambda x0, U: planner.ilqr(model, goal_cost, x0, U, cfg, params, goal)))(X0, U0))
    assert f"f32[{h2},{h1}]" in txt  # the weight itself is there, unbatched
    assert f"f32[{B},{h2},{h1}]" not in txt, "the inner weight was broadcast to the batch"


def test_unrolled_cholesky_matches_lapack(x64):
    from dexjax.planner import lqr

    rng = np.random.default_rng(0)
    for m in (1, 2, 4, 6):
        A0 = rng.normal(size=(m, m))
        A = jnp.asarray(A0 @ A0.T + 0.1 * np.eye(m))
        B = jnp.asarray(rng.normal(size=(m, 5)))
        X, ok = lqr._spd_solve_small(A, B)
        assert bool(ok)
        np.testing.assert_allclose(X, np.linalg.solve(A, B), rtol=1e-9, atol=1e-10)
        _, ok = lqr._spd_solve_small(A - 2.0 * float(jnp.linalg.eigvalsh(A).max()) * jnp.eye(m), B)
        assert not bool(ok)
        _, ok = lqr._spd_solve_small(A.at[0, 0].set(jnp.nan), B)
        assert not bool(ok)


@pytest.mark.parametrize("mode", ["map", "vmap", "auto"])
def test_batch_solver_modes_equal_python_loop(mode):
    """``batch_solver`` (HVAT planning's batching) solves each problem as alone, in every mode."""
    A = jnp.array([[1.0, 0.1], [0.0, 1.0]])
    Bm = jnp.array([[0.0], [0.1]])
    dyn_fn = lambda p, x, u: A @ x + Bm @ u + p * jnp.sin(x)  # noqa: E731
    cost_fn = lambda g, x, u, t: jnp.sum((x - g) ** 2) + 0.1 * jnp.sum(u ** 2)  # noqa: E731
    cfg = PlannerConfig(horizon=5, max_iterations=5)
    X0 = jnp.array([[1.0, 0.0], [0.5, -0.5], [-1.0, 0.2]])
    G = jnp.zeros((3, 2))

    def one(x0, g):
        return planner.ilqr(dyn_fn, cost_fn, x0, jnp.zeros((5, 1)), cfg, 0.05, g)[:2]

    Xb, Ub = jax.jit(planner.batch_solver(one, mode))(X0, G)
    for i in range(3):
        Xi, Ui = jax.jit(one)(X0[i], G[i])
        np.testing.assert_allclose(Ub[i], Ui, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(Xb[i], Xi, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="batch mode"):
        planner.batch_solver(one, "pmap")


_MESH_CHILD = r'''
import jax, jax.numpy as jnp, numpy as np
from dexjax import planner
from dexjax.config import PlannerConfig
assert jax.device_count() == 2, jax.devices()
A = jnp.array([[1.0, 0.1], [0.0, 1.0]]); Bm = jnp.array([[0.0], [0.1]])
dyn_fn = lambda p, x, u: A @ x + Bm @ u + p * jnp.sin(x)
cost_fn = lambda g, x, u, t: jnp.sum((x - g) ** 2) + 0.1 * jnp.sum(u ** 2)
cfg = PlannerConfig(horizon=5, max_iterations=5)
X0 = jnp.array([[1.0, 0.0], [0.5, -0.5], [-1.0, 0.2], [0.3, 0.9]]); G = jnp.zeros((4, 2))
one = lambda x0, g: planner.ilqr(dyn_fn, cost_fn, x0, jnp.zeros((5, 1)), cfg, 0.05, g)[:2]
mesh = jax.sharding.Mesh(np.array(jax.devices()), ("data",))
assert planner.resolve_batch_mode("auto") == "vmap"          # a CPU mesh, none given
assert planner.resolve_batch_mode("auto", mesh) == "map"     # each device maps its share
f = jax.jit(planner.batch_solver(one, "auto", mesh))
Ub = f(X0, G)[1]
assert len(Ub.sharding.device_set) == 2, Ub.sharding         # the solves ran on both devices
for i in range(4):
    np.testing.assert_allclose(Ub[i], jax.jit(one)(X0[i], G[i])[1], rtol=1e-5, atol=1e-6)
try:
    f(X0[:3], G[:3])
except ValueError as e:
    assert "3" in str(e) and "2 devices" in str(e) and "'data'" in str(e), e
else:
    raise AssertionError("a batch of 3 over 2 devices was accepted")
print("MESH-OK")
'''


def test_batch_solver_maps_each_devices_share_of_a_cpu_mesh():
    """``batch_solver(fn, "auto", mesh)`` on 2 host CPU devices (a child process: the device
    count is fixed when jax starts): each device maps over its half of the batch, every
    problem solved as alone; a batch that does not split over the devices is refused."""
    import os
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=" ".join([os.environ.get("XLA_FLAGS", ""),
                                   "--xla_force_host_platform_device_count=2"]))
    r = subprocess.run([sys.executable, "-c", _MESH_CHILD], env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0 and "MESH-OK" in r.stdout, (r.stdout + r.stderr)[-3000:]
