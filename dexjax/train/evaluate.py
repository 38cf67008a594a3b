"""Deterministic evaluation episodes, vmapped over episodes and seeds.

Evaluation goals come from a fixed key (``cfg.train.seed`` folded with a constant), so every
evaluation of a run, and of a resumed run, sees the same start states and goals. The same
function with uniform random actions gives the random-policy reference of the normalised
score (DESIGN.md note 9).
"""

from __future__ import annotations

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


# The abstract value of ``episodes``' random-policy switch (what ``jnp.asarray(False)`` is).
EVAL_SWITCH = jax.ShapeDtypeStruct((), jnp.bool_)


def make_evaluator(env, agent, num_episodes: int, length: int, seed: int):
    """Returns jitted ``(evaluate, evaluate_random)`` on fixed goals.

    ``evaluate(agent_states[S]) -> (metrics[S, E], qpos[S, T, nq])``: deterministic-policy
    episodes, and the joint positions of each seed's first episode (what a video renders, so
    the video costs no second compile of the episode). ``evaluate_random(agent_states=None)
    -> metrics[E]``: uniform-random actions, the reference of the normalised score. Given the
    run's ``agent_states[S]`` it runs evaluate's own compiled program with a traced switch that
    replaces every action by the uniform sample (the policy's actions are computed and
    dropped; every seed sees the same episodes, seed 0's are returned), so a run compiles the
    evaluation episode once, not twice (on CPU a compile costs far more than the S-fold run).
    Without agent states (``agent`` may then be None, e.g. the oracle) it compiles a
    random-only program; both give the same returns up to float rounding.
    """
    keys = eval_keys(seed, num_episodes)
    act_keys = jax.random.split(jax.random.fold_in(keys[0], 1), num_episodes)

    def uniform(k):
        return jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0)

    def policy_or_uniform(policy, obs, k):
        st, random = policy
        return jnp.where(random, uniform(k), agent.act(st, obs, k, True))

    policy_ep = make_episode(env, length, policy_or_uniform, record=lambda st: st.data.qpos)
    random_ep = make_episode(env, length, lambda _, obs, k: uniform(k))

    @jax.jit
    def episodes(agent_states, random):
        def per_seed(st):
            metrics, qpos = jax.vmap(policy_ep, in_axes=(None, 0, 0))((st, random), keys,
                                                                       act_keys)
            return metrics, qpos[0]
        return jax.vmap(per_seed)(agent_states)

    @jax.jit
    def random_only():
        return jax.vmap(random_ep, in_axes=(None, 0, 0))(None, keys, act_keys)

    def evaluate(agent_states):
        return episodes(agent_states, jnp.asarray(False))

    # The one compiled evaluation program, for ahead-of-time compiles (the trainer compiles it
    # on a background thread: ``episodes.lower(agent_states, EVAL_SWITCH).compile()``) and for
    # tests that count its cache entries.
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
