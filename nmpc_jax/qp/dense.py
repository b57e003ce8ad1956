"""Dense primal-dual interior-point method (Mehrotra predictor-corrector) for small QPs

  min 1/2 x^T H x + g^T x   s.t.   G x + h >= 0,         H (n, n) positive definite,

such as the GRF projection QP (17) of the whole-body controller (n = 12, 24 rows).  Same
iteration as the OCP solver ``nmpc_jax.qp.ipm`` (slacks s = G x + h >= 0, multipliers
lambda >= 0, Lagrangian 1/2 x^T H x + g^T x - lambda^T (G x + h)); with no stage structure the
condensed Newton matrix H + G^T diag(lambda / s) G is factorised by one dense Cholesky per
iteration, which serves both the predictor (affine target s lambda = 0) and the corrector
(Mehrotra's sigma = (mu_aff / mu)^3 and second-order term ds_aff * dlambda_aff).

Pure and vmappable; nothing raises inside: the outcome is a ``Status`` and, on failure, the last
finite iterate.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nmpc_jax.precision import full_precision
from nmpc_jax.qp import implicit
from nmpc_jax.qp.ipm import (
    IPMOptions,
    effective_tolerance,
    failure_status,
    max_step_to_boundary,
    next_status,
)
from nmpc_jax.types import Array, SolverStats, Status

_RUNNING = -1


class DenseQP(NamedTuple):
    """min 1/2 x^T H x + g^T x  s.t.  G x + h >= 0.

    H: (n, n)  symmetric positive definite
    g: (n,)
    G: (m, n)
    h: (m,)
    """

    H: Array
    g: Array
    G: Array
    h: Array


class DenseQPSolution(NamedTuple):
    """x (n,), lam (m,) >= 0, s (m,) = G x + h at convergence, status (int32 ``Status``),
    stats (``SolverStats``)."""

    x: Array
    lam: Array
    s: Array
    status: Array
    stats: SolverStats


# The dense solver takes the OCP solver's options (``warm_start_floor`` and ``unroll`` do not
# apply: it always starts cold and has no scan).
DenseIPMOptions = IPMOptions


def _validate(qp: DenseQP) -> None:
    shapes = [np.shape(a) for a in qp]
    h_shape, g_shape, gm_shape, hv_shape = shapes
    if len(g_shape) != 1:
        raise ValueError(f"g must have shape (n,), got {g_shape}.")
    n = g_shape[0]
    if h_shape != (n, n):
        raise ValueError(f"H must have shape ({n}, {n}), got {h_shape}.")
    if len(gm_shape) != 2 or gm_shape[1] != n:
        raise ValueError(f"G must have shape (m, {n}), got {gm_shape}.")
    if hv_shape != (gm_shape[0],):
        raise ValueError(f"h must have shape ({gm_shape[0]},), got {hv_shape}.")


@full_precision
def solve_dense_qp(qp: DenseQP, options: DenseIPMOptions = DenseIPMOptions()) -> DenseQPSolution:
    """Solve the dense QP by Mehrotra's predictor-corrector interior-point method.

    Starts from the unconstrained minimiser x = -H^-1 g with s = max(G x + h, 1), lambda = 1.
    Differentiable in forward and reverse mode with respect to H, g, G, h by the
    implicit-function theorem at the returned point (``qp.implicit``; the iterations are not
    differentiated).
    """
    _validate(qp)
    return _solve_dense_implicit(qp, options)


def _solve_dense(qp: DenseQP, options: DenseIPMOptions) -> DenseQPSolution:
    dtype = qp.g.dtype
    n_con = qp.h.shape[0]
    tol = effective_tolerance(options.tolerance, dtype)
    tau = options.fraction_to_boundary
    one = jnp.ones((), dtype)
    primal_scale = jnp.maximum(one, jnp.max(jnp.abs(qp.h)))
    dual_scale = jnp.maximum(one, jnp.max(jnp.abs(qp.g)))
    mu_scale = jnp.maximum(primal_scale, dual_scale)
    data_ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in qp]))
    H, g, G, h = (jnp.where(data_ok, a, jnp.zeros_like(a)) for a in qp)
    H = jnp.where(data_ok, H, jnp.eye(H.shape[0], dtype=dtype))

    def residuals(x, lam, s):
        r_dual = H @ x + g - G.T @ lam
        r_prim = G @ x + h - s
        return r_dual, r_prim

    def measure(x, lam, s):
        r_dual, r_prim = residuals(x, lam, s)
        stats = SolverStats(
            iterations=jnp.zeros((), jnp.int32),
            primal_residual=jnp.max(jnp.abs(r_prim)),
            dual_residual=jnp.max(jnp.abs(r_dual)),
            complementarity=jnp.max(s * lam),
        )
        return r_dual, r_prim, stats

    def converged(stats: SolverStats) -> Array:
        return (
            (stats.primal_residual <= tol * primal_scale)
            & (stats.dual_residual <= tol * dual_scale)
            & (stats.complementarity <= tol * mu_scale)
        )

    def direction(chol, x, lam, s, r_dual, r_prim, target):
        # (H + G^T Sigma G) dx = -r_dual + G^T (target - s lam - lam r_prim) / s
        rhs = -r_dual + G.T @ ((target - s * lam - lam * r_prim) / s)
        dx = jax.scipy.linalg.cho_solve((chol, True), rhs)
        ds = G @ dx + r_prim
        dlam = (target - s * lam - lam * ds) / s
        return dx, ds, dlam

    def body(carry):
        x, lam, s, k, status, stats = carry
        r_dual, r_prim, _ = measure(x, lam, s)
        kkt = H + G.T @ ((lam / s)[:, None] * G)
        chol = jnp.linalg.cholesky(0.5 * (kkt + kkt.T))
        mu = jnp.sum(s * lam) / n_con

        zero = jnp.zeros_like(s)
        _, ds_aff, dlam_aff = direction(chol, x, lam, s, r_dual, r_prim, zero)
        alpha_aff = jnp.minimum(
            max_step_to_boundary(s, ds_aff), max_step_to_boundary(lam, dlam_aff)
        )
        mu_aff = jnp.sum((s + alpha_aff * ds_aff) * (lam + alpha_aff * dlam_aff)) / n_con
        sigma = jnp.clip((mu_aff / jnp.maximum(mu, jnp.finfo(dtype).tiny)) ** 3, 0.0, 1.0)
        # Centring floor at a tenth of the tolerance (as in qp.ipm): pushing mu to round-off
        # only worsens the conditioning of the Newton matrix.
        target = jnp.maximum(sigma * mu, 0.1 * tol * mu_scale) - ds_aff * dlam_aff
        dx, ds, dlam = direction(chol, x, lam, s, r_dual, r_prim, target)
        alpha = jnp.minimum(
            1.0, tau * jnp.minimum(max_step_to_boundary(s, ds), max_step_to_boundary(lam, dlam))
        )
        x_new, lam_new, s_new = x + alpha * dx, lam + alpha * dlam, s + alpha * ds

        chol_ok = jnp.all(jnp.isfinite(chol))
        new_ok = jnp.all(jnp.isfinite(x_new)) & jnp.all(jnp.isfinite(lam_new)) & jnp.all(
            jnp.isfinite(s_new)
        )
        diverged = (jnp.max(lam_new) > options.infeasibility_threshold * dual_scale) | (
            jnp.max(s_new) > options.infeasibility_threshold * primal_scale
        )
        fail = failure_status(chol_ok, new_ok, diverged)
        keep = fail != _RUNNING
        x_next = jnp.where(keep, x, x_new)
        lam_next = jnp.where(keep, lam, lam_new)
        s_next = jnp.where(keep, s, s_new)
        _, _, new_stats = measure(x_next, lam_next, s_next)
        k_next = k + 1
        status_next = next_status(fail, converged(new_stats), k_next, options.max_iterations)
        return x_next, lam_next, s_next, k_next, status_next, new_stats._replace(iterations=k_next)

    x0 = jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(H), True), -g)
    x0 = jnp.where(jnp.all(jnp.isfinite(x0)), x0, jnp.zeros_like(x0))
    s0 = jnp.maximum(G @ x0 + h, 1.0)
    lam0 = jnp.ones((n_con,), dtype)
    _, _, stats0 = measure(x0, lam0, s0)
    status0 = jnp.where(
        ~data_ok,
        jnp.int32(Status.NONFINITE),
        jnp.where(converged(stats0), jnp.int32(Status.SUCCESS), jnp.int32(_RUNNING)),
    )
    x, lam, s, _, status, stats = jax.lax.while_loop(
        lambda c: c[4] == _RUNNING,
        body,
        (x0, lam0, s0, jnp.zeros((), jnp.int32), status0, stats0),
    )
    return DenseQPSolution(x=x, lam=lam, s=s, status=status, stats=stats)


_solve_dense_implicit = implicit.implicit_dense_solver(_solve_dense)


__all__ = ["DenseIPMOptions", "DenseQP", "DenseQPSolution", "solve_dense_qp"]
