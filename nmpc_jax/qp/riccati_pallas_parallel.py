"""The Riccati sweeps in parallel time as GPU kernels (Pallas, Triton backend): one robot's
stages spread over the card's multiprocessors instead of walked by one.

``riccati_pallas`` walks the N stages in one program: for one robot that is one warp on one
multiprocessor, waiting on a chain of 16 x 16 products and a Cholesky elimination per stage
(~8 us a stage on an H100).  Here the factorisation is the associative scan of
``riccati_parallel`` (Särkkä and García-Fernández; read that module for the elements
e = (F, c, C, eta, J) and their combination), with each level of the scan one kernel of N + 1
programs that run side by side:

  1. elements: stage k's element from H~_k (the barrier term added in registers), M_k and b_k
     (element N the terminal one, (0, 0, 0, -q_N, Q_N));
  2. ceil(log2(N + 1)) combination levels of a Kogge-Stone suffix scan: at offset o program i
     combines its element [i, i + o) with [i + o, ...] (unchanged where i + o > N), so after
     the last level element i is the cost-to-go of stage i, P_i = J, p_i = -eta;
  3. gains: stage k's factor (Z_uu = L L^T, L^{-1}, K, k and P_k, p_k) from P_{k+1}, p_{k+1},
     exactly the stage of the sequential sweep.

Steps 1 and 3 have no kernels of their own (one robot's IPM iteration is bound by the number of
kernels it launches): program i of the first level makes the elements i and i + 1 it combines,
and program k of the gains kernel runs the last level for element k + 1 before its stage.

The combination solves (I + C_1 J_2) W = [F_1, c_1 + C_1 eta_2, C_1 F_2^T]; the matrix is not
symmetric, and although its eigenvalues are >= 1 an elimination without row exchanges can meet
a zero pivot, so it is solved by Gauss-Jordan elimination with partial pivoting in registers
(``riccati_pallas._gauss_jordan``).

The vector passes (``solve_vector``, ``forward``, the costates' ``affine_backward``) are affine
recursions v_k = Phi_k v_{k+-1} + phi_k, scanned the same way: ceil(log2(N + 1)) kernels
compose the stage maps (the closed loop A + B K, or its transpose) towards the boundary value
(x_0, or q_N); the first level makes the two maps it composes, and the last reads off the
values (u = K x + k, or the feed-forward k) where it makes them.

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


def _element(k, N, nx_p, nu, barrier, H_ref, h_ref, QN_ref, qN_ref, M_ref, b_ref, G_refs):
    """Stage k's element (k < N) or the terminal one (k = N), in registers."""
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
    return tuple(jnp.where(last, t, a) for a, t in zip(stage, terminal))


def _suffix_combine(load, i, offset, N, n_real):
    """Element [i, ...) after the suffix scan's level at ``offset``: element i combined with
    element i + offset (unchanged where i + offset > N); ``load(k)`` gives element k of the
    level before."""
    e1 = load(i)
    combined = _combine(e1, load(jnp.minimum(i + offset, N)), n_real)
    valid = i + offset <= N
    return tuple(jnp.where(valid, a, b) for a, b in zip(combined, e1))


def _first_combine_kernel(*refs, N, nx_p, nu, n_real, barrier):
    """Program i: the elements of stages i and i + 1 (made here, from the QP's blocks), combined:
    the elements kernel and the scan's first level (offset 1) in one."""
    n_in = rp._factor_inputs(barrier)
    (H_ref, h_ref, QN_ref, qN_ref, M_ref, b_ref, *G_refs), outs = refs[:n_in], refs[n_in:]
    i = pl.program_id(0)

    def load(k):
        return _element(k, N, nx_p, nu, barrier, H_ref, h_ref, QN_ref, qN_ref, M_ref, b_ref,
                        G_refs)

    for ref, a in zip(outs, _suffix_combine(load, i, 1, N, n_real)):
        ref[i] = a


def _offset(offset: int) -> Array:
    """A scan level's offset as the (1,) int32 argument its kernel reads."""
    return jnp.full((1,), offset, jnp.int32)


def _combine_kernel(*refs, N, n_real):
    """Program i: element [i, ...) of the suffix scan at the level of the offset in the last
    input ref (an argument, not a constant: one compiled kernel serves every level)."""
    ins, offset_ref, outs = refs[:5], refs[5], refs[6:]
    i = pl.program_id(0)
    combined = _suffix_combine(lambda k: tuple(ref[k] for ref in ins), i, offset_ref[0], N,
                               n_real)
    for ref, a in zip(outs, combined):
        ref[i] = a


def _gains_kernel(*refs, N, nx_p, nu, n_real, barrier):
    """Program k: the scan's last level at element k + 1 (the cost-to-go of stage k + 1: J and
    -eta), then stage k's factor from it.  The last level's offset is the last input ref; 0
    when the first level was the last (the elements are then read as they are)."""
    n_in = rp._factor_inputs(barrier)
    (H_ref, h_ref, QN_ref, qN_ref, M_ref, b_ref, *G_refs), rest = refs[:n_in], refs[n_in:]
    elems, offset_ref = rest[:5], rest[5]
    P_ref, Li_ref, K_ref, p_ref, k_ref = rest[6:]
    k = pl.program_id(0)
    offset = offset_ref[0]

    def load(m):
        return tuple(ref[m] for ref in elems)

    combined = _suffix_combine(load, k + 1, jnp.maximum(offset, 1), N, n_real)
    J = jnp.where(offset > 0, combined[4], elems[4][k + 1])
    eta = jnp.where(offset > 0, combined[3], elems[3][k + 1])
    blocks = rp._stage_blocks(k, H_ref, h_ref, M_ref, b_ref, G_refs, nx_p, barrier)
    P, p, L_inv, K, kk = rp._stage_factor(blocks, J, -eta, nu)
    P_ref[k] = P
    p_ref[k] = p
    Li_ref[k] = L_inv
    K_ref[k] = K
    k_ref[k] = kk

    @pl.when(k == N - 1)
    def _():
        P_ref[N] = QN_ref[...]
        p_ref[N] = qN_ref[...]


def _offsets(length: int) -> list[int]:
    """A Kogge-Stone scan's offsets over ``length`` + 1 elements: 1, 2, 4, ... <= length."""
    offsets = [1]
    while 2 * offsets[-1] <= length:
        offsets.append(2 * offsets[-1])
    return offsets


def _inner_levels(length: int) -> tuple[list[int], int]:
    """The offsets of the levels between a scan's first (offset 1, merged with the kernel that
    makes its operands) and its last (merged with the kernel that reads off its results), and
    the last's offset: 0 where the first level is the last (length 1)."""
    offsets = _offsets(length)
    return offsets[1:-1], offsets[-1] if len(offsets) > 1 else 0


def factorize(
    H: Array, h: Array, Q_N: Array, q_N: Array, M: Array, b: Array, unroll: int = 1,
    barrier: Barrier | None = None,
) -> tuple[PaddedFactor, PaddedVector]:
    """``riccati.factorize`` in parallel time: ceil(log2(N + 1)) kernels of N or N + 1 programs
    (one when N = 1: two), the elements made inside the first level and the gains inside the
    last (``unroll`` is accepted and unused)."""
    del unroll
    args, mode, (N, nx, nu, nx_p, nu_p) = rp._factor_operands(H, h, Q_N, q_N, M, b, barrier)
    dt = h.dtype
    mat = jax.ShapeDtypeStruct((N + 1, nx_p, nx_p), dt)
    vec = jax.ShapeDtypeStruct((N + 1, nx_p), dt)
    shapes = (mat, vec, mat, vec, mat)
    middle, last = _inner_levels(N)
    elems = rp._call(_first_combine_kernel, shapes, *args, grid=(N + 1,), N=N, nx_p=nx_p, nu=nu,
                     n_real=nx, barrier=mode)
    for offset in middle:
        elems = rp._call(_combine_kernel, shapes, *elems, _offset(offset), grid=(N + 1,), N=N,
                         n_real=nx)
    outs = rp._call(_gains_kernel, rp._factor_shapes(N, nx_p, nu_p, dt), *args, *elems,
                    _offset(last), grid=(N,), N=N, nx_p=nx_p, nu=nu, n_real=nx, barrier=mode)
    return rp._factor_outputs(*outs, nx, nu)


# ----------------------------------------------------------------------------------------------
# Vector passes: affine recursions as Kogge-Stone scans of affine maps
# ----------------------------------------------------------------------------------------------


def _affine_compose(load, end, i, offset, L, reverse):
    """Map i of the scan of the maps v -> Phi_i v + phi_i, i = 0 ... L - 1, after the level at
    ``offset``, towards a boundary element (0, end) at index L (reverse: v_i = Phi_i v_{i+1} +
    phi_i, v_L = end) or at index -1 (forward: v_{i+1} = Phi_i v_i + phi_i, v_0 = end): map i
    composed with the one ``offset`` nearer the boundary (unchanged beyond it); ``load(k)``
    gives map k of the level before.  After the last level every map reaches the boundary, so
    its phi is the recursion's value."""
    if reverse:
        j, boundary = i + offset, L
    else:
        j, boundary = i - offset, -1
    at_boundary = j == boundary
    valid = (j <= L) if reverse else (j >= -1)
    Phi_i, phi_i = load(i)
    Phi_j, phi_j = load(jnp.clip(j, 0, L - 1))
    Phi_j = jnp.where(at_boundary, jnp.zeros_like(Phi_i), Phi_j)
    phi_j = jnp.where(at_boundary, end, phi_j)
    return (jnp.where(valid, rp._mm(Phi_i, Phi_j), Phi_i),
            jnp.where(valid, rp._mv(Phi_i, phi_j) + phi_i, phi_i))


def _affine_value(load, end, m, offset, L, reverse):
    """The recursion's value at map m after the scan's last level, at ``offset`` (0: the level
    before was the last; its phi is read as it is)."""
    _, phi = _affine_compose(load, end, m, jnp.maximum(offset, 1), L, reverse)
    return jnp.where(offset > 0, phi, load(m)[1])


def _affine_level_kernel(Phi_ref, phi_ref, end_ref, offset_ref, Phi_out, phi_out, *, L, reverse):
    """One level of the scan (``_affine_compose``; the offset is an argument: one compiled
    kernel for every level)."""
    i = pl.program_id(0)
    Phi, phi = _affine_compose(lambda k: (Phi_ref[k], phi_ref[k]), end_ref[...], i,
                               offset_ref[0], L, reverse)
    Phi_out[i] = Phi
    phi_out[i] = phi


def _affine_levels(Phi: Array, phi: Array, end: Array, offsets, reverse: bool):
    """The scan's levels at ``offsets`` by one kernel each of L programs (padded maps)."""
    L = phi.shape[0]
    shapes = (jax.ShapeDtypeStruct(Phi.shape, Phi.dtype),
              jax.ShapeDtypeStruct(phi.shape, phi.dtype))
    for offset in offsets:
        Phi, phi = rp._call(_affine_level_kernel, shapes, Phi, phi, end, _offset(offset),
                            grid=(L,), L=L, reverse=reverse)
    return Phi, phi


def _affine_scan(Phi: Array, phi: Array, end: Array, reverse: bool) -> Array:
    """The values of the recursion of ``_affine_compose`` (padded): v_0 ... v_{L-1} (reverse)
    or v_1 ... v_L (forward), by ceil(log2(L + 1)) kernels of L programs."""
    return _affine_levels(Phi, phi, end, _offsets(phi.shape[0]), reverse)[1]


def _pass_operands(M: Array, b: Array):
    """A vector pass's N, sizes (nx, nu, nx_p, nu_p), padded M and b, the shapes of its stage
    maps (Phi (N, nx_p, nx_p), phi (N, nx_p)) and of its values ((N + 1, nx_p), (N, nu_p)), and
    its scan's inner levels (``_inner_levels``)."""
    N = b.shape[0]
    nx, nu, nx_p, nu_p = rp._sizes(rp._array(M))
    M_p = rp._or_pad(M, lambda a: rp._pad_M(a, nx, nx_p, nu_p))
    dt = b.dtype
    maps = (jax.ShapeDtypeStruct((N, nx_p, nx_p), dt), jax.ShapeDtypeStruct((N, nx_p), dt))
    values = (jax.ShapeDtypeStruct((N + 1, nx_p), dt), jax.ShapeDtypeStruct((N, nu_p), dt))
    return (N, (nx, nu, nx_p, nu_p), M_p, rp._pad_axis(b, -1, nx_p), maps, values,
            _inner_levels(N))


def _forward_map(s, M_ref, b_ref, K_ref, k_ref, nx_p):
    """Stage s's closed-loop map x -> (A + B K) x + (B k + b)."""
    A, B = M_ref[s, :, :nx_p], M_ref[s, :, nx_p:]
    return A + rp._mm(B, K_ref[s]), rp._mv(B, k_ref[s]) + b_ref[s]


def _forward_first_kernel(M_ref, b_ref, K_ref, k_ref, x0_ref, Phi_out, phi_out, *, N, nx_p):
    """Program i: the closed-loop maps of stages i and i - 1 (made here), composed: the scan's
    first level (offset 1) towards x_0."""
    i = pl.program_id(0)
    Phi, phi = _affine_compose(lambda s: _forward_map(s, M_ref, b_ref, K_ref, k_ref, nx_p),
                               x0_ref[...], i, 1, N, reverse=False)
    Phi_out[i] = Phi
    phi_out[i] = phi


def _forward_last_kernel(Phi_ref, phi_ref, x0_ref, K_ref, k_ref, offset_ref, x_out, u_out, *, N):
    """Program i: x_i (x_0, or the scan's last level at map i - 1) and u_i = K_i x_i + k_i."""
    i = pl.program_id(0)
    x0 = x0_ref[...]
    value = _affine_value(lambda k: (Phi_ref[k], phi_ref[k]), x0, jnp.maximum(i - 1, 0),
                          offset_ref[0], N, reverse=False)
    x = jnp.where(i == 0, x0, value)
    x_out[i] = x

    @pl.when(i < N)
    def _():
        s = jnp.minimum(i, N - 1)
        u_out[s] = rp._mv(K_ref[s], x) + k_ref[s]


def forward(
    factor: PaddedFactor, vector: PaddedVector, M: Array, b: Array, x0: Array, unroll: int = 1
) -> tuple[Array, Array]:
    """``riccati.forward`` in parallel time: states (N + 1, nx) and inputs (N, nu), by
    ceil(log2(N + 1)) kernels (two when N = 1): the stage maps are made inside the scan's
    first level and the inputs inside its last."""
    del unroll
    N, (nx, nu, nx_p, nu_p), M_p, b_p, maps, values, (middle, last) = _pass_operands(M, b)
    x0_p = rp._or_pad(x0, lambda a: rp._pad_axis(a, -1, nx_p))
    Phi, phi = rp._call(_forward_first_kernel, maps, M_p, b_p, factor.K_pad, vector.k_pad, x0_p,
                        grid=(N,), N=N, nx_p=nx_p)
    Phi, phi = _affine_levels(Phi, phi, x0_p, middle, reverse=False)
    xs, us = rp._call(_forward_last_kernel, values, Phi, phi, x0_p, factor.K_pad, vector.k_pad,
                      _offset(last), grid=(N + 1,), N=N)
    return xs[:, :nx], us[:, :nu]


def _solve_vector_map(s, M_ref, b_ref, P_ref, K_ref, h_ref, nx_p):
    """Stage s's map p -> (A + B K)^T p + (z_x + K^T z_u), z = h + M^T P_{s+1} b."""
    A, B = M_ref[s, :, :nx_p], M_ref[s, :, nx_p:]
    K = K_ref[s]
    Pb = rp._mv(P_ref[s + 1], b_ref[s])
    z_x, z_u = h_ref[s, :nx_p] + rp._mtv(A, Pb), h_ref[s, nx_p:] + rp._mtv(B, Pb)
    return (A + rp._mm(B, K)).T, z_x + rp._mtv(K, z_u)


def _solve_vector_first_kernel(M_ref, b_ref, P_ref, K_ref, h_ref, qN_ref, Phi_out, phi_out, *,
                               N, nx_p):
    """Program i: the maps of stages i and i + 1 (made here), composed: the scan's first level
    (offset 1) towards q_N."""
    i = pl.program_id(0)
    Phi, phi = _affine_compose(
        lambda s: _solve_vector_map(s, M_ref, b_ref, P_ref, K_ref, h_ref, nx_p), qN_ref[...], i,
        1, N, reverse=True)
    Phi_out[i] = Phi
    phi_out[i] = phi


def _solve_vector_last_kernel(Phi_ref, phi_ref, qN_ref, offset_ref, M_ref, b_ref, P_ref, Li_ref,
                              h_ref, p_out, k_out, *, N, nx_p):
    """Program i: p_i (q_N, or the scan's last level at map i) and, from p_{i+1},
    k_i = -Z_uu^{-1} (h_u + B^T (P_{i+1} b + p_{i+1}))."""
    i = pl.program_id(0)
    qN = qN_ref[...]

    def value(m):
        return _affine_value(lambda k: (Phi_ref[k], phi_ref[k]), qN, jnp.minimum(m, N - 1),
                             offset_ref[0], N, reverse=True)

    p_out[i] = jnp.where(i == N, qN, value(i))

    @pl.when(i < N)
    def _():
        s = jnp.minimum(i, N - 1)
        p_next = jnp.where(s == N - 1, qN, value(s + 1))
        Pb = rp._mv(P_ref[s + 1], b_ref[s]) + p_next
        z_u = h_ref[s, nx_p:] + rp._mtv(M_ref[s, :, nx_p:], Pb)
        L_inv = Li_ref[s]
        k_out[s] = -rp._mtv(L_inv, rp._mv(L_inv, z_u))


def solve_vector(
    factor: PaddedFactor, h: Array, q_N: Array, M: Array, b: Array, unroll: int = 1
) -> PaddedVector:
    """``riccati.solve_vector`` in parallel time, by ceil(log2(N + 1)) kernels (two when
    N = 1): the stage maps are made inside the scan's first level and the feed-forward inside
    its last."""
    del unroll
    N, (nx, nu, nx_p, nu_p), M_p, b_p, maps, values, (middle, last) = _pass_operands(M, b)
    qN_p, h_p = rp._pad_axis(q_N, -1, nx_p), rp._pad_z(h, -1, nx, nx_p, nu_p)
    Phi, phi = rp._call(_solve_vector_first_kernel, maps, M_p, b_p, factor.P_pad, factor.K_pad,
                        h_p, qN_p, grid=(N,), N=N, nx_p=nx_p)
    Phi, phi = _affine_levels(Phi, phi, qN_p, middle, reverse=True)
    p, k = rp._call(_solve_vector_last_kernel, values, Phi, phi, qN_p, _offset(last), M_p, b_p,
                    factor.P_pad, factor.L_inv_pad, h_p, grid=(N + 1,), N=N, nx_p=nx_p)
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
