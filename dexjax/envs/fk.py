"""Closed-form forward kinematics of the fingertips: the hinge chains read off the MjModel.

``s`` needs the two fingertip positions and velocities (``dexjax.envs.hand``), and a reach
goal is the fingertips' position at a random pose. ``mjx.kinematics`` computes every body,
joint, geom, site, camera and light of the scene in quaternions, and the tip velocities
then need ``com_pos`` and the tip Jacobians; in the train step that pass ran three times
an env step (the step's ``s``, the auto-reset's ``s`` and its goal) plus once for the
planner's goals, about a fifth of the chunk's program (session 51). Here each tip is its
chain of bodies from the world, each body a fixed offset and rotation from its parent and
its hinges' rotations (Rodrigues), exactly MuJoCo's ``mj_kinematics`` restricted to those
bodies; the tip velocity is the forward-mode derivative along the joint velocities
(``J q_dot``, what ``mjx.jac`` gives).

Only hinge joints are supported on a tip's chain (``tip_chains`` raises otherwise), which is
what the hand's scenes have.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np


@dataclasses.dataclass(frozen=True)
class Link:
    """One body of a chain: its frame relative to its parent's (``pos [3]``, ``rot [3, 3]``)
    and its hinges in order, each ``(joint slot in q, anchor [3], unit axis [3], qpos0)``."""

    pos: np.ndarray
    rot: np.ndarray
    hinges: tuple[tuple[int, np.ndarray, np.ndarray, float], ...]


@dataclasses.dataclass(frozen=True)
class TipChains:
    """The chains of ``K`` sites: ``links[k]`` from the world's child down to site ``k``'s
    body, and ``site_pos[k] [3]`` in that body's frame."""

    links: tuple[tuple[Link, ...], ...]
    site_pos: tuple[np.ndarray, ...]


def tip_chains(m: mujoco.MjModel, sites, joints) -> TipChains:
    """The chains of ``sites`` (site ids) in model ``m``, with ``q``'s slots in the order of
    ``joints`` (joint ids): slot ``i`` of ``q`` is joint ``joints[i]``'s angle.

    Raises:
      ValueError: a chain holds a joint that is not a hinge, or one not in ``joints``.
    """
    slot = {int(j): i for i, j in enumerate(joints)}
    chains, site_pos = [], []
    for site in sites:
        body, links = int(m.site_bodyid[site]), []
        while body != 0:
            hinges = []
            for j in range(m.body_jntadr[body], m.body_jntadr[body] + m.body_jntnum[body]):
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
                if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                    raise ValueError(f"fingertip kinematics handles hinge joints only; joint "
                                     f"{name!r} on the chain of site {site} is type "
                                     f"{int(m.jnt_type[j])}")
                if j not in slot:
                    raise ValueError(f"joint {name!r} on the chain of site {site} is not one "
                                     f"of the given joints")
                hinges.append((slot[j], np.array(m.jnt_pos[j]), np.array(m.jnt_axis[j]),
                               float(m.qpos0[m.jnt_qposadr[j]])))
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, m.body_quat[body])
            links.append(Link(np.array(m.body_pos[body]), rot.reshape(3, 3), tuple(hinges)))
            body = int(m.body_parentid[body])
        chains.append(tuple(reversed(links)))
        site_pos.append(np.array(m.site_pos[site]))
    return TipChains(tuple(chains), tuple(site_pos))


def _rotation(axis: np.ndarray, angle: jax.Array) -> jax.Array:
    """``[3, 3]`` rotation by ``angle`` about the unit ``axis`` (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    # the constant matrices on the host (numpy), only the angle's terms in the program
    return (np.eye(3, dtype=np.float32) + jnp.sin(angle) * k.astype(np.float32)
            + (1.0 - jnp.cos(angle)) * (k @ k).astype(np.float32))


def tip_positions(chains: TipChains, q: jax.Array) -> jax.Array:
    """World positions ``[K, 3]`` of the chains' sites at joint angles ``q [J]`` (the slots
    of ``tip_chains``). Per body, as ``mj_kinematics``: ``x = x_parent + R_parent p``,
    ``R = R_parent R_body``, then per hinge (anchor ``a``, axis ``n``) ``x_a = x + R a``,
    ``R <- R rot(n, q - qpos0)``, ``x = x_a - R a``."""
    out = []
    for links, site in zip(chains.links, chains.site_pos):
        x, r = jnp.zeros(3, q.dtype), jnp.eye(3, dtype=q.dtype)
        for link in links:
            x = x + r @ jnp.asarray(link.pos, q.dtype)
            r = r @ jnp.asarray(link.rot, q.dtype)
            for i, anchor, axis, q0 in link.hinges:
                a = jnp.asarray(anchor, q.dtype)
                xa = x + r @ a
                r = r @ _rotation(axis, q[i] - q0).astype(q.dtype)
                x = xa - r @ a
        out.append(x + r @ jnp.asarray(site, q.dtype))
    return jnp.stack(out)


def tip_motion(chains: TipChains, q: jax.Array, qd: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Site positions and velocities ``([K, 3], [K, 3])`` at angles ``q [J]`` and angular
    velocities ``qd [J]``: the velocity is ``J(q) qd``, one forward-mode derivative."""
    return jax.jvp(lambda a: tip_positions(chains, a), (q,), (qd,))
