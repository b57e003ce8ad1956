"""The Riccati sweeps in parallel time as GPU kernels (Pallas, Triton backend): one robot's
stages spread over the card's multiprocessors instead of walked by one.

``riccati_pallas`` walks the N stages in one program: for one robot that is one warp on one
multiprocessor, waiting on a chain of 16 x 16 products and a Cholesky elimination per stage
(~8 us a stage on an H100).  Here the factorisation is the associative scan of
``riccati_parallel`` (Särkkä and García-Fernández; read that module for the elements
e = (F, c, C, eta, J) and their combination), with each level of the scan one kernel of N + 1
programs that run side by side:

  1. elements: program k forms stage k's element from H~_k (the barrier term added in
     registers), M_k and b_k (program N the terminal element (0, 0, 0, -q_N, Q_N));
  2. ceil(log2(N + 1)) combination levels of a Kogge-Stone suffix scan: at offset o program i
     combines its element [i, i + o) with [i + o, ...] (unchanged where i + o > N), so after
     the last level element i is the cost-to-go of stage i, P_i = J, p_i = -eta;
  3. gains: program k makes stage k's factor (Z_uu = L L^T, L^{-1}, K, k and P_k, p_k) from
     P_{k+1}, p_{k+1}, exactly the stage of the sequential sweep.

The combination solves (I + C_1 J_2) W = [F_1, c_1 + C_1 eta_2, C_1 F_2^T]; the matrix is not
symmetric, and although its eigenvalues are >= 1 an elimination without row exchanges can meet
a zero pivot, so it is solved by Gauss-Jordan elimination with partial pivoting in registers
(``riccati_pallas._gauss_jordan``).

The vector passes (``solve_vector``, ``forward``, the costates' ``affine_backward``) are affine
recursions v_k = Phi_k v_{k+-1} + phi_k, scanned the same way: a kernel makes each stage's map
(the closed loop A + B K, or its transpose), ceil(log2(N + 1)) kernels compose the maps towards
the boundary value (x_0, or q_N), and a last kernel reads off the values (u = K x + k, or the
feed-forward k).

The work is ~N log2 N combinations against N stages, so under ``vmap`` (a grid axis per robot)
the sequential kernels of ``riccati_pallas`` are the better choice: this backend is for one
robot's latency.  The factor and vector are ``riccati_pallas``' padded types; the results are
those of ``qp.riccati`` to round-off.  (One H100, N = 50, float32, the HyQ closed loop, session
16: RTI step 1.86 ms against 2.38 ms with ``riccati_pallas`` in the same run; the factorisation
73 us of kernel time per IPM iteration, where the sequential kernel took 242 us in a trace on an
H200; ``benchmarks/README.md``.)

Off a GPU the kernels run in Pallas' interpret mode (the tests check them there against
``qp.riccati`` in float64).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from nmpc_jax.qp import riccati_pallas as rp
from nmpc_jax.qp.riccati import Barrier
from nmpc_jax.qp.riccati_pallas import PaddedFactor, PaddedVector, operands
from nmpc_jax.types import Array


def _sym(m: Array) -> Array:
    return 0.5 * (m + m.T)


def _combine(e1, e2, n_real: int):
    """``riccati_parallel._combine`` on register tensors: the element of [i, j) from e1 on
    [i, k) and e2 on [k, j)."""
    F1, c1, C1, eta1, J1 = e1
    F2, c2, C2, eta2, J2 = e2
    n = F1.shape[0]
    eye = jnp.where(jax.lax.broadcasted_iota(jnp.int32, (n, n), 0)
                    == jax.lax.broadcasted_iota(jnp.int32, (n, n), 1), 1.0, 0.0).astype(F1.dtype)
    WF, Wc, WC = rp._gauss_jordan(eye + rp._mm(C1, J2),
                                   (F1, c1 + rp._mv(C1, eta2), rp._mm(C1, F2.T)), n_real)
    F = rp._mm(F2, WF)
    c = rp._mv(F2, Wc) + c2
    C = _sym(rp._mm(F2, WC) + C2)
    J = _sym(rp._mm(WF.T, rp._mm(J2, F1)) + J1)
    eta = rp._mtv(WF, eta2 - rp._mv(J2, c1)) + eta1
    return F, c, C, eta, J


def _elements_kernel(*refs, N, nx_p, nu, barrier):
    """Program k: stage k's element (k < N) or the terminal one (k = N)."""
    n_in = rp._factor_inputs(barrier)
    (H_ref, h_ref, QN_ref, qN_ref, M_ref, b_ref, *G_refs), outs = refs[:n_in], refs[n_in:]
    k = pl.program_id(0)
    s = jnp.minimum(k, N - 1)
    Q, S, R, q, r, A, B, b = rp._stage_blocks(s, H_ref, h_ref, M_ref, b_ref, G_refs, nx_p,
                                              barrier)
    # R^{-1} = L^-T L^-1: with Y_S = L^-1 S, Y_B = L^-1 B^T, y = L^-1 r,
    # F = A - B R^-1 S = A - Y_B^T Y_S, c = b - Y_B^T y, C = Y_B^T Y_B, J = Q - Y_S^T Y_S and
    # eta = -(q - Y_S^T y).
    L_inv = rp._cholesky_inverse(R, nu)
    Y_S, Y_B, y = rp._mm(L_inv, S), rp._mm(L_inv, B.T), rp._mv(L_inv, r)
    stage = (A - rp._mm(Y_B.T, Y_S), b - rp._mtv(Y_B, y), _sym(rp._mm(Y_B.T, Y_B)),
             rp._mtv(Y_S, y) - q, _sym(Q - rp._mm(Y_S.T, Y_S)))
    zero = jnp.zeros_like(Q)
    terminal = (zero, jnp.zeros_like(q), zero, -qN_ref[...], QN_ref[...])
    last = k == N
    for ref, a, t in zip(outs, stage, terminal):
        ref[k] = jnp.where(last, t, a)


def _offset(offset: int) -> Array:
    """A scan level's offset as the (1,) int32 argument its kernel reads."""
    return jnp.full((1,), offset, jnp.int32)


def _combine_kernel(*refs, N, n_real):
    """Program i: element [i, ...) of the suffix scan at the level of the offset in the last
    input ref (an argument, not a constant: one compiled kernel serves every level)."""
    ins, offset_ref, outs = refs[:5], refs[5], refs[6:]
    offset = offset_ref[0]
    i = pl.program_id(0)
    j = jnp.minimum(i + offset, N)
    e1 = tuple(ref[i] for ref in ins)
    e2 = tuple(ref[j] for ref in ins)
    combined = _combine(e1, e2, n_real)
    valid = i + offset <= N
    for ref, a, b in zip(outs, combined, e1):
        ref[i] = jnp.where(valid, a, b)


def _gains_kernel(*refs, N, nx_p, nu, barrier):
    """Program k: stage k's factor from the cost-to-go of stage k + 1 (the scan's J, -eta)."""
    n_in = rp._factor_inputs(barrier)
    (H_ref, h_ref, QN_ref, qN_ref, M_ref, b_ref, *G_refs), rest = refs[:n_in], refs[n_in:]
    (J_ref, eta_ref), (P_ref, Li_ref, K_ref, p_ref, k_ref) = rest[:2], rest[2:]
    k = pl.program_id(0)
    blocks = rp._stage_blocks(k, H_ref, h_ref, M_ref, b_ref, G_refs, nx_p, barrier)
    P, p, L_inv, K, kk = rp._stage_factor(blocks, J_ref[k + 1], -eta_ref[k + 1], nu)
    P_ref[k] = P
    p_ref[k] = p
    Li_ref[k] = L_inv
    K_ref[k] = K
    k_ref[k] = kk

    @pl.when(k == N - 1)
    def _():
        P_ref[N] = QN_ref[...]
        p_ref[N] = qN_ref[...]


def factorize(
    H: Array, h: Array, Q_N: Array, q_N: Array, M: Array, b: Array, unroll: int = 1,
    barrier: Barrier | None = None,
) -> tuple[PaddedFactor, PaddedVector]:
    """``riccati.factorize`` in parallel time: 2 + ceil(log2(N + 1)) kernels of N or N + 1
    programs (``unroll`` is accepted and unused)."""
    del unroll
    args, mode, (N, nx, nu, nx_p, nu_p) = rp._factor_operands(H, h, Q_N, q_N, M, b, barrier)
    dt = h.dtype
    mat = jax.ShapeDtypeStruct((N + 1, nx_p, nx_p), dt)
    vec = jax.ShapeDtypeStruct((N + 1, nx_p), dt)
    shapes = (mat, vec, mat, vec, mat)
    elems = rp._call(_elements_kernel, shapes, *args, grid=(N + 1,), N=N, nx_p=nx_p, nu=nu,
                     barrier=mode)
    offset = 1
    while offset <= N:
        elems = rp._call(_combine_kernel, shapes, *elems, _offset(offset), grid=(N + 1,), N=N,
                         n_real=nx)
        offset *= 2
    outs = rp._call(_gains_kernel, rp._factor_shapes(N, nx_p, nu_p, dt), *args, elems[4],
                    elems[3], grid=(N,), N=N, nx_p=nx_p, nu=nu, barrier=mode)
    return rp._factor_outputs(*outs, nx, nu)


# ----------------------------------------------------------------------------------------------
# Vector passes: affine recursions as Kogge-Stone scans of affine maps
# ----------------------------------------------------------------------------------------------


def _affine_level_kernel(Phi_ref, phi_ref, end_ref, offset_ref, Phi_out, phi_out, *, L, reverse):
    """One level of the scan of the maps v -> Phi_i v + phi_i, i = 0 ... L - 1, towards a
    boundary element (0, end) at index L (reverse: v_i = Phi_i v_{i+1} + phi_i, v_L = end) or
    at index -1 (forward: v_{i+1} = Phi_i v_i + phi_i, v_0 = end).  Program i composes its map
    with the one ``offset`` nearer the boundary; after the last level every map reaches the
    boundary, so its phi is the recursion's value and its Phi is 0.  The offset is an argument
    (one compiled kernel for every level)."""
    offset = offset_ref[0]
    i = pl.program_id(0)
    if reverse:
        j, boundary = i + offset, L
    else:
        j, boundary = i - offset, -1
    at_boundary = j == boundary
    valid = (j <= L) if reverse else (j >= -1)
    jc = jnp.clip(j, 0, L - 1)
    Phi_i, phi_i = Phi_ref[i], phi_ref[i]
    Phi_j = jnp.where(at_boundary, jnp.zeros_like(Phi_i), Phi_ref[jc])
    phi_j = jnp.where(at_boundary, end_ref[...], phi_ref[jc])
    Phi_out[i] = jnp.where(valid, rp._mm(Phi_i, Phi_j), Phi_i)
    phi_out[i] = jnp.where(valid, rp._mv(Phi_i, phi_j) + phi_i, phi_i)


def _affine_scan(Phi: Array, phi: Array, end: Array, reverse: bool) -> Array:
    """The values of the recursion of ``_affine_level_kernel`` (padded): v_0 ... v_{L-1}
    (reverse) or v_1 ... v_L (forward), by ceil(log2(L + 1)) kernels of L programs."""
    L = phi.shape[0]
    shapes = (jax.ShapeDtypeStruct(Phi.shape, Phi.dtype),
              jax.ShapeDtypeStruct(phi.shape, phi.dtype))
    offset = 1
    while offset <= L:
        Phi, phi = rp._call(_affine_level_kernel, shapes, Phi, phi, end, _offset(offset),
                            grid=(L,), L=L, reverse=reverse)
        offset *= 2
    return phi


def _pass_operands(M: Array, b: Array):
    """A vector pass's N, sizes (nx, nu, nx_p, nu_p), padded M and b, the shapes of its stage
    maps (Phi (N, nx_p, nx_p), phi (N, nx_p)) and of its values ((N + 1, nx_p), (N, nu_p))."""
    N = b.shape[0]
    nx, nu, nx_p, nu_p = rp._sizes(rp._array(M))
    M_p = rp._or_pad(M, lambda a: rp._pad_M(a, nx, nx_p, nu_p))
    dt = b.dtype
    maps = (jax.ShapeDtypeStruct((N, nx_p, nx_p), dt), jax.ShapeDtypeStruct((N, nx_p), dt))
    values = (jax.ShapeDtypeStruct((N + 1, nx_p), dt), jax.ShapeDtypeStruct((N, nu_p), dt))
    return N, (nx, nu, nx_p, nu_p), M_p, rp._pad_axis(b, -1, nx_p), maps, values


def _forward_init_kernel(M_ref, b_ref, K_ref, k_ref, Phi_ref, phi_ref, *, nx_p):
    """Stage k's closed-loop map x -> (A + B K) x + (B k + b)."""
    s = pl.program_id(0)
    A, B = M_ref[s, :, :nx_p], M_ref[s, :, nx_p:]
    Phi_ref[s] = A + rp._mm(B, K_ref[s])
    phi_ref[s] = rp._mv(B, k_ref[s]) + b_ref[s]


def _forward_final_kernel(xs_ref, x0_ref, K_ref, k_ref, x_out, u_out, *, N):
    """States x_0 ... x_N and inputs u_k = K_k x_k + k_k."""
    i = pl.program_id(0)
    x = jnp.where(i == 0, x0_ref[...], xs_ref[jnp.maximum(i - 1, 0)])
    x_out[i] = x

    @pl.when(i < N)
    def _():
        s = jnp.minimum(i, N - 1)
        u_out[s] = rp._mv(K_ref[s], x) + k_ref[s]


def forward(
    factor: PaddedFactor, vector: PaddedVector, M: Array, b: Array, x0: Array, unroll: int = 1
) -> tuple[Array, Array]:
    """``riccati.forward`` in parallel time: states (N + 1, nx) and inputs (N, nu)."""
    del unroll
    N, (nx, nu, nx_p, nu_p), M_p, b_p, maps, values = _pass_operands(M, b)
    x0_p = rp._pad_axis(x0, -1, nx_p)
    Phi, phi = rp._call(_forward_init_kernel, maps, M_p, b_p, factor.K_pad, vector.k_pad,
                        grid=(N,), nx_p=nx_p)
    xs = _affine_scan(Phi, phi, x0_p, reverse=False)
    xs, us = rp._call(_forward_final_kernel, values, xs, x0_p, factor.K_pad, vector.k_pad,
                      grid=(N + 1,), N=N)
    return xs[:, :nx], us[:, :nu]


def _solve_vector_init_kernel(M_ref, b_ref, P_ref, K_ref, h_ref, Phi_ref, phi_ref, *, nx_p):
    """Stage s's map p -> (A + B K)^T p + (z_x + K^T z_u), z = h + M^T P_{s+1} b."""
    s = pl.program_id(0)
    A, B = M_ref[s, :, :nx_p], M_ref[s, :, nx_p:]
    K = K_ref[s]
    Pb = rp._mv(P_ref[s + 1], b_ref[s])
    z_x, z_u = h_ref[s, :nx_p] + rp._mtv(A, Pb), h_ref[s, nx_p:] + rp._mtv(B, Pb)
    Phi_ref[s] = (A + rp._mm(B, K)).T
    phi_ref[s] = z_x + rp._mtv(K, z_u)


def _solve_vector_final_kernel(ps_ref, qN_ref, M_ref, b_ref, P_ref, Li_ref, h_ref, p_out, k_out,
                               *, N, nx_p):
    """p_0 ... p_N and k_s = -Z_uu^{-1} (h_u + B^T (P_{s+1} b + p_{s+1}))."""
    i = pl.program_id(0)
    qN = qN_ref[...]
    p_out[i] = jnp.where(i == N, qN, ps_ref[jnp.minimum(i, N - 1)])

    @pl.when(i < N)
    def _():
        s = jnp.minimum(i, N - 1)
        p_next = jnp.where(s == N - 1, qN, ps_ref[jnp.minimum(s + 1, N - 1)])
        Pb = rp._mv(P_ref[s + 1], b_ref[s]) + p_next
        z_u = h_ref[s, nx_p:] + rp._mtv(M_ref[s, :, nx_p:], Pb)
        L_inv = Li_ref[s]
        k_out[s] = -rp._mtv(L_inv, rp._mv(L_inv, z_u))


def solve_vector(
    factor: PaddedFactor, h: Array, q_N: Array, M: Array, b: Array, unroll: int = 1
) -> PaddedVector:
    """``riccati.solve_vector`` in parallel time."""
    del unroll
    N, (nx, nu, nx_p, nu_p), M_p, b_p, maps, values = _pass_operands(M, b)
    qN_p, h_p = rp._pad_axis(q_N, -1, nx_p), rp._pad_z(h, -1, nx, nx_p, nu_p)
    Phi, phi = rp._call(_solve_vector_init_kernel, maps, M_p, b_p, factor.P_pad, factor.K_pad,
                        h_p, grid=(N,), nx_p=nx_p)
    ps = _affine_scan(Phi, phi, qN_p, reverse=True)
    p, k = rp._call(_solve_vector_final_kernel, values, ps, qN_p, M_p, b_p, factor.P_pad,
                    factor.L_inv_pad, h_p, grid=(N + 1,), N=N, nx_p=nx_p)
    return PaddedVector(p[:, :nx], k[:, :nu], p, k)


def affine_backward(Phi: Array, phi: Array, v_end: Array, unroll: int = 1) -> Array:
    """``riccati.affine_backward`` in parallel time."""
    del unroll
    n = phi.shape[-1]
    n_p = rp._padded(n)
    Phi_p = rp._or_pad(Phi, rp._pad_square)
    out = _affine_scan(Phi_p, rp._pad_axis(phi, -1, n_p), rp._pad_axis(v_end, -1, n_p),
                       reverse=True)
    return out[:, :n]


__all__ = ["affine_backward", "factorize", "forward", "operands", "solve_vector"]
