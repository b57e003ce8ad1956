"""Parallel-in-time Riccati recursion: the sweeps of ``qp.riccati`` as associative scans.

Same problem, same outputs (``RiccatiFactor``, ``RiccatiVector``) as ``qp.riccati``; the
sequential scans of depth N become ``lax.associative_scan``s of depth ~2 log2 N, at several
times the arithmetic.  That trade wins where a sequential step is expensive for reasons other
than arithmetic: one robot on a GPU (each scan step is a few kernel launches and a loop
predicate copied to the host, ~16 us on an H100, while the stage matrices are 12 x 12).  For
big batches the sequential sweeps do less work and stay the better choice.

Backward (factorisation).  Following Särkkä and García-Fernández, "Temporal parallelization of
dynamic programming and linear quadratic control" (IEEE TAC 2023), stage k's cross term is
removed with u = v - R^{-1} (S x + r) (R = H_uu, positive definite), which leaves

  cost 1/2 x^T J x - eta^T x + 1/2 v^T R v,   x' = F x + c + B v,
  J = Q - S^T R^{-1} S,  eta = -(q - S^T R^{-1} r),  F = A - B R^{-1} S,  c = b - B R^{-1} r.

Its conditional value function (exact arrival at y) in dual form is

  V(x, y) = 1/2 x^T J x - eta^T x + max_l [ l^T (y - F x - c) - 1/2 l^T C l ],  C = B R^{-1} B^T,

an element e = (F, c, C, eta, J).  Minimising V_1(x, z) + V_2(z, y) over z combines two
consecutive elements with W = (I + C_1 J_2)^{-1} (its eigenvalues are >= 1: C, J are PSD):

  F = F_2 W F_1,           c = F_2 W (c_1 + C_1 eta_2) + c_2,     C = F_2 W C_1 F_2^T + C_2,
  J = (W F_1)^T J_2 F_1 + J_1,   eta = (W F_1)^T (eta_2 - J_2 c_1) + eta_1,

using (I + J_2 C_1)^{-1} = W^T.  The terminal cost is the element (0, 0, 0, -q_N, Q_N); the
suffix combination e_k (x) ... (x) e_N is the cost-to-go, P_k = J, p_k = -eta.  The gains then
follow stage by stage, independently (a vmap over k): Z = H_k + M_k^T P_{k+1} M_k,
Z_uu = L L^T, [K k] = -Z_uu^{-1} [Z_ux z_u], exactly as in the sequential sweep.

Vector passes are affine recursions, v_k = Phi_k v_{k+-1} + phi_k, scanned as compositions of
affine maps (Phi_2, phi_2) o (Phi_1, phi_1) = (Phi_2 Phi_1, Phi_2 phi_1 + phi_2):

  forward:       x_{k+1} = (A + B K) x_k + (B k + b)
  solve_vector:  p_k = (A + B K)^T p_{k+1} + [I K^T] (h_k + M_k^T P_{k+1} b_k)
  costates:      pi_{k-1} = A_k^T pi_k + g_k                       (``affine_backward``)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve

from nmpc_jax.qp.riccati import (Barrier, RiccatiFactor, RiccatiVector, operands, stage_factor,
                                 with_barrier)
from nmpc_jax.types import Array


def _t(m: Array) -> Array:
    return jnp.swapaxes(m, -1, -2)


def _sym(m: Array) -> Array:
    return 0.5 * (m + _t(m))


def _combine(e1, e2):
    """Element of [i, j] from e1 on [i, k] and e2 on [k, j] (batched over a leading axis)."""
    F1, c1, C1, eta1, J1 = e1
    F2, c2, C2, eta2, J2 = e2
    nx = F1.shape[-1]
    eye = jnp.eye(nx, dtype=F1.dtype)
    rhs = jnp.concatenate([F1, (c1 + jnp.einsum("...ij,...j->...i", C1, eta2))[..., None],
                           C1 @ _t(F2)], axis=-1)
    W = jnp.linalg.solve(eye + C1 @ J2, rhs)
    WF, Wc, WC = W[..., :nx], W[..., nx], W[..., nx + 1:]
    F = F2 @ WF
    c = jnp.einsum("...ij,...j->...i", F2, Wc) + c2
    C = _sym(F2 @ WC + C2)
    J = _sym(_t(WF) @ (J2 @ F1) + J1)
    eta = jnp.einsum("...ji,...j->...i", WF, eta2 - jnp.einsum("...ij,...j->...i", J2, c1)) + eta1
    return F, c, C, eta, J


def cost_to_go(H: Array, h: Array, Q_N: Array, q_N: Array, M: Array, b: Array):
    """P (N + 1, nx, nx) and p (N + 1, nx) of the LQ problem by one reverse associative scan."""
    nx = Q_N.shape[-1]
    A, B = M[..., :nx], M[..., nx:]
    Q, S, R = H[:, :nx, :nx], H[:, nx:, :nx], H[:, nx:, nx:]
    q, r = h[:, :nx], h[:, nx:]
    cho = jnp.linalg.cholesky(_sym(R))
    # R^{-1} [S r B^T] in one solve per stage.
    Rinv = jax.vmap(lambda c, m: cho_solve((c, True), m))(
        cho, jnp.concatenate([S, r[..., None], _t(B)], axis=-1))
    RS, Rr, RB = Rinv[..., :nx], Rinv[..., nx], Rinv[..., nx + 1:]
    F = A - B @ RS
    c = b - jnp.einsum("kij,kj->ki", B, Rr)
    C = _sym(B @ RB)
    J = _sym(Q - _t(S) @ RS)
    eta = -(q - jnp.einsum("kji,kj->ki", S, Rr))
    zeros = jnp.zeros_like(Q_N)
    elems = (
        jnp.concatenate([F, zeros[None]]),
        jnp.concatenate([c, jnp.zeros_like(q_N)[None]]),
        jnp.concatenate([C, zeros[None]]),
        jnp.concatenate([eta, -q_N[None]]),
        jnp.concatenate([J, Q_N[None]]),
    )
    # reverse=True calls fn(later, earlier).
    suffix = jax.lax.associative_scan(lambda late, early: _combine(early, late), elems,
                                      reverse=True)
    return suffix[4], -suffix[3]


def factorize(
    H: Array, h: Array, Q_N: Array, q_N: Array, M: Array, b: Array, unroll: int = 1,
    barrier: Barrier | None = None,
) -> tuple[RiccatiFactor, RiccatiVector]:
    """``riccati.factorize`` in parallel time (``unroll`` is accepted and unused)."""
    del unroll
    nx = Q_N.shape[-1]
    H = with_barrier(H, barrier)
    P, p = cost_to_go(H, h, Q_N, q_N, M, b)
    _, _, L_inv, _, gains = jax.vmap(stage_factor, in_axes=(0, 0, 0, 0, 0, 0, None))(
        P[1:], p[1:], H, h, M, b, nx)
    K, k = gains[..., :nx], gains[..., nx]
    # A non-positive-definite Z_uu gives NaN in L_inv (the IPM's ``jnp.isfinite`` check).
    return RiccatiFactor(P, L_inv, K), RiccatiVector(p, k)


def _compose(early, late):
    """(Phi_late, phi_late) o (Phi_early, phi_early)."""
    Pe, pe = early
    Pl, pl = late
    return Pl @ Pe, jnp.einsum("...ij,...j->...i", Pl, pe) + pl


def affine_forward(Phi: Array, phi: Array, v0: Array) -> Array:
    """v_{k+1} = Phi_k v_k + phi_k from v0: v_1 ... v_N  (N, n)."""
    phi = phi.at[0].add(Phi[0] @ v0)
    Phi = Phi.at[0].set(jnp.zeros_like(Phi[0]))
    return jax.lax.associative_scan(_compose, (Phi, phi))[1]


def affine_backward(Phi: Array, phi: Array, v_end: Array, unroll: int = 1) -> Array:
    """v_k = Phi_k v_{k+1} + phi_k for k = N-1 ... 0 from v_N = v_end: v_0 ... v_{N-1}  (N, n)
    (``unroll`` is accepted and unused)."""
    del unroll
    phi = phi.at[-1].add(Phi[-1] @ v_end)
    Phi = Phi.at[-1].set(jnp.zeros_like(Phi[-1]))
    return jax.lax.associative_scan(lambda late, early: _compose(late, early), (Phi, phi),
                                    reverse=True)[1]


def _closed_loop(factor: RiccatiFactor, M: Array) -> Array:
    nx = M.shape[1]
    return M[..., :nx] + M[..., nx:] @ factor.K


def solve_vector(
    factor: RiccatiFactor, h: Array, q_N: Array, M: Array, b: Array, unroll: int = 1
) -> RiccatiVector:
    """``riccati.solve_vector`` in parallel time."""
    del unroll
    nx = q_N.shape[-1]
    P_next = factor.P[1:]
    z0 = h + jnp.einsum("kji,kj->ki", M, jnp.einsum("kij,kj->ki", P_next, b))
    phi = z0[:, :nx] + jnp.einsum("kji,kj->ki", factor.K, z0[:, nx:])
    ps = affine_backward(_t(_closed_loop(factor, M)), phi, q_N)
    p_all = jnp.concatenate([ps, q_N[None]], axis=0)
    z_u = z0[:, nx:] + jnp.einsum("kji,kj->ki", M[..., nx:], p_all[1:])
    Linv = factor.L_inv
    k = -jnp.einsum("kji,kj->ki", Linv, jnp.einsum("kij,kj->ki", Linv, z_u))
    return RiccatiVector(p_all, k)


def forward(
    factor: RiccatiFactor, vector: RiccatiVector, M: Array, b: Array, x0: Array, unroll: int = 1
) -> tuple[Array, Array]:
    """``riccati.forward`` in parallel time."""
    del unroll
    nx = x0.shape[-1]
    phi = jnp.einsum("kij,kj->ki", M[..., nx:], vector.k) + b
    xs = affine_forward(_closed_loop(factor, M), phi, x0)
    xs = jnp.concatenate([x0[None], xs], axis=0)
    us = jnp.einsum("kij,kj->ki", factor.K, xs[:-1]) + vector.k
    return xs, us


__all__ = ["affine_backward", "affine_forward", "cost_to_go", "factorize", "forward", "operands",
           "solve_vector"]
