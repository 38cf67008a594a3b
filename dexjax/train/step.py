"""One jitted train step of HVAT-SAC (paper Table 4, Fig. 1), built by a factory.

``make(cfg, env)`` returns ``(init, train_step)``:

* ``init(key) -> TrainState``
* ``train_step(state) -> (state, metrics)``, pure, jittable, scannable:

  1. act with the actor in ``N`` vmapped envs (uniform random during warm-up) and store the
     transitions in the real buffer (final observations kept, so truncation bootstraps);
  2. ``K`` agent gradient steps on mixed real / HVAT minibatches (one ``lax.scan`` inside
     the agent's ``update``);
  3. every ``M`` steps, a round of dynamics-ensemble updates (generator + discriminator);
  4. every ``P`` steps, HVAT generation: start states and goals from the real buffer (goals
     re-sampled), an initial trajectory from the current policy rolled out in the model, a
     vmapped iLQR on the ensemble-mean model, and the planned transitions with the model's
     confidence written to the HVAT buffer.

Steps 2-4 sit under ``lax.cond`` on the shared step counter, so the step never retraces and
skipped work costs nothing. Every piece is written for one seed and vmapped over seeds.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from dexjax import dynamics as dyn
from dexjax import planner, replay
from dexjax.config import Config
from dexjax.train import sharding
from dexjax.train.state import SeedState, TrainState, example_transition, hvat_capacity
from dexjax.types import Transition


class Agent(NamedTuple):
    """The agent interface the off-policy train step needs (SAC or DDPG)."""

    init: Callable[[jax.Array], Any]
    update: Callable[..., tuple[Any, dict]]  # (state, real [G,B], hvat [G,B] | None, key, valid)
    act: Callable[..., jax.Array]  # (state, obs, key, deterministic) -> action
    update_normalizer: Callable[[Any, jax.Array], Any]
    policy_params: Callable[[Any], Any]
    policy_apply: Callable[..., jax.Array]  # (policy_params, obs, key, deterministic)


def make_agent(cfg: Config, obs_size: int, action_size: int) -> Agent:
    """Builds the agent adapter for ``cfg.train.agent``."""
    if cfg.train.agent == "sac":
        from dexjax.agents import sac

        return Agent(
            init=lambda key: sac.init(key, cfg.sac, obs_size, action_size),
            update=lambda st, real, hv, key, valid: sac.update(st, real, hv, key,
                                                               hvat_valid=valid),
            act=sac.act,
            update_normalizer=sac.update_normalizer,
            policy_params=sac.policy_params,
            policy_apply=sac.policy_apply,
        )
    if cfg.train.agent == "ddpg":
        from dexjax.agents import ddpg

        return Agent(
            init=lambda key: ddpg.init(key, cfg.ddpg, obs_size, action_size),
            update=lambda st, real, hv, key, valid: ddpg.update(st, real, key),
            act=ddpg.act,
            update_normalizer=getattr(ddpg, "update_normalizer", lambda st, obs: st),
            policy_params=lambda st: st,
            policy_apply=lambda st, obs, key, deterministic=True: ddpg.act(st, obs, key, True),
        )
    raise ValueError(f"train.agent={cfg.train.agent!r} has no off-policy train step; "
                     "on-policy agents run through dexjax.train.onpolicy")


def _per_seed(fn: Callable, num_seeds: int, in_axes: Any = 0, sequential: bool = False
              ) -> Callable:
    """``jax.vmap(fn, in_axes)`` over the seed axis; for one seed, ``fn`` on the squeezed
    arguments with the outputs given their seed axis back. Same result, but no size-1 batch
    dimension on every matmul and ``while_loop`` of the step: on CPU, batched ``dot_general``s
    and loops turned into ``select``s cost ~1.3x on the HVAT planning solve (measured).
    ``sequential``: ``lax.map`` over the seeds instead of ``vmap`` (all ``in_axes`` 0)."""
    if num_seeds > 1 and sequential:
        return lambda *args: jax.lax.map(lambda a: fn(*a), args)
    if num_seeds > 1:
        return jax.vmap(fn, in_axes=in_axes)

    def one(*args):
        axes = in_axes if isinstance(in_axes, tuple) else (in_axes,) * len(args)
        args = [a if ax is None else jax.tree.map(lambda x: x[0], a)
                for a, ax in zip(args, axes)]
        return jax.tree.map(lambda x: x[None], fn(*args))

    return one


def _cond_or_zeros(pred: jax.Array, fn: Callable, *args):
    """``lax.cond(pred, fn, skip, *args)`` where ``fn(*args) -> (args[0]', metrics)`` and the
    skipped branch returns ``args[0]`` unchanged with zero metrics of the same structure.

    ``fn`` is wrapped in ``jax.jit`` so that the ``eval_shape`` (for the skip branch's zeros)
    and the cond's true branch share one trace (jit's trace cache; the nested jit is inlined
    when lowering): traced twice, the model round, the planning round and the SAC updates
    cost the chunk's trace ~2 s more on the 2-core CPU (session 49)."""
    fn = jax.jit(fn)
    _, metrics_shape = jax.eval_shape(fn, *args)

    def skip(*a):
        return a[0], jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), metrics_shape)

    return jax.lax.cond(pred, fn, skip, *args)


def step_envs(env, env_states: Any, action: jax.Array) -> Any:
    """``env.step`` of every (seed, env) pair: states ``[S, N, ...]``, actions ``[S, N, A]``
    -> next states ``[S, N, ...]``, as ONE vmap over the ``N * S`` pairs (env-major, so an env
    axis split over a device mesh stays split) instead of a seed vmap around an env vmap.
    One batching level instead of two: the MJX step traces ~1.5x faster (reach, 5 x 32 envs,
    2-core CPU: 4.7-5.4 s -> 3.2-3.9 s; the ``--gpu-sized`` HVAT-SAC chunk 11.0 -> 8.8 s).
    Equal to the nested vmap up to float rounding (XLA batches the physics differently)."""
    S, N = action.shape[:2]
    flat = lambda x: x.swapaxes(0, 1).reshape((N * S,) + x.shape[2:])  # noqa: E731
    unflat = lambda x: x.reshape((N, S) + x.shape[1:]).swapaxes(0, 1)  # noqa: E731
    nxt = jax.vmap(env.step)(jax.tree.map(flat, env_states), flat(action))
    return jax.tree.map(unflat, nxt)


def first_learning_step(warmup_steps: int, num_envs: int, min_fill: int) -> int:
    """The first train step that updates the networks: the warm-up is over and the replay
    holds ``min_fill`` rows (one minibatch of the largest learner). One train step adds
    ``num_envs`` rows, so row count after step ``i`` is ``(i + 1) * num_envs``."""
    return max(-(-warmup_steps // num_envs), -(-min_fill // num_envs) - 1)


def round_due(step, every: int, phase: int):
    """Whether a periodic round (model update or HVAT planning) falls on train ``step``:
    ``(step - phase) % every == 0``. ``phase`` 0 counts from train step 0 (the default);
    ``first_learning_step`` puts a round on the first update (``train.rounds_at_first_update``).
    Works on Python ints and traced int32 scalars alike; steps before ``phase`` may read
    True, so callers AND it with ``learning``."""
    return (step - phase) % every == 0


def make_hvat_solver(cfg: Config, env, agent: Agent, predict: Callable = dyn.predict) -> Callable:
    """The batched HVAT planning solve of one round (step 4 of the module doc).

    Returns ``solve_batch(dyn_params, policy_params, s0, goals, key) -> (X, U, info)``:
    for each of the ``B`` start states ``s0 [B, n]`` and goals ``goals [B, g]``, an initial
    trajectory from the policy rolled out in the ensemble-mean model (``dyn_params``, folded
    or not), then the adaptive iLQR (``cfg.planner``) on the cost ``env.cost(x, u, goal)``;
    ``predict(params, s, u) -> s'`` is the model planned on (``dyn.predict``, or
    ``env.true_model_step`` for ``train.hvat_dynamics="true"``);
    ``X [B, H+1, n]``, ``U [B, H, m]`` clipped to [-1, 1], ``info`` an ``ILQRInfo`` of
    ``[B]`` arrays. Batched by ``planner.batch_solver(cfg.planner.batch_mode)``, with the
    mesh of ``sharding.constrain_step`` when one is tracing (each CPU device maps its share).
    Pure; also what ``bench/profile_plan.py`` times on its own.
    """
    H = cfg.planner.horizon

    def hvat_cost(goal, x, u, t_):
        return env.cost(x, u, goal)

    def policy_fn(pp, x, k, goal):
        return agent.policy_apply(pp, env.obs(x, goal), k, False)

    def solve_batch(params, pol_params, s0, goals, key):
        # Inside ``constrain_step`` on a CPU device mesh, each device maps over its share of
        # the batch (bench/README CPU "Session 55", 2 host devices: one round 1.19x faster
        # than the partitioned vmap); one device, a GPU or no mesh: as before.
        mesh = sharding.trace_mesh()
        if mesh is not None and s0.shape[0] % mesh.size:
            mesh = None  # a batch that does not split: jit's partitioner, as before
        mode = planner.resolve_batch_mode(cfg.planner.batch_mode, mesh)
        pcfg = planner.resolve_line_search_chunk(cfg.planner, mode)

        def solve(x0, goal, k):
            _, U0 = planner.policy_rollout(predict, params,
                                           lambda pp, x, kk: policy_fn(pp, x, kk, goal),
                                           pol_params, x0, H, k)
            X, U, info = planner.ilqr(predict, hvat_cost, x0, U0, pcfg,
                                      dyn_params=params, cost_params=goal)
            return X, jnp.clip(U, -1.0, 1.0), info

        return planner.batch_solver(solve, mode, mesh)(
            s0, goals, jax.random.split(key, s0.shape[0]))

    return solve_batch


def _corr(x: jax.Array, y: jax.Array, w: jax.Array) -> jax.Array:
    """Weighted Pearson correlation of ``x [K]`` and ``y [K]`` with weights ``w [K]`` (0 where
    either is constant)."""
    w = w / jnp.maximum(w.sum(), 1e-12)
    xc, yc = x - (w * x).sum(), y - (w * y).sum()
    cov = (w * xc * yc).sum()
    den = jnp.sqrt((w * xc**2).sum() * (w * yc**2).sum())
    return jnp.where(den > 1e-12, cov / jnp.maximum(den, 1e-12), 0.0)


def hvat_diagnostics(env, params: Any, X: jax.Array, U: jax.Array, goals: jax.Array,
                     conf: jax.Array, real: Transition,
                     real_windows: tuple[Transition, jax.Array] | None = None) -> dict:
    """One HVAT round measured against the simulator (``TrainConfig.hvat_diagnostics``).

    Args:
      env: the ``HandEnv`` (its ``true_model_step`` is the reference dynamics).
      params: the ensemble parameters the round planned with (folded or not).
      X: ``[B, H+1, n]`` the plan rolled out in the model; U: ``[B, H, m]`` its actions.
      goals: ``[B, g]``. conf: ``[B*H]`` the confidence stored with each planned transition.
      real: real transitions ``[R, ...]`` from the replay buffer (reference error).
      real_windows: optional ``(rows [W, H, ...], valid [W, H])`` from
        ``replay.sample_sequences``: real trajectories of the plan's length, on which the model
        is rolled out open loop along the logged actions (the drift the plans would have on
        real data).

    Returns scalars (state errors are mean |.| over the ``n`` state dimensions):
      ``one_step_error``: model ``s'`` against the simulator's ``s'`` from the same planned
      ``(s, a)``, the error each stored HVAT transition carries into the TD target;
      ``one_step_error_real``: the same on real transitions (a planned-state error well above
      it means the plans leave the data); ``relative_error``: summed error / summed true
      ``|s' - s|`` (1 = no better than predicting no change), ``relative_error_real`` the
      same on the real transitions; ``reward_error``: mean ``|r_model - r_true|`` of the
      stored rewards;
      ``reward_bias``: mean ``r_model - r_true`` (> 0: the planner exploits model optimism);
      ``conf_error_corr``: correlation of confidence with the one-step error (confidence
      weighting helps only where it is clearly negative); ``drift_mid`` / ``drift_final``: the
      plan's open-loop state gap to the simulator replaying ``U`` from ``X[:, 0]`` at step
      ``H // 2`` and ``H``; the error's tail, where a mean hides it: ``one_step_error_p95``
      and ``one_step_error_max`` over the round's transitions; ``outside_real_range``: the
      fraction of planned next states with a component outside the ``[min, max]`` of the
      real sample's states (plans that leave the data, where the critic extrapolates).
      Where ``env.state_blocks`` names the state's blocks (``HandEnv``), the relative errors
      broken down by block, ``relative_error_<block>`` and ``relative_error_<block>_real``;
      with a pointer also ``pointer_angle_error`` (mean wrapped angle, rad, between model and
      simulator ``s'``), ``pointer_angle_change`` (the simulator's own mean |change| of the
      angle a step, its scale) and ``pointer_angle_drift_final`` (the open-loop angle gap at
      ``H``). With ``real_windows``: ``drift_final_real`` (and on pointer
      ``pointer_angle_drift_final_real``), the open-loop gap at ``H`` on the unbroken real
      windows, and ``real_windows_used``, their share (0 and 0 when none is unbroken); beside
      ``drift_final`` it separates a model that cannot predict ``H`` steps of real motion
      from plans that exploit it. Non-finite planned transitions are left out. The simulator's
      step from a model state starts its contact solver cold (``HandEnv.true_model_step``),
      so the reference itself can differ from a real step by the solver's residual.
    """
    B, H = U.shape[:2]
    true_step = lambda x, u: env.true_model_step((), x, u)  # noqa: E731
    flat = lambda x: x.reshape((B * H,) + x.shape[2:])  # noqa: E731
    s, s_model, a = flat(X[:, :-1]), flat(X[:, 1:]), flat(U)
    g = jnp.repeat(goals, H, axis=0)
    s_true = jax.vmap(true_step)(s, a)
    r_model = -jax.vmap(env.cost)(s_model, a, g)
    r_true = -jax.vmap(env.cost)(s_true, a, g)
    err = jnp.mean(jnp.abs(s_model - s_true), -1)
    ok = (jnp.isfinite(err) & jnp.isfinite(r_model) & jnp.isfinite(r_true)).astype(jnp.float32)
    n_ok = jnp.maximum(ok.sum(), 1.0)
    clean = lambda x: jnp.where(ok > 0, x, 0.0)  # noqa: E731
    err, dr = clean(err), clean(r_model - r_true)
    step_size = clean(jnp.mean(jnp.abs(s_true - s), -1))

    def replay_plan(x0, u):
        def body(x, uk):
            x1 = true_step(x, uk)
            return x1, x1
        return jnp.concatenate([x0[None], jax.lax.scan(body, x0, u)[1]], 0)

    X_true = jax.vmap(replay_plan)(X[:, 0], U)
    drift = jnp.mean(jnp.abs(X_true - X), -1)  # [B, H+1]
    drift_ok = jnp.isfinite(drift).all(-1)
    drift = jnp.where(drift_ok[:, None], drift, 0.0)
    n_drift = jnp.maximum(drift_ok.sum(), 1)
    real_pred = jax.vmap(lambda x, u: dyn.predict(params, x, u))(real.s, real.action)
    real_err = jnp.abs(real_pred - real.next_s)
    seen = jnp.concatenate([real.s, real.next_s], 0)
    lo, hi = seen.min(0), seen.max(0)
    outside = jnp.any((s_model < lo) | (s_model > hi), -1).astype(jnp.float32)
    by_block = {}
    for name, sl in getattr(env, "state_blocks", {}).items():
        e = clean(jnp.sum(jnp.abs(s_model - s_true)[:, sl], -1)).sum()
        moved = clean(jnp.sum(jnp.abs(s_true - s)[:, sl], -1)).sum()
        by_block[f"hvat_diag/relative_error_{name}"] = e / jnp.maximum(moved, 1e-12)
        by_block[f"hvat_diag/relative_error_{name}_real"] = real_err[:, sl].sum() / jnp.maximum(
            jnp.abs(real.next_s - real.s)[:, sl].sum(), 1e-12)
    gap = lambda x, y: jnp.abs(jnp.arctan2(  # noqa: E731  wrapped angle between (cos, sin)
        x[..., 1] * y[..., 0] - x[..., 0] * y[..., 1],
        x[..., 0] * y[..., 0] + x[..., 1] * y[..., 1]))
    has_pointer = "pointer" in getattr(env, "state_blocks", {})
    if real_windows is not None:
        rows, valid = real_windows
        model_end = jax.vmap(lambda x0, u: planner.rollout(dyn.predict, params, x0, u)[-1])(
            rows.s[:, 0], rows.action)
        real_end = rows.next_s[:, -1]
        whole = (valid[:, -1] > 0) & jnp.isfinite(model_end).all(-1)
        n_whole = jnp.maximum(whole.sum(), 1)
        by_block["hvat_diag/drift_final_real"] = jnp.where(
            whole, jnp.mean(jnp.abs(model_end - real_end), -1), 0.0).sum() / n_whole
        by_block["hvat_diag/real_windows_used"] = whole.mean()
        if has_pointer:
            sl = env.state_blocks["pointer"]
            by_block["hvat_diag/pointer_angle_drift_final_real"] = jnp.where(
                whole, gap(model_end[:, sl], real_end[:, sl]), 0.0).sum() / n_whole
    if has_pointer:
        sl = env.state_blocks["pointer"]
        by_block["hvat_diag/pointer_angle_error"] = clean(
            gap(s_model[:, sl], s_true[:, sl])).sum() / n_ok
        by_block["hvat_diag/pointer_angle_change"] = clean(
            gap(s_true[:, sl], s[:, sl])).sum() / n_ok
        by_block["hvat_diag/pointer_angle_drift_final"] = jnp.where(
            drift_ok, gap(X_true[:, H, sl], X[:, H, sl]), 0.0).sum() / n_drift
    return by_block | {
        "hvat_diag/one_step_error": err.sum() / n_ok,
        "hvat_diag/one_step_error_p95": jnp.nanquantile(jnp.where(ok > 0, err, jnp.nan), 0.95),
        "hvat_diag/one_step_error_max": err.max(),
        "hvat_diag/outside_real_range": (outside * ok).sum() / n_ok,
        "hvat_diag/one_step_error_real": real_err.mean(),
        "hvat_diag/relative_error": err.sum() / jnp.maximum(step_size.sum(), 1e-12),
        "hvat_diag/relative_error_real": real_err.sum() / jnp.maximum(
            jnp.abs(real.next_s - real.s).sum(), 1e-12),
        "hvat_diag/reward_error": jnp.abs(dr).sum() / n_ok,
        "hvat_diag/reward_bias": dr.sum() / n_ok,
        "hvat_diag/conf_error_corr": _corr(clean(conf), err, ok),
        "hvat_diag/drift_mid": drift[:, H // 2].sum() / n_drift,
        "hvat_diag/drift_final": drift[:, H].sum() / n_drift,
    }


def make(cfg: Config, env) -> tuple[Callable, Callable]:
    """Returns ``(init, train_step)`` for ``cfg`` on the auto-reset ``env`` (see module doc)."""
    t, S, N = cfg.train, cfg.train.num_seeds, cfg.train.num_envs
    agent = make_agent(cfg, env.observation_size, env.action_size)
    example = example_transition(env)
    sac_batch = cfg.sac.batch_size
    hvat_frac = cfg.replay.hvat_fraction if t.hvat else 0.0
    H = cfg.planner.horizon
    # train.hvat_dynamics="true": plan on the simulator (diagnostic), no learned model at all.
    true_dyn = t.hvat and t.hvat_dynamics == "true"
    use_model = t.hvat and not true_dyn
    predict = env.true_model_step if true_dyn else dyn.predict
    # iLQR through MJX vmapped over seeds measured pathological on the CPU (16 problems a seed,
    # map mode: 2 seeds 3.4 s, 5 seeds > 300 s; lax.map over 5 seeds 10.5 s): seeds in turn.
    map_seeds = true_dyn and planner.resolve_batch_mode(cfg.planner.batch_mode) == "map"
    diagnose = use_model and t.hvat_diagnostics

    # ------------------------------------------------------------------ init
    def init_seed(key: jax.Array) -> SeedState:
        k_env, k_agent, k_dyn, k_next = jax.random.split(key, 4)
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, N))
        dyn_state = (dyn.init(k_dyn, cfg.dynamics, env.state_size, env.action_size,
                              env.model_angle if cfg.dynamics.angle_prior else None)
                     if use_model else None)
        return SeedState(
            env=env_state,
            real=replay.init(cfg.replay.capacity, example),
            hvat=replay.init(hvat_capacity(cfg), example),
            agent=agent.init(k_agent),
            dynamics=dyn_state,
            key=k_next,
            episode_return=jnp.zeros((N,), jnp.float32),
        )

    def init(key: jax.Array) -> TrainState:
        seeds = jax.vmap(init_seed)(jax.random.split(key, S))
        return TrainState(step=jnp.zeros((), jnp.int32), seeds=seeds)

    # ------------------------------------------------------------------ 1. act and store
    def action_seed(ss: SeedState, warm: jax.Array):
        key, k_act, k_rand = jax.random.split(ss.key, 3)
        policy_a = jax.vmap(lambda o, k: agent.act(ss.agent, o, k, False))(
            ss.env.obs, jax.random.split(k_act, N))
        random_a = jax.random.uniform(k_rand, policy_a.shape, minval=-1.0, maxval=1.0)
        return jnp.where(warm, random_a, policy_a), key

    def store_seed(ss: SeedState, nxt, action: jax.Array, key: jax.Array):
        obs = ss.env.obs
        done = jnp.maximum(nxt.terminated, nxt.truncated)
        tr = Transition(obs=obs, action=action, reward=nxt.reward,
                        next_obs=nxt.info["final_obs"], terminated=nxt.terminated,
                        truncated=nxt.truncated, s=ss.env.s, next_s=nxt.info["final_s"],
                        goal=ss.env.goal, conf=jnp.ones((N,), jnp.float32))
        ret = ss.episode_return + nxt.reward
        metrics = {
            "env/reward": nxt.reward.mean(),
            "env/episodes_done": done.sum(),
            "env/episode_return_sum": (ret * done).sum(),
            "env/distance": nxt.metrics["distance"].mean(),
            "env/nonfinite_resets": nxt.metrics.get("nonfinite_resets", jnp.zeros(N)).sum(),
            "env/sanitized_actions": nxt.metrics.get("sanitized_actions", jnp.zeros(N)).sum(),
        }
        ss = ss.replace(env=nxt, real=replay.add(ss.real, tr),
                        agent=agent.update_normalizer(ss.agent, obs), key=key,
                        episode_return=ret * (1.0 - done))
        return ss, metrics

    # ------------------------------------------------------------------ 2. agent updates
    def agent_seed(ss: SeedState):
        key, k_sample, k_update = jax.random.split(ss.key, 3)
        ks = jax.random.split(k_sample, t.sac_updates_per_step)
        if hvat_frac > 0.0:
            real, hv, valid = jax.vmap(
                lambda k: replay.sample_mixed(ss.real, ss.hvat, k, sac_batch, hvat_frac))(ks)
        else:
            real = jax.vmap(lambda k: replay.sample(ss.real, k, sac_batch))(ks)
            hv, valid = None, jnp.zeros((t.sac_updates_per_step,))
        new_agent, metrics = agent.update(ss.agent, real, hv, k_update, valid)
        return ss.replace(agent=new_agent, key=key), metrics

    # ------------------------------------------------------------------ 3. model updates
    def model_seed(ss: SeedState):
        key, k_round = jax.random.split(ss.key)

        def one(d, k):
            k_s, k_u = jax.random.split(k)
            if cfg.dynamics.rollout_steps == 1:
                return dyn.update(d, replay.sample(ss.real, k_s, cfg.dynamics.batch_size), k_u)
            # windows of one env's consecutive steps: its rows are N apart in the buffer
            batch, valid = replay.sample_sequences(ss.real, k_s, cfg.dynamics.batch_size,
                                                   cfg.dynamics.rollout_steps, N)
            return dyn.update(d, batch, k_u, valid)

        d, metrics = jax.lax.scan(one, ss.dynamics,
                                  jax.random.split(k_round, t.model_updates_per_round))
        metrics = jax.tree.map(lambda m: m[-1], metrics)
        return ss.replace(dynamics=d, key=key), metrics

    # ------------------------------------------------------------------ 4. HVAT planning
    solve_batch = make_hvat_solver(cfg, env, agent, predict)

    def plan_seed(ss: SeedState):
        key, k_start, k_goal, k_pol = jax.random.split(ss.key, 4)
        B = t.plan_batch
        start = replay.sample(ss.real, k_start, B)
        goals = jax.vmap(env.sample_goal)(jax.random.split(k_goal, B))
        # On a device mesh the planning batch is split along the data axis (identity else).
        start, goals = sharding.constrain_batch((start, goals))
        # Polar layers pre-folded: C x fewer FLOPs. The simulator has no parameters.
        params = () if true_dyn else dyn.fold(ss.dynamics.params)
        X, U, info = solve_batch(params, agent.policy_params(ss.agent), start.s, goals, k_pol)
        # Re-roll the clipped plan in the model, so stored (s, a, s') are consistent.
        X = jax.vmap(lambda x0, u: planner.rollout(predict, params, x0, u))(X[:, 0], U)
        s, s_next = X[:, :-1], X[:, 1:]
        g = jnp.broadcast_to(goals[:, None], (B, H, goals.shape[-1]))
        flat = lambda x: x.reshape((B * H,) + x.shape[2:])
        s, s_next, a, g = flat(s), flat(s_next), flat(U), flat(g)
        conf = (jnp.ones((B * H,), jnp.float32) if true_dyn else
                jax.vmap(lambda x, u: dyn.confidence(params, x, u))(s, a))
        reward = -jax.vmap(env.cost)(s_next, a, g)
        finite = (jnp.isfinite(s_next).all(-1) & jnp.isfinite(reward) & jnp.isfinite(conf))
        zeros = jnp.zeros((B * H,), jnp.float32)
        tr = Transition(obs=jax.vmap(env.obs)(s, g), action=a,
                        reward=jnp.where(finite, reward, 0.0),
                        next_obs=jax.vmap(env.obs)(jnp.where(finite[:, None], s_next, s), g),
                        terminated=zeros, truncated=zeros, s=s,
                        next_s=jnp.where(finite[:, None], s_next, s), goal=g,
                        conf=jnp.where(finite, conf, 0.0))  # a non-finite plan weighs 0
        metrics = {
            "hvat/cost_initial": info.cost_initial.mean(),
            "hvat/cost_final": info.cost_final.mean(),
            "hvat/iterations": info.iterations.astype(jnp.float32).mean(),
            # The solver's effort: backward passes (LM retries included) and line-search
            # rollouts a problem, and the batch's most passes: a batched while loop runs each
            # iteration's retries until its slowest problem is done, so the round runs at
            # least that many passes (the sum over iterations of each one's max), whatever
            # the mean.
            "hvat/backward_passes": info.num_backward_passes.astype(jnp.float32).mean(),
            "hvat/backward_passes_max": info.num_backward_passes.max().astype(jnp.float32),
            "hvat/rollouts": info.num_rollouts.astype(jnp.float32).mean(),
            "hvat/mu": info.mu.mean(),
            "hvat/conf_mean": tr.conf.mean(),
            "hvat/reward_mean": tr.reward.mean(),
            "hvat/nonfinite": (1.0 - finite).sum(),
        }
        if diagnose:
            # Its own key stream (folded off the round's), so training is unchanged.
            ref = replay.sample(ss.real, jax.random.fold_in(k_start, 1), B * H)
            windows = replay.sample_sequences(ss.real, jax.random.fold_in(k_start, 2), B, H, N)
            metrics.update(hvat_diagnostics(env, params, X, U, goals, tr.conf, ref, windows))
        return ss.replace(hvat=replay.add(ss.hvat, tr), key=key), metrics

    # ------------------------------------------------------------------ the step
    warmup_train_steps = -(-t.warmup_steps // N)
    hvat_start_train_steps = -(-t.hvat_start_steps // N)
    min_fill = max(sac_batch, cfg.dynamics.batch_size if use_model else 0)
    first_learning = first_learning_step(t.warmup_steps, N, min_fill)
    phase = first_learning if t.rounds_at_first_update else 0

    def train_step(ts: TrainState):
        step = ts.step
        warm = step < warmup_train_steps
        action, keys = _per_seed(action_seed, S, in_axes=(0, None))(ts.seeds, warm)
        nxt = step_envs(env, ts.seeds.env, action)  # one vmap over every (seed, env) pair
        seeds, m_act = _per_seed(store_seed, S)(ts.seeds, nxt, action, keys)
        learning = step >= first_learning  # warm-up over and one minibatch in the replay
        metrics = dict(m_act)
        if t.hvat:
            do_plan = jnp.logical_and(learning, round_due(step, t.plan_every, phase))
            if t.hvat_start_steps > 0:  # train.hvat_start_steps (not in the paper)
                do_plan = jnp.logical_and(do_plan, step >= hvat_start_train_steps)
        if use_model:
            do_model = jnp.logical_and(learning, round_due(step, t.model_update_every, phase))
            seeds, m_dyn = _cond_or_zeros(do_model, _per_seed(model_seed, S), seeds)
            metrics.update({f"dynamics/{k}": v for k, v in m_dyn.items()})
            # Plan only once the model has had at least one round.
            do_plan = jnp.logical_and(do_plan, seeds.dynamics.step.max() > 0)
        if t.hvat:
            seeds, m_plan = _cond_or_zeros(do_plan, _per_seed(plan_seed, S, sequential=map_seeds),
                                           seeds)
            metrics.update(m_plan)
            metrics["hvat/rounds"] = do_plan.astype(jnp.float32) * jnp.ones((S,))
        seeds, m_agent = _cond_or_zeros(learning, _per_seed(agent_seed, S), seeds)
        metrics.update({f"agent/{k}": v for k, v in m_agent.items()})
        metrics["train/learning"] = learning.astype(jnp.float32) * jnp.ones((S,))
        return TrainState(step=step + 1, seeds=seeds), metrics

    return init, train_step


def run_chunk(state: TrainState, train_step: Callable, length: int):
    """``length`` train steps fused in one ``lax.scan``; metrics stacked ``[length, S, ...]``."""
    return jax.lax.scan(lambda s, _: train_step(s), state, None, length=length)


# Jitted under its own name (its programs show as ``jit(run_chunk)``), and once more per set
# of compiler options by ``chunk_runner``.
_run_chunk = run_chunk
run_chunk = jax.jit(_run_chunk, static_argnames=("train_step", "length"), donate_argnums=0)


def compiler_options(cfg: Config) -> dict[str, Any] | None:
    """The XLA options this run's programs compile with (``jax.jit``'s ``compiler_options``):
    ``None`` (XLA's defaults) unless ``train.triton_gemm`` is False."""
    return None if cfg.train.triton_gemm else {"xla_gpu_enable_triton_gemm": False}


@functools.cache
def _chunk_runner(options: tuple[tuple[str, Any], ...]) -> Callable:
    return jax.jit(_run_chunk, static_argnames=("train_step", "length"), donate_argnums=0,
                   compiler_options=dict(options))


def chunk_runner(options: dict[str, Any] | None) -> Callable:
    """``run_chunk`` compiled with the XLA ``options`` (``compiler_options(cfg)``): ``run_chunk``
    itself for ``None``, else one jitted twin per distinct ``options`` (so its compiled
    programs are cached like ``run_chunk``'s)."""
    return run_chunk if not options else _chunk_runner(tuple(sorted(options.items())))
