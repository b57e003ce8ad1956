"""Riccati recursion for the equality-constrained LQ problem behind each interior-point step.

Problem (one Newton system of the IPM, or an unconstrained OCP QP), with z_k = (x_k, u_k):

  min  sum_k 1/2 z_k^T H_k z_k + h_k^T z_k + 1/2 x_N^T Q_N x_N + q_N^T x_N
  s.t. x_0 = x0,  x_{k+1} = M_k z_k + b_k,   M_k = [A_k  B_k].

With the cost-to-go V_{k+1}(x) = 1/2 x^T P x + p^T x, the stage's value in (x, u) is

  Z = H_k + M_k^T P M_k,   z = h_k + M_k^T (P b_k + p),

and minimising over u gives the feedback u = K x + k with [K k] = -Z_uu^{-1} [Z_ux z_u] and

  [P_k p_k] = [Z_xx z_x] - Y_x^T Y,   Y = L^{-1} [Z_ux z_u],   Z_uu = L L^T.

The forward pass is u_k = K_k x_k + k_k, x_{k+1} = M_k (x_k, u_k) + b_k.

The matrix part (P, L^{-1} with Z_uu = L L^T, K) depends only on H and M: ``factorize`` computes it
once (and the first vector pass in the same sweep), ``solve_vector`` reuses it for further
right-hand sides (the IPM's corrector) with matrix-vector products only.  Stacking [A B] and [Z_ux z_u] keeps the number
of operations per stage small, which is what a sequential scan on a CPU pays for.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

from nmpc_jax.types import Array


class RiccatiFactor(NamedTuple):
    """P: (N + 1, nx, nx) cost-to-go Hessians; L_inv: (N, nu, nu) inverses of the Cholesky
    factors of the reduced input Hessians Z_uu = L L^T; K: (N, nu, nx) feedback gains."""

    P: Array
    L_inv: Array
    K: Array


class RiccatiVector(NamedTuple):
    """p: (N + 1, nx) cost-to-go gradients; k: (N, nu) feed-forward terms."""

    p: Array
    k: Array


class Barrier(NamedTuple):
    """The interior-point method's term of the Newton matrix, H~ = H + G^T diag(sigma) G on the
    trailing columns: G (N, nc, n - lo) holds the columns lo, ..., n - 1 of the stage's
    constraint rows [C D] (lo = 0: all; lo = nx: the inputs' block D), sigma (N, nc) = lambda / s.
    ``factorize`` forms H~ itself, so a backend can do it where it reads H (the fused GPU
    kernels do it in registers instead of writing H~ to memory every iteration)."""

    G: Array
    sigma: Array


class LoopOperands(NamedTuple):
    """A QP solve's stage blocks that stay fixed over its iterations, in the form the sweeps
    take (``operands``): H (N, n, n), M (N, nx, n), the barrier rows G (N, nc, n - lo), the
    costate recursion's Phi = A_{1:}^T (N - 1, nx, nx), the terminal cost Q_N (nx, nx) and the
    forward pass's initial state x0 (nx,) (the IPM's Newton steps all start at dx_0 = 0)."""

    H: Array
    M: Array
    G: Array
    Phi: Array
    Q_N: Array
    x0: Array


def operands(H: Array, M: Array, G: Array, Phi: Array, Q_N: Array, x0: Array) -> LoopOperands:
    """The sweeps' forms of a solve's fixed blocks, made once before its iteration loop: here the
    arrays themselves (``riccati_pallas`` pads them once instead of in every sweep)."""
    return LoopOperands(H, M, G, Phi, Q_N, x0)


def with_barrier(H: Array, barrier: Barrier | None) -> Array:
    """H~ = H + G^T diag(sigma) G on the block of ``barrier``'s columns (H for None)."""
    if barrier is None:
        return H
    lo = H.shape[-1] - barrier.G.shape[-1]
    term = jnp.einsum("kci,kcj->kij", barrier.G * barrier.sigma[..., None], barrier.G)
    return H + term if lo == 0 else H.at[:, lo:, lo:].add(term)


def _symmetrize(m: Array) -> Array:
    return 0.5 * (m + m.T)


def stage_dynamics(A: Array, B: Array) -> Array:
    """M_k = [A_k B_k]  (N, nx, nx + nu)."""
    return jnp.concatenate([A, B], axis=-1)


def stage_factor(P: Array, p: Array, Hk: Array, hk: Array, Mk: Array, bk: Array, nx: int):
    """One stage of the backward sweep from the cost-to-go (P, p) at k + 1: Z, z, L^{-1} with
    Z_uu = L L^T, Y = L^{-1} [Z_ux z_u] and the gains [K k] = -L^{-T} Y."""
    Z = Hk + Mk.T @ (P @ Mk)
    z = hk + Mk.T @ (P @ bk + p)
    L = jnp.linalg.cholesky(_symmetrize(Z[nx:, nx:]))
    L_inv = solve_triangular(L, jnp.eye(L.shape[0], dtype=Z.dtype), lower=True)
    Y = L_inv @ jnp.concatenate([Z[nx:, :nx], z[nx:, None]], axis=1)
    return Z, z, L_inv, Y, -L_inv.T @ Y


def factorize(
    H: Array, h: Array, Q_N: Array, q_N: Array, M: Array, b: Array, unroll: int = 1,
    barrier: Barrier | None = None,
) -> tuple[RiccatiFactor, RiccatiVector]:
    """Backward sweep: the factorisation and, in the same sweep, the first vector pass.

    H (N, n, n) stage Hessians of z = (x, u), h (N, n), Q_N (nx, nx), q_N (nx,), M (N, nx, n),
    b (N, nx), with n = nx + nu; with ``barrier``, of H~ = ``with_barrier(H, barrier)``.  A
    non-positive-definite Z_uu gives NaN factors (check ``jnp.isfinite``); nothing raises.
    """
    nx = Q_N.shape[-1]
    H = with_barrier(H, barrier)

    def body(carry, stage):
        P, p = carry
        Z, z, L_inv, Y, gains = stage_factor(P, p, *stage, nx)
        # [P p] = [Z_xx z_x] - Y_x^T Y keeps P a Schur complement in Gram form (symmetric, and
        # positive semi-definite up to round-off).
        update = jnp.concatenate([Z[:nx, :nx], z[:nx, None]], axis=1) - Y[:, :nx].T @ Y
        return (_symmetrize(update[:, :nx]), update[:, nx]), (
            _symmetrize(update[:, :nx]), update[:, nx], L_inv, gains[:, :nx], gains[:, nx]
        )

    _, (Ps, ps, Linv, Ks, ks) = jax.lax.scan(
        body, (Q_N, q_N), (H, h, M, b), reverse=True, unroll=unroll
    )
    P_all = jnp.concatenate([Ps, Q_N[None]], axis=0)
    p_all = jnp.concatenate([ps, q_N[None]], axis=0)
    return RiccatiFactor(P_all, Linv, Ks), RiccatiVector(p_all, ks)


def solve_vector(
    factor: RiccatiFactor, h: Array, q_N: Array, M: Array, b: Array, unroll: int = 1
) -> RiccatiVector:
    """Backward vector pass for a new right-hand side (h, q_N, b), reusing ``factor``."""
    nx = q_N.shape[-1]

    def body(p, stage):
        P, L_inv, K, hk, Mk, bk = stage
        z = hk + Mk.T @ (P @ bk + p)
        p_new = z[:nx] + K.T @ z[nx:]
        return p_new, (p_new, -L_inv.T @ (L_inv @ z[nx:]))

    _, (ps, ks) = jax.lax.scan(
        body, q_N, (factor.P[1:], factor.L_inv, factor.K, h, M, b), reverse=True, unroll=unroll
    )
    return RiccatiVector(jnp.concatenate([ps, q_N[None]], axis=0), ks)


def forward(
    factor: RiccatiFactor, vector: RiccatiVector, M: Array, b: Array, x0: Array, unroll: int = 1
) -> tuple[Array, Array]:
    """Forward pass from x0: states (N + 1, nx) and inputs (N, nu)."""

    def body(x, stage):
        K, k, Mk, bk = stage
        u = K @ x + k
        x_next = Mk @ jnp.concatenate([x, u]) + bk
        return x_next, (x_next, u)

    _, (xs, us) = jax.lax.scan(body, x0, (factor.K, vector.k, M, b), unroll=unroll)
    return jnp.concatenate([x0[None], xs], axis=0), us


def affine_backward(Phi: Array, phi: Array, v_end: Array, unroll: int = 1) -> Array:
    """v_k = Phi_k v_{k+1} + phi_k for k = N-1 ... 0 from v_N = v_end: v_0 ... v_{N-1}  (N, n),
    one reverse scan (the IPM's costates)."""

    def body(v, stage):
        Phi_k, phi_k = stage
        v_prev = Phi_k @ v + phi_k
        return v_prev, v_prev

    _, vs = jax.lax.scan(body, v_end, (Phi, phi), reverse=True, unroll=unroll)
    return vs


def costates(factor: RiccatiFactor, vector: RiccatiVector, xs: Array) -> Array:
    """Dynamics multipliers of the LQ solution, pi_k = P_{k+1} x_{k+1} + p_{k+1}  (N, nx)."""
    return jnp.einsum("kij,kj->ki", factor.P[1:], xs[1:]) + vector.p[1:]


def stage_hessians(Q: Array, S: Array, R: Array) -> Array:
    """H_k = [[Q_k, S_k^T], [S_k, R_k]] for k < N  (N, nx + nu, nx + nu)."""
    top = jnp.concatenate([Q[: S.shape[0]], jnp.swapaxes(S, -1, -2)], axis=-1)
    bottom = jnp.concatenate([S, R], axis=-1)
    return jnp.concatenate([top, bottom], axis=-2)


def solve_lq(
    Q: Array, S: Array, R: Array, q: Array, r: Array, A: Array, B: Array, b: Array, x0: Array,
    unroll: int = 1,
) -> tuple[Array, Array, Array, RiccatiFactor]:
    """Solve the equality-constrained LQ problem (OCPQP layout): (xs, us, pis, factor)."""
    M = stage_dynamics(A, B)
    h = jnp.concatenate([q[:-1], r], axis=-1)
    factor, vector = factorize(stage_hessians(Q, S, R), h, Q[-1], q[-1], M, b, unroll)
    xs, us = forward(factor, vector, M, b, x0, unroll)
    return xs, us, costates(factor, vector, xs), factor
