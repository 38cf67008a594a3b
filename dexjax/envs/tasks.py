"""Task definitions: goals, goal features, task errors (paper Sections 3.2-3.3).

A task is the part of an environment that is not the hand: which scene it loads, how goals are
sampled, which goal features the observation carries and what the task error is. The shared
cost (eqs. 13 and 16) lives in ``dexjax.envs.env``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dexjax.envs import hand as H


class Reach:
    """Both fingertips to random targets. Goal ``[6]``: f1 xyz, f2 xyz in metres.

    Goals are the forward kinematics of joint angles drawn uniformly within the joint ranges,
    so they are reachable by construction. Goal features ``[12]``: goal / 0.1 m and
    (goal - fingertip) / 0.1 m.
    """

    name = "reach"
    xml = "hand.xml"
    goal_size = 6
    goal_feature_size = 12

    def goal_angles(self, hand: H.Hand, key: jax.Array) -> jax.Array:
        """``[6]`` the joint angles whose forward kinematics is the goal drawn with ``key``."""
        return jax.random.uniform(key, (H.NUM_HAND,), minval=hand.joint_lo, maxval=hand.joint_hi)

    def sample_goal(self, hand: H.Hand, key: jax.Array) -> jax.Array:
        return hand.fk_tips(self.goal_angles(hand, key)).reshape(-1)

    def error_vectors(self, s: jax.Array, goal: jax.Array) -> jax.Array:
        """``[2, 3]`` fingertip - target in metres."""
        return (s[H.S_TIP] * H.TIP_POS_SCALE - goal).reshape(2, 3)

    def goal_features(self, s: jax.Array, goal: jax.Array) -> jax.Array:
        return jnp.concatenate([goal / H.TIP_POS_SCALE,
                                (goal - s[H.S_TIP] * H.TIP_POS_SCALE) / H.TIP_POS_SCALE])


class Pointer:
    """Turn the pointer to a random angle by touching it. Goal ``[2]``: (cos, sin) of the target.

    The task error is the wrapped angle difference ``atan2(sin(th - g), cos(th - g))`` in
    (-pi, pi], computed from the cos/sin entries. Goal features ``[4]``: cos g, sin g, and
    sin / cos of (g - th).
    """

    name = "pointer"
    xml = "pointer.xml"
    goal_size = 2
    goal_feature_size = 4

    def sample_goal(self, hand: H.Hand, key: jax.Array) -> jax.Array:
        g = jax.random.uniform(key, (), minval=-jnp.pi, maxval=jnp.pi)
        return jnp.stack([jnp.cos(g), jnp.sin(g)])

    @staticmethod
    def _diff(s: jax.Array, goal: jax.Array) -> tuple[jax.Array, jax.Array]:
        c, si = s[H.S_POINTER][0], s[H.S_POINTER][1]
        cg, sg = goal[0], goal[1]
        return si * cg - c * sg, c * cg + si * sg   # sin(th - g), cos(th - g)

    def angle_error(self, s: jax.Array, goal: jax.Array) -> jax.Array:
        sd, cd = self._diff(s, goal)
        return jnp.arctan2(sd, cd)

    def goal_features(self, s: jax.Array, goal: jax.Array) -> jax.Array:
        sd, cd = self._diff(s, goal)
        return jnp.stack([goal[0], goal[1], -sd, cd])


TASK_TYPES = {"reach": Reach, "pointer": Pointer}
