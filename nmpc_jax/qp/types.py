"""Data of the OCP-structured QP (20) and its solution."""

from __future__ import annotations

from typing import NamedTuple

from nmpc_jax.types import Array, SolverStats


class OCPQP(NamedTuple):
    """min  sum_k 1/2 [x_k; u_k]^T [[Q_k, S_k^T], [S_k, R_k]] [x_k; u_k] + q_k^T x_k + r_k^T u_k
              + 1/2 x_N^T Q_N x_N + q_N^T x_N
       s.t. x_0 = x0,
            x_{k+1} = A_k x_k + B_k u_k + b_k,          k = 0..N-1
            C_k x_k + D_k u_k + d_k >= 0,                k = 0..N-1

    Q: (N + 1, nx, nx)   (Q[N] is the terminal block)
    S: (N, nu, nx)
    R: (N, nu, nu)
    q: (N + 1, nx)
    r: (N, nu)
    A: (N, nx, nx)
    B: (N, nx, nu)
    b: (N, nx)
    C: (N, nc, nx)
    D: (N, nc, nu)
    d: (N, nc)
    x0: (nx,)
    """

    Q: Array
    S: Array
    R: Array
    q: Array
    r: Array
    A: Array
    B: Array
    b: Array
    C: Array
    D: Array
    d: Array
    x0: Array


class QPIterate(NamedTuple):
    """Primal-dual iterate, also the warm start.

    x:   (N + 1, nx)  states
    u:   (N, nu)      inputs
    pi:  (N, nx)      multipliers of the dynamics x_{k+1} = ... (costates of x_{k+1})
    lam: (N, nc)      inequality multipliers (>= 0)
    s:   (N, nc)      inequality slacks, s = C x + D u + d (>= 0)
    """

    x: Array
    u: Array
    pi: Array
    lam: Array
    s: Array


class QPSolution(NamedTuple):
    """iterate: the final QPIterate; status: a ``Status`` code (int32 array); stats: SolverStats."""

    iterate: QPIterate
    status: Array
    stats: SolverStats
