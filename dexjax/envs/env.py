"""The two-finger hand environment: one pure ``reset`` / ``step`` pair per task (vmap outside).

Reward is ``-cost(s, a, goal)`` with the paper's smooth distance loss (eq. 13) on the scaled task
error and its U-shaped action loss (eq. 16)::

    cost = sum_fingers l_s(distance_scale * |tip - target|)            (reach)
         = l_s(angle_scale * wrap(theta - theta_goal))                 (pointer)
         + action_cost_weight * sum_i l_a(a_i)

Safety: actions are sanitised inside jit (NaN -> 0, clip to [-1, 1]; ``metrics
["sanitized_actions"]`` counts the offending entries of this step). A step whose physics state
comes out non-finite is replaced by a fresh initial pose (goal kept), the step is marked
``truncated`` and ``metrics["nonfinite_resets"]`` is 1 for it. Metrics are per-step values;
sum them over envs and steps for totals. ``metrics["reward/<term>"]`` hold ``-cost_terms``, so
they add up to ``reward``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from dexjax.config import EnvConfig
from dexjax.envs import hand as H
from dexjax.envs.tasks import TASK_TYPES
from dexjax.planner.costs import smooth_distance, u_shaped


@struct.dataclass
class EnvState:
    """State of one environment (add leading axes with vmap).

    Attributes:
      data: ``mjx.Data`` physics state.
      obs: ``[observation_size]`` observation ``concat(s, goal features)``.
      s: ``[state_size]`` model state (see ``dexjax.envs.hand`` for the layout and scaling).
      goal: ``[goal_size]`` goal of the episode.
      reward: ``[]`` reward of the step just taken (0 after reset).
      terminated: ``[]`` 1.0 if the episode ended in a terminal state (never, for these tasks).
      truncated: ``[]`` 1.0 if the step reached ``episode_length`` (or hit a non-finite reset).
      step: ``[]`` int32 control steps taken in this episode.
      metrics: dict of ``[]`` per-step values.
      info: dict; ``"key"`` is the PRNG key of future resets.
    """

    data: mjx.Data
    obs: jax.Array
    s: jax.Array
    goal: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    step: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


class HandEnv:
    """A two-finger-hand task on MJX. Build with ``dexjax.envs.make``."""

    def __init__(self, cfg: EnvConfig):
        self.cfg = cfg
        self.task = TASK_TYPES[cfg.task]()
        self.hand = H.Hand(H.load_model(self.task.xml, cfg), cfg)
        self.mj_model = self.hand.mj_model
        self.action_size = H.NUM_HAND
        self.state_size = self.hand.state_size
        self.goal_size = self.task.goal_size
        self.observation_size = self.state_size + self.task.goal_feature_size
        self.episode_length = cfg.episode_length
        self.physics_size = self.hand.nx
        self.state_blocks = dict(H.STATE_BLOCKS, **(
            {"pointer": H.S_POINTER} if self.hand.has_pointer else {}))
        """``{name: slice}`` of the model state's blocks (``dexjax.envs.hand``), for
        diagnostics that break an error down by what it is an error of."""
        self.model_angle = ((H.S_POINTER.start, H.S_POINTER.start + 1, H.S_POINTER.start + 2,
                             H.POINTER_VEL_SCALE * cfg.ctrl_dt) if self.hand.has_pointer else None)
        """The pointer hinge as ``DynamicsParams.angle`` ``(i_cos, i_sin, i_vel, k)``: its
        state entries and ``k`` = radians a control step per unit of its scaled velocity
        (``dynamics.angle_prior``); None without a pointer."""
        self._reset_jit = jax.jit(self._reset)
        self._step_jit = jax.jit(self._step)

    # ------------------------------------------------------------------ public API
    def reset(self, key: jax.Array) -> EnvState:
        """Starts an episode: rest pose with small noise, random pointer angle, random goal."""
        if isinstance(key, jax.core.Tracer):
            return self._reset(key)
        return self._reset_jit(key)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """One control step (``sim_substeps`` physics steps) under ``action [action_size]``.

        Raises:
          ValueError: outside jit, if ``action`` has the wrong shape or non-finite entries.
        """
        if isinstance(action, jax.core.Tracer) or isinstance(state.s, jax.core.Tracer):
            return self._step(state, action)
        validate_action(self, action)
        return self._step_jit(state, jnp.asarray(action))

    def sample_goal(self, key: jax.Array) -> jax.Array:
        """``[goal_size]`` goal (reach: FK of random joint angles; pointer: [cos, sin])."""
        return self.task.sample_goal(self.hand, key)

    def obs(self, s: jax.Array, goal: jax.Array) -> jax.Array:
        """``[observation_size]`` = ``concat(s, goal features)``; works on planned states too."""
        return jnp.concatenate([s, self.task.goal_features(s, goal)])

    def task_error(self, s: jax.Array, goal: jax.Array) -> jax.Array:
        """``[]`` reach: mean fingertip-target distance (m); pointer: |angle error| (rad)."""
        if self.task.name == "reach":
            return jnp.mean(_safe_norm(self.task.error_vectors(s, goal)))
        return jnp.abs(self.task.angle_error(s, goal))

    def cost_terms(self, s: jax.Array, a: jax.Array, goal: jax.Array) -> dict[str, jax.Array]:
        """Per-term costs ``{"distance": eq. 13 term, "action": weighted eq. 16 term}``."""
        c = self.cfg
        if self.task.name == "reach":
            e = c.distance_scale * _safe_norm(self.task.error_vectors(s, goal))   # [2]
        else:
            e = c.angle_scale * self.task.angle_error(s, goal)[None]             # [1]
        return {"distance": jnp.sum(smooth_distance(e, c.alpha_s)),
                "action": c.action_cost_weight * jnp.sum(u_shaped(a, c.alpha_a))}

    def cost(self, s: jax.Array, a: jax.Array, goal: jax.Array) -> jax.Array:
        """``[]`` task cost (reward = -cost); pure and differentiable in ``s`` and ``a``."""
        return sum(self.cost_terms(s, a, goal).values())

    # ------------------------------------------------------------------ planning oracle
    def physics_state(self, state: EnvState) -> jax.Array:
        """``[physics_size]`` flat physics state ``[qpos, qvel, qacc_warmstart]``."""
        return self.hand.to_x(state.data)

    def physics_dynamics(self, params: Any, x: jax.Array, u: jax.Array) -> jax.Array:
        """One control step of the true simulator from ``x`` under ``u`` (clipped to [-1, 1]).

        Differentiable with ``jax.jacfwd`` for ``impl="jax"``; ``params`` is unused."""
        del params
        d = self.hand.from_x(x, self.hand.ctrl_from_action(jnp.clip(u, -1.0, 1.0)))
        return self.hand.to_x(self.hand.control_step(d))

    def physics_to_s(self, x: jax.Array, u: jax.Array) -> jax.Array:
        """Model state ``s`` of physics state ``x`` whose servos hold targets from ``u``."""
        d = self.hand.from_x(x, self.hand.ctrl_from_action(jnp.clip(u, -1.0, 1.0)))
        return self.hand.s_from_data(d)[1]

    def true_model_step(self, params: Any, s: jax.Array, u: jax.Array) -> jax.Array:
        """The simulator as a model of ``s``: ``[state_size]`` state after one control step
        from model state ``s`` under ``u`` (clipped to [-1, 1]).

        Same signature as ``dexjax.dynamics.predict`` (``params`` unused), so the HVAT planner
        can run on the true dynamics instead of the learned ensemble
        (``TrainConfig.hvat_dynamics="true"``, a diagnostic). The physics state is rebuilt
        from ``s`` with ``hand.x_from_s`` (zero solver warm start). Differentiable with
        ``jax.jacfwd`` for ``impl="jax"``."""
        x = self.hand.x_from_s(s)
        return self.physics_to_s(self.physics_dynamics(params, x, u), u)

    # ------------------------------------------------------------------ internals
    def _initial_data(self, key: jax.Array) -> mjx.Data:
        k_hand, k_ptr = jax.random.split(key)
        h = self.hand
        q_hand = jnp.asarray(H.REST_QPOS) + jax.random.uniform(
            k_hand, (H.NUM_HAND,), minval=-H.REST_NOISE, maxval=H.REST_NOISE)
        qpos = h.d0.qpos.at[h.hand_qpos].set(q_hand)
        if h.has_pointer:
            qpos = qpos.at[h.pointer_qpos].set(
                jax.random.uniform(k_ptr, (), minval=-jnp.pi, maxval=jnp.pi))
        return h.d0.replace(qpos=qpos, qvel=jnp.zeros_like(h.d0.qvel), ctrl=q_hand)

    def _reset(self, key: jax.Array) -> EnvState:
        k_next, k_phys, k_goal = jax.random.split(key, 3)
        data, s = self.hand.s_from_data(self._initial_data(k_phys))
        goal = self.sample_goal(k_goal)
        zero = jnp.zeros(())
        a0 = jnp.zeros(self.action_size)
        metrics = self._metrics(s, a0, goal, zero, zero)
        return EnvState(data=data, obs=self.obs(s, goal), s=s, goal=goal, reward=zero,
                        terminated=zero, truncated=zero, step=jnp.zeros((), jnp.int32),
                        metrics=metrics, info={"key": k_next})

    def _metrics(self, s, a, goal, nonfinite, sanitized) -> dict[str, jax.Array]:
        terms = self.cost_terms(s, a, goal)
        m = {f"reward/{k}": -v for k, v in terms.items()}
        m.update(distance=self.task_error(s, goal), nonfinite_resets=nonfinite,
                 sanitized_actions=sanitized)
        return m

    def _step(self, state: EnvState, action: jax.Array) -> EnvState:
        bad = ~jnp.isfinite(action) | (jnp.abs(action) > 1.0)
        a = jnp.clip(jnp.where(jnp.isfinite(action), action, 0.0), -1.0, 1.0)
        data = state.data.replace(ctrl=self.hand.ctrl_from_action(a))
        data = self.hand.control_step(data)
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        key, k_reset = jax.random.split(state.info["key"])
        fresh = self._initial_data(k_reset)
        data = jax.tree.map(lambda d, f: jnp.where(finite, d, f), data, fresh)
        key = jnp.where(finite, state.info["key"], key)
        data, s = self.hand.s_from_data(data)
        nonfinite = 1.0 - finite.astype(jnp.float32)
        step = state.step + 1
        truncated = jnp.maximum((step >= self.episode_length).astype(jnp.float32), nonfinite)
        reward = -self.cost(s, a, state.goal)
        metrics = self._metrics(s, a, state.goal, nonfinite, jnp.sum(bad).astype(jnp.float32))
        return state.replace(data=data, obs=self.obs(s, state.goal), s=s, reward=reward,
                             terminated=jnp.zeros(()), truncated=truncated, step=step,
                             metrics=metrics, info={**state.info, "key": key})


def validate_action(env, action) -> None:
    """Outside jit: raises ``ValueError`` naming the problem for a wrong shape or NaN/inf."""
    a = np.asarray(action)
    name = env.task.name
    if a.shape != (env.action_size,):
        raise ValueError(f"{name}: action must have shape ({env.action_size},) for one env "
                         f"(vmap for a batch), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: action contains non-finite values (NaN/inf) at indices "
                         f"{np.flatnonzero(~np.isfinite(a)).tolist()}: {a}")


def _safe_norm(v: jax.Array) -> jax.Array:
    """Euclidean norm over the last axis with a zero (not NaN) gradient at 0."""
    sq = jnp.sum(v**2, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
