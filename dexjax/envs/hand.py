"""The MJX two-finger hand: model loading, constants, and the model state ``s``.

Model state ``s`` (the paper's state vector, Section 2.1), every block scaled to O(1):

====================  =====  ==========================================  ===============
block                 size   content                                     scaling
====================  =====  ==========================================  ===============
joint angles          6      f1 (abd, flex1, flex2), f2 (same)           rad (already O(1))
joint velocities      6      same order                                  / 10 rad/s
joint torques         6      actuator forces (position servos)           / 0.3 N m (limit)
fingertip positions   6      f1 xyz, f2 xyz, world frame (palm at 0)     / 0.1 m
fingertip velocities  6      f1 xyz, f2 xyz                              / 1 m/s
pointer (pointer)     3      cos(theta), sin(theta), theta_dot           -, -, / 10 rad/s
====================  =====  ==========================================  ===============

so ``state_size`` is 30 for reach and 33 for pointer. The torques are those the servos apply in
the state (``kp (ctrl - q) - kv q_dot`` clipped to the force range), so they depend on the
action that set ``ctrl``. ``s`` is computed from ``qpos``, ``qvel`` and ``ctrl``: the fingertips
by the closed-form kinematics of their hinge chains (``dexjax.envs.fk``; no sensor read-out,
whose values lag one sub-step behind ``mjx.step``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from dexjax.config import EnvConfig
from dexjax.envs import fk
from dexjax.envs.assets import xml_path

JOINTS = ("f1_abd", "f1_flex1", "f1_flex2", "f2_abd", "f2_flex1", "f2_flex2")
TIPS = ("f1_tip", "f2_tip")
NUM_HAND = len(JOINTS)

JOINT_VEL_SCALE = 10.0   # rad/s
TORQUE_SCALE = 0.3       # N m, the actuators' force limit
TIP_POS_SCALE = 0.1      # m
TIP_VEL_SCALE = 1.0      # m/s
POINTER_VEL_SCALE = 10.0  # rad/s

HAND_STATE_SIZE = 5 * NUM_HAND  # angles, velocities, torques, tip positions, tip velocities
# Slices of s (shared by cost, obs and tests).
S_Q = slice(0, 6)
S_QD = slice(6, 12)
S_TAU = slice(12, 18)
S_TIP = slice(18, 24)
S_TIPV = slice(24, 30)
S_POINTER = slice(30, 33)   # cos, sin, theta_dot / 10

STATE_BLOCKS = {"q": S_Q, "qd": S_QD, "tau": S_TAU, "tip": S_TIP, "tipv": S_TIPV}
"""Named blocks of the hand's model state (the table above); ``pointer`` adds ``S_POINTER``."""

# Reset posture of the hand: nearly straight fingers, clear of the pointer for any blade angle.
REST_QPOS = np.array([0.0, 0.0, 0.3, 0.0, 0.0, 0.3])
REST_NOISE = 0.05  # rad, uniform


def load_model(xml_name: str, cfg: EnvConfig) -> mujoco.MjModel:
    """Loads an MJCF file and applies the EnvConfig's timing and solver settings."""
    m = mujoco.MjModel.from_xml_path(xml_path(xml_name))
    m.opt.timestep = cfg.ctrl_dt / cfg.sim_substeps
    m.opt.iterations = cfg.solver_iterations
    m.opt.ls_iterations = cfg.ls_iterations
    return m


def put_model(m: mujoco.MjModel, impl: str) -> mjx.Model:
    """``mjx.put_model`` with a clear error when the requested implementation is missing."""
    if impl == "warp":
        try:
            import mujoco_warp  # noqa: F401
            import warp  # noqa: F401
        except ImportError as e:
            raise ValueError("env.impl='warp' needs the `warp-lang` and `mujoco-warp` packages "
                             f"(and a CUDA GPU); import failed: {e}. Use impl='jax'.") from e
    elif impl != "jax":
        raise ValueError(f"env.impl must be 'jax' or 'warp', got {impl!r}")
    return mjx.put_model(m, impl=impl)


def mjx_setup(m: mujoco.MjModel, impl: str) -> tuple[mjx.Model, mjx.Data]:
    """``(mjx.Model, mjx.Data)`` of ``m`` on the default device, both as MJX makes them.

    For ``impl="jax"`` MJX's set-up runs eagerly on the CPU backend and only the finished
    arrays move to the default device (uncommitted, as ``mjx.make_data`` leaves them): its six
    small eager ops (one in ``put_model``, five in ``make_data``) each compile a program,
    ~10 ms on the CPU against 0.1-0.2 s on a GPU, and they sit on the cold start's longest
    path, before the train chunk's trace (bench/README, session 53). On a CPU-only machine
    this is the plain set-up plus one host copy of a few KiB."""
    if impl != "jax":
        mx = put_model(m, impl)
        return mx, mjx.make_data(mx)
    with jax.default_device(jax.devices("cpu")[0]):
        mx = put_model(m, impl)
        host = jax.device_get((mx, mjx.make_data(mx)))
    return jax.device_put(host)


class Hand:
    """Static facts about a loaded scene and the pure functions from physics to ``s``."""

    def __init__(self, m: mujoco.MjModel, cfg: EnvConfig):
        self.mj_model = m
        self.mx, self.d0 = mjx_setup(m, cfg.impl)
        self.cfg = cfg
        self.has_pointer = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "pointer") >= 0
        jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in JOINTS]
        self.hand_qpos = np.array([m.jnt_qposadr[j] for j in jid])
        self.hand_dof = np.array([m.jnt_dofadr[j] for j in jid])
        if self.has_pointer:
            pj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "pointer")
            self.pointer_qpos = int(m.jnt_qposadr[pj])
            self.pointer_dof = int(m.jnt_dofadr[pj])
        self.tip_site = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, t)
                                  for t in TIPS])
        self.chains = fk.tip_chains(m, self.tip_site, jid)  # q's slots in JOINTS order
        # Host (numpy float32) constants: a jnp.asarray here is an eager device op, i.e. one
        # more small compile before the train chunk's trace can start (session 52).
        f32 = lambda x: np.asarray(x, np.float32)
        lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
        self.ctrl_mid = f32((lo + hi) / 2)
        self.ctrl_half = f32((hi - lo) / 2)
        self.joint_lo = f32(m.jnt_range[jid, 0])
        self.joint_hi = f32(m.jnt_range[jid, 1])
        self.gain = f32(m.actuator_gainprm[:, 0])
        self.bias = f32(m.actuator_biasprm[:, :3])
        self.force_lo = f32(m.actuator_forcerange[:, 0])
        self.force_hi = f32(m.actuator_forcerange[:, 1])
        self.state_size = HAND_STATE_SIZE + (3 if self.has_pointer else 0)
        self.nx = m.nq + 2 * m.nv

    # ------------------------------------------------------------------ actions
    def ctrl_from_action(self, a: jax.Array) -> jax.Array:
        """``[6]`` action in [-1, 1] -> position targets spanning the joint ranges (affine)."""
        return self.ctrl_mid + a * self.ctrl_half

    # ------------------------------------------------------------------ physics -> s
    def torques(self, q: jax.Array, qd: jax.Array, ctrl: jax.Array) -> jax.Array:
        """Servo torques ``gain ctrl + b0 + b1 q + b2 q_dot`` clipped to the force range."""
        f = self.gain * ctrl + self.bias[:, 0] + self.bias[:, 1] * q + self.bias[:, 2] * qd
        return jnp.clip(f, self.force_lo, self.force_hi)

    def s_from_data(self, d: mjx.Data) -> tuple[mjx.Data, jax.Array]:
        """Model state ``s [state_size]`` of ``d`` (its qpos, qvel, ctrl), and ``d`` itself.

        The fingertips come from the closed-form chains (``dexjax.envs.fk``), not from
        ``mjx.kinematics``: ``d``'s derived fields (body poses, site positions) are left as
        they were, and ``step`` recomputes them from qpos (tested against MuJoCo C)."""
        q, qd = d.qpos[self.hand_qpos], d.qvel[self.hand_dof]
        tip, tipv = fk.tip_motion(self.chains, q, qd)
        parts = [q, qd / JOINT_VEL_SCALE, self.torques(q, qd, d.ctrl) / TORQUE_SCALE,
                 tip.reshape(-1) / TIP_POS_SCALE, tipv.reshape(-1) / TIP_VEL_SCALE]
        if self.has_pointer:
            th = d.qpos[self.pointer_qpos]
            parts.append(jnp.stack([jnp.cos(th), jnp.sin(th),
                                    d.qvel[self.pointer_dof] / POINTER_VEL_SCALE]))
        return d, jnp.concatenate(parts)

    def fk_tips(self, q_hand: jax.Array) -> jax.Array:
        """Forward kinematics: ``[6]`` hand joint angles -> ``[2, 3]`` fingertip positions (m)."""
        return fk.tip_positions(self.chains, q_hand)

    # ------------------------------------------------------------------ flat physics state
    def to_x(self, d: mjx.Data) -> jax.Array:
        """Flat physics state ``x = [qpos, qvel, qacc_warmstart]`` (``[nq + 2 nv]``).

        The solver warm start is part of the state because with 2 solver iterations it changes
        the next contact forces; carrying it makes ``dynamics(x)`` reproduce ``env.step``."""
        return jnp.concatenate([d.qpos, d.qvel, d.qacc_warmstart])

    def x_from_s(self, s: jax.Array) -> jax.Array:
        """Flat physics state ``[nx]`` of model state ``s [state_size]``: joint angles and
        velocities un-scaled (pointer angle from its cos / sin), zero solver warm start.

        The inverse of :meth:`s_from_data` on ``qpos`` / ``qvel`` (the other blocks of ``s``
        are functions of those and ``ctrl``); the warm start is not in ``s``, so a contact
        step from ``x_from_s(s)`` can differ from the simulator's own step by the solver's
        2-iteration residual."""
        m = self.mj_model
        qpos = jnp.zeros(m.nq, s.dtype).at[self.hand_qpos].set(s[S_Q])
        qvel = jnp.zeros(m.nv, s.dtype).at[self.hand_dof].set(s[S_QD] * JOINT_VEL_SCALE)
        if self.has_pointer:
            p = s[S_POINTER]
            qpos = qpos.at[self.pointer_qpos].set(jnp.arctan2(p[1], p[0]))
            qvel = qvel.at[self.pointer_dof].set(p[2] * POINTER_VEL_SCALE)
        return jnp.concatenate([qpos, qvel, jnp.zeros(m.nv, s.dtype)])

    def from_x(self, x: jax.Array, ctrl: jax.Array) -> mjx.Data:
        nq, nv = self.mj_model.nq, self.mj_model.nv
        return self.d0.replace(qpos=x[:nq], qvel=x[nq:nq + nv], qacc_warmstart=x[nq + nv:],
                               ctrl=ctrl)

    def control_step(self, d: mjx.Data) -> mjx.Data:
        """``sim_substeps`` calls of ``mjx.step`` with ``d.ctrl`` held (one control period)."""
        def body(_, dd):
            return mjx.step(self.mx, dd)

        return jax.lax.fori_loop(0, self.cfg.sim_substeps, body, d)
