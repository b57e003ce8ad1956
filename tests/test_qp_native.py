"""The native CPU kernel of the IPM (``qp.native``, ``IPMOptions(kernel="native")``) against XLA's
implementation of the same algorithm (``kernel="xla"``) and the dense references of
tests/references/casadi_qp.py.

float64: the same status and iteration count as XLA's IPM, iterates (x, u, pi, lam, s) within
1e-9 relative (measured: at most 4e-13 on these QPs), and the accuracies of tests/test_qp.py
against the dense reference.  float32: the same status, iterates within 1e-3 relative, iteration
counts within one (measured over 320 random QPs of test_qp's sizes, tolerance 1e-5: 313 equal,
6 off by one; one QP, (N, nx, nu, nc) = (1, 2, 1, 2), active, seed 39, stopped at 7 (XLA) and
15 (native) iterations at the same solution: its float32 stationarity residual, with
multipliers ~4e3, is round-off of the size of the tolerance, which one order of summation meets
and the other does not until later).  Constructed failures, batches (one failing robot never
changes another's result) and derivatives (``qp.implicit`` at either kernel's solution) agree
too.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax.qp import IPMOptions, ipm, native, solve_qp
from nmpc_jax.qp.types import OCPQP, QPIterate
from nmpc_jax.types import Status
from references import casadi_qp as cq

_HAS_COMPILER = bool(os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++"))
needs_native = pytest.mark.skipif(
    not _HAS_COMPILER or os.environ.get("NMPC_JAX_NATIVE", "1") == "0",
    reason="the native QP kernel needs a C++ compiler (and NMPC_JAX_NATIVE != 0)")

OPTIONS = {k: IPMOptions(max_iterations=100, kernel=k) for k in ("xla", "native")}
OPTIONS_F32 = {k: IPMOptions(max_iterations=100, tolerance=1e-5, kernel=k)
               for k in ("xla", "native")}
# state_constraints=False, capped at 20 iterations: with C = 0 (RTI-like rows) it converges in
# about 10; with C != 0 it does not converge on the locomotion QP (inexact steps), and native and
# XLA then differ by round-off amplified ~10x every 8 iterations (measured: 2e-12 relative after
# 20, 1.5e-8 after 50, 3e-4 after 80 iterations).
INPUT_ONLY = {k: IPMOptions(max_iterations=20, state_constraints=False, kernel=k)
              for k in ("xla", "native")}
CAPPED = {k: IPMOptions(max_iterations=2, tolerance=1e-10, kernel=k) for k in ("xla", "native")}

_solve = jax.jit(solve_qp, static_argnames=("options",))
_solve_batch = jax.jit(jax.vmap(lambda qp: solve_qp(qp, options=OPTIONS["native"])))

# test_qp.py's sizes (N, nx, nu, nc); the last is the locomotion QP's stage size.
SIZES = [(1, 2, 1, 2), (5, 4, 2, 4), (10, 6, 3, 5), (8, 12, 12, 24)]
SIZE_IDS = ["N%d-nx%d-nu%d-nc%d" % s for s in SIZES]
SMALL, LOCOMOTION = (5, 4, 2, 4), (8, 12, 12, 24)


def _rel(a, ref) -> float:
    a, ref = np.asarray(a, np.float64), np.asarray(ref, np.float64)
    if not a.size:
        return 0.0
    return float(np.max(np.abs(a - ref)) / max(float(np.max(np.abs(ref))), 1.0))


@functools.lru_cache(maxsize=None)
def _qp(size, active, seed=0):
    return cq.random_qp(np.random.default_rng(1000 * seed + 17), *size, active=active)


@functools.lru_cache(maxsize=None)
def _case(size, active, seed=0):
    qp = _qp(size, active, seed)
    return qp, cq.solve_qp_dense(qp)


def _modified(qp: OCPQP, **arrays) -> OCPQP:
    return qp._replace(**{k: jnp.asarray(v, qp.A.dtype) for k, v in arrays.items()})


def _stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def _index(tree, i):
    return jax.tree.map(lambda a: a[i], tree)


def _both(qp, options, warm_start=None):
    """(xla, native) solutions of ``qp`` with ``options`` (a dict by kernel)."""
    return tuple(_solve(qp, warm_start, options=options[k]) for k in ("xla", "native"))


def _assert_same(xla, nat, qp, rtol=1e-9, residual_atol=1e-10):
    """Same status and iteration count, iterates within ``rtol`` relative, and the same
    statistics (primal and dual residuals to ``residual_atol`` times the QP's primal and dual
    scales, the scales of the IPM's own convergence test, as they are round-off at a converged
    point and round-off grows with the data; complementarity, which is not, to 1e-6
    relative)."""
    scales = dict(zip(("primal_residual", "dual_residual"), map(float, ipm._scales(qp))))
    assert int(nat.status) == int(xla.status), (Status(int(nat.status)), Status(int(xla.status)))
    assert int(nat.stats.iterations) == int(xla.stats.iterations)
    for name in QPIterate._fields:
        a, b = getattr(nat.iterate, name), getattr(xla.iterate, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert _rel(a, b) <= rtol, (name, _rel(a, b))
    for name in ("primal_residual", "dual_residual"):
        a, b = float(getattr(nat.stats, name)), float(getattr(xla.stats, name))
        assert abs(a - b) <= residual_atol * scales[name] + 1e-6 * abs(b), (name, a, b)
    a, b = float(nat.stats.complementarity), float(xla.stats.complementarity)
    assert abs(a - b) <= 1e-6 * abs(b), ("complementarity", a, b)


def _assert_matches_reference(qp, sol, ref):
    """test_qp.py's accuracies against the dense reference (float64)."""
    xs, us, pi, lam = ref
    it = sol.iterate
    assert int(sol.status) == Status.SUCCESS, Status(int(sol.status)).message
    assert _rel(it.x, xs) <= 1e-8 and _rel(it.u, us) <= 1e-8
    assert _rel(it.pi, pi) <= 1e-7 and _rel(it.lam, lam) <= 1e-7
    slack = (np.einsum("kcx,kx->kc", np.asarray(qp.C), np.asarray(it.x)[:-1])
             + np.einsum("kcu,ku->kc", np.asarray(qp.D), np.asarray(it.u)) + np.asarray(qp.d))
    assert _rel(it.s, slack) <= 1e-8
    res = cq.kkt_residuals(qp, it.x, it.u, it.pi, it.lam)
    assert max(res.values()) <= 1e-8, res


# ------------------------------------------------------------------------------------------
# float64: native == XLA (to round-off) == dense reference
# ------------------------------------------------------------------------------------------


@needs_native
def test_native_kernel_available():
    assert native.available(), native.unavailable_reason()


@needs_native
@pytest.mark.parametrize("active", [False, True], ids=["inactive", "active"])
@pytest.mark.parametrize("size", SIZES, ids=SIZE_IDS)
def test_matches_xla_and_dense_reference(size, active):
    qp, ref = _case(size, active)
    assert np.any(np.asarray(qp.C) != 0)  # rows on states and inputs
    xla, nat = _both(qp, OPTIONS)
    _assert_same(xla, nat, qp)
    _assert_matches_reference(qp, nat, ref)
    assert 0 < int(nat.stats.iterations) < OPTIONS["native"].max_iterations
    if active:
        assert float(np.max(np.asarray(nat.iterate.lam))) > 1e-2


@needs_native
def test_unconstrained_qp():
    """nc = 0: one Riccati solve; native == XLA == the dense KKT solution."""
    qp = _qp((6, 5, 3, 4), False)
    qp = qp._replace(C=qp.C[:, :0], D=qp.D[:, :0], d=qp.d[:, :0])
    xs, us, pi, _ = cq.solve_eq_qp_dense(qp)
    xla, nat = _both(qp, OPTIONS)
    _assert_same(xla, nat, qp)
    assert int(nat.status) == Status.SUCCESS
    assert nat.iterate.lam.shape == (6, 0) and nat.iterate.s.shape == (6, 0)
    assert _rel(nat.iterate.x, xs) <= 1e-10 and _rel(nat.iterate.u, us) <= 1e-10
    assert _rel(nat.iterate.pi, pi) <= 1e-9


@functools.lru_cache(maxsize=None)
def _state_constrained_case():
    """(10, 6, 3, 5) with its last row replaced by a pure state bound, x_k[0] <= x*_k[0] - 0.3
    (k >= 1; x* the solution of the original QP), so the active rows include rows with D = 0."""
    qp, (xs, _, _, _) = _case((10, 6, 3, 5), True)
    C, D, d = (np.array(a) for a in (qp.C, qp.D, qp.d))
    C[:, -1], D[:, -1] = 0.0, 0.0
    C[:, -1, 0] = -1.0
    d[:, -1] = xs[:-1, 0] - 0.3
    d[0, -1] = abs(xs[0, 0]) + 10.0  # x_0 is fixed: the row is loose at stage 0
    qp = _modified(qp, C=C, D=D, d=d)
    return qp, cq.solve_qp_dense(qp)


@needs_native
def test_state_constraints():
    qp, ref = _state_constrained_case()
    xla, nat = _both(qp, OPTIONS)
    _assert_same(xla, nat, qp)
    _assert_matches_reference(qp, nat, ref)
    # The pure state rows are active (lam > 0) at most stages.
    assert np.sum(np.asarray(nat.iterate.lam)[1:, -1] > 1e-3) >= 5


@needs_native
def test_input_only_newton_matrix():
    """RTI-like rows (C = 0) under ``state_constraints=False``: native == XLA == the dense
    reference; with C != 0 (inexact Newton steps under that option) native and XLA still take
    the same steps (over 20 iterations: this QP then never converges, see INPUT_ONLY)."""
    qp, _ = _case(LOCOMOTION, True)
    input_only = _modified(qp, C=np.zeros(qp.C.shape))
    xla, nat = _both(input_only, INPUT_ONLY)
    _assert_same(xla, nat, input_only)
    _assert_matches_reference(input_only, nat, cq.solve_qp_dense(input_only))
    # Same iterates as the full Newton matrix (C = 0: the same method).
    full = _solve(input_only, options=OPTIONS["native"])
    assert int(full.stats.iterations) == int(nat.stats.iterations)
    assert _rel(full.iterate.u, nat.iterate.u) <= 1e-12
    xla, nat = _both(qp, INPUT_ONLY)
    _assert_same(xla, nat, qp)
    assert int(nat.status) == Status.MAX_ITERATIONS and int(nat.stats.iterations) == 20


def _block_rows_qp(state_terms: bool) -> OCPQP:
    """The locomotion stage size with constraint rows that act on few columns, as the friction
    pyramids do (each band on the 3 inputs of its "foot"): the native kernel's barrier term then
    takes the rank-1 updates of the nonzero columns only.  Stage 3 keeps dense rows (the product
    path), one row of stage 1 is all zero, and with ``state_terms`` stages 2 and 6 add state
    columns to their rows (rows whose nonzero columns span x and u)."""
    N, nx, nu, nc = LOCOMOTION
    n_band = nc // 2
    mask_u = np.zeros((N, n_band, nu))
    for j in range(n_band):
        foot = j // 3
        mask_u[:, j, 3 * foot:3 * foot + 3] = 1.0
    mask_u[3] = 1.0
    mask_x = np.zeros((N, n_band, nx))
    if state_terms:
        mask_x[2, :, 8:] = 1.0
        mask_x[6, ::2, :3] = 1.0
    qp = cq.random_qp(np.random.default_rng(23), N, nx, nu, nc, active=True,
                      masks=(mask_x, mask_u))
    C, D, d = (np.array(a) for a in (qp.C, qp.D, qp.d))
    C[1, 0], D[1, 0], d[1, 0] = 0.0, 0.0, 1.0
    return _modified(qp, C=C, D=D, d=d)


@needs_native
@pytest.mark.parametrize("state_terms", [False, True], ids=["input-rows", "state-and-input-rows"])
def test_sparse_constraint_rows(state_terms):
    """Rows with few nonzero columns (and an all-zero row): native == XLA == the dense
    reference, with the full Newton matrix and, where C = 0, with ``state_constraints=False``."""
    qp = _block_rows_qp(state_terms)
    assert (np.count_nonzero(np.asarray(qp.D)[0], axis=1) <= 3).all()
    ref = cq.solve_qp_dense(qp)
    xla, nat = _both(qp, OPTIONS)
    _assert_same(xla, nat, qp)
    _assert_matches_reference(qp, nat, ref)
    assert np.sum(np.asarray(nat.iterate.lam) > 1e-3) >= 3
    if not state_terms:
        xla, nat = _both(qp, INPUT_ONLY)
        _assert_same(xla, nat, qp)
        _assert_matches_reference(qp, nat, ref)


@needs_native
def test_long_horizon():
    """N = 50 at the locomotion stage size; the reference is the dense KKT solve on the active
    set the native kernel found (checked to be a KKT point: lam >= 0 on it, slack >= 0 off it,
    so the unique solution of this strictly convex QP; qpOASES takes over a minute here)."""
    qp = _qp((50, 12, 12, 24), True)
    xla, nat = _both(qp, OPTIONS)
    _assert_same(xla, nat, qp)
    assert int(nat.status) == Status.SUCCESS
    lam = np.asarray(nat.iterate.lam)
    active = lam > 1e-6 * lam.max()
    assert 50 <= active.sum() < active.size
    xs, us, pi, lam_ref = cq.solve_eq_qp_dense(qp, active)
    assert lam_ref[active].min() > 0.0
    slack = (np.einsum("kcx,kx->kc", np.asarray(qp.C), xs[:-1])
             + np.einsum("kcu,ku->kc", np.asarray(qp.D), us) + np.asarray(qp.d))
    assert slack[~active].min() > 0.0
    assert _rel(nat.iterate.x, xs) <= 1e-8 and _rel(nat.iterate.u, us) <= 1e-8
    assert _rel(nat.iterate.pi, pi) <= 1e-7 and _rel(nat.iterate.lam, lam_ref) <= 1e-7


def _perturbed_qp_start(qp, rng):
    """The solution of the QP with perturbed linear terms."""
    other = _modified(qp, q=np.asarray(qp.q) + 0.1 * rng.normal(size=qp.q.shape),
                      r=np.asarray(qp.r) + 0.1 * rng.normal(size=qp.r.shape))
    sol = _solve(other, options=OPTIONS["xla"])
    assert int(sol.status) == Status.SUCCESS
    return sol.iterate


def _perturbed_iterate_start(qp, rng):
    """The solution perturbed, some multipliers and slacks below zero (raised to the floor)."""
    it = _solve(qp, options=OPTIONS["xla"]).iterate
    noisy = {name: np.asarray(getattr(it, name)) + 0.05 * rng.normal(size=getattr(it, name).shape)
             for name in ("x", "u", "pi", "s")}
    noisy["lam"] = np.asarray(it.lam) * (1.0 + rng.normal(size=it.lam.shape))
    start = QPIterate(**{k: jnp.asarray(v) for k, v in noisy.items()})
    assert np.any(np.asarray(start.lam) < 0) and np.any(np.asarray(start.s) < 0)
    return start


@needs_native
@pytest.mark.parametrize("start", [_perturbed_qp_start, _perturbed_iterate_start],
                         ids=["perturbed-qp", "perturbed-iterate"])
def test_warm_start(start):
    qp, ref = _case(LOCOMOTION, True)
    warm = start(qp, np.random.default_rng(3))
    xla, nat = _both(qp, OPTIONS, warm)
    _assert_same(xla, nat, qp)
    _assert_matches_reference(qp, nat, ref)
    cold = _solve(qp, options=OPTIONS["native"])
    assert int(nat.stats.iterations) != int(cold.stats.iterations) or not np.array_equal(
        nat.iterate.lam, cold.iterate.lam)  # the warm start was used


# ------------------------------------------------------------------------------------------
# float32
# ------------------------------------------------------------------------------------------


@needs_native
@pytest.mark.parametrize("case", [(SMALL, True), (LOCOMOTION, False), (LOCOMOTION, True)],
                         ids=["small-active", "locomotion-inactive", "locomotion-active"])
def test_float32(case):
    """Same status, iterates within 1e-3 relative, iteration counts within one (measured: 9 XLA
    and 8 native iterations on the first case, equal on the others)."""
    size, active = case
    qp, (xs, us, _, _) = _case(size, active)
    qp32 = jax.tree.map(lambda a: a.astype(jnp.float32), qp)
    xla, nat = _both(qp32, OPTIONS_F32)
    assert nat.iterate.u.dtype == jnp.float32 and nat.stats.primal_residual.dtype == jnp.float32
    assert int(nat.status) == int(xla.status) == Status.SUCCESS
    assert abs(int(nat.stats.iterations) - int(xla.stats.iterations)) <= 1
    for name in QPIterate._fields:
        assert _rel(getattr(nat.iterate, name), getattr(xla.iterate, name)) <= 1e-3, name
    assert _rel(nat.iterate.x, xs) <= 1e-3 and _rel(nat.iterate.u, us) <= 1e-3


# ------------------------------------------------------------------------------------------
# Constructed failures (test_qp.py's cases): the same status and returned iterate as XLA's
# ------------------------------------------------------------------------------------------


def _infeasible():
    """u_0 >= 1 and u_0 <= -1 at stage 2."""
    qp = _qp(SMALL, False)
    C, D, d = (np.array(a) for a in (qp.C, qp.D, qp.d))
    C[2, 0:2] = 0.0
    D[2, 0:2] = 0.0
    D[2, 0, 0], d[2, 0] = 1.0, -1.0
    D[2, 1, 0], d[2, 1] = -1.0, -1.0
    return _modified(qp, C=C, D=D, d=d), None, OPTIONS, Status.INFEASIBLE


def _bad_data(where, value):
    def make():
        qp = _qp(SMALL, True)
        arr = np.array(getattr(qp, where))
        arr[{"A": (3, 0, 0), "x0": (0,), "q": (2, 1), "D": (1, 0, 1), "b": (1, 2)}[where]] = value
        return _modified(qp, **{where: arr}), None, OPTIONS, Status.NONFINITE
    return make


def _nan_warm_start():
    qp = _qp(LOCOMOTION, True)
    it = _solve(qp, options=OPTIONS["xla"]).iterate
    return qp, it._replace(lam=it.lam.at[3, 5].set(jnp.nan)), OPTIONS, Status.NONFINITE


def _indefinite():
    """R_1 = -1000 I (S_1 = 0), one band for three inputs: NOT_POSITIVE_DEFINITE."""
    qp = _qp((5, 4, 3, 2), False)
    R, S = np.array(qp.R), np.array(qp.S)
    R[1] = -1000.0 * np.eye(3)
    S[1] = 0.0
    return _modified(qp, R=R, S=S), None, OPTIONS, Status.NOT_POSITIVE_DEFINITE


def _iteration_cap():
    return _qp((10, 6, 3, 5), True), None, CAPPED, Status.MAX_ITERATIONS


FAILURES = {
    "infeasible": _infeasible,
    "nan-A": _bad_data("A", np.nan), "nan-x0": _bad_data("x0", np.nan),
    "nan-q": _bad_data("q", np.nan), "nan-D": _bad_data("D", np.nan),
    "inf-b": _bad_data("b", np.inf), "nan-warm-start": _nan_warm_start,
    "indefinite": _indefinite, "iteration-cap": _iteration_cap,
}


@needs_native
@pytest.mark.parametrize("name", list(FAILURES))
def test_failures_match_xla(name):
    """The documented status from both kernels, the same iteration count, and the same returned
    iterate: finite (the last finite iterate, the zero start for bad data, pi included) and equal
    to round-off."""
    qp, warm, options, expected = FAILURES[name]()
    xla, nat = _both(qp, options, warm)
    assert int(xla.status) == int(nat.status) == expected
    assert int(nat.stats.iterations) == int(xla.stats.iterations)
    if expected == Status.MAX_ITERATIONS:
        assert int(nat.stats.iterations) == options["native"].max_iterations
    if expected == Status.INFEASIBLE:
        assert int(nat.stats.iterations) > 0
    for field in QPIterate._fields:
        a, b = np.asarray(getattr(nat.iterate, field)), np.asarray(getattr(xla.iterate, field))
        assert np.isfinite(a).all() and np.isfinite(b).all(), field
        assert _rel(a, b) <= 1e-9, field
    if expected != Status.NONFINITE:
        _assert_same(xla, nat, qp)


# ------------------------------------------------------------------------------------------
# Batches: the kernel shares the vmapped axis out over XLA's CPU threads, each robot on its own
# ------------------------------------------------------------------------------------------


def _batch_qps():
    return [_qp(SMALL, active, seed) for seed, active in ((0, True), (1, False), (2, True),
                                                           (3, True))]


def _assert_bitwise_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@needs_native
def test_vmap_equals_single_solves():
    qps = _batch_qps()
    batch = _solve_batch(_stack(qps))
    assert batch.iterate.u.shape == (4, 5, 2) and batch.status.shape == (4,)
    for i, qp in enumerate(qps):
        one = _solve(qp, options=OPTIONS["native"])
        assert int(one.status) == Status.SUCCESS
        _assert_bitwise_equal(_index(batch, i), one)
        _assert_same(_solve(qp, options=OPTIONS["xla"]), _index(batch, i), qp)


@needs_native
def test_vmap_over_initial_state_only():
    """A batch axis on x0 alone (the QP data broadcast to the batch by the kernel's
    vmap_method)."""
    qp = _qp(SMALL, True)
    x0s = np.asarray(qp.x0) + 0.3 * np.random.default_rng(4).normal(size=(3, qp.x0.shape[0]))
    batch = jax.jit(jax.vmap(lambda x0: solve_qp(qp._replace(x0=x0),
                                                 options=OPTIONS["native"])))(jnp.asarray(x0s))
    for i, x0 in enumerate(x0s):
        one = _solve(qp._replace(x0=jnp.asarray(x0)), options=OPTIONS["native"])
        assert int(one.status) == Status.SUCCESS
        _assert_bitwise_equal(_index(batch, i), one)
    assert _rel(batch.iterate.u[0], batch.iterate.u[1]) > 1e-3


@needs_native
def test_failing_robot_is_isolated():
    """One robot with NaN data and one infeasible in the batch: their documented statuses, and
    every robot's result bit-identical to solving it alone."""
    good = _batch_qps()
    A = np.array(good[1].A)
    A[3, 0, 0] = np.nan
    nan_qp = _modified(good[1], A=A)
    infeasible = _infeasible()[0]
    qps = [good[0], nan_qp, good[2], infeasible]
    batch = _solve_batch(_stack(qps))
    assert [int(s) for s in batch.status] == [Status.SUCCESS, Status.NONFINITE, Status.SUCCESS,
                                             Status.INFEASIBLE]
    for i, qp in enumerate(qps):
        _assert_bitwise_equal(_index(batch, i), _solve(qp, options=OPTIONS["native"]))
    # The good robots are also unchanged by swapping the failing ones for good QPs.
    clean = _solve_batch(_stack(good))
    for i in (0, 2):
        _assert_bitwise_equal(_index(batch, i), _index(clean, i))


@needs_native
def test_batch_over_threads_equals_single_solves():
    """A batch larger than XLA's CPU thread pool at the locomotion size (the kernel shares the
    robots out over the pool's threads, in no fixed order): each robot bit-identical to solving
    it alone, a NaN robot among them included."""
    qps = [_qp(LOCOMOTION, seed % 3 != 1, seed) for seed in range(11)]
    A = np.array(qps[5].A)
    A[2, 1, 1] = np.nan
    qps[5] = _modified(qps[5], A=A)
    batch = _solve_batch(_stack(qps))
    assert int(batch.status[5]) == Status.NONFINITE
    assert sum(int(s) == Status.SUCCESS for s in batch.status) == 10
    for i, qp in enumerate(qps):
        _assert_bitwise_equal(_index(batch, i), _solve(qp, options=OPTIONS["native"]))


# ------------------------------------------------------------------------------------------
# Derivatives: qp.implicit at the returned point, for either kernel
# ------------------------------------------------------------------------------------------


def _loss(q, b, d, qp, weights, options):
    sol = solve_qp(qp._replace(q=q, b=b, d=d), options=options)
    return jnp.sum(sol.iterate.u * weights[0]) + jnp.sum(sol.iterate.x[1:] * weights[1])


_grad = jax.jit(jax.grad(_loss, argnums=(0, 1, 2)), static_argnames=("options",))


@needs_native
def test_gradients_match_xla():
    qp = _qp(SMALL, True)
    rng = np.random.default_rng(5)
    weights = (jnp.asarray(rng.normal(size=qp.r.shape)), jnp.asarray(rng.normal(size=qp.b.shape)))
    grads = {k: _grad(qp.q, qp.b, qp.d, qp, weights, options=OPTIONS[k]) for k in OPTIONS}
    for name, nat, xla in zip("qbd", grads["native"], grads["xla"]):
        assert float(jnp.max(jnp.abs(xla))) > 1e-2, name
        assert _rel(nat, xla) <= 1e-9, (name, _rel(nat, xla))


# ------------------------------------------------------------------------------------------
# Options and kernel selection
# ------------------------------------------------------------------------------------------


def test_invalid_kernel_options():
    with pytest.raises(ValueError, match="kernel"):
        IPMOptions(kernel="bogus")
    with pytest.raises(ValueError, match="parallel"):
        IPMOptions(kernel="native", riccati="parallel")
    with pytest.raises(ValueError, match="kernel"):
        dataclasses.replace(OPTIONS["xla"], kernel="gpu")
    IPMOptions(kernel="auto", riccati="parallel")  # auto picks XLA's there


@needs_native
def test_kernel_selection_in_lowered_program():
    """The program's custom call: "auto" is the native kernel with the sequential recursion and
    XLA's IPM with the parallel one."""
    qp = _qp(SMALL, True)

    def text(options, data=qp):
        return _solve.lower(data, options=options).as_text()

    assert "nmpc_ocp_ipm_f64" in text(IPMOptions(kernel="auto"))
    assert "nmpc_ocp_ipm_f64" in text(IPMOptions(kernel="native"))
    assert "nmpc_ocp_ipm" not in text(IPMOptions(kernel="auto", riccati="parallel"))
    assert "nmpc_ocp_ipm" not in text(IPMOptions(kernel="xla"))
    qp32 = jax.tree.map(lambda a: a.astype(jnp.float32), qp)
    assert "nmpc_ocp_ipm_f32" in text(IPMOptions(kernel="native"), qp32)


_DISABLED_SCRIPT = """
import warnings
import jax
import numpy as np
jax.config.update("jax_enable_x64", True)
from nmpc_jax.qp import IPMOptions, solve_qp
from nmpc_jax.qp.types import OCPQP
I = np.eye
qp = OCPQP(Q=np.stack([I(2)] * 4), S=np.zeros((3, 1, 2)), R=np.stack([I(1)] * 3),
           q=np.ones((4, 2)), r=np.zeros((3, 1)), A=np.stack([I(2)] * 3), B=np.ones((3, 2, 1)),
           b=np.zeros((3, 2)), C=np.zeros((3, 2, 2)), D=np.tile([[1.0], [-1.0]], (3, 1, 1)),
           d=np.ones((3, 2)), x0=np.array([1.0, -1.0]))
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    sol = jax.jit(solve_qp, static_argnames="options")(qp, options=IPMOptions(kernel="auto"))
print("STATUS", int(sol.status))
for w in caught:
    print("WARNING", w.category.__name__, str(w.message).replace(chr(10), " "))
try:
    solve_qp(qp, options=IPMOptions(kernel="native"))
    print("NATIVE RAN")
except ValueError as err:
    print("RAISED", str(err).replace(chr(10), " "))
"""


def test_disabled_native_kernel_falls_back():
    """NMPC_JAX_NATIVE=0: "auto" solves with XLA's IPM after one RuntimeWarning, "native"
    raises a ValueError that names the switch."""
    env = dict(os.environ, NMPC_JAX_NATIVE="0", JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", _DISABLED_SCRIPT], env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.splitlines()
    assert "STATUS %d" % Status.SUCCESS in lines, done.stdout
    warns = [line for line in lines if line.startswith("WARNING")]
    assert len(warns) == 1 and warns[0].startswith("WARNING RuntimeWarning"), done.stdout
    assert "native" in warns[0] and "NMPC_JAX_NATIVE=0" in warns[0], warns
    raised = [line for line in lines if line.startswith("RAISED")]
    assert len(raised) == 1 and "NMPC_JAX_NATIVE" in raised[0], done.stdout
