"""Linearisation and the regularised LQR backward pass of iLQR (Section 2.2, eqs. 9-12).

Everything here is for one problem; ``dexjax.planner.ilqr`` vmaps nothing itself and the
caller vmaps the whole solve.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import cho_solve

DynamicsFn = Callable[[Any, jax.Array, jax.Array], jax.Array]
CostFn = Callable[[Any, jax.Array, jax.Array, jax.Array], jax.Array]


class Linearization(NamedTuple):
    """Derivatives of dynamics and cost along a trajectory (``H`` steps, state ``n``, control ``m``).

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


def linearize(dynamics_fn: DynamicsFn, cost_fn: CostFn, dyn_params, cost_params,
              X: jax.Array, U: jax.Array, second_order: bool = False) -> Linearization:
    """Jacobians of the dynamics (``jax.jacfwd``) and cost gradients / Hessians (autodiff).

    All ``H`` steps are linearised in one ``vmap``; the cost is differentiated jointly in
    ``(x, u)`` at ``t = 0..H`` with ``u = 0`` at the terminal step ``t = H``.

    Args:
      X: ``[H+1, n]`` states; U: ``[H, m]`` controls.
    """
    H, m = U.shape
    n = X.shape[-1]

    def f(x, u):
        return dynamics_fn(dyn_params, x, u)

    fx, fu = jax.vmap(jax.jacfwd(f, argnums=(0, 1)))(X[:-1], U)

    def l(xu, t):
        return cost_fn(cost_params, xu[:n], xu[n:], t)

    XU = jnp.concatenate([X, jnp.concatenate([U, jnp.zeros((1, m), U.dtype)])], axis=-1)
    ts = jnp.arange(H + 1)
    g = jax.vmap(jax.grad(l))(XU, ts)
    h = jax.vmap(jax.hessian(l))(XU, ts)
    lin = Linearization(fx=fx, fu=fu, lx=g[:, :n], lu=g[:-1, n:], lxx=h[:, :n, :n],
                        luu=h[:-1, n:, n:], lux=h[:-1, n:, :n])
    if second_order:
        def fxu(xu):
            return f(xu[:n], xu[n:])

        fh = jax.vmap(jax.hessian(fxu))(XU[:-1])  # [H, n, n+m, n+m]
        lin = lin._replace(fxx=fh[:, :, :n, :n], fuu=fh[:, :, n:, n:], fux=fh[:, :, n:, :n])
    return lin


def backward_pass(lin: Linearization, mu: jax.Array, regularization: str = "state"
                  ) -> BackwardResult:
    """Regularised Riccati recursion from ``t = H-1`` down to 0 (eqs. 9-12).

    ``"state"`` regularisation adds ``mu I`` to ``V'_xx`` inside ``Q_uu`` and ``Q_ux``, as in
    eqs. 11-12 (Tassa et al. 2012, eq. 10); ``"control"`` adds ``mu I`` to ``Q_uu`` only
    (Levenberg-Marquardt on the controls). ``Q_uu`` is factorised by Cholesky; a non-finite
    factor (not positive definite) marks the pass as failed. The value update uses the
    unregularised ``Q`` with the regularised gains (Tassa et al. 2012, eq. 11); at ``mu = 0``
    it is exactly eqs. 9-10.
    """
    m = lin.lux.shape[-2]
    eye_m = jnp.eye(m, dtype=lin.lx.dtype)
    second = lin.fxx is not None
    xs = dict(fx=lin.fx, fu=lin.fu, lx=lin.lx[:-1], lu=lin.lu, lxx=lin.lxx[:-1], luu=lin.luu,
              lux=lin.lux)
    if second:
        xs.update(fxx=lin.fxx, fuu=lin.fuu, fux=lin.fux)

    def step(carry, s):
        vx, vxx, ok = carry
        fx, fu = s["fx"], s["fu"]
        qx = s["lx"] + fx.T @ vx
        qu = s["lu"] + fu.T @ vx
        qxx = s["lxx"] + fx.T @ vxx @ fx
        quu = s["luu"] + fu.T @ vxx @ fu
        qux = s["lux"] + fu.T @ vxx @ fx
        if second:  # DDP: the dynamics curvature weighted by the costate V'_x
            qxx = qxx + jnp.einsum("i,ijk->jk", vx, s["fxx"])
            quu = quu + jnp.einsum("i,ijk->jk", vx, s["fuu"])
            qux = qux + jnp.einsum("i,ijk->jk", vx, s["fux"])
        if regularization == "state":
            quu_r = quu + mu * fu.T @ fu
            qux_r = qux + mu * fu.T @ fx
        else:
            quu_r = quu + mu * eye_m
            qux_r = qux
        quu_r = 0.5 * (quu_r + quu_r.T)
        chol = jnp.linalg.cholesky(quu_r)
        ok = ok & jnp.all(jnp.isfinite(chol))
        kK = -cho_solve((chol, True), jnp.concatenate([qu[:, None], qux_r], axis=1))
        k, K = kK[:, 0], kK[:, 1:]
        vx = qx + K.T @ quu @ k + K.T @ qu + qux.T @ k
        vxx = qxx + K.T @ quu @ K + K.T @ qux + qux.T @ K
        vxx = 0.5 * (vxx + vxx.T)
        return (vx, vxx, ok), (k, K, k @ qu, 0.5 * k @ quu @ k)

    init = (lin.lx[-1], lin.lxx[-1], jnp.array(True))
    (_, _, ok), (k, K, d1, d2) = lax.scan(step, init, xs, reverse=True)
    return BackwardResult(k=k, K=K, dv1=jnp.sum(d1), dv2=jnp.sum(d2), ok=ok)
