"""Dense linear solves of small, static size: the implicit midpoint rule's 12 x 12 Newton
matrices, one per stage.

For a batch of tiny systems, ``jnp.linalg.solve`` on a CPU lowers to LAPACK's getrf per matrix,
a 12-trip ``while`` loop that turns its pivots into a permutation, and the triangular solves.
For one robot's 50 stages that is about 0.3 ms of the 0.9 ms linearisation on one core, where
the arithmetic takes microseconds.  On a CPU ``solve`` therefore runs the native kernel
(``qp/native/dense_solve.cc``: Gaussian elimination with LAPACK's partial-pivoting rule, one FFI
call for the whole batch).  On a GPU, XLA's solve is cuSOLVER's batched getrf and two cuBLAS
triangular solves with their pointer arrays and pivot conversion: about ten small kernels per
solve with the host in between (0.18-0.36 ms of idle card per single-robot RTI step, in traces
of session 16 on an H200 and an H100).  There ``solve`` is one Pallas kernel instead, one program per system:
Gauss-Jordan elimination with the same partial-pivoting rule on the matrix in registers
(``qp.riccati_pallas._gauss_jordan``).  Where the native kernels cannot be built
(``qp.native.available()``), XLA's solve runs on CPUs.

``solve`` is differentiable in both arguments, forward and reverse mode, and vmappable: it is a
``jax.lax.custom_linear_solve``, as ``jnp.linalg.solve`` is, so its derivatives are solves with
the same matrix (or its transpose), not derivatives of the elimination.  A singular matrix gives
inf / NaN, as LAPACK does; callers check finiteness.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nmpc_jax.qp import native, riccati_pallas
from nmpc_jax.types import Array


def _xla_solve(a: Array, b: Array) -> Array:
    return jnp.linalg.solve(a, b)


def _solve_kernel(a_ref, b_ref, x_ref, *, n):
    """x = a^{-1} b for one zero-padded system."""
    x_ref[...] = riccati_pallas._gauss_jordan(a_ref[...], (b_ref[...],), n)[0]


def _pallas_solve(a: Array, b: Array) -> Array:
    """a^{-1} b as one Pallas kernel (interpreted off a GPU); sizes padded to the kernels'."""
    rp = riccati_pallas
    n, k = b.shape
    n_p, k_p = rp._padded(n), rp._padded(k)
    a_p = rp._pad_axis(rp._pad_axis(a, -1, n_p), -2, n_p)
    b_p = rp._pad_axis(rp._pad_axis(b, -1, k_p), -2, n_p)
    x = rp._call(_solve_kernel, jax.ShapeDtypeStruct((n_p, k_p), b.dtype), a_p, b_p, n=n)
    return x[:n, :k]


def _use_pallas() -> bool:
    return jax.default_backend() == "gpu"


def _solve_matrix(a: Array, b: Array) -> Array:
    """a^{-1} b for one square a (n, n) and b (n, k), by the platform's kernel."""
    if _use_pallas():
        return _pallas_solve(a, b)
    if jax.default_backend() != "cpu" or not native.available():
        return _xla_solve(a, b)
    return jax.lax.platform_dependent(a, b, cpu=native.dense_solve, default=_xla_solve)


def solve(a: Array, b: Array) -> Array:
    """x with a x = b: a (n, n), b (n,) or (n, k), with a small n (one system; use ``jax.vmap``
    for batches).  ValueError for other shapes."""
    a = jnp.asarray(a)
    b = jnp.asarray(b)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"solve: a must be square (n, n), got shape {a.shape}.")
    if b.ndim not in (1, 2) or b.shape[0] != a.shape[0]:
        raise ValueError(f"solve: b must be ({a.shape[0]},) or ({a.shape[0]}, k), got shape "
                         f"{b.shape}.")
    dtype = jnp.result_type(a, b)
    a = a.astype(dtype)
    b2 = (b[:, None] if b.ndim == 1 else b).astype(dtype)
    x = jax.lax.custom_linear_solve(
        lambda v: a @ v, b2,
        solve=lambda _, rhs: _solve_matrix(a, rhs),
        transpose_solve=lambda _, rhs: _solve_matrix(a.T, rhs),
    )
    return x[:, 0] if b.ndim == 1 else x


def inv(a: Array) -> Array:
    """a^{-1} of a small square a (n, n): ``solve`` with the identity."""
    a = jnp.asarray(a)
    return solve(a, jnp.eye(a.shape[0], dtype=a.dtype))


__all__ = ["inv", "solve"]
