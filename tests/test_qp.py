"""nmpc_jax.qp.solve_qp against the dense references of tests/references/casadi_qp.py.

Accuracy (float64): ||delta||_inf / max(||ref||_inf, 1) <= 1e-8 for x and u, 1e-7 for the
multipliers pi and lam (they are what an interior point recovers least accurately), and the KKT
residuals of the returned point, evaluated stage by stage, <= 1e-8.  float32: 1e-3 relative.
Constructed failures must return exactly the documented status.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax.qp import IPMOptions, solve_qp
from nmpc_jax.qp.types import OCPQP, QPIterate
from nmpc_jax.types import Status
from references import casadi_qp as cq

# Default tolerance (1e-10 relative, on the largest s * lam): the comparisons below hold at the
# issue's 1e-8 with the solver's defaults; only the iteration cap is raised for cold starts.
OPTIONS = IPMOptions(max_iterations=100)
OPTIONS_F32 = IPMOptions(max_iterations=100, tolerance=1e-5)

_solve = jax.jit(solve_qp, static_argnames=("options",))
_solve_batch = jax.jit(jax.vmap(lambda qp: solve_qp(qp, options=OPTIONS)))

# (N, nx, nu, nc); the last is the size of the locomotion QP per stage (12 states, 12 forces,
# 24 contact rows), over a short horizon to keep the dense reference quick.
SIZES = [(1, 2, 1, 2), (5, 4, 2, 4), (10, 6, 3, 5), (8, 12, 12, 24)]
SIZE_IDS = ["N%d-nx%d-nu%d-nc%d" % s for s in SIZES]


def _rel(a, ref) -> float:
    a, ref = np.asarray(a, np.float64), np.asarray(ref, np.float64)
    return float(np.max(np.abs(a - ref)) / max(float(np.max(np.abs(ref))), 1.0))


@functools.lru_cache(maxsize=None)
def _case(size, active, seed=0):
    qp = cq.random_qp(np.random.default_rng(1000 * seed + 17), *size, active=active)
    return qp, cq.solve_qp_dense(qp)


def _modified(qp: OCPQP, **arrays) -> OCPQP:
    return qp._replace(**{k: jnp.asarray(v, qp.A.dtype) for k, v in arrays.items()})


def _stack(qps):
    return jax.tree.map(lambda *a: jnp.stack(a), *qps)


def _index(tree, i):
    return jax.tree.map(lambda a: a[i], tree)


@pytest.mark.parametrize("active", [False, True], ids=["inactive", "active"])
@pytest.mark.parametrize("size", SIZES, ids=SIZE_IDS)
def test_matches_dense_reference(size, active):
    qp, (xs, us, pi, lam) = _case(size, active)
    sol = _solve(qp, options=OPTIONS)
    it = sol.iterate
    assert int(sol.status) == Status.SUCCESS, Status(int(sol.status)).message
    N, nx, nu, nc = size
    assert it.x.shape == (N + 1, nx) and it.u.shape == (N, nu)
    assert it.pi.shape == (N, nx) and it.lam.shape == (N, nc) and it.s.shape == (N, nc)
    assert _rel(it.x, xs) <= 1e-8
    assert _rel(it.u, us) <= 1e-8
    assert _rel(it.pi, pi) <= 1e-7
    assert _rel(it.lam, lam) <= 1e-7
    slack = (np.einsum("kcx,kx->kc", np.asarray(qp.C), np.asarray(it.x)[:-1])
             + np.einsum("kcu,ku->kc", np.asarray(qp.D), np.asarray(it.u)) + np.asarray(qp.d))
    assert _rel(it.s, slack) <= 1e-8
    res = cq.kkt_residuals(qp, it.x, it.u, it.pi, it.lam)
    assert max(res.values()) <= 1e-8, res
    assert 0 < int(sol.stats.iterations) <= OPTIONS.max_iterations


def test_default_tolerance_accuracy():
    """Default options (tolerance 1e-10 on float64): SUCCESS, and x, u within 1e-8 relative."""
    qp, (xs, us, _, _) = _case((8, 12, 12, 24), True)
    sol = jax.jit(solve_qp)(qp)
    assert int(sol.status) == Status.SUCCESS
    assert _rel(sol.iterate.x, xs) <= 1e-8 and _rel(sol.iterate.u, us) <= 1e-8


@pytest.mark.parametrize("size", [(5, 4, 2, 4), (8, 12, 12, 24)], ids=["small", "locomotion"])
def test_warm_start_from_solution(size):
    qp, (xs, us, pi, lam) = _case(size, True)
    cold = _solve(qp, options=OPTIONS)
    warm = _solve(qp, cold.iterate, options=OPTIONS)
    assert int(warm.status) == Status.SUCCESS
    assert _rel(warm.iterate.x, xs) <= 1e-8 and _rel(warm.iterate.u, us) <= 1e-8


@pytest.mark.parametrize("active", [False, True], ids=["inactive", "active"])
def test_float32_close_to_float64_reference(active):
    """float32 data: within 1e-3 relative of the float64 solution (x, u)."""
    size = (8, 12, 12, 24)
    qp, (xs, us, _, _) = _case(size, active)
    qp32 = jax.tree.map(lambda a: a.astype(jnp.float32), qp)
    sol = _solve(qp32, options=OPTIONS_F32)
    assert sol.iterate.u.dtype == jnp.float32
    assert int(sol.status) in (Status.SUCCESS, Status.MAX_ITERATIONS)
    assert _rel(sol.iterate.x, xs) <= 1e-3
    assert _rel(sol.iterate.u, us) <= 1e-3


# ------------------------------------------------------------------------------------------
# Constructed failures
# ------------------------------------------------------------------------------------------


def test_infeasible_bounds():
    """u_0 >= 1 and u_0 <= -1 at stage 2 -> INFEASIBLE."""
    qp, _ = _case((5, 4, 2, 4), False)
    C, D, d = (np.array(a) for a in (qp.C, qp.D, qp.d))
    C[2, 0:2] = 0.0
    D[2, 0:2] = 0.0
    D[2, 0, 0], d[2, 0] = 1.0, -1.0  # u_0 - 1 >= 0
    D[2, 1, 0], d[2, 1] = -1.0, -1.0  # -u_0 - 1 >= 0
    sol = _solve(_modified(qp, C=C, D=D, d=d), options=OPTIONS)
    assert int(sol.status) == Status.INFEASIBLE


@pytest.mark.parametrize("where", ["A", "x0", "q", "D"])
def test_nan_data(where):
    qp, _ = _case((5, 4, 2, 4), True)
    arr = np.array(getattr(qp, where))
    index = {"A": (3, 0, 0), "x0": (0,), "q": (2, 1), "D": (1, 0, 1)}[where]
    arr[index] = np.nan
    sol = _solve(_modified(qp, **{where: arr}), options=OPTIONS)
    assert int(sol.status) == Status.NONFINITE


def test_inf_data():
    qp, _ = _case((5, 4, 2, 4), True)
    b = np.array(qp.b)
    b[1, 2] = np.inf
    sol = _solve(_modified(qp, b=b), options=OPTIONS)
    assert int(sol.status) == Status.NONFINITE


def test_iteration_cap():
    """Two iterations cannot solve a problem with active inequalities -> MAX_ITERATIONS."""
    qp, _ = _case((10, 6, 3, 6), True)
    capped = IPMOptions(max_iterations=2, tolerance=1e-10)
    sol = _solve(qp, options=capped)
    assert int(sol.status) == Status.MAX_ITERATIONS
    assert int(sol.stats.iterations) == 2


def test_indefinite_hessian():
    """R_1 = -1000 I (S_1 = 0), and one band for three inputs, so the Hessian reduced to the
    dynamics and the constraints' null space is indefinite -> NOT_POSITIVE_DEFINITE."""
    qp, _ = _case((5, 4, 3, 2), False)
    R, S = np.array(qp.R), np.array(qp.S)
    R[1] = -1000.0 * np.eye(3)
    S[1] = 0.0
    sol = _solve(_modified(qp, R=R, S=S), options=OPTIONS)
    assert int(sol.status) == Status.NOT_POSITIVE_DEFINITE


# ------------------------------------------------------------------------------------------
# Batches
# ------------------------------------------------------------------------------------------


def _batch_qps():
    return [_case((5, 4, 2, 4), active, seed)[0] for seed, active in
            ((0, True), (1, False), (2, True))]


def test_vmap_equals_loop():
    """Same statuses and iteration counts; iterates equal to 1e-10 (batched kernels may sum in
    another order, and near-active rows amplify that round-off)."""
    qps = _batch_qps()
    batch = _solve_batch(_stack(qps))
    for i, qp in enumerate(qps):
        one = _solve(qp, options=OPTIONS)
        assert int(batch.status[i]) == int(one.status) == Status.SUCCESS
        assert int(batch.stats.iterations[i]) == int(one.stats.iterations)
        for name in QPIterate._fields:
            got, ref = getattr(batch.iterate, name)[i], getattr(one.iterate, name)
            assert _rel(got, ref) <= 1e-10, name


def test_nan_in_batch_is_isolated():
    """One QP with NaN data: NONFINITE for it, the others identical (to 1e-12) to a batch
    without it."""
    good = _batch_qps()
    A = np.array(good[1].A)
    A[3, 0, 0] = np.nan
    bad = _modified(good[1], A=A)
    with_bad = _solve_batch(_stack([good[0], bad, good[2]]))
    without = _solve_batch(_stack([good[0], good[2]]))
    assert [int(s) for s in with_bad.status] == [Status.SUCCESS, Status.NONFINITE, Status.SUCCESS]
    for i_with, i_without in ((0, 0), (2, 1)):
        a, b = _index(with_bad, i_with), _index(without, i_without)
        assert int(a.stats.iterations) == int(b.stats.iterations)
        for name in QPIterate._fields:
            assert _rel(getattr(a.iterate, name), getattr(b.iterate, name)) <= 1e-12, name


def test_unconstrained_qp_and_riccati_match_dense_kkt():
    """nc = 0: the IPM reduces to one Riccati solve; both it and ``riccati.solve_lq`` equal the
    dense KKT solution of the equality-constrained problem."""
    from nmpc_jax.qp import riccati

    qp, _ = _case((6, 5, 3, 4), False)
    qp = qp._replace(C=qp.C[:, :0], D=qp.D[:, :0], d=qp.d[:, :0])
    xs, us, pi, _ = cq.solve_eq_qp_dense(qp)
    sol = _solve(qp, options=OPTIONS)
    assert int(sol.status) == Status.SUCCESS
    assert _rel(sol.iterate.x, xs) <= 1e-10 and _rel(sol.iterate.u, us) <= 1e-10
    assert _rel(sol.iterate.pi, pi) <= 1e-9
    rx, ru, rpi, _ = riccati.solve_lq(qp.Q, qp.S, qp.R, qp.q, qp.r, qp.A, qp.B, qp.b, qp.x0)
    assert _rel(rx, xs) <= 1e-10 and _rel(ru, us) <= 1e-10 and _rel(rpi, pi) <= 1e-9


INPUT_ONLY = IPMOptions(max_iterations=100, state_constraints=False)


@pytest.mark.parametrize("size", SIZES[2:], ids=SIZE_IDS[2:])
def test_input_only_newton_matrix(size):
    """``state_constraints=False`` forms the barrier term on the input block only: on a QP whose
    rows act on the inputs alone (C = 0) it is the same method (same iterates to round-off); with
    C != 0 its Newton steps are inexact but residuals are exact, so a SUCCESS is still a solution
    of the QP (checked against the dense reference) and never a wrong answer."""
    qp, _ = _case(size, True)
    input_only = _modified(qp, C=np.zeros(qp.C.shape))
    ref = cq.solve_qp_dense(input_only)
    full, fast = _solve(input_only, options=OPTIONS), _solve(input_only, options=INPUT_ONLY)
    assert int(full.status) == int(fast.status) == Status.SUCCESS
    assert int(full.stats.iterations) == int(fast.stats.iterations)
    assert _rel(fast.iterate.u, full.iterate.u) <= 1e-12
    assert _rel(fast.iterate.u, ref[1]) <= 1e-8
    sol = _solve(qp, options=INPUT_ONLY)
    xs, us = cq.solve_qp_dense(qp)[:2]
    if int(sol.status) == Status.SUCCESS:
        assert _rel(sol.iterate.x, xs) <= 1e-7 and _rel(sol.iterate.u, us) <= 1e-7
    else:
        assert int(sol.status) == Status.MAX_ITERATIONS


@pytest.mark.parametrize("max_iterations,ks", [
    (100, (0, 2)), (1, (0, 2)), pytest.param(100, (0, 7), marks=pytest.mark.slow)],
    ids=["converged", "capped-at-1", "converged-7"])
def test_speculative_iterations_change_nothing(max_iterations, ks):
    """Iterations before the loop's first test are masked once the solve stops: XLA's IPM gives
    the same statuses, iteration counts, residuals and iterates with 0 and k of them, alone and
    in a batch whose problems stop at different iterations and in different states (NaN data:
    NONFINITE at the start, inside the k).  The batch's problems take 6, 7 and 10 iterations:
    with k = 7 (slow) some stop inside those 7 and some go on in the loop; with a cap of 1 the
    cap stops them all inside."""
    qps = _batch_qps()
    A = np.array(qps[1].A)
    A[3, 0, 0] = np.nan
    qps = [*qps, _modified(qps[1], A=A)]
    batch = _stack(qps)
    runs = {}
    for k in ks:
        options = IPMOptions(max_iterations=max_iterations, kernel="xla",
                             speculative_iterations=k)
        runs[k] = jax.jit(jax.vmap(lambda qp, o=options: solve_qp(qp, options=o)))(batch)
    base = runs[0]
    counts = [int(i) for i in base.stats.iterations]
    assert int(base.status[-1]) == Status.NONFINITE
    if max_iterations > 1:
        assert min(counts[:3]) < 7 < max(counts[:3])
    for k in ks[1:]:
        np.testing.assert_array_equal(np.asarray(runs[k].status), np.asarray(base.status))
        np.testing.assert_array_equal(np.asarray(runs[k].stats.iterations), counts)
        for a, b in zip(jax.tree.leaves((runs[k].iterate, runs[k].stats)),
                        jax.tree.leaves((base.iterate, base.stats))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-13)
    if max_iterations > 1:
        one = _solve(qps[0], options=IPMOptions(max_iterations=max_iterations, kernel="xla",
                                                speculative_iterations=2))
        assert int(one.stats.iterations) == counts[0]


def test_speculative_iterations_must_be_nonnegative():
    with pytest.raises(ValueError, match="speculative_iterations"):
        IPMOptions(speculative_iterations=-1)
