"""The Riccati sweeps of ``qp.riccati`` as fused GPU kernels (Pallas, Triton backend).

Same problem and outputs as ``qp.riccati``; each sweep (factorisation, vector pass, forward
pass, and the costates' affine recursion) is one kernel that walks the N stages sequentially
with the stage matrices in registers.  An XLA program spends several kernels per stage on the
same sweep (or several per level of ``riccati_parallel``'s associative scans): for one robot on
a GPU those launches, not arithmetic, are the time.  Under ``vmap`` the kernel gets a grid axis,
one program per problem.  (One H100, N = 50, float32, the HyQ closed loop: RTI step 2.64 ms
against 5.07 ms with ``riccati_parallel`` and 10.76 ms with the sequential XLA sweeps;
57,957 against 41,626 batched steps per second at 16,384 robots; ``benchmarks/README.md``.)

The factorisation also forms the IPM's barrier term (``riccati.Barrier``): each stage's
G^T diag(sigma) G is added to the blocks of H in registers, so H~ is never written to memory.

Triton tensors have power-of-two sizes (and ``tl.dot`` at least 16): the wrappers pad x and u
each to ``_padded(n)``; the padded rows of P, K and the states are zero and the padded block of
Z_uu is the identity (so the Cholesky factor stays regular).  The factors keep their padded
copies (``PaddedFactor``, ``PaddedVector``) for the later sweeps of the same IPM iteration; their
``P`` / ``L_inv`` / ``K`` / ``p`` / ``k`` are the unpadded views of ``qp.riccati``'s types.

Off a GPU the kernels run in Pallas' interpret mode (the same kernel body as XLA operations):
slow, but the same arithmetic, which is what the tests on CPUs check against ``qp.riccati``.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from nmpc_jax.qp.riccati import Barrier, LoopOperands, with_barrier
from nmpc_jax.types import Array

# Warps per program: one robot's 16 x 16 blocks fill one warp (8 entries a thread); on an H200
# 2 and 4 warps were 1.1-1.6x slower, for one robot and for 65,536.
NUM_WARPS = 1


class PaddedFactor(NamedTuple):
    """``riccati.RiccatiFactor``'s fields (unpadded views) and the padded arrays behind them."""

    P: Array
    L_inv: Array
    K: Array
    P_pad: Array
    L_inv_pad: Array
    K_pad: Array


class PaddedVector(NamedTuple):
    """``riccati.RiccatiVector``'s fields (unpadded views) and the padded arrays behind them."""

    p: Array
    k: Array
    p_pad: Array
    k_pad: Array


class Padded(NamedTuple):
    """A block that is fixed over a solve's iterations (``operands``) and its padded form (an
    array, or a tuple of arrays for the barrier rows), so the sweeps pad it once, not per call."""

    array: Array
    padded: Any


def _array(a):
    return a.array if isinstance(a, Padded) else a


def _or_pad(a, pad):
    return a.padded if isinstance(a, Padded) else pad(a)


def _padded(n: int) -> int:
    """The kernels' size for a dimension of n: a power of two, at least 16."""
    return max(16, 1 << (n - 1).bit_length())


def _pad_axis(a: Array, axis: int, size: int) -> Array:
    widths = [(0, 0)] * a.ndim
    widths[axis] = (0, size - a.shape[axis])
    return jnp.pad(a, widths)


def _pad_z(a: Array, axis: int, nx: int, nx_p: int, nu_p: int) -> Array:
    """z = (x, u) along ``axis`` padded to (x, 0, u, 0) of sizes (nx_p, nu_p)."""
    axis = axis % a.ndim
    x, u = jnp.split(a, [nx], axis=axis)
    return jnp.concatenate([_pad_axis(x, axis, nx_p), _pad_axis(u, axis, nu_p)], axis=axis)


def _on_gpu() -> bool:
    return jax.default_backend() == "gpu"


def _call(kernel, out_shapes, *args, grid=(), **static):
    """``pallas_call`` of ``kernel`` (with the static keyword arguments) on the GPU's Triton
    backend, or interpreted elsewhere; ``grid``: programs that run side by side (each sees the
    whole arrays and reads its index with ``pl.program_id``)."""
    body = functools.partial(kernel, **static)
    if _on_gpu():
        from jax.experimental.pallas import triton as pl_triton

        return pl.pallas_call(body, out_shape=out_shapes, grid=grid,
                              compiler_params=pl_triton.CompilerParams(num_warps=NUM_WARPS))(*args)
    return pl.pallas_call(body, out_shape=out_shapes, grid=grid, interpret=True)(*args)


# ----------------------------------------------------------------------------------------------
# Small dense algebra on register tensors (no indexing into a tensor: Triton has none)
# ----------------------------------------------------------------------------------------------


def _mm(a: Array, b: Array) -> Array:
    # Full float32 products (XLA's GPU default for float32 is TF32).
    return jnp.dot(a, b, precision=jax.lax.Precision.HIGHEST, preferred_element_type=a.dtype)


def _mv(m: Array, v: Array) -> Array:
    return jnp.sum(m * v[None, :], axis=1)


def _mtv(m: Array, v: Array) -> Array:
    return jnp.sum(m * v[:, None], axis=0)


def _cholesky_inverse(Z: Array, n_real: int) -> Array:
    """L^{-1} with sym(Z) + I_pad = L L^T (the identity on the padded rows n_real...).

    Forward elimination on [Z | I] gives [D L_1^T | L_1^{-1}] with Z = L_1 D L_1^T (L_1 unit
    lower triangular), so L^{-1} = D^{-1/2} L_1^{-1}.  It is unrolled over the (static) size,
    two pivots per step: a step takes rows j, j + 1 and the pivot block out of the register
    tensors by masked sums, all independent of each other (so they overlap), applies pivot j
    to row j + 1 as vectors, then eliminates both below.  The trailing block that remains to be
    eliminated is symmetric, so its rows serve as its columns (the multipliers): a Cholesky
    factorisation that reads one triangle, with two masked sums a step fewer than taking the
    columns too (8 % off the factorisation kernel for one robot on an H100, 3 % at 16,384).
    The arithmetic is that of single pivots; the dependent chain of reductions, which a
    single-robot kernel waits on, is half as long.  A matrix that is not positive definite
    gets a non-positive pivot and NaN rows, as ``jnp.linalg.cholesky`` gives NaN."""
    n = Z.shape[0]
    row = jax.lax.broadcasted_iota(jnp.int32, (n, n), 0)
    col = jax.lax.broadcasted_iota(jnp.int32, (n, n), 1)
    idx = jax.lax.broadcasted_iota(jnp.int32, (n,), 0)
    zero = jnp.zeros((), Z.dtype)
    # The padded rows are the identity, decoupled: no elimination step, and their rows of
    # L^{-1} are e_i.
    eye = jnp.where(row == col, 1.0, zero).astype(Z.dtype)
    A = 0.5 * (Z + Z.T)
    X = eye
    L_inv = jnp.where(row >= n_real, eye, zero)

    def take_row(T, j):
        return jnp.sum(jnp.where(row == j, T, zero), axis=0)

    def entry(j, k):
        return jnp.sum(jnp.where((row == j) & (col == k), A, zero))

    for j in range(0, n_real, 2):
        if j + 1 == n_real:  # a last single pivot
            L_inv = jnp.where(row == j, take_row(X, j)[None, :] / jnp.sqrt(entry(j, j)), L_inv)
            break
        # Rows j, j + 1 and the pivot block, all read from the same A and X.
        a_j, a_k = take_row(A, j), take_row(A, j + 1)
        x_j, x_k = take_row(X, j), take_row(X, j + 1)
        d_j, d_kj, d_k = entry(j, j), entry(j + 1, j), entry(j + 1, j + 1)
        # Step j's effect on row j + 1 (the single-pivot elimination, reordered).
        m = d_kj / d_j
        a_k, x_k = a_k - m * a_j, x_k - m * x_j
        d_k = d_k - m * d_kj
        # The multipliers of the rows below: the pivot rows' entries there (symmetry).
        below = idx > j + 1
        f_j = jnp.where(below, a_j, zero) / d_j
        f_k = jnp.where(below, a_k, zero) / d_k
        A = A - f_j[:, None] * a_j[None, :] - f_k[:, None] * a_k[None, :]
        X = X - f_j[:, None] * x_j[None, :] - f_k[:, None] * x_k[None, :]
        L_inv = jnp.where(row == j, (x_j / jnp.sqrt(d_j))[None, :],
                          jnp.where(row == j + 1, (x_k / jnp.sqrt(d_k))[None, :], L_inv))
    return L_inv


def _gauss_jordan(T: Array, rhs: tuple, n_real: int) -> tuple:
    """X with T X = R for each R in ``rhs`` (matrices (n, m) or vectors (n,)), T (n, n) padded
    beyond n_real with zero rows and columns off its padded block, which is never read (the
    padded rows of R zero, and those of X come out zero).

    Gauss-Jordan elimination with partial pivoting, unrolled over the static size: step j
    picks the not yet used row r with the largest |T[r, j]| (masked reductions), eliminates
    column j from every other row, and records r; at the end X[j] = R[r_j] / T[r_j, j], the
    row permutation applied as a product with its permutation matrix."""
    n = T.shape[0]
    dt = T.dtype
    row = jax.lax.broadcasted_iota(jnp.int32, (n, n), 0)
    col = jax.lax.broadcasted_iota(jnp.int32, (n, n), 1)
    # Row indices as floats: the pivot search's reductions are float max / min.
    idx = jax.lax.broadcasted_iota(jnp.int32, (n,), 0).astype(dt)
    zero = jnp.zeros((), dt)
    one = jnp.ones((), dt)
    real = idx < n_real
    # Padded rows: X = R there (the identity, never eliminated).
    perm = jnp.where((row == col) & (row >= n_real), one, zero)
    dinv = jnp.where(real, zero, one)
    unused = real
    A = T
    R = list(rhs)
    for j in range(n_real):
        a_col = jnp.sum(jnp.where(col == j, A, zero), axis=1)
        cand = jnp.where(unused, jnp.abs(a_col), -1.0)
        best = jnp.max(cand)
        r = jnp.min(jnp.where(cand == best, idx, jnp.asarray(n, dt)))
        is_r = idx == r
        pivot = jnp.sum(jnp.where(is_r, a_col, zero))
        f = jnp.where(is_r, zero, a_col / pivot)
        a_r = jnp.sum(jnp.where(is_r[:, None], A, zero), axis=0)
        A = A - f[:, None] * a_r[None, :]
        for i, Ri in enumerate(R):
            if Ri.ndim == 1:
                R[i] = Ri - f * jnp.sum(jnp.where(is_r, Ri, zero))
            else:
                r_row = jnp.sum(jnp.where(is_r[:, None], Ri, zero), axis=0)
                R[i] = Ri - f[:, None] * r_row[None, :]
        unused = unused & ~is_r
        perm = jnp.where((row == j) & (col.astype(dt) == r), one, perm)
        dinv = jnp.where(idx == j, one / pivot, dinv)
    out = []
    for Ri in R:
        if Ri.ndim == 1:
            out.append(dinv * _mv(perm, Ri))
        else:
            out.append(dinv[:, None] * _mm(perm, Ri))
    return tuple(out)


# ----------------------------------------------------------------------------------------------
# Kernels (one problem each; refs padded)
# ----------------------------------------------------------------------------------------------


def _stage_blocks(s, H_ref, h_ref, M_ref, b_ref, G_refs, nx_p, barrier):
    """Stage s's blocks Q, S, R (with the barrier term added in registers), q, r, A, B, b."""
    Q, S, R = H_ref[s, :nx_p, :nx_p], H_ref[s, nx_p:, :nx_p], H_ref[s, nx_p:, nx_p:]
    if barrier is not None:
        sigma = G_refs[-1][s]
        G_u = G_refs[-2][s]
        G_u_s = G_u * sigma[:, None]
        R = R + _mm(G_u_s.T, G_u)
        if barrier == "all":
            G_x = G_refs[0][s]
            Q = Q + _mm((G_x * sigma[:, None]).T, G_x)
            S = S + _mm(G_u_s.T, G_x)
    q, r = h_ref[s, :nx_p], h_ref[s, nx_p:]
    A, B, b = M_ref[s, :, :nx_p], M_ref[s, :, nx_p:], b_ref[s]
    return Q, S, R, q, r, A, B, b


def _stage_factor(blocks, P, p, nu):
    """One stage of the factorisation from the cost-to-go (P, p) of the next: (P, p, L_inv, K,
    k) of this stage (``qp.riccati.stage_factor``)."""
    Q, S, R, q, r, A, B, b = blocks
    PA, PB = _mm(P, A), _mm(P, B)
    Z_xx = Q + _mm(A.T, PA)
    Z_ux = S + _mm(B.T, PA)
    Z_uu = R + _mm(B.T, PB)
    Pb = _mv(P, b) + p
    z_x, z_u = q + _mtv(A, Pb), r + _mtv(B, Pb)
    L_inv = _cholesky_inverse(Z_uu, nu)
    Y, y = _mm(L_inv, Z_ux), _mv(L_inv, z_u)
    # [P p] = [Z_xx z_x] - Y^T [Y y] (a Schur complement in Gram form, as qp.riccati).
    P_new = Z_xx - _mm(Y.T, Y)
    P_new = 0.5 * (P_new + P_new.T)
    p_new = z_x - _mtv(Y, y)
    return P_new, p_new, L_inv, -_mm(L_inv.T, Y), -_mtv(L_inv, y)


def _factor_inputs(barrier):
    """The number of input refs of a factorisation kernel for ``barrier`` (H, h, Q_N, q_N, M,
    b and the barrier's blocks)."""
    return 6 + {None: 0, "inputs": 2, "all": 3}[barrier]


def _factorize_kernel(*refs, N, nx_p, nu, barrier):
    """``barrier``: None, "inputs" (refs G_u, sigma: H~ = H + D^T Sigma D on the inputs' block)
    or "all" (refs G_x, G_u, sigma: H~ = H + G^T Sigma G), formed per stage in registers."""
    n_in = _factor_inputs(barrier)
    (H_ref, h_ref, QN_ref, qN_ref, M_ref, b_ref, *G_refs), outs = refs[:n_in], refs[n_in:]
    P_ref, Li_ref, K_ref, p_ref, k_ref = outs
    P_N, p_N = QN_ref[...], qN_ref[...]
    P_ref[N] = P_N
    p_ref[N] = p_N

    def body(i, carry):
        s = N - 1 - i
        blocks = _stage_blocks(s, H_ref, h_ref, M_ref, b_ref, G_refs, nx_p, barrier)
        P_new, p_new, L_inv, K, k = _stage_factor(blocks, *carry, nu)
        P_ref[s] = P_new
        p_ref[s] = p_new
        Li_ref[s] = L_inv
        K_ref[s] = K
        k_ref[s] = k
        return P_new, p_new

    jax.lax.fori_loop(0, N, body, (P_N, p_N))


def _solve_vector_kernel(M_ref, b_ref, P_ref, Li_ref, K_ref, h_ref, qN_ref, p_ref, k_ref, *,
                         N, nx_p):
    p_N = qN_ref[...]
    p_ref[N] = p_N

    def body(i, p):
        s = N - 1 - i
        A, B = M_ref[s, :, :nx_p], M_ref[s, :, nx_p:]
        Pb = _mv(P_ref[s + 1], b_ref[s]) + p
        z_x, z_u = h_ref[s, :nx_p] + _mtv(A, Pb), h_ref[s, nx_p:] + _mtv(B, Pb)
        p_new = z_x + _mtv(K_ref[s], z_u)
        L_inv = Li_ref[s]
        p_ref[s] = p_new
        k_ref[s] = -_mtv(L_inv, _mv(L_inv, z_u))
        return p_new

    jax.lax.fori_loop(0, N, body, p_N)


def _forward_kernel(M_ref, b_ref, K_ref, k_ref, x0_ref, xs_ref, us_ref, *, N, nx_p):
    x0 = x0_ref[...]
    xs_ref[0] = x0

    def body(s, x):
        u = _mv(K_ref[s], x) + k_ref[s]
        x_next = _mv(M_ref[s, :, :nx_p], x) + _mv(M_ref[s, :, nx_p:], u) + b_ref[s]
        us_ref[s] = u
        xs_ref[s + 1] = x_next
        return x_next

    jax.lax.fori_loop(0, N, body, x0)


def _affine_backward_kernel(Phi_ref, phi_ref, v_ref, out_ref, *, N):
    def body(i, v):
        s = N - 1 - i
        v_new = _mv(Phi_ref[s], v) + phi_ref[s]
        out_ref[s] = v_new
        return v_new

    jax.lax.fori_loop(0, N, body, v_ref[...])


# ----------------------------------------------------------------------------------------------
# The sweeps (signatures of qp.riccati)
# ----------------------------------------------------------------------------------------------


def _sizes(M: Array) -> tuple[int, int, int, int]:
    nx, nu = M.shape[-2], M.shape[-1] - M.shape[-2]
    return nx, nu, _padded(nx), _padded(nu)


def _pad_M(M: Array, nx: int, nx_p: int, nu_p: int) -> Array:
    return _pad_axis(_pad_z(M, -1, nx, nx_p, nu_p), -2, nx_p)


def _pad_H(H: Array, nx: int, nx_p: int, nu_p: int) -> Array:
    return _pad_z(_pad_z(H, -1, nx, nx_p, nu_p), -2, nx, nx_p, nu_p)


def _pad_square(a: Array) -> Array:
    n_p = _padded(a.shape[-1])
    return _pad_axis(_pad_axis(a, -1, n_p), -2, n_p)


def _barrier_mode(G: Array, nx: int, n: int) -> str | None:
    """The kernel's barrier mode for rows G of the columns lo...n - 1: "inputs" (lo = nx), "all"
    (lo = 0), None for any other split (then formed before the kernel)."""
    return {nx: "inputs", 0: "all"}.get(n - G.shape[-1])


def _barrier_blocks(G: Array, nx: int, nx_p: int, nu_p: int, n: int) -> tuple:
    """The padded blocks of the barrier rows G for ``_barrier_mode``: (G_u,) or (G_x, G_u)."""
    mode = _barrier_mode(G, nx, n)
    nc_p = _padded(G.shape[-2])

    def block(a, size):
        return _pad_axis(_pad_axis(a, -1, size), -2, nc_p)

    if mode == "inputs":
        return (block(G, nu_p),)
    if mode == "all":
        return block(G[..., :nx], nx_p), block(G[..., nx:], nu_p)
    return ()


def _padded_barrier(barrier: Barrier, nx: int, nx_p: int, nu_p: int, n: int):
    """(kernel mode, padded G blocks and sigma) for the columns ``barrier`` covers: the inputs'
    block (lo = nx) or all (lo = 0); (None, ()) for any other split."""
    G = _array(barrier.G)
    mode = _barrier_mode(G, nx, n)
    if mode is None:
        return None, ()
    blocks = _or_pad(barrier.G, lambda a: _barrier_blocks(a, nx, nx_p, nu_p, n))
    return mode, (*blocks, _pad_axis(barrier.sigma, -1, _padded(G.shape[-2])))


def operands(H: Array, M: Array, G: Array, Phi: Array, Q_N: Array, x0: Array) -> LoopOperands:
    """``riccati.operands``: the fixed blocks with their padded forms, made once per solve (the
    sweeps of an IPM iteration then pad only its vectors; XLA does not hoist a pad of a
    loop-invariant array out of the while loop, the tick's optimised HLO of session 20 showed
    Q_N's and the zero x0's padded in every iteration)."""
    nx, _, nx_p, nu_p = _sizes(M)
    return LoopOperands(
        H=Padded(H, _pad_H(H, nx, nx_p, nu_p)), M=Padded(M, _pad_M(M, nx, nx_p, nu_p)),
        G=Padded(G, _barrier_blocks(G, nx, nx_p, nu_p, H.shape[-1])),
        Phi=Padded(Phi, _pad_square(Phi)), Q_N=Padded(Q_N, _pad_square(Q_N)),
        x0=Padded(x0, _pad_axis(x0, -1, nx_p)))


def _factor_operands(H, h, Q_N, q_N, M, b, barrier):
    """The padded inputs of a factorisation kernel, its barrier mode and the sizes
    (N, nx, nu, nx_p, nu_p)."""
    N = _array(H).shape[0]
    nx, nu, nx_p, nu_p = _sizes(_array(M))
    mode, G_blocks = (None, ()) if barrier is None else _padded_barrier(
        barrier, nx, nx_p, nu_p, _array(H).shape[-1])
    if barrier is not None and mode is None:
        H = with_barrier(_array(H), barrier._replace(G=_array(barrier.G)))
    H_p = _or_pad(H, lambda a: _pad_H(a, nx, nx_p, nu_p))
    h_p = _pad_z(h, -1, nx, nx_p, nu_p)
    QN_p = _or_pad(Q_N, _pad_square)
    qN_p = _pad_axis(q_N, -1, nx_p)
    M_p = _or_pad(M, lambda a: _pad_M(a, nx, nx_p, nu_p))
    b_p = _pad_axis(b, -1, nx_p)
    return (H_p, h_p, QN_p, qN_p, M_p, b_p, *G_blocks), mode, (N, nx, nu, nx_p, nu_p)


def _factor_shapes(N: int, nx_p: int, nu_p: int, dt) -> tuple:
    """Output shapes of a factorisation: P, L_inv, K, p, k (padded)."""
    return (
        jax.ShapeDtypeStruct((N + 1, nx_p, nx_p), dt), jax.ShapeDtypeStruct((N, nu_p, nu_p), dt),
        jax.ShapeDtypeStruct((N, nu_p, nx_p), dt), jax.ShapeDtypeStruct((N + 1, nx_p), dt),
        jax.ShapeDtypeStruct((N, nu_p), dt),
    )


def _factor_outputs(P, L_inv, K, p, k, nx: int, nu: int):
    """(PaddedFactor, PaddedVector) of a factorisation kernel's padded outputs."""
    factor = PaddedFactor(P[:, :nx, :nx], L_inv[:, :nu, :nu], K[:, :nu, :nx], P, L_inv, K)
    return factor, PaddedVector(p[:, :nx], k[:, :nu], p, k)


def factorize(
    H: Array, h: Array, Q_N: Array, q_N: Array, M: Array, b: Array, unroll: int = 1,
    barrier: Barrier | None = None,
) -> tuple[PaddedFactor, PaddedVector]:
    """``riccati.factorize`` as one kernel (``unroll`` is accepted and unused); the barrier term
    is formed inside the kernel (for the IPM's two column splits, else before it)."""
    del unroll
    args, mode, (N, nx, nu, nx_p, nu_p) = _factor_operands(H, h, Q_N, q_N, M, b, barrier)
    outs = _call(_factorize_kernel, _factor_shapes(N, nx_p, nu_p, h.dtype), *args, N=N,
                 nx_p=nx_p, nu=nu, barrier=mode)
    return _factor_outputs(*outs, nx, nu)


def _vector_sweep(kernel, M: Array, b: Array, padded_inputs):
    """``kernel`` (M, b, *padded_inputs(nx, nx_p, nu_p)) with outputs (N + 1, nx) and (N, nu):
    (first, second) unpadded, then padded."""
    N = b.shape[0]
    nx, nu, nx_p, nu_p = _sizes(_array(M))
    M_p = _or_pad(M, lambda a: _pad_M(a, nx, nx_p, nu_p))
    b_p = _pad_axis(b, -1, nx_p)
    shapes = (jax.ShapeDtypeStruct((N + 1, nx_p), b.dtype),
              jax.ShapeDtypeStruct((N, nu_p), b.dtype))
    first, second = _call(kernel, shapes, M_p, b_p, *padded_inputs(nx, nx_p, nu_p), N=N,
                          nx_p=nx_p)
    return first[:, :nx], second[:, :nu], first, second


def solve_vector(
    factor: PaddedFactor, h: Array, q_N: Array, M: Array, b: Array, unroll: int = 1
) -> PaddedVector:
    """``riccati.solve_vector`` as one kernel."""
    del unroll
    return PaddedVector(*_vector_sweep(
        _solve_vector_kernel, M, b, lambda nx, nx_p, nu_p: (
            factor.P_pad, factor.L_inv_pad, factor.K_pad, _pad_z(h, -1, nx, nx_p, nu_p),
            _pad_axis(q_N, -1, nx_p))))


def forward(
    factor: PaddedFactor, vector: PaddedVector, M: Array, b: Array, x0: Array, unroll: int = 1
) -> tuple[Array, Array]:
    """``riccati.forward`` as one kernel: states (N + 1, nx) and inputs (N, nu)."""
    del unroll
    xs, us, _, _ = _vector_sweep(_forward_kernel, M, b, lambda nx, nx_p, nu_p: (
        factor.K_pad, vector.k_pad, _or_pad(x0, lambda a: _pad_axis(a, -1, nx_p))))
    return xs, us


def affine_backward(Phi: Array, phi: Array, v_end: Array, unroll: int = 1) -> Array:
    """``riccati.affine_backward`` as one kernel."""
    del unroll
    N, n = phi.shape
    n_p = _padded(n)
    Phi_p = _or_pad(Phi, _pad_square)
    out = _call(_affine_backward_kernel, jax.ShapeDtypeStruct((N, n_p), phi.dtype), Phi_p,
                _pad_axis(phi, -1, n_p), _pad_axis(v_end, -1, n_p), N=N)
    return out[:, :n]
