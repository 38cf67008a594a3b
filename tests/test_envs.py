"""Env contract, cost, physics, safety, wrappers and rendering of the two-finger hand.

Compile time dominates on CPU, so each task compiles ONE batched program (`rollout`: a scan of
T vmapped AutoReset steps from given start states) plus a batched reset; every test reuses them.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import dexjax.envs as E
from dexjax.envs import hand as H
from dexjax.envs.wrappers import AutoReset

N, T, EP = 16, 200, 100   # envs, rollout steps, episode length (one auto-reset inside T)


def _act_for(env, q_hand):
    """Action whose position targets are the joint angles ``q_hand``."""
    h = env.unwrapped.hand if hasattr(env, "unwrapped") else env.hand
    return (np.asarray(q_hand) - np.asarray(h.ctrl_mid)) / np.asarray(h.ctrl_half)


class Bundle:
    def __init__(self, task):
        self.base = E.make(task, episode_length=EP)
        self.env = AutoReset(self.base)
        self.reset = jax.jit(jax.vmap(self.env.reset))

        def rollout(st, actions):
            def body(st, a):
                st = jax.vmap(self.env.step)(st, a)
                out = dict(s=st.s, obs=st.obs, reward=st.reward, truncated=st.truncated,
                           terminated=st.terminated, final_obs=st.info["final_obs"],
                           final_s=st.info["final_s"], goal=st.goal, step=st.step,
                           metrics=st.metrics, x=jax.vmap(self.base.physics_state)(st))
                return st, out
            return jax.lax.scan(body, st, actions)

        self.rollout = jax.jit(rollout)
        self.keys = jax.random.split(jax.random.PRNGKey(0), N)
        self.st0 = self.reset(self.keys)
        rng = np.random.default_rng(0)
        acts = rng.uniform(-1, 1, (T, N, 6)).astype(np.float32)
        acts[5, 0, 2] = np.nan       # sanitised inside jit
        acts[6, 1, 0] = 3.0          # out of range, clipped
        self.random_actions = jnp.asarray(acts)
        # env 3 starts from a non-finite physics state: it must be reset, never returned.
        st0 = self.st0
        bad = st0.replace(data=st0.data.replace(qvel=st0.data.qvel.at[3].set(jnp.nan)))
        self.random_final, self.random_traj = self.rollout(bad, self.random_actions)


@functools.cache
def _bundle(task):
    """One Bundle (one rollout compile) per task, shared by every test of the module."""
    return Bundle(task)


@pytest.fixture(scope="module", params=list(E.TASKS))
def bundle(request):
    return _bundle(request.param)


@pytest.fixture(scope="module")
def pointer_bundle():
    return _bundle("pointer")


# ---------------------------------------------------------------------- contract
def test_sizes_and_obs_shape(bundle):
    env, tr = bundle.env, bundle.random_traj
    assert env.action_size == 6 and env.episode_length == EP
    assert env.state_size == (30 if env.task.name == "reach" else 33)
    assert env.observation_size == env.state_size + (12 if env.task.name == "reach" else 4)
    assert env.goal_size == (6 if env.task.name == "reach" else 2)
    assert bundle.st0.obs.shape == (N, env.observation_size)
    assert tr["obs"].shape == (T, N, env.observation_size)
    assert tr["s"].shape == (T, N, env.state_size)
    st = bundle.base.reset(jax.random.PRNGKey(3))   # unbatched reset through the public API
    np.testing.assert_allclose(st.obs, env.obs(st.s, st.goal))


def test_no_nan_and_safety_counters(bundle):
    tr = bundle.random_traj
    for k in ("s", "obs", "reward", "final_obs"):
        assert np.all(np.isfinite(tr[k])), k
    m = tr["metrics"]
    assert all(np.all(np.isfinite(v)) for v in m.values())
    nf = np.asarray(m["nonfinite_resets"])
    assert nf[0, 3] == 1 and nf.sum() == 1          # only the poisoned env, only once
    assert tr["truncated"][0, 3] == 1               # its episode ends there
    san = np.asarray(m["sanitized_actions"])
    assert san[5, 0] == 1 and san[6, 1] == 1 and san.sum() == 2
    assert np.all(np.abs(tr["s"][:, :, H.S_Q]) < 2.0)  # joint angles stay in their ranges


def test_same_key_same_trajectory_different_key_different_goal(bundle):
    st_a = bundle.reset(bundle.keys)
    _, tr_a = bundle.rollout(st_a, bundle.random_actions)
    _, tr_b = bundle.rollout(bundle.reset(bundle.keys), bundle.random_actions)
    np.testing.assert_array_equal(tr_a["s"], tr_b["s"])
    np.testing.assert_array_equal(tr_a["reward"], tr_b["reward"])
    goals = np.asarray(st_a.goal)
    dists = np.linalg.norm(goals[:, None] - goals[None], axis=-1) + np.eye(N)
    assert dists.min() > 1e-4


def test_auto_reset_keeps_final_obs(bundle):
    tr = bundle.random_traj
    t_end = EP - 1                                    # step EP is the time limit
    trunc = np.asarray(tr["truncated"])
    assert np.all(trunc[t_end, 4:] == 1) and np.all(trunc[1:t_end, 4:] == 0)
    assert np.all(tr["terminated"] == 0)
    # final steps: final_obs is the finished episode's; obs is the new episode's first one.
    assert not np.allclose(tr["final_obs"][t_end, 4:], tr["obs"][t_end, 4:])
    assert np.all(np.asarray(tr["step"])[t_end, 4:] == 0)
    np.testing.assert_allclose(tr["final_obs"][t_end - 1], tr["obs"][t_end - 1])
    # the reward of the final step is that of the finished episode's last state and goal.
    goal_old = tr["goal"][t_end - 1, 5]
    a = jnp.clip(bundle.random_actions[t_end, 5], -1, 1)
    np.testing.assert_allclose(tr["reward"][t_end, 5],
                               -bundle.env.cost(tr["final_s"][t_end, 5], a, goal_old), rtol=1e-5)
    assert not np.allclose(tr["goal"][t_end, 5], goal_old)


# ---------------------------------------------------------------------- cost (eqs. 13, 16)
def _s_with(env, st, tips=None, angle=None):
    s = np.array(st.s)
    if tips is not None:
        s[H.S_TIP] = np.asarray(tips).reshape(-1) / H.TIP_POS_SCALE
    if angle is not None:
        s[30:32] = [math.cos(angle), math.sin(angle)]
    return jnp.asarray(s)


def test_reward_terms_hand_computed():
    reach = E.make("reach")
    st = reach.reset(jax.random.PRNGKey(1))
    goal = jnp.array([0.05, 0.03, 0.06, 0.05, -0.03, 0.06])
    s = _s_with(reach, st, tips=np.array(goal) + [0.03, 0, 0, 0, 0.04, 0])
    a = jnp.array([0.3, -0.3, 0, 0, 0, 0])
    terms = reach.cost_terms(s, a, goal)
    # eq. 13, alpha_s = 0.2, distance_scale 10: errors 0.3 and 0.4 ->
    # (sqrt(0.09 + 0.04) - 0.2) + (sqrt(0.16 + 0.04) - 0.2) = 0.160555 + 0.247214 = 0.407769
    np.testing.assert_allclose(terms["distance"], 0.4077687, rtol=1e-5)
    # eq. 16, alpha_a = 0.3: 0.09 (cosh(1) - 1) = 0.0488773 per entry; x2 entries x0.1 weight
    np.testing.assert_allclose(terms["action"], 0.0097755, rtol=1e-5)
    np.testing.assert_allclose(reach.cost(s, a, goal), 0.4175442, rtol=1e-5)
    np.testing.assert_allclose(reach.task_error(s, goal), 0.035, rtol=1e-5)

    ptr = E.make("pointer")
    st = ptr.reset(jax.random.PRNGKey(1))
    z = jnp.zeros(6)
    # angle error 0.5 rad: sqrt(0.25 + 0.04) - 0.2 = 0.338516
    s = _s_with(ptr, st, angle=0.5)
    np.testing.assert_allclose(ptr.cost_terms(s, z, jnp.array([1.0, 0.0]))["distance"],
                               0.3385165, rtol=1e-5)
    # wrapping: theta 3, goal -3 -> 6 - 2 pi = -0.283185: sqrt(0.080194 + 0.04) - 0.2 = 0.146690
    s = _s_with(ptr, st, angle=3.0)
    g = jnp.array([math.cos(-3.0), math.sin(-3.0)])
    np.testing.assert_allclose(ptr.cost_terms(s, z, g)["distance"], 0.1466899, rtol=1e-4)
    np.testing.assert_allclose(ptr.task_error(s, g), 0.2831853, rtol=1e-4)


@pytest.mark.parametrize("task", E.TASKS)
def test_reward_highest_at_goal(task):
    env = E.make(task)
    st = env.reset(jax.random.PRNGKey(2))
    goal, z = st.goal, jnp.zeros(6)
    if task == "reach":
        at = _s_with(env, st, tips=goal)
        near = _s_with(env, st, tips=np.array(goal) + 0.01)
        far = _s_with(env, st, tips=np.array(goal) + 0.05)
    else:
        g = math.atan2(float(goal[1]), float(goal[0]))
        at, near, far = (_s_with(env, st, angle=g + d) for d in (0.0, 0.3, 2.0))
    r = [-float(env.cost(s, z, goal)) for s in (at, near, far)]
    assert r[0] == pytest.approx(0.0, abs=1e-6) and r[0] > r[1] > r[2]
    assert -float(env.cost(at, jnp.full(6, 0.8), goal)) < r[0]   # action loss lowers it
    grad = jax.grad(env.cost)(at, z, goal)                          # differentiable at the goal
    assert np.all(np.isfinite(grad))


# ---------------------------------------------------------------------- physics
def test_scripted_sweep_turns_pointer_and_rest_keeps_it(pointer_bundle):
    b = pointer_bundle
    rest = list(H.REST_QPOS[:3])
    seq = ([_act_for(b.env, [-0.5, 0, 1.2] + rest)] * 15
           + [_act_for(b.env, [x, 0, 1.2] + rest) for x in np.linspace(-0.5, 0.5, 30)]
           + [_act_for(b.env, [0.5, 0, 1.2] + rest)] * 10)
    seq = np.asarray(seq + [seq[-1]] * (T - len(seq)), np.float32)            # [T, 6]
    acts = np.broadcast_to(_act_for(b.env, H.REST_QPOS), (T, N, 6)).copy()
    acts[:, :8] = seq[:, None]                  # envs 0-7 sweep, envs 8-15 hold the rest pose
    st0 = b.st0
    st0 = st0.replace(data=st0.data.replace(qpos=st0.data.qpos.at[:8, 6].set(0.0)))
    _, tr = b.rollout(st0, jnp.asarray(acts))
    theta = np.arctan2(tr["s"][:, :, 31], tr["s"][:, :, 30])                  # [T, N]
    turned = theta[EP - 2, :8]
    assert np.all(turned > 0.5), turned          # ~1.1 rad in MuJoCo C with the same script
    theta0 = np.asarray(st0.data.qpos[8:, 6])
    np.testing.assert_allclose(theta[EP - 2, 8:], np.arctan2(np.sin(theta0), np.cos(theta0)),
                               atol=1e-5)        # no contact -> the pointer stays put


def test_reach_goals_are_reachable():
    """Goals equal MuJoCo C forward kinematics of the joint angles they were drawn from."""
    env = E.make("reach")
    m = env.mj_model
    d = mujoco.MjData(m)
    for i in range(4):
        key = jax.random.PRNGKey(10 + i)
        _, _, k_goal = jax.random.split(key, 3)    # the same split as env.reset
        q = np.asarray(env.task.goal_angles(env.hand, k_goal))
        assert np.all(q >= m.jnt_range[:6, 0]) and np.all(q <= m.jnt_range[:6, 1])
        d.qpos[env.hand.hand_qpos] = q
        mujoco.mj_kinematics(m, d)
        goal = np.asarray(env.reset(key).goal).reshape(2, 3)
        np.testing.assert_allclose(goal, d.site_xpos[env.hand.tip_site], atol=1e-5)


@pytest.mark.parametrize("task", ["reach", "pointer"])
def test_fingertips_match_mujoco_c_kinematics_and_jacobians(task):
    """``s``'s fingertip blocks (``dexjax.envs.fk``'s closed-form hinge chains) equal MuJoCo
    C's ``mj_forward`` site positions and ``mj_jacSite @ qvel`` velocities at random poses
    and velocities (every joint, the pointer's too); a reset's tip velocities are zero."""
    from dexjax.envs import fk

    env = E.make(task)
    m, h = env.mj_model, env.hand
    d = mujoco.MjData(m)
    rng = np.random.default_rng(7)
    for i in range(8):
        d.qpos[:] = rng.uniform(-1.5, 1.5, m.nq)
        d.qvel[:] = rng.uniform(-5.0, 5.0, m.nv)
        mujoco.mj_forward(m, d)
        pos_c = d.site_xpos[h.tip_site]
        vel_c = []
        for site in h.tip_site:
            jacp = np.zeros((3, m.nv))
            mujoco.mj_jacSite(m, d, jacp, None, int(site))
            vel_c.append(jacp @ d.qvel)
        data = h.d0.replace(qpos=jnp.asarray(d.qpos, jnp.float32),
                            qvel=jnp.asarray(d.qvel, jnp.float32))
        s = h.s_from_data(data)[1]
        np.testing.assert_allclose(np.asarray(s[H.S_TIP]) * H.TIP_POS_SCALE,
                                   pos_c.reshape(-1), atol=1e-6, err_msg=f"{task} {i}: tips")
        np.testing.assert_allclose(np.asarray(s[H.S_TIPV]) * H.TIP_VEL_SCALE,
                                   np.reshape(vel_c, -1), atol=1e-5,
                                   err_msg=f"{task} {i}: tip velocities")
    st = env.reset(jax.random.PRNGKey(3))
    np.testing.assert_array_equal(st.s[H.S_TIPV], 0.0)
    with pytest.raises(ValueError, match="not one of the given joints"):
        fk.tip_chains(m, h.tip_site, [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT,
                                                       "f1_abd")])


def test_fingertip_chains_off_centre_hinges_and_a_non_hinge_joint():
    """The closed form on a chain the hand does not have (rotated bodies, off-centre hinge
    anchors, a nonzero reference angle) equals ``mj_kinematics``; a slide joint on a tip's
    chain is refused by name."""
    from dexjax.envs import fk

    m = mujoco.MjModel.from_xml_string("""<mujoco><worldbody>
      <body pos="0.1 0.2 0.3" euler="0.3 -0.2 0.5">
        <joint name="a" axis="0 1 1" pos="0.02 0 -0.01" ref="0.2"/><geom size="0.01"/>
        <body pos="0 0.05 0.04" euler="-0.4 0.1 0.2">
          <joint name="b" axis="1 0 0.3" pos="0 0.01 0.03"/><geom size="0.01"/>
          <site name="tip" pos="0.01 0.02 0.06"/></body></body></worldbody></mujoco>""")
    chains = fk.tip_chains(m, [0], [0, 1])
    d = mujoco.MjData(m)
    for q in ([0.0, 0.0], [0.7, -1.1], [-2.0, 2.5]):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(fk.tip_positions(chains, jnp.asarray(q, jnp.float32))[0],
                                   d.site_xpos[0], atol=1e-6, err_msg=str(q))
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><joint name="rail" type="slide" axis="1 0 0"/>'
        '<geom size="0.01"/><site name="tip"/></body></worldbody></mujoco>')
    with pytest.raises(ValueError, match="hinge joints only.*'rail'"):
        fk.tip_chains(m, [0], [0])


# ---------------------------------------------------------------------- bad input
_SETUP_ON_HOST = """
import json, jax, numpy as np
from mujoco import mjx
from dexjax.config import EnvConfig
from dexjax.envs import hand as H
jax.config.update("jax_default_device", jax.devices()[1])  # cpu:1 plays the accelerator
seen = []
for name in ("put_model", "make_data"):
    def spy(*a, _f=getattr(mjx, name), _n=name, **k):
        seen.append([_n, str(jax.config.jax_default_device)])
        return _f(*a, **k)
    setattr(mjx, name, spy)
m = H.load_model("pointer.xml", EnvConfig())
mx, d0 = H.mjx_setup(m, "jax")
ref_mx = mjx.put_model(m, impl="jax")
ref = (ref_mx, mjx.make_data(ref_mx))
leaves = jax.tree.leaves((mx, d0))
same = jax.tree.structure((mx, d0)) == jax.tree.structure(ref) and all(
    a.dtype == b.dtype and np.array_equal(a, b) for a, b in zip(leaves, jax.tree.leaves(ref)))
print(json.dumps({"seen": seen[:2], "devices": sorted({str(x.devices()) for x in leaves}),
                  "committed": any(x.committed for x in leaves), "same": bool(same)}))
"""


def test_mjx_setup_runs_on_the_host_and_lands_uncommitted_on_the_default_device():
    """``hand.mjx_setup``: MJX's eager set-up ops run on the CPU backend (on a GPU each is a
    0.1-0.2 s compile before the chunk's trace), and the model and data arrive on the default
    device, uncommitted like ``mjx.make_data``'s own, equal to the plain set-up leaf for leaf.
    Two host devices stand in for CPU + accelerator, in a fresh process."""
    import json
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": root, "XLA_FLAGS": " ".join(
        [os.environ.get("XLA_FLAGS", ""), "--xla_force_host_platform_device_count=2"])}
    r = subprocess.run([sys.executable, "-c", _SETUP_ON_HOST], cwd=root, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["seen"] == [["put_model", "cpu:0"], ["make_data", "cpu:0"]], got
    assert got["devices"] == ["{CpuDevice(id=1)}"], got
    assert not got["committed"] and got["same"], got


def test_bad_input_errors():
    with pytest.raises(ValueError, match="unknown task 'juggle'.*reach.*pointer"):
        E.make("juggle")
    with pytest.raises(ValueError, match="unknown EnvConfig field"):
        E.make("reach", episode_lenght=5)
    with pytest.raises(ValueError, match="episode_length"):
        E.make("reach", episode_length=0)
    env = E.make("reach")
    st = env.reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="non-finite.*indices \\[1\\]"):
        env.step(st, jnp.array([0.0, jnp.nan, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="shape \\(6,\\).*\\(5,\\)"):
        env.step(st, jnp.zeros(5))
    with pytest.raises(ValueError, match="non-finite"):
        AutoReset(env).step(st, np.full(6, np.inf))
    with pytest.raises(ValueError, match="warp|impl"):
        E.make("reach", impl="warp")


def test_xml_helper_finds_files_independent_of_cwd(tmp_path, monkeypatch):
    from dexjax.envs.assets import xml_path

    monkeypatch.chdir(tmp_path)
    for name in ("hand.xml", "pointer.xml"):
        assert mujoco.MjModel.from_xml_path(xml_path(name)).nu == 6
    with pytest.raises(FileNotFoundError, match="nope.xml"):
        xml_path("nope.xml")


# ---------------------------------------------------------------------- planning oracle
@pytest.mark.slow
def test_physics_dynamics_matches_step_and_jacobian_is_finite():
    env = E.make("pointer")
    st = env.reset(jax.random.PRNGKey(0))
    u = jnp.full(6, 0.2)
    x = env.physics_state(st)
    x1 = jax.jit(env.physics_dynamics)((), x, u)
    st1 = env.step(st, u)
    np.testing.assert_allclose(x1, env.physics_state(st1), atol=1e-5)
    np.testing.assert_allclose(env.physics_to_s(x1, u), st1.s, atol=1e-5)
    jx, ju = jax.jit(jax.jacfwd(env.physics_dynamics, argnums=(1, 2)))((), x, u)
    assert jx.shape == (env.physics_size, env.physics_size) and ju.shape == (env.physics_size, 6)
    assert np.all(np.isfinite(jx)) and np.all(np.isfinite(ju)) and np.abs(ju).max() > 0


# reach is slow-marked (~20 s of compile): pointer exercises the hand and the pointer blocks
# of hand.x_from_s; the train tests plan on reach with it.
@pytest.mark.parametrize("task", [pytest.param("reach", marks=pytest.mark.slow), "pointer"])
def test_true_model_step_reproduces_env_step(task):
    # The simulator as a model of s (train.hvat_dynamics="true"): from s_t alone (the physics
    # state rebuilt by hand.x_from_s), one step under a_{t+1} must give the rollout's s_{t+1}.
    # Reuses the module's random rollout (no second compile of the env step).
    b = _bundle(task)
    env, tr = b.base, b.random_traj
    s, x = np.asarray(tr["s"]), np.asarray(tr["x"])
    nqv = env.hand.mj_model.nq + env.hand.mj_model.nv
    x_rebuilt = np.asarray(jax.jit(jax.vmap(jax.vmap(env.hand.x_from_s)))(s))
    if env.hand.has_pointer:  # s holds the pointer angle as cos / sin: equal modulo 2 pi
        k = env.hand.pointer_qpos
        x = x.copy()
        wrapped = (x[..., k] - x_rebuilt[..., k] + np.pi) % (2 * np.pi) - np.pi
        x[..., k] = x_rebuilt[..., k] + wrapped
    np.testing.assert_allclose(x_rebuilt[..., :nqv], x[..., :nqv], atol=1e-5)
    assert np.all(x_rebuilt[..., nqv:] == 0.0)  # no warm start in s
    # 12 transitions inside episodes (no auto-reset between t and t + 1); envs 0-3 carry the
    # NaN / out-of-range actions and the non-finite start.
    ended = (np.asarray(tr["truncated"]) > 0) | (np.asarray(tr["terminated"]) > 0)
    pairs = [(t, i) for t, i in zip(range(3, 190, 16), range(4, 16)) if not ended[t + 1, i]]
    assert len(pairs) >= 10
    ts, envs = np.array(pairs).T
    acts = np.asarray(b.random_actions)[ts + 1, envs]
    pred = jax.jit(jax.vmap(lambda a, u: env.true_model_step((), a, u)))(s[ts, envs], acts)
    # 1e-4: a contact step may differ by the solver's residual from the warm start s omits.
    np.testing.assert_allclose(pred, s[ts + 1, envs], atol=1e-4)
    assert float(np.abs(s[ts + 1, envs] - s[ts, envs]).max()) > 1e-2  # the states do move


# ---------------------------------------------------------------------- brax, render
def test_brax_interface():
    from dexjax.envs.brax_compat import BraxEnv

    env = BraxEnv(E.make("reach"))
    assert env.backend == "mjx" and env.observation_size == 42 and env.action_size == 6


def test_brax_trainer_starts_on_reach():
    pytest.importorskip("brax", reason="brax is an optional extra (pip install dexjax[brax])")
    from brax.training.agents.ppo import train as ppo

    from dexjax.envs.brax_compat import BraxEnv, patch_jax_for_brax

    patch_jax_for_brax()
    env = BraxEnv(E.make("reach", episode_length=10))
    _, params, metrics = ppo.train(env, num_timesteps=64, episode_length=10, num_envs=4,
                                   batch_size=4, num_minibatches=1, unroll_length=4,
                                   num_evals=1, seed=0)
    assert params is not None and np.isfinite(float(metrics["eval/episode_reward"]))


def test_render_writes_gif(tmp_path, pointer_bundle):
    from dexjax.envs.render import render, write_video

    states = jax.tree.map(lambda x: x[:3], pointer_bundle.st0)     # 3 frames
    try:
        frames = render(pointer_bundle.env, states, height=48, width=64)
    except RuntimeError as e:
        pytest.skip(f"no headless GL backend: {e}")
    assert frames.shape == (3, 48, 64, 3) and frames.dtype == np.uint8
    assert frames.mean() > 20                       # lit scene, not black
    # The trainer's video renders the evaluation's qpos [T, nq] alone: the same frames.
    np.testing.assert_array_equal(
        render(pointer_bundle.env, np.asarray(states.data.qpos), height=48, width=64), frames)
    path = write_video(frames, str(tmp_path / "pointer.gif"), fps=10)
    assert (tmp_path / "pointer.gif").stat().st_size > 100 and path.endswith(".gif")
