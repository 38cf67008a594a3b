"""The one frozen configuration tree of dexjax.

Every default comes from the paper's Tables 1-3 (cited per field) or, where the paper is
silent, from what DESIGN.md and the issues fix. ``Config.validate()`` runs before anything
compiles and raises ``ValueError`` naming the field and its allowed range. The tree
round-trips through JSON (``to_json`` / ``from_json``) and takes command-line overrides in
the dotted form ``--env.task pointer`` (see ``from_cli``).

Each section is a frozen dataclass: hashable, so a whole section can be closed over or
passed as a static argument to ``jax.jit``.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any, Literal, Sequence

TASKS = ("reach", "pointer")
AGENTS = ("sac", "ddpg", "ppo")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The MJX two-finger hand and its task (paper Sections 3.1-3.3)."""

    task: str = "reach"
    """Task name: ``"reach"`` (fingertip to a random target) or ``"pointer"`` (turn a pointer)."""
    episode_length: int = 500
    """Control steps per episode (Section 3.1: 500 steps)."""
    ctrl_dt: float = 0.02
    """Control period in seconds (Section 3.1: 0.02 s)."""
    sim_substeps: int = 4
    """Physics sub-steps per control step (physics dt = ctrl_dt / sim_substeps)."""
    impl: str = "jax"
    """MJX implementation: ``"jax"`` (differentiable, default) or ``"warp"`` (where installed)."""
    solver_iterations: int = 2
    """MJX constraint-solver iterations (DESIGN.md: 2 instead of MuJoCo's default, ~6x faster)."""
    ls_iterations: int = 4
    """MJX solver line-search iterations."""
    alpha_s: float = 0.2
    """Smoothness of the distance loss, eq. 13 (Section 2.3: 0.2)."""
    alpha_a: float = 0.3
    """U-shape coefficient of the action loss, eq. 16 (Section 2.3: 0.3)."""
    action_cost_weight: float = 0.1
    """Weight of the U-shaped action loss in the task cost (paper silent)."""
    distance_scale: float = 10.0
    """Reach: fingertip distances (metres) are multiplied by this before eq. 13."""
    angle_scale: float = 1.0
    """Pointer: the wrapped angle error (radians, already O(1)) is multiplied by this before
    eq. 13."""


@dataclasses.dataclass(frozen=True)
class DynamicsConfig:
    """GAN-trained dynamics ensemble (Section 2.1, Table 2, eqs. 1-4, 21)."""

    ensemble_size: int = 3
    """Members of the ensemble, ES in eq. 21 (paper: 3)."""
    num_polar_layers: int = 2
    """Polar micro-blocks (kernel-1 conv + Dense + ReLU) in series (Table 2: 2)."""
    polar_channels: int = 16
    """Output channels of the kernel-1 polarity convolution (Section 2.1: 16)."""
    hidden_size: int = 256
    """Neurons of each Dense layer (Table 2: 256)."""
    num_mapping_layers: int = 3
    """Dense mapping layers after the polar blocks, the last one linear (Section 2.1: 3)."""
    chi: float = 0.4
    """Adversarial coefficient of eq. 3 (Table 2: 0.4); 0 is the no-GAN ablation (Fig. 9)."""
    learning_rate: float = 1e-4
    """AdamW learning rate of generator and discriminator (Table 2: 1e-4)."""
    weight_decay: float = 1e-4
    """AdamW weight decay (Table 2: 1e-4)."""
    batch_size: int = 256
    """Minibatch per ensemble member and update (each member draws its own bootstrap batch)."""
    conditional_discriminator: bool = False
    """If True the discriminator also sees (s_t, a_t); the paper's default is unconditional."""
    confidence_scale: float = 1.0
    """Confidence rule: conf = clip(confidence_scale * u_ref / (u + eps), 0, 1), see
    ``dexjax.dynamics.confidence``."""
    angle_prior: bool = False
    """Pointer only: model the pointer's hinge with a kinematic prior (``θ' = θ + θ̇ dt + y``,
    the generator learning ``y`` and ``Δθ̇``, ``(cos, sin)`` rebuilt on the unit circle; see
    ``dexjax.dynamics.encode_delta``). Off (the paper's eq. 2, ``Δcos``, ``Δsin`` learnt as
    they are) by default; issue 7's probe found the plain model no better than "no change" on
    the pointer block."""
    turn_weight: float = 1.0
    """Pointer only, with ``angle_prior``: regression weight of the transitions in which the
    pointer turns by more than ``turn_threshold`` rad (the rest weigh 1; eq. 3's mean becomes
    the weighted mean, so the loss keeps its scale). 1 is eq. 3. Not in the paper: issue 7's
    probe found the models seeing only 0.2 - 0.4 of the simulator's action gradient of the
    pointer angle where the fingers touch it, about a fifth of the real data."""
    turn_threshold: float = 1e-3
    """Rotation (rad a control step) beyond which a transition counts as turning
    (``turn_weight``)."""
    turn_weight_final: float = 1.0
    """Pointer only: the weight ``turn_weight`` decays to, linearly over
    ``turn_weight_decay_steps`` model updates from update ``turn_weight_decay_begin`` on
    (``optax.linear_schedule`` of ``DynamicsState.step``; ``gan.turn_weight_at``). Unused
    while ``turn_weight_decay_steps == 0`` (a constant ``turn_weight``). Not in the paper:
    issue 7 found 16x weighting faster to every return threshold but with a lower final
    return; annealing it back to 1 (eq. 3) aims to keep the first and undo the second."""
    turn_weight_decay_begin: int = 0
    """Model updates (``DynamicsState.step``) before ``turn_weight`` starts decaying. The
    ensemble takes ``train.model_updates_per_round`` updates every
    ``train.model_update_every`` train steps after the warm-up, i.e.
    ``model_updates_per_round / (model_update_every * num_envs)`` an env step (the CPU
    budget's 20 / (50 * 16): one update per 40 env steps)."""
    turn_weight_decay_steps: int = 0
    """Model updates over which ``turn_weight`` moves linearly to ``turn_weight_final``;
    0 (default) keeps ``turn_weight`` constant."""
    turn_signal: str = "rotation"
    """What ``turn_threshold`` is compared with: ``"rotation"``, the pointer's turn
    ``|wrap(θ' - θ)|``, or ``"kick"``, its turn beyond the constant-velocity step, ``|wrap(θ' -
    θ) - θ̇ dt|`` (the angle prior's target, ``encode_delta``): nonzero where a force acts on
    the pointer. Against the held-out rows where the simulator's pointer angle depends on the
    action (22%; ``experiments/results/probe-cpu-pointer-100k-turn-proxy``, 3 seeds):
    rotation > 1e-3 marks 52% of the rows and finds 98% of those (precision 0.45), kick > 3e-3
    marks 20% and finds 58% (precision 0.65)."""
    rollout_steps: int = 1
    """Transitions per training window: 1 is eq. 3's one-step fit; K > 1 fits the regression
    term along the member's own K-step open-loop rollout on windows of real data (not in the
    paper; see ``dexjax.dynamics.gan``). The planner rolls the model out ``planner.horizon``
    steps; issue 7 found the one-step fit's drift over them large on the pointer."""


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Adaptive iLQR planning kernel (Sections 2.2-2.4, eqs. 5-18, Table 3)."""

    horizon: int = 15
    """Planning horizon H (Table 3: 15; 10 in the MPC experiment)."""
    max_iterations: int = 20
    """Maximum iLQR iterations (Table 3: 20)."""
    mu0: float = 0.1
    """Initial Levenberg-Marquardt regularisation mu (Table 3: 0.1)."""
    mu_min: float = 1e-6
    """Below this mu is set to 0 (Tassa et al. 2012)."""
    mu_max: float = 10.0
    """Largest mu; beyond it the iteration gives up (Table 3: 10)."""
    max_retries: int = -1
    """LM retries an iteration may take (backward passes after its first, each with mu grown)
    before the problem gives up as it does past ``mu_max``; -1 (default, the paper): until mu
    passes ``mu_max`` (with the defaults 3 retries from mu0, 8 from mu = 0). Not in the paper: a cap
    bounds a batched solve's time, since a vmapped round waits each iteration for its slowest
    problem's retries."""
    delta0: float = 1.5
    """Base factor of the mu schedule (Table 3: Delta_0 = 1.5)."""
    delta_star: float = 1.2
    """Initial value of the running factor Delta (Table 3: Delta* = 1.2)."""
    alpha_decay: float = 1.1
    """Line search divides alpha by this until the cost falls (Section 2.4: 1.1)."""
    alpha_min: float = 0.05
    """Floor of the line-search step; reaching it grows mu and reruns the backward pass."""
    line_search: str = "sequential"
    """``"sequential"`` (paper) or ``"parallel"`` (K step sizes in one vmapped rollout)."""
    num_parallel_alphas: int = 8
    """Step sizes evaluated at once by the parallel line search."""
    line_search_chunk: int = -1
    """Step sizes the sequential search evaluates at once (one vmapped rollout), in order; the
    first (largest) decreasing one wins, so the accepted step equals the one-at-a-time search's.
    1 is the classical loop; 0 evaluates the whole grid at once (branch-free); -1 ("auto")
    is 0 for a batch vmapped on an accelerator and 8 otherwise (one problem, ``lax.map`` or a
    CPU vmap). Under a GPU vmap the chunk loop runs until the slowest problem has a step, so
    the whole grid at once measured 1.49x faster on an HVAT round (0.348 vs 0.519 s, 256
    problems, H200, same accepted steps; ``bench/README.md``, session 7)."""
    linearize_chunk: int = 0
    """Time steps whose dynamics Jacobians are formed at once (0: the whole horizon). 0 is
    fastest for one problem at a time (``batch_mode="map"``, the CPU default: 1.2x over 5 at
    B16, bench_ilqr); under a large ``vmap`` on CPU, 5 keeps the JVP activations in cache
    (1.3x over 0 at B64)."""
    jacobian: str = "auto"
    """How the dynamics Jacobians ``[f_x f_u]`` are formed: ``"forward"`` (``jax.jacfwd``,
    ``n + m`` JVPs a step), ``"reverse"`` (``jax.jacrev``, ``n`` VJPs a step) or ``"auto"``
    (reverse on CPU, where it measured 1.26x faster on the bench MLP's Jacobians, when the
    dynamics can be reverse-differentiated, e.g. not MJX's physics step; forward on other
    backends: on an H100 reverse measured only 2.5% faster on a whole HVAT round, before the
    session-6 planner fix, and is not re-measured). Same values to rounding."""
    jacobian_precision: str = "default"
    """Matmul precision of the dynamics Jacobians only (``jax.default_matmul_precision``):
    ``"default"`` (the backend's), ``"highest"`` (full fp32), ``"tensorfloat32"`` or
    ``"bfloat16"``. Rollouts, costs and the Riccati pass keep the default, so a step is still
    accepted only when the cost at working precision decreases: a rougher Jacobian can change
    the search direction, never accept an increase. No effect on CPU. On an H100 the default
    already runs f32 matmuls as TF32, so ``"tensorfloat32"`` compiles to the same kernels and
    ``"highest"`` cost 7% on an HVAT round (``bench/README.md``, session 6)."""
    riccati_precision: str = "highest"
    """Matmul precision of the LQR part of the solve: the Riccati backward pass and the
    feedback term ``K (x - X)`` of the line-search rollouts (the model keeps the default, see
    ``jacobian_precision``). Same choices as ``jacobian_precision``. ``"highest"`` (full fp32)
    costs no measurable FLOPs (``n + m`` = 36 at most). Why it is the default: on an H200,
    whose default f32 matmul is TF32, a whole solve at fp32 ran 2.24x faster than at the
    default (B4096, ``bench/README.md`` session 7); the hypothesis is that TF32 products in
    the small Riccati recursion change which passes fail and which steps are accepted, and
    under ``vmap`` each extra retry costs every problem a trip. Measured alone on an H100
    (session 8, an HVAT round of 256 problems): sequential search (the default) 1.07x faster
    at fp32, parallel search 0.92x (set ``"default"`` there). No effect on CPU (measured: same
    costs, same times)."""
    scan_unroll: int = 1
    """``lax.scan`` unroll factor of the rollouts and the Riccati pass (1 = a loop; the horizon
    = straight-line code). No gain measured anywhere: CPU vmap B16 0.272 vs 0.274 s (3x the
    compile time), CPU map B64 slower (666 -> 738 ms), H100 HVAT-SAC step 14.0 -> 14.5 s a
    chunk (bench/README.md)."""
    batch_mode: str = "auto"
    """How a batch of planning problems (HVAT) is solved: ``"vmap"`` (one batched solve: every
    loop runs until the slowest problem ends; the GPU's choice), ``"map"`` (``lax.map``, one
    problem after another inside the same jit; 2x faster at B64 on a 2-core CPU, see
    bench/README.md) or ``"auto"`` (map on a single CPU device, vmap otherwise). With a CPU
    device mesh (``XLA_FLAGS=--xla_force_host_platform_device_count=D``), ``"auto"`` maps
    on each device (``planner.batch_solver(..., mesh=)``; the trainer passes its mesh: 1.9x at
    B256 on 2 cores in the bench, 1.19x on a trainer planning round, bench/README CPU
    "Session 55")."""
    regularization: str = "state"
    """``"state"`` (V'_xx + mu I, eqs. 11-12) or ``"control"`` (Q_uu + mu I)."""
    second_order: bool = False
    """Include second-order dynamics terms (DDP); off by default."""
    tolerance: float = 1e-6
    """Relative cost decrease below which the solve counts as converged."""


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Improved SAC (Section 2.5, Table 1, eqs. 19-30)."""

    learning_rate: float = 3e-4
    """Adam learning rate of actor, critics, value and temperature (Table 1: 3e-4)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layers of every network (Table 1: 2 layers of 256)."""
    discount: float = 0.99
    """Discount factor gamma (Table 1: 0.99)."""
    batch_size: int = 256
    """Minibatch of one gradient step (Table 1: 256)."""
    reward_scale: float = 10.0
    """SAC-v1 reward scale; Table 1's "entropy coefficient tmp = 10" read as reward scale 10 with
    temperature 1 (DESIGN.md note 3)."""
    init_temperature: float = 1.0
    """Temperature alpha; fixed unless ``learn_temperature`` (DESIGN.md note 3)."""
    learn_temperature: bool = False
    """SAC-v2 automatic temperature tuning towards ``target_entropy``."""
    target_entropy: float | None = None
    """Target entropy for the learned temperature; None means -action_size."""
    tau: float = 0.005
    """Polyak factor of the target value network."""
    confidence_weighting: bool = True
    """Weight the HVAT critic loss by the model's confidence (eq. 20); False is an ablation."""
    hvat_value_mix: float = 0.5
    """Weight of ``Q(s, a_hvat)`` in the value target on HVAT rows: 0.5 is eq. 22's
    ``1/2 (Q(s, a') + Q(s, a_hvat))`` (the paper), 0 the plain SAC-v1 target ``Q(s, a')``
    there too (an ablation, not in the paper)."""
    confidence_threshold: float = 0.0
    """HVAT rows whose stored confidence is below this are dropped from every loss (critic,
    value, policy) and from the denominator, as if not sampled; 0 keeps every row (the paper).
    An extension, not in the paper: as the ensemble's confidence on the plans falls, the
    effective HVAT share of each batch falls with it (see ``make_loss_batch``)."""
    hvat_imitation: float = 0.0
    """Weight ``lambda`` of a planner-imitation term in the actor loss on HVAT rows:
    ``lambda * mean|Q| * conf * ||tanh(mean(s)) - a_hvat||^2`` (TD3+BC's scale-free form,
    ``mean|Q|`` under stop-gradient); 0 switches it off (the paper). An extension, not in the
    paper: the planner's actions teach the actor directly instead of only through the critic
    (see ``losses.actor_loss``)."""
    hvat_imitation_q_filter: bool = False
    """With ``hvat_imitation > 0``: imitate an HVAT row only where the critic rates the
    planner's action above the policy's sample (the Q-filter of Nair et al. 2018), so the pull
    fades as the policy overtakes the plans. Not in the paper."""
    hvat_imitation_decay_steps: int = 0
    """With ``hvat_imitation > 0``: the imitation weight falls linearly from ``lambda`` to 0
    over this many SAC gradient steps (``optax.linear_schedule`` on the SAC step) and stays 0
    after, so the plans shape the early policy and then let go; 0 keeps ``lambda`` constant.
    One train step makes ``train.sac_updates_per_step`` gradient steps after the warm-up
    (cpu-small: 4 per 16 env steps, so 1 000 steps end at warm-up + 4 000 env steps). Not in
    the paper."""
    normalize_observations: bool = True
    """Running mean/std observation normalisation kept in the state."""


@dataclasses.dataclass(frozen=True)
class DDPGConfig:
    """DDPG baseline (Lillicrap et al. 2016; paper Section 3.3 comparison)."""

    actor_learning_rate: float = 3e-4
    """Adam learning rate of the deterministic actor (same as SAC, Table 1)."""
    critic_learning_rate: float = 3e-4
    """Adam learning rate of the Q critic (same as SAC, Table 1)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layers of actor and critic (as SAC, Table 1)."""
    discount: float = 0.99
    """Discount factor gamma (Table 1: 0.99)."""
    batch_size: int = 256
    """Minibatch of one gradient step (Table 1: 256)."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this in the critic target."""
    tau: float = 0.005
    """Polyak factor of the target actor and critic (``optax.incremental_update``)."""
    exploration_noise: float = 0.1
    """Std of the Gaussian exploration noise added to the actor's action (then clipped)."""


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """On-policy baselines: PPO, A2C and vanilla policy gradient as settings of one code path."""

    algorithm: str = "ppo"
    """``"ppo"`` (clipped surrogate + GAE), ``"a2c"`` (advantage actor-critic, no clipping, one
    epoch) or ``"pg"`` (REINFORCE with Monte-Carlo returns)."""
    learning_rate: float = 3e-4
    """Adam learning rate of policy and value network (one optimiser)."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layers of the policy and of the value network."""
    discount: float = 0.99
    """Discount factor gamma."""
    gae_lambda: float = 0.95
    """GAE lambda (ppo, a2c); pg uses lambda = 1 with no value bootstrap inside the rollout."""
    clip_epsilon: float = 0.2
    """PPO ratio clip; ignored by a2c and pg."""
    value_coef: float = 0.5
    """Weight of the value loss."""
    entropy_coef: float = 0.0
    """Weight of the entropy bonus (Gaussian entropy before squashing)."""
    num_epochs: int = 4
    """Passes over each rollout (ppo); a2c and pg always use 1."""
    num_minibatches: int = 4
    """Minibatches per epoch (ppo); a2c and pg use the whole rollout as one batch."""
    rollout_length: int = 64
    """T: environment steps per env between updates."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    normalize_advantages: bool = True
    """Standardise advantages per minibatch."""
    pg_baseline: bool = False
    """pg only: subtract the learned value as a baseline (off = plain REINFORCE)."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this before returns are computed."""
    init_log_std: float = -0.5
    """Initial log std of the state-independent Gaussian policy."""
    normalize_observations: bool = False
    """Running mean/std observation normalisation kept in the state (``dexjax.normalizer``);
    statistics are refreshed after each update so a rollout and its update see the same ones."""


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
    """Device-resident replay buffers (real and HVAT partitions)."""

    capacity: int = 1_000_000
    """Rows of the real-transition ring buffer."""
    hvat_capacity: int = 200_000
    """Rows of the HVAT ring buffer."""
    hvat_fraction: float = 0.25
    """Fraction of each SAC minibatch drawn from the HVAT buffer, in [0, 1]."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The train step (Table 4) and the host loop."""

    agent: str = "sac"
    """Algorithm: ``"sac"`` (improved SAC), ``"ddpg"`` or ``"ppo"``."""
    hvat: bool = True
    """Generate and learn from HVAT data; False gives the plain-SAC ablation."""
    hvat_dynamics: str = "model"
    """What the HVAT planner plans on: ``"model"`` (the learned GAN ensemble, the paper's
    method) or ``"true"`` (the MJX simulator itself, ``HandEnv.true_model_step``, confidence
    1 and no model rounds): a diagnostic upper bound on what planned data can give when the
    model is perfect. Needs ``env.impl="jax"`` (differentiated with ``jax.jacfwd``)."""
    hvat_diagnostics: bool = False
    """Measure each HVAT round against the simulator (metrics ``hvat_diag/*``): the learned
    model's one-step error on the planned transitions, the reward error it causes, how well
    confidence tracks that error, the open-loop drift of the plan, and the same one-step
    error on real transitions for reference. Costs ``plan_batch * (horizon + 1)`` simulator
    steps a round; changes no training state or random stream. Needs ``env.impl="jax"``;
    no-op with ``hvat_dynamics="true"``."""
    rounds_at_first_update: bool = False
    """Count the model and HVAT rounds (every ``model_update_every`` / ``plan_every`` train
    steps) from the first train step that updates the networks, so both rounds run at it.
    False (the default; every study before session 43) counts from train step 0: with a
    warm-up that is not a multiple of those periods, or when learning waits for the replay to
    hold one minibatch (``sac.batch_size / num_envs`` train steps), the first rounds come up
    to ``plan_every - 1`` train steps after SAC's first update, and in those steps HVAT-SAC
    is plain SAC."""
    hvat_start_steps: int = 0
    """Environment steps (per seed) before the first HVAT round; 0 (the paper) plans from the
    first model round after the warm-up on (see ``rounds_at_first_update``). Not in the
    paper: a later start lets the ensemble train on more real data before its plans enter the
    critic's batches (the model still trains from the start; until then every minibatch row
    is real)."""
    seed: int = 0
    """Root PRNG seed."""
    num_seeds: int = 1
    """Independent seeds trained at once, vmapped in one jit."""
    num_envs: int = 16
    """Vectorised MJX environments stepped per train step."""
    total_env_steps: int = 32_000
    """Budget of environment steps per seed (summed over envs). The default is CPU-sized: the
    reach task learns within it (README); GPU studies use 10^5-10^6."""
    warmup_steps: int = 2_000
    """Environment steps with uniform random actions and no updates."""
    sac_updates_per_step: int = 4
    """K: gradient steps per train step (one train step = num_envs env steps)."""
    model_update_every: int = 50
    """M: train steps between dynamics-model rounds."""
    model_updates_per_round: int = 20
    """Gradient steps of the ensemble per round."""
    plan_every: int = 100
    """P: train steps between HVAT generation rounds."""
    plan_batch: int = 16
    """Start states planned in parallel per HVAT round (CPU-sized default; 1024+ on a GPU)."""
    chunk_length: int = 100
    """Train steps fused in one jitted ``lax.scan``; host work happens between chunks."""
    eval_every: int = 1
    """Chunks between evaluations."""
    eval_episodes: int = 4
    """Deterministic evaluation episodes (vmapped)."""
    eval_episode_length: int = 100
    """Control steps of an evaluation episode."""
    video_every: int = 0
    """Chunks between evaluation videos; 0 disables video."""
    checkpoint_every: int = 5
    """Chunks between checkpoints; 0 disables checkpoints."""
    max_checkpoints: int = 3
    """Checkpoints kept on disk."""
    run_dir: str = "runs"
    """Parent folder of run folders."""
    run_name: str = ""
    """Run folder name; empty means a timestamp."""
    tensorboard: bool = True
    """Write TensorBoard event files."""
    progress: bool = True
    """Show a progress bar."""
    triton_gemm: bool = True
    """Let XLA fuse matmuls into Triton kernels and autotune their tilings on a GPU (XLA's
    default, its ``xla_gpu_enable_triton_gemm``); False compiles this run's programs (the
    chunk, the initialiser, the evaluation episode) with every matmul on cuBLAS: a shorter
    cold compile, a slower chunk. Measured (session 50, NVIDIA H200, reach HVAT-SAC 4x at
    ``--gpu-sized``, four same-host pairs of fresh processes on three hosts): the chunk's
    compile 52-71 -> 32-47 s, every chunk after the first 23-27% slower (8.0-8.4 -> 10.0-10.3
    s), the median seed at 0.9 13-32 s sooner (86.0-109.2 -> 63.5-90.5 s); so False pays off
    for short runs (up to roughly 6-16 chunks of that size), True for long ones. A resume
    must keep the run's setting, as every field but the budget (the two compiles round
    differently). No effect on the CPU (no Triton there: bit-identical runs)."""
    autotune_table: bool = True
    """Before the first compile on a GPU, copy dexjax's shipped XLA autotune results
    (``dexjax/autotune_tables``) that the persistent compile cache lacks into it
    (``dexjax.autotune``): a program and card they were recorded for compiles without timing
    its gemm tilings and fusion emitters, anything else autotunes as usual. Needs a
    persistent compile cache (``make`` sets one). Measured (session 53, H100, reach HVAT-SAC
    4x at ``--gpu-sized``): the chunk's cold compile 38.5 -> 24.0 s with the same tilings,
    0.9 reached 60.3 -> 46.6 s; session 54, another H100 host, this switch's own copy: 56.4-62.8
    -> 31.4-33.0 s, 82.4-90.0 -> 56.9-60.8 s; session 55, H200 (the table of its own):
    77.9-79.0 -> 49.3-54.5 s on the slow machine that recorded it, 42.0 -> 25.9 s on a fast
    one, 0.9 at 63.7 -> 49.6 s there. No effect on the CPU."""


@dataclasses.dataclass(frozen=True)
class ParallelConfig:
    """Data-parallel training over a device mesh and several processes (``dexjax.train.sharding``).

    May differ between a run and its resume: a checkpoint restores onto any mesh.
    """

    num_devices: int = 0
    """Devices of the 1-D data mesh; 0 uses every device of every process (``jax.devices()``).
    ``train.num_envs`` must be divisible by it."""
    data_axis: str = "data"
    """Name of the mesh axis that env states, replay rows and planning batches are split on."""
    distributed: bool = False
    """Call ``jax.distributed.initialize`` before anything touches a device (multi-host runs,
    one process per host)."""
    coordinator_address: str = ""
    """``host:port`` of process 0's coordinator; empty reads ``JAX_COORDINATOR_ADDRESS`` or lets
    JAX auto-detect (SLURM, Open MPI, cloud TPU)."""
    num_processes: int = 0
    """Processes in the run; 0 reads ``JAX_NUM_PROCESSES`` or lets JAX auto-detect."""
    process_id: int = -1
    """This process's index in ``[0, num_processes)``; -1 reads ``JAX_PROCESS_ID`` or lets JAX
    auto-detect."""


@dataclasses.dataclass(frozen=True)
class Config:
    """The whole configuration: one frozen tree, validated once before compiling."""

    env: EnvConfig = EnvConfig()
    dynamics: DynamicsConfig = DynamicsConfig()
    planner: PlannerConfig = PlannerConfig()
    sac: SACConfig = SACConfig()
    ddpg: DDPGConfig = DDPGConfig()
    ppo: PPOConfig = PPOConfig()
    replay: ReplayConfig = ReplayConfig()
    train: TrainConfig = TrainConfig()
    parallel: ParallelConfig = ParallelConfig()

    # ------------------------------------------------------------------ validation
    def validate(self) -> "Config":
        """Checks every field; raises ``ValueError`` naming the field and its allowed range.

        Returns:
          ``self``, so ``cfg = Config(...).validate()`` reads naturally.
        """
        _check_types(self, "")
        e, d, p, s, r, t = self.env, self.dynamics, self.planner, self.sac, self.replay, self.train
        _choice("env.task", e.task, TASKS)
        _choice("env.impl", e.impl, ("jax", "warp"))
        _positive_int("env.episode_length", e.episode_length)
        _positive("env.ctrl_dt", e.ctrl_dt)
        _positive_int("env.sim_substeps", e.sim_substeps)
        _positive_int("env.solver_iterations", e.solver_iterations)
        _positive_int("env.ls_iterations", e.ls_iterations)
        _positive("env.alpha_s", e.alpha_s)
        _positive("env.alpha_a", e.alpha_a)
        _nonnegative("env.action_cost_weight", e.action_cost_weight)
        _positive("env.distance_scale", e.distance_scale)
        _positive("env.angle_scale", e.angle_scale)

        _positive_int("dynamics.ensemble_size", d.ensemble_size)
        if d.ensemble_size < 2:
            raise ValueError("dynamics.ensemble_size must be >= 2 (eq. 21 needs a variance across "
                             f"members), got {d.ensemble_size}")
        _positive_int("dynamics.num_polar_layers", d.num_polar_layers)
        _positive_int("dynamics.polar_channels", d.polar_channels)
        _positive_int("dynamics.hidden_size", d.hidden_size)
        _positive_int("dynamics.num_mapping_layers", d.num_mapping_layers)
        _unit_interval("dynamics.chi", d.chi)
        _positive("dynamics.learning_rate", d.learning_rate)
        _nonnegative("dynamics.weight_decay", d.weight_decay)
        _positive_int("dynamics.batch_size", d.batch_size)
        _positive("dynamics.confidence_scale", d.confidence_scale)

        _positive_int("planner.horizon", p.horizon)
        _positive_int("planner.max_iterations", p.max_iterations)
        _positive("planner.mu0", p.mu0)
        _nonnegative("planner.mu_min", p.mu_min)
        if not p.mu_max > p.mu0:
            raise ValueError(f"planner.mu_max must be > planner.mu0 ({p.mu0}), got {p.mu_max}")
        if (isinstance(p.max_retries, bool) or not isinstance(p.max_retries, int)
                or p.max_retries < -1):
            raise ValueError("planner.max_retries must be an int >= -1 (-1: until mu passes "
                             f"mu_max), got {p.max_retries!r}")
        for name in ("delta0", "delta_star", "alpha_decay"):
            v = getattr(p, name)
            if not v > 1.0:
                raise ValueError(f"planner.{name} must be > 1, got {v}")
        if not 0.0 < p.alpha_min <= 1.0:
            raise ValueError(f"planner.alpha_min must be in (0, 1], got {p.alpha_min}")
        _choice("planner.line_search", p.line_search, ("sequential", "parallel"))
        _positive_int("planner.num_parallel_alphas", p.num_parallel_alphas)
        if not isinstance(p.line_search_chunk, int) or p.line_search_chunk < -1:
            raise ValueError("planner.line_search_chunk must be an int >= -1 (-1: auto, 0: the "
                             f"whole grid), got {p.line_search_chunk!r}")
        _nonnegative("planner.linearize_chunk", p.linearize_chunk)
        _positive_int("planner.scan_unroll", p.scan_unroll)
        _choice("planner.jacobian", p.jacobian, ("auto", "forward", "reverse"))
        _choice("planner.jacobian_precision", p.jacobian_precision,
                ("default", "highest", "tensorfloat32", "bfloat16"))
        _choice("planner.riccati_precision", p.riccati_precision,
                ("default", "highest", "tensorfloat32", "bfloat16"))
        _choice("planner.batch_mode", p.batch_mode, ("auto", "vmap", "map"))
        _choice("planner.regularization", p.regularization, ("state", "control"))
        _nonnegative("planner.tolerance", p.tolerance)

        _positive("sac.learning_rate", s.learning_rate)
        if len(s.hidden_sizes) == 0 or any(int(h) <= 0 for h in s.hidden_sizes):
            raise ValueError(f"sac.hidden_sizes must be a non-empty tuple of positive ints, "
                             f"got {s.hidden_sizes}")
        if not 0.0 <= s.discount < 1.0:
            raise ValueError(f"sac.discount must be in [0, 1), got {s.discount}")
        _positive_int("sac.batch_size", s.batch_size)
        _positive("sac.reward_scale", s.reward_scale)
        _positive("sac.init_temperature", s.init_temperature)
        if not 0.0 < s.tau <= 1.0:
            raise ValueError(f"sac.tau must be in (0, 1], got {s.tau}")
        _unit_interval("sac.confidence_threshold", s.confidence_threshold)
        _unit_interval("sac.hvat_value_mix", s.hvat_value_mix)
        if not 0.0 <= s.hvat_imitation < float("inf"):  # NaN fails too
            raise ValueError(f"sac.hvat_imitation must be finite and >= 0, got "
                             f"{s.hvat_imitation}")
        if s.hvat_imitation_q_filter and s.hvat_imitation == 0.0:
            raise ValueError("sac.hvat_imitation_q_filter filters the imitation term: set "
                             "sac.hvat_imitation > 0 too")
        if not isinstance(s.hvat_imitation_decay_steps, int) or isinstance(
                s.hvat_imitation_decay_steps, bool) or s.hvat_imitation_decay_steps < 0:
            raise ValueError("sac.hvat_imitation_decay_steps must be an int >= 0 (0: constant "
                             f"weight), got {s.hvat_imitation_decay_steps!r}")
        if s.hvat_imitation_decay_steps and s.hvat_imitation == 0.0:
            raise ValueError("sac.hvat_imitation_decay_steps decays the imitation weight: set "
                             "sac.hvat_imitation > 0 too")

        _validate_baselines(self.ddpg, self.ppo)

        _positive_int("replay.capacity", r.capacity)
        _positive_int("replay.hvat_capacity", r.hvat_capacity)
        _unit_interval("replay.hvat_fraction", r.hvat_fraction)
        if r.capacity < s.batch_size:
            raise ValueError(f"replay.capacity ({r.capacity}) must be >= sac.batch_size "
                             f"({s.batch_size})")
        if r.capacity < d.batch_size:
            raise ValueError(f"replay.capacity ({r.capacity}) must be >= dynamics.batch_size "
                             f"({d.batch_size})")
        if t.hvat and r.hvat_capacity < t.plan_batch * p.horizon:
            raise ValueError(f"replay.hvat_capacity ({r.hvat_capacity}) must be >= one HVAT round "
                             f"(train.plan_batch * planner.horizon = {t.plan_batch * p.horizon})")

        _positive_int("dynamics.rollout_steps", d.rollout_steps)
        if r.capacity < d.rollout_steps * t.num_envs:
            raise ValueError(f"replay.capacity ({r.capacity}) must hold one window of every env: "
                             f">= dynamics.rollout_steps * train.num_envs "
                             f"({d.rollout_steps * t.num_envs})")
        _positive("dynamics.turn_weight", d.turn_weight)
        _nonnegative("dynamics.turn_threshold", d.turn_threshold)
        _choice("dynamics.turn_signal", d.turn_signal, ("rotation", "kick"))
        _positive("dynamics.turn_weight_final", d.turn_weight_final)
        _nonnegative("dynamics.turn_weight_decay_begin", d.turn_weight_decay_begin)
        _nonnegative("dynamics.turn_weight_decay_steps", d.turn_weight_decay_steps)
        if d.turn_weight_decay_steps == 0 and (d.turn_weight_final != 1.0
                                               or d.turn_weight_decay_begin != 0):
            raise ValueError("dynamics.turn_weight_final and dynamics.turn_weight_decay_begin "
                             "schedule the turn weight and need "
                             "dynamics.turn_weight_decay_steps > 0, got "
                             f"turn_weight_final={d.turn_weight_final!r}, "
                             f"turn_weight_decay_begin={d.turn_weight_decay_begin!r}, "
                             "turn_weight_decay_steps=0")
        if d.turn_weight_decay_steps > 0 and d.turn_weight == d.turn_weight_final:
            raise ValueError("dynamics.turn_weight_decay_steps > 0 decays nothing: "
                             f"turn_weight == turn_weight_final == {d.turn_weight!r}")
        if ((d.turn_weight != 1.0 or d.turn_weight_decay_steps > 0)
                and not d.angle_prior):
            raise ValueError("dynamics.turn_weight weights the pointer's turning transitions "
                             "and needs dynamics.angle_prior=True (which locates the hinge), "
                             f"got turn_weight={d.turn_weight!r}, turn_weight_decay_steps="
                             f"{d.turn_weight_decay_steps!r}, angle_prior=False")
        if d.angle_prior and e.task != "pointer":
            raise ValueError("dynamics.angle_prior models the pointer's hinge and needs "
                             f"env.task='pointer', got env.task={e.task!r}")
        _choice("train.agent", t.agent, AGENTS)
        _choice("train.hvat_dynamics", t.hvat_dynamics, ("model", "true"))
        if t.hvat and t.hvat_dynamics == "true" and e.impl != "jax":
            raise ValueError("train.hvat_dynamics='true' differentiates the simulator and needs "
                             f"env.impl='jax', got env.impl={e.impl!r}")
        if t.hvat_diagnostics and e.impl != "jax":
            raise ValueError("train.hvat_diagnostics=True steps the MJX simulator inside the "
                             f"train step and needs env.impl='jax', got env.impl={e.impl!r}")
        if t.hvat and t.agent != "sac":
            raise ValueError(f"train.hvat=True needs train.agent='sac', got agent={t.agent!r}")
        if t.seed < 0:
            raise ValueError(f"train.seed must be >= 0, got {t.seed}")
        for name in ("num_seeds", "num_envs", "total_env_steps", "sac_updates_per_step",
                     "model_update_every", "model_updates_per_round", "plan_every", "plan_batch",
                     "chunk_length", "eval_every", "eval_episodes", "eval_episode_length",
                     "max_checkpoints"):
            _positive_int(f"train.{name}", getattr(t, name))
        for name in ("warmup_steps", "hvat_start_steps", "video_every", "checkpoint_every"):
            if getattr(t, name) < 0:
                raise ValueError(f"train.{name} must be >= 0, got {getattr(t, name)}")
        if t.total_env_steps < t.num_envs:
            raise ValueError(f"train.total_env_steps ({t.total_env_steps}) must be >= "
                             f"train.num_envs ({t.num_envs})")
        if t.hvat and t.hvat_start_steps >= t.total_env_steps:
            raise ValueError(f"train.hvat_start_steps ({t.hvat_start_steps}) must be below "
                             f"train.total_env_steps ({t.total_env_steps}): no HVAT round would "
                             "run (use train.hvat=False for plain SAC)")
        _validate_parallel(self.parallel, t)
        return self

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self, indent: int = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Config":
        """Builds a Config from a nested dict; unknown keys raise ``ValueError``."""
        return _from_dict(cls, d, "")

    @classmethod
    def from_json(cls, s: str) -> "Config":
        return cls.from_dict(json.loads(s))

    def replace(self, **dotted: Any) -> "Config":
        """Returns a copy with dotted overrides, e.g. ``cfg.replace(**{"env.task": "pointer"})``."""
        d = self.to_dict()
        for key, value in dotted.items():
            section, _, field = key.partition(".")
            if section not in d or not field or field not in d[section]:
                raise ValueError(f"unknown config field {key!r}")
            d[section][field] = value
        return Config.from_dict(d)


def from_cli(argv: Sequence[str] | None = None, default: Config | None = None) -> Config:
    """Parses ``--section.field value`` overrides (tyro), validates and returns the Config."""
    import tyro

    cfg = tyro.cli(Config, args=argv, default=default or Config(),
                   config=(tyro.conf.FlagConversionOff,))
    return cfg.validate()


# ---------------------------------------------------------------------- helpers
def _validate_baselines(dd: "DDPGConfig", pp: "PPOConfig") -> None:
    """Validation of the ``ddpg`` and ``ppo`` sections."""
    for sec, c in (("ddpg", dd), ("ppo", pp)):
        if len(c.hidden_sizes) == 0 or any(int(h) <= 0 for h in c.hidden_sizes):
            raise ValueError(f"{sec}.hidden_sizes must be a non-empty tuple of positive ints, "
                             f"got {c.hidden_sizes}")
        if not 0.0 <= c.discount < 1.0:
            raise ValueError(f"{sec}.discount must be in [0, 1), got {c.discount}")
        _positive(f"{sec}.reward_scale", c.reward_scale)
    _positive("ddpg.actor_learning_rate", dd.actor_learning_rate)
    _positive("ddpg.critic_learning_rate", dd.critic_learning_rate)
    _positive_int("ddpg.batch_size", dd.batch_size)
    if not 0.0 < dd.tau <= 1.0:
        raise ValueError(f"ddpg.tau must be in (0, 1], got {dd.tau}")
    _nonnegative("ddpg.exploration_noise", dd.exploration_noise)
    _choice("ppo.algorithm", pp.algorithm, ("ppo", "a2c", "pg"))
    _positive("ppo.learning_rate", pp.learning_rate)
    _unit_interval("ppo.gae_lambda", pp.gae_lambda)
    _positive("ppo.clip_epsilon", pp.clip_epsilon)
    _nonnegative("ppo.value_coef", pp.value_coef)
    _nonnegative("ppo.entropy_coef", pp.entropy_coef)
    for name in ("num_epochs", "num_minibatches", "rollout_length"):
        _positive_int(f"ppo.{name}", getattr(pp, name))
    _positive("ppo.max_grad_norm", pp.max_grad_norm)


def _validate_parallel(pl: "ParallelConfig", t: "TrainConfig") -> None:
    """Validation of the ``parallel`` section (device-count checks that need the devices run
    again in ``dexjax.train.sharding.make_mesh``)."""
    _nonnegative("parallel.num_devices", pl.num_devices)
    if pl.num_devices > 0 and t.num_envs % pl.num_devices:
        raise ValueError(f"train.num_envs ({t.num_envs}) must be divisible by "
                         f"parallel.num_devices ({pl.num_devices})")
    if not pl.data_axis or not pl.data_axis.isidentifier():
        raise ValueError(f"parallel.data_axis must be a non-empty identifier, got {pl.data_axis!r}")
    _nonnegative("parallel.num_processes", pl.num_processes)
    if pl.process_id < -1:
        raise ValueError(f"parallel.process_id must be >= -1 (-1 = from the environment), "
                         f"got {pl.process_id}")
    if pl.num_processes > 0 and pl.process_id >= pl.num_processes:
        raise ValueError(f"parallel.process_id ({pl.process_id}) must be < "
                         f"parallel.num_processes ({pl.num_processes})")


def _from_dict(cls, d: dict[str, Any], prefix: str):
    if not isinstance(d, dict):
        raise ValueError(f"config section {prefix or 'root'!r} must be a mapping, got {type(d)}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ValueError(f"unknown config field(s) {sorted(prefix + k for k in unknown)}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in d.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _from_dict(hint, value, f"{prefix}{name}.")
        elif typing.get_origin(hint) is tuple and isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def _check_types(node, prefix: str) -> None:
    hints = typing.get_type_hints(type(node))
    for f in dataclasses.fields(node):
        value, hint, name = getattr(node, f.name), hints[f.name], prefix + f.name
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, hint):
                raise ValueError(f"{name} must be a {hint.__name__}, got {type(value).__name__}")
            _check_types(value, name + ".")
            continue
        if not _type_ok(value, hint):
            raise ValueError(f"{name} must be of type {_hint_name(hint)}, got {value!r} "
                             f"({type(value).__name__})")


def _type_ok(value, hint) -> bool:
    origin = typing.get_origin(hint)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is bool:
        return isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin is tuple:
        return isinstance(value, tuple) and all(
            isinstance(v, int) and not isinstance(v, bool) for v in value)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        return any(_type_ok(value, a) if a is not type(None) else value is None
                   for a in typing.get_args(hint))
    if origin is Literal:
        return value in typing.get_args(hint)
    return True


def _hint_name(hint) -> str:
    return getattr(hint, "__name__", str(hint))


def _positive(name: str, v) -> None:
    if not v > 0:
        raise ValueError(f"{name} must be > 0, got {v}")


def _positive_int(name: str, v) -> None:
    if not v >= 1:
        raise ValueError(f"{name} must be an integer >= 1, got {v}")


def _nonnegative(name: str, v) -> None:
    if not v >= 0:
        raise ValueError(f"{name} must be >= 0, got {v}")


def _unit_interval(name: str, v) -> None:
    if not 0.0 <= v <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {v}")


def _choice(name: str, v, allowed) -> None:
    if v not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {v!r}")
