"""The host loop: ``dexjax.train(cfg)``.

It validates the config (before anything compiles), builds the env and the train step, and
runs ``jit(lax.scan(train_step, length=chunk), donate_argnums=0)`` chunks. Between chunks
only, it logs (CSV, JSONL, TensorBoard, progress bar), evaluates on fixed goals, renders a
video now and then, and checkpoints the whole ``TrainState`` with orbax. ``resume=run_dir``
continues a run where its last valid checkpoint left it; the continuation is bit-identical
to an uninterrupted run on the same machine.

The budget ``train.total_env_steps`` is rounded up to whole chunks
(``chunk_length * num_envs`` env steps each), so every chunk is one compiled program.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from dexjax import autotune, envs
from dexjax.config import Config
from dexjax.envs.wrappers import AutoReset
from dexjax.train import evaluate as ev
from dexjax.train import sharding
from dexjax.train import step as step_lib
from dexjax.train.state import TrainState


@dataclasses.dataclass
class TrainResult:
    """What ``dexjax.train`` returns.

    Attributes:
      state: the final ``TrainState`` (host may keep training it with ``run_chunk``).
      history: one dict of scalar metrics per chunk (``env_steps``, train and eval metrics).
      run_dir: the run folder (config, metrics, checkpoints, plots, videos).
      random_return: mean evaluation return of the uniform random policy on the same goals.
    """

    state: Any
    history: list[dict[str, float]]
    run_dir: Path
    random_return: float


class NonFiniteError(RuntimeError):
    """Raised when a chunk produced non-finite losses or parameters (nothing is saved)."""


def _make_run_dir(cfg: Config, resume: str | None, main: bool = True) -> Path:
    """The run folder: ``resume`` itself, else ``train.run_dir / train.run_name`` (a fresh
    folder that must not already hold a run: its logs would mix with the old ones), else a
    new time-stamped folder (``-2``, ``-3``... appended when that stamp is taken). ``main``:
    this process writes the run (in a multi-process run the others only join it)."""
    if resume is not None:
        run_dir = Path(resume)
        if not (run_dir / "config.json").exists():
            raise FileNotFoundError(f"resume={resume!r}: no config.json in that folder; "
                                    "pass the run folder that dexjax.train created")
        return run_dir
    base = Path(cfg.train.run_dir)
    if cfg.train.run_name:
        run_dir = base / cfg.train.run_name
        held = [f for f in ("config.json", "metrics.jsonl", "checkpoints")
                if (run_dir / f).exists()]
        if main and held:
            raise FileExistsError(
                f"train.run_dir / train.run_name = {str(run_dir)!r} already holds a run "
                f"({', '.join(held)}); pass resume={str(run_dir)!r} to continue it, or choose "
                "another train.run_name (or move that folder away)")
    else:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir, i = base / stamp, 2
        while main and run_dir.exists():
            run_dir, i = base / f"{stamp}-{i}", i + 1
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_dir


def reduce_chunk(metrics: dict[str, jax.Array]) -> dict[str, float]:
    """Chunk metrics ``[T, S, ...]`` -> scalars: means, except counts (summed) and the episode
    return (sum of finished returns / finished episodes)."""
    m = {k: np.asarray(v) for k, v in metrics.items()}
    out: dict[str, float] = {}
    done = m.pop("env/episodes_done").sum()
    ret_sum = m.pop("env/episode_return_sum").sum()
    if done > 0:  # absent (not NaN) in chunks where no episode finished
        out["train/episode_return"] = float(ret_sum / done)
    out["train/episodes"] = float(done)
    rounds = m.get("hvat/rounds")
    for k, v in m.items():
        if k in ("env/nonfinite_resets", "env/sanitized_actions", "hvat/nonfinite",
                 "hvat/rounds"):
            out[k] = float(v.sum())
        elif k.startswith(("hvat/", "hvat_diag/")) and rounds is not None:
            # Average only over the steps where planning ran (diagnostics absent without one).
            w = rounds.reshape(rounds.shape + (1,) * (v.ndim - rounds.ndim))
            if w.sum() > 0 or k.startswith("hvat/"):
                out[k] = float((v * w).sum() / max(w.sum(), 1.0))
        else:
            out[k] = float(v.mean())
    return out


def _check_finite(state: TrainState, chunk_metrics: dict[str, float], chunk: int) -> None:
    bad = [k for k, v in chunk_metrics.items()
           if k.startswith(("agent/", "dynamics/")) and not math.isfinite(v)]
    leaves = jax.tree_util.tree_leaves_with_path(state.seeds.agent)
    bad += [jax.tree_util.keystr(p) for p, x in leaves
            if jnp.issubdtype(x.dtype, jnp.floating) and not bool(jnp.isfinite(x).all())]
    if bad:
        raise NonFiniteError(f"chunk {chunk}: non-finite values in {bad[:8]}; the run stops "
                             "here and the last checkpoint stays the previous valid one")


# Fields that only steer the host loop: two configs that differ only in these compile to the
# same programs, so ``_build`` reuses them (a resume, a longer run, a renamed run).
_HOST_ONLY = ("train.total_env_steps", "train.run_name", "train.run_dir", "train.eval_every",
              "train.video_every", "train.checkpoint_every", "train.max_checkpoints",
              "train.tensorboard", "train.progress")
_BUILT: dict[str, "_Built"] = {}
_BUILT_MAX = 4


@dataclasses.dataclass(frozen=True)
class _Built:
    """The compiled-once pieces of one config: env, train step pinned to its placement,
    initialiser, agent adapter and evaluators."""

    eval_env: Any
    agent: Any
    evaluate: Any
    evaluate_random: Any
    init: Any
    train_step: Any
    shardings: Any
    run_chunk: Any = step_lib.run_chunk  # step_lib.chunk_runner(compiler_options)
    compiler_options: Any = None  # step_lib.compiler_options(cfg), for every program


def _build(cfg: Config) -> _Built:
    """Builds (or reuses) the programs of ``cfg``.

    Every ``train`` call used to trace fresh closures, so a second call with the same config
    (a resume, an extended budget, a sweep repeating a config) recompiled everything: XLA's
    persistent cache does not help within a process because JAX's lowering caches number the
    private functions of the second trace differently (measured: same program, different
    cache key). Keyed on the config minus ``_HOST_ONLY`` fields; the last ``_BUILT_MAX``
    builds are kept.
    """
    t = cfg.train
    key = cfg.replace(**{f: getattr(Config().train, f.split(".")[1]) for f in _HOST_ONLY}
                      ).to_json()
    if key in _BUILT:
        return _BUILT[key]
    env = AutoReset(envs.make(cfg.env.task, cfg=cfg.env))
    eval_env = envs.make(cfg.env.task, cfg=cfg.env)
    init, train_step = step_lib.make(cfg, env)
    agent = step_lib.make_agent(cfg, env.observation_size, env.action_size)
    options = step_lib.compiler_options(cfg)
    evaluate, evaluate_random = ev.make_evaluator(eval_env, agent, t.eval_episodes,
                                                  t.eval_episode_length, t.seed, options)
    # --- parallel (issue 9): the state placed on the data mesh (env, replay rows split;
    # the rest replicated), the same train_step pinned to that placement (sharding.py).
    mesh = sharding.make_mesh(cfg)
    shardings = sharding.state_shardings(jax.eval_shape(init, _abstract_key()), mesh)
    train_step = sharding.constrain_step(train_step, shardings, mesh)
    # --- end parallel
    built = _Built(eval_env, agent, evaluate, evaluate_random, init, train_step, shardings,
                   step_lib.chunk_runner(options), options)
    while len(_BUILT) >= _BUILT_MAX:
        _BUILT.pop(next(iter(_BUILT)))
    _BUILT[key] = built
    return built


# How a cold start schedules its compiles (``schedule_compiles``), in this loop and in
# ``onpolicy.py``'s: "chunk": the chunk traces first, alone, and compiles on a background
# thread while the initialiser and the evaluation episode build and run; "lowered": the chunk
# and then the evaluation episode trace and lower on the caller's thread, one after the
# other, and each compiles on its own background thread as soon as it is lowered, while the
# initialiser builds and runs; "all": the chunk and the evaluation episode trace and compile
# on two background threads side by side with the initialiser (session 48's schedule);
# "auto" (or True, the default): "all" on the CPU, "chunk" on an accelerator, as measured in
# session 49; False: every program compiles at its first call, one after another.
PRECOMPILE: bool | str = "auto"


def compile_in_background(*lowerings: Callable[[], Any]) -> list[concurrent.futures.Future]:
    """Runs each ``lowering()`` (a thunk returning a ``jax.stages.Lowered``) and compiles it,
    each on its own background thread; returns one future a program.

    XLA's compiles release the GIL, so a program compiles here while the caller traces,
    compiles and runs others (``_precompile``: the chunk, while the initialiser and the
    evaluation episode build and run). ``.lower(...).compile()`` fills the caches a
    call uses (the later calls reuse the executables; the tests count the compiles), but a
    call that starts before its compile has finished compiles it a second time:
    ``result()`` each future before the first call of its program.
    """
    pool = concurrent.futures.ThreadPoolExecutor(len(lowerings),
                                                 thread_name_prefix="dexjax-compile")
    futures = [pool.submit(lambda f=f: f().compile()) for f in lowerings]
    pool.shutdown(wait=False)
    return futures


def schedule_compiles(lower_chunk: Callable[[], Any],
                      lower_episodes: Callable[[], Any]) -> dict[str, concurrent.futures.Future]:
    """Starts the cold start's compiles as ``PRECOMPILE`` says; returns ``{program: future}``
    for those compiling in the background (``"chunk"``, and ``"episodes"`` under ``"all"``):
    ``result()`` each before the first call of its program (``"lowered"`` returns both too).

    The chunk's trace, lowering and compile are the cold start's longest path, and tracing is
    Python under the GIL. Under ``"all"`` the chunk traces side by side with the initialiser
    and the evaluation episode; under ``"chunk"`` it is traced and lowered first, here, on the
    caller's thread, and compiles in the background while the caller builds and runs the
    others (the evaluation episode compiles at its first call, the random-policy reference).
    Measured (session 49, HVAT-SAC reach, ``bench/compile_events.py``): on an H100 the chunk's
    trace took 8.7 s alone against 17.3 s side by side and the median seed reached 0.9 in
    78.9 s against 97.3 s ("chunk" wins); on the 2-core CPU, where the compiles themselves
    share two cores, ``make train``'s default config reached its first row in a median 80.5 s
    against 77.5 s (3 pairs; "all" wins). ``"auto"`` picks by backend accordingly.
    ``"lowered"`` keeps ``"chunk"``'s lone trace and takes the evaluation episode's compile off
    the caller's thread as well (its trace and lowering stay there, after the chunk's): under
    ``"chunk"`` the initialiser's and the episode's compiles run one after the other there
    (session 50, H200: 13.0 s + 14.0 s, ending with the chunk's 32.4 s compile), a path
    that becomes the longest once the chunk compiles faster."""
    mode = PRECOMPILE
    if mode is True or mode == "auto":
        mode = "all" if jax.default_backend() == "cpu" else "chunk"
    if mode is False or mode is None:
        return {}
    if mode == "all":
        episodes, chunk = compile_in_background(lower_episodes, lower_chunk)
        return {"episodes": episodes, "chunk": chunk}
    if mode == "chunk":
        lowered = lower_chunk()
        return {"chunk": compile_in_background(lambda: lowered)[0]}
    if mode == "lowered":
        chunk = lower_chunk()
        compiling = {"chunk": compile_in_background(lambda: chunk)[0]}
        episodes = lower_episodes()
        return compiling | {"episodes": compile_in_background(lambda: episodes)[0]}
    raise ValueError(f"loop.PRECOMPILE must be 'auto', 'chunk', 'lowered', 'all', True or False, "
                     f"got {PRECOMPILE!r}")


def _abstract_key() -> jax.ShapeDtypeStruct:
    """The shape and dtype of ``jax.random.PRNGKey(seed)``, without running it: an eager
    ``PRNGKey`` is a small compile of its own, and the programs' abstract state needs none."""
    return jax.eval_shape(lambda: jax.random.PRNGKey(0))


def _precompile(built: _Built, length: int) -> dict[str, concurrent.futures.Future]:
    """``schedule_compiles`` for the chunk of ``length`` train steps and the evaluation
    episode, on the state ``init(key)`` placed on ``built.shardings`` (abstractly: no device
    op runs before the chunk's trace)."""
    shapes = jax.eval_shape(built.init, _abstract_key())
    abstract = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                            shapes, built.shardings)
    return schedule_compiles(
        lambda: built.run_chunk.lower(abstract, built.train_step, length),
        lambda: built.evaluate.episodes.lower(abstract.seeds.agent, ev.EVAL_SWITCH))


def run_chunk_placed(state: TrainState, train_step, length: int, shardings,
                     run_chunk: Callable = step_lib.run_chunk):
    """``run_chunk`` (``step_lib.run_chunk`` or its ``chunk_runner`` twin), its output state
    relabelled with ``shardings`` (no copy).

    XLA may return an equivalent but differently written sharding (on a one-device mesh a
    split spec comes back as ``P()``); the next chunk then missed ``run_chunk``'s dispatch
    cache and made it a second entry. Measured (2-core CPU, tiny HVAT config, session 12):
    that miss re-dispatched without recompiling (second chunk 0.13 s before, 0.06 s after;
    the first, compiling, 136-140 s either way), so the gain is small; what matters is that
    ``run_chunk._cache_size()`` now stays 1, which the no-retrace test can check. The buffers
    are kept (``sharding.place`` relabels; tested: same pointer)."""
    state, metrics = run_chunk(state, train_step, length)
    return sharding.place(state, shardings), metrics


def train(cfg: Config, resume: str | None = None) -> TrainResult:
    """Trains ``cfg`` (validated first) and returns a ``TrainResult``.

    Args:
      cfg: the whole configuration; ``cfg.validate()`` runs before anything compiles.
      resume: a run folder written by an earlier call; training continues from its last
        valid checkpoint. ``cfg`` must equal the stored config except for
        ``train.total_env_steps`` (which may grow to extend the run).

    The chunk is traced first and compiles ahead of time on a background thread while the
    initialiser and the evaluation episode build and run (``schedule_compiles``; ``PRECOMPILE``
    picks another schedule). Each history row has
    ``train/chunk_seconds`` (the chunk's training alone: since session 48 the first one no
    longer holds the chunk's compile, only its first run) and ``train/wall_seconds``:
    seconds from this call's start to the end of that row's chunk, its evaluation included
    (so the wall-clock to a score is the ``train/wall_seconds`` of the first row that
    reaches it; a resumed call counts from its own start).
    """
    wall_start = time.perf_counter()
    cfg.validate()
    if cfg.train.agent == "ppo":
        from dexjax.train.onpolicy import train_from_config

        autotune.seed_for_run(cfg.train.autotune_table, jax.default_backend())
        return train_from_config(cfg)
    from dexjax.logging import RunLogger, plot_learning_curve, read_jsonl

    # --- parallel (issue 9): processes join before anything touches a device.
    sharding.maybe_initialize_distributed(cfg.parallel)
    main = sharding.is_main_process()
    # --- end parallel
    # Shipped autotune results into the compile cache before anything compiles (GPU only).
    autotune.seed_for_run(cfg.train.autotune_table, jax.default_backend())

    run_dir = _make_run_dir(cfg, resume, main)
    if resume is not None:
        stored = Config.from_json((run_dir / "config.json").read_text())
        # Only the budget may change on resume (extending a run); anything else would make
        # the restored state inconsistent with the config.
        same = stored.replace(**{"train.total_env_steps": cfg.train.total_env_steps,
                                 "train.run_name": cfg.train.run_name,
                                 "train.run_dir": cfg.train.run_dir})
        same = dataclasses.replace(same, parallel=cfg.parallel)  # a resume may reshard
        if same != cfg:
            diff = [f"{sec}.{k}" for sec, fields in cfg.to_dict().items()
                    for k, v in fields.items() if same.to_dict()[sec][k] != v]
            raise ValueError(f"resume={resume!r}: config differs from the stored one in "
                             f"{diff}; only train.total_env_steps may change on resume")
    if main:
        (run_dir / "config.json").write_text(cfg.to_json())

    t = cfg.train
    built = _build(cfg)
    eval_env, evaluate, evaluate_random = built.eval_env, built.evaluate, built.evaluate_random
    shardings, train_step = built.shardings, built.train_step
    compiling = _precompile(built, t.chunk_length)
    # Imported once the chunk is compiling: orbax's import (~0.4 s) is off the cold start's
    # longest path here (session 52).
    from dexjax.checkpoint import Checkpointer

    state = sharding.init_sharded(built.init, jax.random.PRNGKey(t.seed), shardings,
                                  built.compiler_options)
    steps_per_chunk = t.chunk_length * t.num_envs
    num_chunks = -(-t.total_env_steps // steps_per_chunk)
    ckpt = Checkpointer(run_dir / "checkpoints", max_to_keep=t.max_checkpoints)
    history: list[dict[str, float]] = []
    start_chunk = 0
    if resume is not None and ckpt.latest_step() is not None:
        state, _, extra = ckpt.restore(state)
        state = sharding.place(state, shardings)  # parallel: onto this run's mesh
        start_chunk = int(extra["chunk"])
        history = [h for h in read_jsonl(run_dir / "metrics.jsonl")
                   if h.get("chunk", 0) < start_chunk]

    if "episodes" in compiling:
        compiling["episodes"].result()  # before its first call
    random_return = float(jnp.mean(evaluate_random(state.seeds.agent)["return"]))
    if "chunk" in compiling:
        compiling["chunk"].result()  # before its first call
    logger = RunLogger(run_dir, tensorboard=t.tensorboard,
                       progress_total=num_chunks * steps_per_chunk if t.progress else None,
                       resume_step=start_chunk * steps_per_chunk if resume else None
                       ) if main else _NullLogger()  # parallel: process 0 logs
    try:
        for chunk in range(start_chunk, num_chunks):
            t0 = time.perf_counter()
            state, metrics = run_chunk_placed(state, train_step, t.chunk_length, shardings,
                                              built.run_chunk)
            row = reduce_chunk(metrics)
            jax.block_until_ready(state)
            dt = time.perf_counter() - t0
            _check_finite(state, row, chunk)
            env_steps = (chunk + 1) * steps_per_chunk
            row.update({"chunk": chunk, "env_steps": env_steps,
                        "train/env_steps_per_s": steps_per_chunk * t.num_seeds / dt,
                        "train/chunk_seconds": dt, "eval/random_return": random_return})
            last = chunk == num_chunks - 1
            # A video chunk evaluates too (every process: evaluate is one program over the
            # mesh); process 0 writes the video.
            video = bool(t.video_every) and ((chunk + 1) % t.video_every == 0 or last)
            if (chunk + 1) % t.eval_every == 0 or last or video:
                eval_metrics, qpos = evaluate(state.seeds.agent)
                row.update(ev.summarize(eval_metrics))
                if video and main:
                    _write_video(cfg, eval_env, qpos[0], run_dir / "videos" / f"{env_steps}.gif")
            row["train/wall_seconds"] = time.perf_counter() - wall_start
            history.append(row)
            logger.log(env_steps, row)
            logger.progress(env_steps, {"return": row.get("eval/return",
                                                          row.get("train/episode_return"))})
            # Every process calls save (orbax's multi-process protocol).
            if t.checkpoint_every and ((chunk + 1) % t.checkpoint_every == 0 or last):
                ckpt.save(chunk + 1, state, cfg.to_json(), {"chunk": chunk + 1})
    finally:
        logger.close()
    if main and history:
        keys = [k for k in ("eval/return", "train/episode_return", "eval/random_return")
                if k in history[-1]]
        plot_learning_curve(history, "env_steps", keys, run_dir / "learning_curve.png")
    if main:
        (run_dir / "summary.json").write_text(json.dumps(history[-1] if history else {}, indent=2))
    return TrainResult(state=state, history=history, run_dir=run_dir,
                       random_return=random_return)


class _NullLogger:
    """The logger of processes other than 0 (parallel runs): writes nothing."""

    def log(self, *a, **k) -> None:
        pass

    def progress(self, *a, **k) -> None:
        pass

    def close(self) -> None:
        pass


def _write_video(cfg: Config, env, qpos: jax.Array, path: Path) -> None:
    """Renders ``qpos [T, nq]`` (seed 0's first evaluation episode, from ``evaluate``, so no
    second compile of the episode) to ``path`` (GIF)."""
    from dexjax.envs import render

    try:
        frames = render.render(env, np.asarray(qpos))
        path.parent.mkdir(parents=True, exist_ok=True)
        render.write_video(frames, path, fps=int(round(1.0 / cfg.env.ctrl_dt)))
    except Exception as e:  # rendering must never kill a training run
        print(f"[dexjax] video skipped: {e}")
