"""Riccati recursion for the equality-constrained LQ problem behind each interior-point step.

Problem (one Newton system of the IPM, or an unconstrained OCP QP):

  min  sum_k 1/2 [x;u]^T [[Q_k, S_k^T], [S_k, R_k]] [x;u] + q_k^T x + r_k^T u + 1/2 x_N^T Q_N x_N + q_N^T x_N
  s.t. x_0 = x0,  x_{k+1} = A_k x_k + B_k u_k + b_k.

With the cost-to-go V_k(x) = 1/2 x^T P_k x + p_k^T x the backward recursion is

  Quu = R + B^T P B,  Qux = S + B^T P A,  Qxx = Q + A^T P A,   (P = P_{k+1})
  K = -Quu^{-1} Qux,  P_k = Qxx + Qux^T K,
  qu = r + B^T (P b + p),  qx = q + A^T (P b + p),  k = -Quu^{-1} qu,  p_k = qx + K^T qu,

and the forward pass is u_k = K_k x_k + k_k, x_{k+1} = A_k x_k + B_k u_k + b_k, with the dynamics
multiplier (costate) pi_k = P_{k+1} x_{k+1} + p_{k+1}.

The matrix part (P, chol(Quu), K) depends only on Q, S, R, A, B: ``factorize`` computes it once,
``solve_vector`` reuses it for further right-hand sides (the IPM's predictor and corrector).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve

from nmpc_jax.types import Array


class RiccatiFactor(NamedTuple):
    """P: (N + 1, nx, nx) cost-to-go Hessians; L: (N, nu, nu) Cholesky factors of Quu;
    K: (N, nu, nx) feedback gains."""

    P: Array
    L: Array
    K: Array


class RiccatiVector(NamedTuple):
    """p: (N + 1, nx) cost-to-go gradients; k: (N, nu) feed-forward terms."""

    p: Array
    k: Array


def _symmetrize(m: Array) -> Array:
    return 0.5 * (m + m.T)


def factorize(
    Q: Array, S: Array, R: Array, q: Array, r: Array, A: Array, B: Array, b: Array,
    unroll: int = 1,
) -> tuple[RiccatiFactor, RiccatiVector]:
    """Backward sweep: the factorisation and, fused into the same sweep, the first vector pass.

    Q (N+1, nx, nx), S (N, nu, nx), R (N, nu, nu), q (N+1, nx), r (N, nu), A (N, nx, nx),
    B (N, nx, nu), b (N, nx).  A non-positive-definite Quu gives NaN factors (check
    ``jnp.isfinite``); nothing raises.
    """

    def body(carry, stage):
        P, p = carry
        Qk, Sk, Rk, qk, rk, Ak, Bk, bk = stage
        PB = P @ Bk
        Quu = _symmetrize(Rk + Bk.T @ PB)
        Qux = Sk + PB.T @ Ak
        L = jnp.linalg.cholesky(Quu)
        K = -cho_solve((L, True), Qux)
        w = P @ bk + p
        qu = rk + Bk.T @ w
        kff = -cho_solve((L, True), qu)
        P_new = _symmetrize(Qk + Ak.T @ (P @ Ak) + Qux.T @ K)
        p_new = qk + Ak.T @ w + K.T @ qu
        return (P_new, p_new), (P_new, p_new, L, K, kff)

    (_, _), (Ps, ps, Ls, Ks, ks) = jax.lax.scan(
        body, (Q[-1], q[-1]), (Q[:-1], S, R, q[:-1], r, A, B, b), reverse=True, unroll=unroll
    )
    P_all = jnp.concatenate([Ps, Q[-1:]], axis=0)
    p_all = jnp.concatenate([ps, q[-1:]], axis=0)
    return RiccatiFactor(P_all, Ls, Ks), RiccatiVector(p_all, ks)


def solve_vector(
    factor: RiccatiFactor, q: Array, r: Array, A: Array, B: Array, b: Array, unroll: int = 1
) -> RiccatiVector:
    """Backward vector pass for a new right-hand side (q, r, b), reusing ``factor``."""

    def body(p, stage):
        P, L, K, qk, rk, Ak, Bk, bk = stage
        w = P @ bk + p
        qu = rk + Bk.T @ w
        kff = -cho_solve((L, True), qu)
        p_new = qk + Ak.T @ w + K.T @ qu
        return p_new, (p_new, kff)

    _, (ps, ks) = jax.lax.scan(
        body,
        q[-1],
        (factor.P[1:], factor.L, factor.K, q[:-1], r, A, B, b),
        reverse=True,
        unroll=unroll,
    )
    return RiccatiVector(jnp.concatenate([ps, q[-1:]], axis=0), ks)


def forward(
    factor: RiccatiFactor, vector: RiccatiVector, A: Array, B: Array, b: Array, x0: Array,
    unroll: int = 1,
) -> tuple[Array, Array, Array]:
    """Forward pass from x0: states (N+1, nx), inputs (N, nu), dynamics multipliers (N, nx)."""

    def body(x, stage):
        K, kff, Ak, Bk, bk, P_next, p_next = stage
        u = K @ x + kff
        x_next = Ak @ x + Bk @ u + bk
        pi = P_next @ x_next + p_next
        return x_next, (x_next, u, pi)

    _, (xs, us, pis) = jax.lax.scan(
        body, x0, (factor.K, vector.k, A, B, b, factor.P[1:], vector.p[1:]), unroll=unroll
    )
    return jnp.concatenate([x0[None], xs], axis=0), us, pis


def solve_lq(
    Q: Array, S: Array, R: Array, q: Array, r: Array, A: Array, B: Array, b: Array, x0: Array,
    unroll: int = 1,
) -> tuple[Array, Array, Array, RiccatiFactor]:
    """Solve the equality-constrained LQ problem: (xs, us, pis, factor)."""
    factor, vector = factorize(Q, S, R, q, r, A, B, b, unroll)
    xs, us, pis = forward(factor, vector, A, B, b, x0, unroll)
    return xs, us, pis, factor
