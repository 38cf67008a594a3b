"""Deterministic evaluation episodes, vmapped over episodes and seeds.

Evaluation goals come from a fixed key (``cfg.train.seed`` folded with a constant), so every
evaluation of a run, and of a resumed run, sees the same start states and goals. The same
function with uniform random actions gives the random-policy reference of the normalised
score (DESIGN.md note 9).
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp

EVAL_KEY_SALT = 0x5EED


def eval_keys(seed: int, num_episodes: int) -> jax.Array:
    """``[E, 2]`` fixed evaluation reset keys of a run."""
    return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_KEY_SALT),
                            num_episodes)


def make_episode(env, length: int, action_fn: Callable, with_trajectory: bool = False,
                 record: Callable | None = None):
    """One evaluation episode of ``length`` steps (no auto-reset) on the raw ``env``.

    ``action_fn(policy, obs, key) -> action``. Returns ``episode(policy, reset_key, act_key)
    -> metrics`` with the summed reward ``return``, the mean and final task error, and, if
    ``with_trajectory``, also the ``EnvState`` of every step (for rendering), or, if
    ``record`` is given, ``record(state)`` of every step (e.g. only ``qpos``: ``[T, nq]``).
    """
    if with_trajectory and record is None:
        record = lambda st: st  # noqa: E731

    def episode(policy, reset_key, act_key):
        state = env.reset(reset_key)

        def body(st, k):
            nxt = env.step(st, action_fn(policy, st.obs, k))
            out = (nxt.reward, nxt.metrics["distance"])
            return nxt, (out, None if record is None else record(nxt))

        last, ((rewards, dist), traj) = jax.lax.scan(body, state,
                                                    jax.random.split(act_key, length))
        metrics = {"return": rewards.sum(), "distance_mean": dist.mean(),
                   "distance_final": dist[-1]}
        return metrics if record is None else (metrics, traj)

    return episode


def make_batched_episodes(env, length: int, action_fn: Callable,
                          record: Callable | None = None):
    """``make_episode``'s episodes for ``S`` policies x ``E`` start states, the time loop
    outermost: ``run(policies, policy_axes, num_policies, reset_keys[E], act_keys[E])``.

    The maths is ``make_episode``'s for one (policy, episode) pair, vmapped at the call site
    inside the scan's body: the action over ``[S, E]`` (``policy_axes``: the policy pytree's
    ``in_axes`` over ``S``; every policy sees the same ``E`` episodes), the env step once over
    the flat ``S E`` states. ``scan(vmap(step))`` rather than ``vmap(vmap(scan(step)))``: the
    same program, but a scan under vmap is traced unbatched and then batched once per vmap
    level, twice a level when its carry's batched-ness grows (jax's fixpoint), and each pass
    re-interprets the whole MJX step (whose own sub-step loop is batched once a vmap level
    too): the evaluation episode's trace took 21.4 s on the 2-core CPU, 13.8 s of it in that
    batching (session 49), all of it Python under the GIL that the cold start's other traces
    wait on.

    Returns ``(metrics, traj)``: ``metrics`` ``{"return", "distance_mean",
    "distance_final"}`` each ``[S, E]``; ``traj`` ``record(state)`` of episode 0 of each
    policy at every step, ``[S, T, ...]`` (None without ``record``).
    """
    def act_one(policy, st, k):
        return action_fn(policy, st.obs, k)

    def run(policies, policy_axes, num_policies: int, reset_keys, act_keys):
        num_eps = reset_keys.shape[0]
        act = jax.vmap(jax.vmap(act_one, in_axes=(None, 0, 0)), in_axes=(policy_axes, 0, None))
        start = jax.vmap(env.reset)(reset_keys)                        # [E]
        start = jax.tree.map(lambda x: jnp.tile(x, (num_policies,) + (1,) * (x.ndim - 1)),
                             start)                                    # [S E], row s E + e
        step_keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, length))(act_keys),
                                 0, 1)                                 # [T, E, 2]
        split = lambda x: x.reshape((num_policies, num_eps) + x.shape[1:])  # noqa: E731
        flat = lambda x: x.reshape((num_policies * num_eps,) + x.shape[2:])  # noqa: E731

        def body(st, k):
            a = act(policies, jax.tree.map(split, st), k)              # [S, E, a]
            nxt = jax.vmap(env.step)(st, flat(a))                      # [S E]
            rec = None if record is None else record(jax.tree.map(lambda x: x[::num_eps], nxt))
            return nxt, ((split(nxt.reward), split(nxt.metrics["distance"])), rec)

        _, ((rewards, dist), traj) = jax.lax.scan(body, start, step_keys)  # [T, S, E]
        metrics = {"return": rewards.sum(0), "distance_mean": dist.mean(0),
                   "distance_final": dist[-1]}
        traj = None if record is None else jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), traj)
        return metrics, traj

    return run


# The abstract value of ``episodes``' random-policy switch (what ``jnp.asarray(False)`` is).
EVAL_SWITCH = jax.ShapeDtypeStruct((), jnp.bool_)


def make_evaluator(env, agent, num_episodes: int, length: int, seed: int,
                   compiler_options: dict | None = None):
    """Returns jitted ``(evaluate, evaluate_random)`` on fixed goals, compiled with the XLA
    ``compiler_options`` (``step.compiler_options(cfg)``; None: XLA's defaults).

    ``evaluate(agent_states[S]) -> (metrics[S, E], qpos[S, T, nq])``: deterministic-policy
    episodes, and the joint positions of each seed's first episode (what a video renders, so
    the video costs no second compile of the episode). ``evaluate_random(agent_states=None)
    -> metrics[E]``: uniform-random actions, the reference of the normalised score. Given the
    run's ``agent_states[S]`` it runs evaluate's own compiled program with a traced switch that
    replaces every action by the uniform sample (the policy's actions are computed and
    dropped; every seed sees the same episodes, seed 0's are returned), so a run compiles the
    evaluation episode once, not twice (on CPU a compile costs far more than the S-fold run).
    Without agent states (``agent`` may then be None, e.g. the oracle) it compiles a
    random-only program; both give the same returns up to float rounding. Both run
    ``make_batched_episodes`` (the time loop outermost).
    """
    def episode_keys():
        # Inside the jitted programs, not at build time: eager key ops before the train
        # chunk's trace are small compiles on the cold start's longest path (session 52).
        keys = eval_keys(seed, num_episodes)
        return keys, jax.random.split(jax.random.fold_in(keys[0], 1), num_episodes)

    def uniform(k):
        return jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0)

    def policy_or_uniform(policy, obs, k):
        st, random = policy
        return jnp.where(random, uniform(k), agent.act(st, obs, k, True))

    policy_eps = make_batched_episodes(env, length, policy_or_uniform,
                                       record=lambda st: st.data.qpos)
    random_eps = make_batched_episodes(env, length, lambda _, obs, k: uniform(k))

    jit = functools.partial(jax.jit, compiler_options=compiler_options)

    @jit
    def episodes(agent_states, random):
        num = jax.tree.leaves(agent_states)[0].shape[0]
        return policy_eps((agent_states, random), (0, None), num, *episode_keys())

    @jit
    def random_only():
        metrics, _ = random_eps(None, None, 1, *episode_keys())
        return jax.tree.map(lambda x: x[0], metrics)

    def evaluate(agent_states):
        return episodes(agent_states, jnp.asarray(False))

    # The one compiled evaluation program, for ahead-of-time compiles (under
    # ``loop.PRECOMPILE = "all"`` the trainer compiles it on a background thread:
    # ``episodes.lower(agent_states, EVAL_SWITCH).compile()``) and for tests that count its
    # cache entries.
    evaluate.episodes = episodes

    def evaluate_random(agent_states=None):
        if agent_states is None:
            return random_only()
        metrics, _ = episodes(agent_states, jnp.asarray(True))
        return jax.tree.map(lambda x: x[0], metrics)

    return evaluate, evaluate_random


def summarize(metrics: dict[str, jax.Array]) -> dict[str, float]:
    """Means over seeds and episodes, plus per-seed mean return as ``return/seed<i>``."""
    out = {f"eval/{k}": float(jnp.mean(v)) for k, v in metrics.items()}
    ret = jnp.asarray(metrics["return"])
    if ret.ndim == 2:
        for i, r in enumerate(ret.mean(axis=1)):
            out[f"eval/return/seed{i}"] = float(r)
    return out
