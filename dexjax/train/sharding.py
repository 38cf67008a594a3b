"""Data-parallel training on a device mesh, one host or several (``cfg.parallel``).

The mesh is 1-D, axis ``cfg.parallel.data_axis`` (``"data"``) over every device of every
process (or the first ``cfg.parallel.num_devices``). The *same* ``train_step`` and the same
``run_chunk`` run on 1 device and on N: only the placement of the train state differs, and
jit / GSPMD partitions the program and inserts the collectives.

Placement rule (``state_shardings``, a pure function of the state's structure and shapes):

* env states ``seeds.env`` ``[S, N, ...]`` and ``seeds.episode_return`` ``[S, N]``:
  ``P(None, "data")`` (the env axis is split; ``N % num_devices == 0`` is required);
* replay rows ``seeds.real.data`` / ``seeds.hvat.data`` ``[S, capacity, ...]``:
  ``P(None, "data")`` when ``capacity % num_devices == 0``, else replicated;
* empty leaves (an mjx ``Data``'s zero-size contact arrays): replicated;
* everything else (step counter, PRNG keys, buffer indices, agent / dynamics parameters and
  optimiser states): replicated, ``P()``.

``constrain_step(train_step, shardings)`` wraps the step so the scan carry keeps that
placement (``with_sharding_constraint`` on the state in and out, metrics replicated), which
keeps the output of one chunk a valid input of the next (no recompilation). Gradients need no
explicit ``pmean``: each loss is a mean over a batch, and GSPMD's partitioned reduction is
the all-reduce. The random streams are global (one key per seed, split inside the program;
``jax_threefry_partitionable`` makes values independent of the sharding), so a run on N
devices draws exactly the numbers a 1-device run draws: its metrics agree to float
tolerance (reductions over a split axis change summation order). The planning batch is laid
out by GSPMD propagation from the replay gather; ``constrain_batch`` is the hook that splits
it explicitly along ``data`` (a no-op without a mesh context).

Multi-process: ``maybe_initialize_distributed(cfg.parallel)`` calls
``jax.distributed.initialize`` (settings, else ``JAX_COORDINATOR_ADDRESS`` /
``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``, else JAX's cluster auto-detection). Every process
runs the same program on the global mesh; the initial state is built directly with
``out_shardings`` (no host transfer of global arrays). Randomness inside the train step is
global and must NOT be folded with the process index (all processes hold the same logical
arrays). ``process_key`` (``fold_in(key, jax.process_index())``) is for host-side, genuinely
per-process randomness only; the trainer has none today. Logging, plots and run-folder writes
happen on process 0 (``is_main_process``); checkpoints are called on every process, which is
what orbax's multi-process save expects.

Launch lines::

    # one host, all its GPUs (one process drives them all)
    make train ARGS="--train.num-envs 4096"                   # parallel.num_devices 0 = all
    make train ARGS="--parallel.num-devices 4 --train.num-envs 4096"

    # several hosts, one process per host (here 2 hosts), same command on each:
    JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=<0|1> \\
        python -m dexjax.train --parallel.distributed True --train.num-envs 8192
    # under SLURM / Open MPI the three variables are auto-detected:
    srun -N 2 --ntasks-per-node 1 python -m dexjax.train --parallel.distributed True

    # CPU test of the sharded path on 4 virtual devices
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu make train
"""

from __future__ import annotations

import contextvars
import os
from typing import Any, Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from dexjax.config import Config, ParallelConfig

_initialized = False
_TRACE_MESH: contextvars.ContextVar[Mesh | None] = contextvars.ContextVar(
    "dexjax_trace_mesh", default=None)


# ---------------------------------------------------------------------- processes
def maybe_initialize_distributed(pc: ParallelConfig) -> None:
    """Calls ``jax.distributed.initialize`` once if ``pc.distributed`` (before any device use).

    Settings win; empty / 0 / -1 fall back to ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``
    and ``JAX_PROCESS_ID``, and to JAX's auto-detection where those are unset too.
    """
    global _initialized
    if not pc.distributed or _initialized:
        return
    env = os.environ
    addr = pc.coordinator_address or env.get("JAX_COORDINATOR_ADDRESS") or None
    nproc = pc.num_processes or (int(env["JAX_NUM_PROCESSES"])
                                 if env.get("JAX_NUM_PROCESSES") else None)
    pid = pc.process_id if pc.process_id >= 0 else (int(env["JAX_PROCESS_ID"])
                                                      if env.get("JAX_PROCESS_ID") else None)
    jax.distributed.initialize(coordinator_address=addr, num_processes=nproc, process_id=pid)
    _initialized = True


def is_main_process() -> bool:
    """True on process 0: the one that logs and writes the run folder."""
    return jax.process_index() == 0


def process_key(key: jax.Array) -> jax.Array:
    """A per-process key stream for host-side randomness: ``fold_in(key, process_index)``.

    Identity in a single-process run, so 1-device and N-device runs on one host draw the same
    numbers. Never use it for the train step's keys (those are global arrays).
    """
    return key if jax.process_count() == 1 else jax.random.fold_in(key, jax.process_index())


# ---------------------------------------------------------------------- mesh and placement
def make_mesh(cfg: Config) -> Mesh:
    """The 1-D data mesh of ``cfg.parallel`` over ``jax.devices()`` (all processes).

    Raises:
      ValueError: more devices asked for than exist, or ``train.num_envs`` not divisible by
        the device count.
    """
    pc, devices = cfg.parallel, jax.devices()
    n = pc.num_devices or len(devices)
    if n > len(devices):
        raise ValueError(f"parallel.num_devices={pc.num_devices} but only {len(devices)} "
                         f"device(s) are visible ({devices[0].platform})")
    if cfg.train.num_envs % n:
        raise ValueError(f"train.num_envs ({cfg.train.num_envs}) must be divisible by the "
                         f"number of devices ({n}) of the '{pc.data_axis}' mesh axis; set "
                         "train.num_envs to a multiple or parallel.num_devices to a divisor")
    if jax.process_count() > 1 and n != len(devices):
        raise ValueError("multi-process runs use every device (parallel.num_devices 0), got "
                         f"{n} of {len(devices)}")
    return Mesh(np.asarray(devices[:n]), (pc.data_axis,))


def _spec(path: tuple, leaf: Any, n: int, axis: str) -> P:
    """PartitionSpec of one SeedState leaf (``path`` relative to ``TrainState.seeds``)."""
    names = [getattr(k, "name", getattr(k, "key", None)) for k in path]
    shape = np.shape(leaf)
    top = names[0] if names else None
    if 0 in shape:  # empty leaves (e.g. mjx contact arrays) hold nothing; XLA replicates them
        return P()
    if top in ("env", "episode_return") or (top in ("real", "hvat") and len(names) > 1
                                             and names[1] == "data"):
        if len(shape) >= 2 and shape[1] % n == 0:
            return P(None, axis)
        if top in ("env", "episode_return"):
            raise ValueError(f"seeds{jax.tree_util.keystr(path)}: env axis of size {shape[1:2]} "
                             f"is not divisible by the {n} devices of axis '{axis}'")
    return P()


def state_shardings(state: Any, mesh: Mesh) -> Any:
    """NamedSharding of every leaf of a ``TrainState`` (arrays or ``ShapeDtypeStruct``s).

    Pure: depends only on the state's structure and shapes and on the mesh (see module doc).
    """
    axis, n = mesh.axis_names[0], mesh.size
    rep = NamedSharding(mesh, P())
    seeds = jax.tree_util.tree_map_with_path(
        lambda p, x: NamedSharding(mesh, _spec(p, x, n, axis)), state.seeds)
    return state.replace(step=rep, seeds=seeds)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def init_sharded(init: Callable, key: jax.Array, shardings: Any,
                 compiler_options: dict[str, Any] | None = None) -> Any:
    """``init(key)`` computed straight into ``shardings`` (works across processes), compiled
    with the XLA ``compiler_options`` (``step.compiler_options(cfg)``)."""
    return jax.jit(init, out_shardings=shardings, compiler_options=compiler_options)(key)


def place(state: Any, shardings: Any) -> Any:
    """Moves ``state`` (e.g. a restored checkpoint) onto ``shardings``; no-op where it is."""
    return jax.device_put(state, shardings)


def constrain_step(train_step: Callable, shardings: Any, mesh: Mesh) -> Callable:
    """``train_step`` with its state pinned to ``shardings`` and its metrics replicated.

    While it traces ``train_step``, ``constrain_batch`` inside it splits along this mesh.
    Build it once per run: ``run_chunk`` takes the step as a static argument, so a fresh
    wrapper would retrace.
    """
    rep = replicated(mesh)

    def step(state):
        state = jax.lax.with_sharding_constraint(state, shardings)
        token = _TRACE_MESH.set(mesh)
        try:
            state, metrics = train_step(state)
        finally:
            _TRACE_MESH.reset(token)
        state = jax.lax.with_sharding_constraint(state, shardings)
        return state, jax.lax.with_sharding_constraint(metrics, jax.tree.map(lambda _: rep,
                                                                             metrics))

    return step


def trace_mesh() -> Mesh | None:
    """The mesh ``constrain_step`` is tracing the train step with; None outside it. HVAT
    planning reads it to map each device's share of the batch on a CPU mesh
    (``planner.batch_solver(..., mesh=)``)."""
    return _TRACE_MESH.get()


def constrain_batch(x: Any) -> Any:
    """Splits the leading (batch) axis of every leaf of ``x`` along the data axis of the mesh
    that ``constrain_step`` is tracing with; identity outside it or where the batch does not
    divide. Meant for per-seed planning batches inside ``train_step`` (works under the seed
    ``vmap``: the seed axis stays unsplit)."""
    mesh = _TRACE_MESH.get()
    if mesh is None:
        return x
    n, sh = mesh.size, NamedSharding(mesh, P(mesh.axis_names[0]))

    def one(leaf):
        if np.ndim(leaf) == 0 or np.shape(leaf)[0] % n:
            return leaf
        return jax.lax.with_sharding_constraint(leaf, sh)

    return jax.tree.map(one, x)


def shard_summary(state: Any) -> dict[str, int]:
    """Counts of leaves per PartitionSpec (for logs and tests)."""
    out: dict[str, int] = {}
    for leaf in jax.tree.leaves(state):
        spec = getattr(getattr(leaf, "sharding", None), "spec", None)
        out[str(spec)] = out.get(str(spec), 0) + 1
    return out
