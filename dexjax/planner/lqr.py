"""Linearisation and the regularised LQR backward pass of iLQR (Section 2.2, eqs. 9-12).

Everything here is for one problem; ``dexjax.planner.ilqr`` vmaps nothing itself and the
caller vmaps the whole solve.
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import cho_solve

DynamicsFn = Callable[[Any, jax.Array, jax.Array], jax.Array]
CostFn = Callable[[Any, jax.Array, jax.Array, jax.Array], jax.Array]


class Linearization(NamedTuple):
    """Derivatives of dynamics and cost along a trajectory.

    Sizes: ``H`` steps, state ``n``, control ``m``.

    ``fxx, fuu, fux`` are ``None`` unless second-order (DDP) terms were requested.
    """

    fx: jax.Array  # [H, n, n]
    fu: jax.Array  # [H, n, m]
    lx: jax.Array  # [H+1, n]   (row H is the terminal cost)
    lu: jax.Array  # [H, m]
    lxx: jax.Array  # [H+1, n, n]
    luu: jax.Array  # [H, m, m]
    lux: jax.Array  # [H, m, n]
    fxx: jax.Array | None = None  # [H, n, n, n]
    fuu: jax.Array | None = None  # [H, n, m, m]
    fux: jax.Array | None = None  # [H, n, m, n]


class BackwardResult(NamedTuple):
    """Gains of the control law ``u = U + alpha k + K (x - X)`` and the expected decrease.

    The expected cost change of a step ``alpha`` is ``alpha * dv1 + alpha^2 * dv2``.
    """

    k: jax.Array  # [H, m]
    K: jax.Array  # [H, m, n]
    dv1: jax.Array  # scalar, sum_t k^T Q_u  (<= 0 when the pass succeeded)
    dv2: jax.Array  # scalar, sum_t 1/2 k^T Q_uu k
    ok: jax.Array  # bool: every Q_uu was positive definite (finite Cholesky factor)


def resolve_jacobian(jacobian: str, f: Callable | None = None, x=None, u=None) -> str:
    """The Jacobian mode ``linearize`` uses for ``f(x, u)``.

    ``"auto"`` is ``"reverse"`` on the CPU backend when ``f`` can be reverse-differentiated
    (checked abstractly with ``jax.eval_shape``, at trace time: MJX's physics step, for one,
    holds a ``while_loop`` that ``jacrev`` rejects) and ``"forward"`` otherwise.
    """
    if jacobian not in ("auto", "forward", "reverse"):
        raise ValueError(f"jacobian must be 'auto', 'forward' or 'reverse', got {jacobian!r}")
    if jacobian != "auto":
        return jacobian
    if jax.default_backend() != "cpu" or f is None:
        return "forward"
    try:
        jax.eval_shape(jax.jacrev(f, argnums=(0, 1)), x, u)
    except Exception:  # noqa: BLE001 - any reason jacrev cannot trace f means: use jacfwd
        return "forward"
    return "reverse"


def linearize(dynamics_fn: DynamicsFn, cost_fn: CostFn, dyn_params, cost_params,
              X: jax.Array, U: jax.Array, second_order: bool = False,
              chunk: int = 0, jacobian: str = "forward",
              precision: str = "default") -> Linearization:
    """Jacobians of the dynamics (``jax.jacfwd`` or ``jax.jacrev``) and cost gradients /
    Hessians (autodiff).

    All ``H`` steps are linearised in one ``vmap``; the cost is differentiated jointly in
    ``(x, u)`` at ``t = 0..H`` with ``u = 0`` at the terminal step ``t = H``.

    Args:
      X: ``[H+1, n]`` states; U: ``[H, m]`` controls.
      chunk: time steps whose dynamics Jacobians are formed at once (``lax.map`` with this
        ``batch_size``); 0 means all ``H``. Under a large vmap, all ``H`` at once makes the
        JVP activations ``[B H (n+m), hidden]`` overflow the CPU caches (measured, B = 64:
        68 ms all at once, 39-43 ms in chunks of 3-5 steps).
      jacobian: ``"forward"`` (``n + m`` JVPs a step), ``"reverse"`` (``n`` VJPs a step) or
        ``"auto"`` (see :func:`resolve_jacobian`; ``PlannerConfig.jacobian``).
      precision: matmul precision of the dynamics Jacobians (``"default"`` leaves the
        backend's; ``PlannerConfig.jacobian_precision``); the cost derivatives keep the default.
    """
    H, m = U.shape
    n = X.shape[-1]

    def f(x, u):
        return dynamics_fn(dyn_params, x, u)

    mode = resolve_jacobian(jacobian, f, X[0], U[0])
    jac_raw = {"forward": jax.jacfwd, "reverse": jax.jacrev}[mode](f, argnums=(0, 1))

    def jac(x, u):
        with matmul_precision(precision):  # read when the dots are traced
            return jac_raw(x, u)
    if 0 < chunk < H:
        fx, fu = lax.map(lambda xu: jac(*xu), (X[:-1], U), batch_size=chunk)
    else:
        fx, fu = jax.vmap(jac)(X[:-1], U)

    def stage_cost(xu, t):
        return cost_fn(cost_params, xu[:n], xu[n:], t)

    XU = jnp.concatenate([X, jnp.concatenate([U, jnp.zeros((1, m), U.dtype)])], axis=-1)
    ts = jnp.arange(H + 1)
    g = jax.vmap(jax.grad(stage_cost))(XU, ts)
    h = jax.vmap(jax.hessian(stage_cost))(XU, ts)
    lin = Linearization(fx=fx, fu=fu, lx=g[:, :n], lu=g[:-1, n:], lxx=h[:, :n, :n],
                        luu=h[:-1, n:, n:], lux=h[:-1, n:, :n])
    if second_order:
        def fxu(xu):
            return f(xu[:n], xu[n:])

        fh = jax.vmap(jax.hessian(fxu))(XU[:-1])  # [H, n, n+m, n+m]
        lin = lin._replace(fxx=fh[:, :, :n, :n], fuu=fh[:, :, n:, n:], fux=fh[:, :, n:, :n])
    return lin


_SMALL_M = 8  # controls up to this size use the unrolled Cholesky below


def _spd_solve_small(A: jax.Array, B: jax.Array):
    """Solves ``A X = B`` for a small symmetric ``A`` [m, m] by an unrolled Cholesky.

    Every operation is elementwise on scalars (batched by the caller's vmap), so XLA fuses the
    whole factor-and-solve into a few loops instead of calling LAPACK ``potrf`` / ``trsm`` once
    per tiny matrix (measured: the LAPACK path dominated the batched backward pass on CPU).
    Returns ``(X, ok)``: ``ok`` is False when a pivot is not strictly positive (or NaN), i.e.
    ``A`` is not positive definite; the pivot is then replaced by 1 so ``X`` stays finite.
    """
    m = A.shape[0]
    L = [[None] * m for _ in range(m)]
    inv = [None] * m
    ok = jnp.array(True)
    for j in range(m):
        d = A[j, j] - sum((L[j][k] ** 2 for k in range(j)), jnp.zeros((), A.dtype))
        pos = d > 0
        ok = ok & pos
        inv[j] = lax.rsqrt(jnp.where(pos, d, jnp.ones_like(d)))
        L[j][j] = 1.0 / inv[j]
        for i in range(j + 1, m):
            acc = A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), jnp.zeros((), A.dtype))
            L[i][j] = acc * inv[j]
    y = [None] * m
    for i in range(m):  # L y = B
        y[i] = (B[i] - sum((L[i][k] * y[k] for k in range(i)), jnp.zeros_like(B[i]))) * inv[i]
    x = [None] * m
    for i in reversed(range(m)):  # L^T x = y
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, m)), jnp.zeros_like(B[i]))
                ) * inv[i]
    return jnp.stack(x), ok


def _spd_solve(A: jax.Array, B: jax.Array):
    """``(A^-1 B, ok)`` for symmetric ``A``; ``ok``: ``A`` is positive definite."""
    if A.shape[0] <= _SMALL_M:
        return _spd_solve_small(A, B)
    chol = jnp.linalg.cholesky(A)
    return cho_solve((chol, True), B), jnp.all(jnp.isfinite(chol))


def matmul_precision(precision: str):
    """Context in which traced matmuls get ``precision`` (``"default"``: no change)."""
    return contextlib.nullcontext() if precision == "default" else \
        jax.default_matmul_precision(precision)


def backward_pass(lin: Linearization, mu: jax.Array, regularization: str = "state",
                  unroll: int = 1, precision: str = "default") -> BackwardResult:
    """Regularised Riccati recursion from ``t = H-1`` down to 0 (eqs. 9-12).

    ``"state"`` regularisation adds ``mu I`` to ``V'_xx`` inside ``Q_uu`` and ``Q_ux``, as in
    eqs. 11-12 (Tassa et al. 2012, eq. 10); ``"control"`` adds ``mu I`` to ``Q_uu`` only
    (Levenberg-Marquardt on the controls). ``Q_uu`` is factorised by Cholesky (unrolled for
    ``m <= 8``); a non-positive pivot (not positive definite, or NaN) marks the pass as failed.
    The value update uses the unregularised ``Q`` with the regularised gains (Tassa et al.
    2012, eq. 11); at ``mu = 0`` it is exactly eqs. 9-10.

    The Q blocks come from one product ``Z^T V' Z`` with ``Z = [f_x f_u]`` (two matmuls a step
    instead of six); the regulariser ``mu Z^T Z`` is formed for all steps outside the scan.
    ``unroll`` is the scan's unroll factor (``PlannerConfig.scan_unroll``); ``precision``
    the matmul precision of every product of the pass (``PlannerConfig.riccati_precision``).
    """
    with matmul_precision(precision):  # read when the dots are traced, scan body included
        return _backward_pass(lin, mu, regularization, unroll)


def _backward_pass(lin: Linearization, mu, regularization: str, unroll: int) -> BackwardResult:
    H, n, m = lin.fu.shape
    dt = lin.lx.dtype
    Z = jnp.concatenate([lin.fx, lin.fu], axis=-1)  # [H, n, n+m]
    Lxu = jnp.concatenate([
        jnp.concatenate([lin.lxx[:-1], jnp.swapaxes(lin.lux, -1, -2)], axis=-1),
        jnp.concatenate([lin.lux, lin.luu], axis=-1)], axis=-2)  # [H, n+m, n+m]
    lxu = jnp.concatenate([lin.lx[:-1], lin.lu], axis=-1)  # [H, n+m]
    if regularization == "state":
        # Rows u of mu Z^T Z: [mu fu^T fx, mu fu^T fu] = the change of [Q_ux, Q_uu].
        reg = mu * jnp.einsum("hiu,hij->huj", lin.fu, Z)  # [H, m, n+m]
    else:
        reg = jnp.broadcast_to(mu * jnp.concatenate([jnp.zeros((m, n), dt), jnp.eye(m, dtype=dt)],
                                                    axis=-1), (H, m, n + m))
    xs = dict(Z=Z, Lxu=Lxu, lxu=lxu, reg=reg)
    if lin.fxx is not None:
        fxu = jnp.concatenate([
            jnp.concatenate([lin.fxx, jnp.swapaxes(lin.fux, -1, -2)], axis=-1),
            jnp.concatenate([lin.fux, lin.fuu], axis=-1)], axis=-2)  # [H, n, n+m, n+m]
        xs["fxu"] = fxu

    def step(carry, s):
        vx, vxx, ok = carry
        Z = s["Z"]
        # [Q | q] from one product Z^T [V'_xx Z | V'_x]: two matmuls a step, not three.
        P = Z.T @ jnp.concatenate([vxx @ Z, vx[:, None]], axis=1)  # [n+m, n+m+1]
        q = s["lxu"] + P[:, -1]
        Q = s["Lxu"] + P[:, :-1]
        if "fxu" in s:  # DDP: the dynamics curvature weighted by the costate V'_x
            Q = Q + jnp.einsum("i,ijk->jk", vx, s["fxu"])
        Q = 0.5 * (Q + Q.T)
        qx, qu = q[:n], q[n:]
        qxx, qux, quu = Q[:n, :n], Q[n:, :n], Q[n:, n:]
        R = Q[n:] + s["reg"]  # regularised [Q_ux, Q_uu]
        quu_r = 0.5 * (R[:, n:] + R[:, n:].T)
        sol, ok_t = _spd_solve(quu_r, jnp.concatenate([qu[:, None], R[:, :n]], axis=1))
        kK = -sol
        k, K = kK[:, 0], kK[:, 1:]
        # V_x  = Q_x  + K^T Q_uu k + K^T Q_u  + Q_ux^T k
        # V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K
        G = quu @ kK + jnp.concatenate([qu[:, None], qux], axis=1)  # [m, 1+n]
        # K^T G + Q_ux^T kK as one [n, 2m] @ [2m, 1+n] product.
        V = jnp.concatenate([qx[:, None], qxx], axis=1) + (
            jnp.concatenate([K.T, qux.T], axis=1) @ jnp.concatenate([G, kK], axis=0))
        vx, vxx = V[:, 0], V[:, 1:]
        vxx = 0.5 * (vxx + vxx.T)
        # G[:, 0] = Q_uu k + Q_u, so k^T Q_uu k needs no further product.
        return (vx, vxx, ok & ok_t), (k, K, jnp.sum(k * qu), 0.5 * jnp.sum(k * (G[:, 0] - qu)))

    init = (lin.lx[-1], lin.lxx[-1], jnp.array(True))
    (_, _, ok), (k, K, d1, d2) = lax.scan(step, init, xs, reverse=True, unroll=unroll)
    return BackwardResult(k=k, K=K, dv1=jnp.sum(d1), dv2=jnp.sum(d2), ok=ok)
