"""Implicit derivatives of the QP solvers and of the RTI (nmpc_jax.qp.implicit), float64.

References, none of them produced by the code under test:
  * central finite differences of a scalar loss of the solution, solved to tolerance 1e-13
    (relative error <= 1e-4 on every field of the OCP QP, the dense QP and the RTI inputs);
  * the derivative of the dense KKT system on the active set found by qpOASES
    (tests/references/casadi_qp.py), solved with numpy;
  * forward mode against reverse mode (<jvp(V), W> = <V, vjp(W)>), vmap against a loop.
The random QPs have active constraints (``random_qp(..., active=True)``).
"""

from __future__ import annotations

import functools
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import problems
from nmpc_jax import rti
from nmpc_jax.qp import IPMOptions, solve_qp
from nmpc_jax.qp.dense import DenseIPMOptions, DenseQP, solve_dense_qp
from nmpc_jax.qp.types import OCPQP, QPIterate
from nmpc_jax.types import Status
from references import casadi_qp as cq

TIGHT = IPMOptions(max_iterations=100, tolerance=1e-13)
EPS = 1e-6
# The size of the locomotion QP per stage (12 states, 12 forces, 24 rows) over 8 stages; every
# QP test uses it, so one compiled program serves them all.
SIZE = (8, 12, 12, 24)


def _cold(qp: OCPQP) -> QPIterate:
    """A warm start equal to the solver's cold start (zeros, s = lambda = 1)."""
    n, nx = qp.b.shape
    zeros = jnp.zeros_like
    return QPIterate(x=jnp.zeros((n + 1, nx)), u=zeros(qp.r), pi=zeros(qp.b),
                     lam=jnp.ones_like(qp.d), s=jnp.ones_like(qp.d))


def _solution_loss(qp: OCPQP, warm_start: QPIterate, weights):
    """A nonlinear scalar of the whole primal-dual solution, and the solution."""
    sol = solve_qp(qp, warm_start, TIGHT)
    it = sol.iterate
    cx, cu, cpi, clam = weights
    value = (jnp.sum(cx * jnp.sin(it.x)) + jnp.sum(cu * it.u) + 0.5 * jnp.sum(it.u ** 2)
             + jnp.sum(cpi * it.pi) + jnp.sum(clam * it.lam))
    return value, sol


# The one reverse-mode program of the QP tests: value and gradient (w.r.t. the QP and the warm
# start) of pairs of problems, vmapped, so a central difference is one call.
_pair_value_and_grads = jax.jit(jax.vmap(
    jax.value_and_grad(_solution_loss, argnums=(0, 1), has_aux=True), in_axes=(0, 0, None)))


def _pair(qp_a, qp_b, weights, warm_a=None, warm_b=None):
    """[((loss, solution), (grad_qp, grad_warm))] for the two problems (cold starts unless
    given)."""
    warms = [_cold(q) if w is None else w for q, w in ((qp_a, warm_a), (qp_b, warm_b))]
    stack = lambda *t: jax.tree.map(lambda *a: jnp.stack(a), *t)  # noqa: E731
    out = _pair_value_and_grads(stack(qp_a, qp_b), stack(*warms), weights)
    return [jax.tree.map(lambda a: a[i], out) for i in range(2)]


def _value_and_grad(qp, weights):
    """((loss, solution iterate), gradient w.r.t. qp) of one problem."""
    (value, sol), (grad, _) = _pair(qp, qp, weights)[0]
    return (value, sol.iterate), grad


_jvp = jax.jit(lambda qp, v: jax.jvp(lambda q: solve_qp(q, None, TIGHT).iterate, (qp,), (v,)))


@functools.lru_cache(maxsize=None)
def _qp(size, seed=0, active=True):
    return cq.random_qp(np.random.default_rng(100 + seed), *size, active=active)


def _loss_weights(qp: OCPQP, seed=0):
    rng = np.random.default_rng(seed)
    shapes = (qp.q.shape, qp.r.shape, qp.b.shape, qp.d.shape)
    return tuple(jnp.asarray(rng.normal(size=s)) for s in shapes)


def _direction(qp: OCPQP, field: str, rng) -> OCPQP:
    """A random tangent in one field (symmetric for Q and R), zero elsewhere."""
    v = rng.normal(size=getattr(qp, field).shape)
    if field in ("Q", "R"):
        v = v + np.swapaxes(v, -1, -2)
    zero = jax.tree.map(jnp.zeros_like, qp)
    return zero._replace(**{field: jnp.asarray(v)})


def _shift(qp, v, eps):
    return jax.tree.map(lambda a, b: a + eps * b, qp, v)


def _dot(a, b) -> float:
    return float(sum(jnp.vdot(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))))


def _central_difference(f, qp, v, eps=EPS) -> float:
    return (float(f(_shift(qp, v, eps))) - float(f(_shift(qp, v, -eps)))) / (2 * eps)


def _qp_central_difference(qp, v, weights, eps=EPS) -> float:
    plus, minus = _pair(_shift(qp, v, eps), _shift(qp, v, -eps), weights)
    return (float(plus[0][0]) - float(minus[0][0])) / (2 * eps)


def _rel(a: float, ref: float) -> float:
    return abs(a - ref) / max(abs(ref), 1e-6)


# ------------------------------------------------------------------------------------------
# OCP QP
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_qp_gradient_matches_central_differences(seed):
    """Every OCPQP field: <grad, V> against central differences along a random V."""
    qp = _qp(SIZE, seed)
    w = _loss_weights(qp)
    (_, it), grad = _value_and_grad(qp, w)
    assert int(jnp.sum(it.s < 1e-6)) > 0, "the test problem must have active constraints"
    rng = np.random.default_rng(1)
    errors = {}
    for field in OCPQP._fields:
        v = _direction(qp, field, rng)
        errors[field] = _rel(_dot(grad, v), _qp_central_difference(qp, v, w))
    assert max(errors.values()) <= 1e-4, errors


def _dense_kkt_tangent(qp: OCPQP, v: OCPQP):
    """Derivative of the solution along v from the dense KKT system on qpOASES' active set."""
    xs, us, pi, lam = cq.solve_qp_dense(qp)
    dq = cq.dense(qp)
    dv = cq.dense(_shift(qp, v, 1.0))  # the dense data are affine in the OCPQP fields
    dH, dg, dE, de, dG, dh = (np.asarray(b) - np.asarray(a) for a, b in zip(dq[:6], dv[:6]))
    active = lam.reshape(-1) > 1e-9 * max(1.0, float(np.max(np.abs(lam))))
    w, mu, lam_flat = cq._kkt_solve(dq, active)
    A = np.vstack([dq.E, dq.G[active]])
    n, m = dq.H.shape[0], A.shape[0]
    K = np.block([[dq.H, A.T], [A, np.zeros((m, m))]])
    mu_all = np.concatenate([mu, -lam_flat[active]])
    dA = np.vstack([dE, dG[active]])
    rhs = np.concatenate([-dg - dH @ w - dA.T @ mu_all,
                          np.concatenate([de - dE @ w, -dh[active] - dG[active] @ w])])
    sol = np.linalg.solve(K, rhs)
    sol = sol + np.linalg.solve(K, rhs - K @ sol)
    dw, dmu = sol[:n], sol[n:]
    dlam = np.zeros(dq.G.shape[0])
    dlam[active] = -dmu[dq.E.shape[0]:]
    N, nx, nu = dq.N, dq.nx, dq.nu
    return (dw[:(N + 1) * nx].reshape(N + 1, nx), dw[(N + 1) * nx:].reshape(N, nu),
            dmu[nx:dq.E.shape[0]].reshape(N, nx), dlam.reshape(N, dq.nc))


@pytest.mark.parametrize("seed", [0, 2])
def test_qp_tangent_matches_dense_kkt_derivative(seed):
    """Forward mode along a direction in all fields at once = the dense active-set derivative,
    up to the interior-point smoothing: row i contributes O(mu / lambda_i^2) = O(s_i / lambda_i)
    if active and O(lambda_i / s_i) if inactive, so the bound is 1e-8 + 10 max_i min(s_i,
    lambda_i) / max(s_i, lambda_i) (seed 0 has a row with lambda = 1e-3, s = 8e-10: ratio 8e-7;
    seed 2 is strictly complementary to 1e-8)."""
    qp = _qp(SIZE, seed)
    rng = np.random.default_rng(2)
    v = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), qp)
    v = v._replace(Q=v.Q + jnp.swapaxes(v.Q, -1, -2), R=v.R + jnp.swapaxes(v.R, -1, -2))
    sol, tangent = _jvp(qp, v)
    s, lam = np.asarray(sol.s), np.asarray(sol.lam)
    bound = 1e-8 + 10.0 * float(np.max(np.minimum(s, lam) / np.maximum(s, lam)))
    assert bound < 1e-4
    ref = _dense_kkt_tangent(qp, v)
    for name, r in zip(("x", "u", "pi", "lam"), ref):
        got = np.asarray(getattr(tangent, name))
        err = np.max(np.abs(got - r)) / max(1.0, np.max(np.abs(r)))
        assert err <= bound, (name, err, bound)


def test_batched_gradient_equals_unbatched_forward_mode():
    """Reverse mode, vmapped, equals forward mode, unbatched: <grad, V> of each problem in a
    batch = the loss's directional derivative from the jvp of its solution (random V in all
    fields; to 1e-8, batched kernels sum in another order)."""
    qps = [_qp(SIZE, seed) for seed in (6, 7)]
    w = _loss_weights(qps[0], seed=6)
    rng = np.random.default_rng(6)
    for qp, ((_, sol), (grad, _)) in zip(qps, _pair(*qps, w)):
        v = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), qp)
        _, tangent = _jvp(qp, v)
        it = sol.iterate
        directional = (float(jnp.sum(w[0] * jnp.cos(it.x) * tangent.x))
                       + float(jnp.sum((w[1] + it.u) * tangent.u))
                       + float(jnp.sum(w[2] * tangent.pi)) + float(jnp.sum(w[3] * tangent.lam)))
        assert _rel(_dot(grad, v), directional) <= 1e-8


def test_weakly_active_constraint():
    """A row through the unconstrained optimum (s = lambda = 0 at the solution): the function is
    not differentiable there, its one-sided derivatives differ, and the interior-point derivative
    is finite and lies between them.  For one weakly active row it is the convex combination
    (1 - t) d_free + t d_active, t = sigma g^T H~^-1 g / (1 + sigma g^T H~^-1 g), with
    sigma = lambda / s of order one at the returned point (here ~ sqrt(mu) / sqrt(mu))."""
    qp = _qp(SIZE, seed=5, active=False)
    xs, us, _, _ = cq.solve_qp_dense(qp)
    k, row = 2, 0
    slack = float(qp.C[k, row] @ xs[k] + qp.D[k, row] @ us[k] + qp.d[k, row])
    qp = qp._replace(d=qp.d.at[k, row].add(-slack))
    w = _loss_weights(qp, seed=5)
    (_, it), grad = _value_and_grad(qp, w)
    assert float(it.s[k, row]) < 1e-5 and float(it.lam[k, row]) < 1e-5
    v = jax.tree.map(jnp.zeros_like, qp)._replace(d=jnp.zeros_like(qp.d).at[k, row].set(1.0))
    h = 1e-4
    plus, minus = _pair(_shift(qp, v, h), _shift(qp, v, -h), w)
    value = float(_value_and_grad(qp, w)[0][0])
    right = (float(plus[0][0]) - value) / h
    left = (value - float(minus[0][0])) / h
    implicit = _dot(grad, v)
    assert np.all(np.isfinite(jax.tree.leaves(grad)[0]))
    assert abs(right - left) > 1e-2 * max(abs(right), abs(left))
    lo, hi = min(left, right), max(left, right)
    assert lo - 1e-3 * (hi - lo) <= implicit <= hi + 1e-3 * (hi - lo), (left, implicit, right)


@pytest.mark.parametrize("failure", ["nan", "infeasible"])
def test_failed_solve_has_zero_finite_gradient(failure):
    qp = _qp(SIZE)
    if failure == "nan":
        qp = qp._replace(A=qp.A.at[1, 0, 0].set(jnp.nan))
        expected = Status.NONFINITE
    else:
        # u_0 >= 1 and -u_0 >= 1 at stage 2.
        C, D, d = qp.C.at[2, :2].set(0.0), qp.D.at[2, :2].set(0.0), qp.d
        D = D.at[2, 0, 0].set(1.0).at[2, 1, 0].set(-1.0)
        qp = qp._replace(C=C, D=D, d=d.at[2, 0].set(-1.0).at[2, 1].set(-1.0))
        expected = Status.INFEASIBLE
    good = _qp(SIZE, 1)
    w = _loss_weights(qp)
    (_, bad_sol), bad_grads = _pair(qp, good, w)[0]
    assert int(bad_sol.status) == expected
    for leaf in jax.tree.leaves(bad_grads):
        assert np.all(np.asarray(leaf) == 0.0)
    # The failing problem does not change its batch-mate's gradient.
    (_, with_bad), (grad_with_bad, _) = _pair(qp, good, w)[1]
    (_, alone), (grad_alone, _) = _pair(good, good, w)[0]
    assert int(with_bad.status) == int(alone.status) == Status.SUCCESS
    for a, b in zip(jax.tree.leaves(grad_with_bad), jax.tree.leaves(grad_alone)):
        np.testing.assert_array_equal(a, b)


def test_warm_start_has_zero_derivative():
    """Zero cotangent for the warm start, from a cold and from the solution's own warm start;
    the QP gradient does not depend on the warm start (to the solver's tolerance)."""
    qp = _qp(SIZE)
    w = _loss_weights(qp)
    (_, cold), (grad_cold, grad_warm_cold) = _pair(qp, qp, w)[0]
    (_, warm), (grad, grad_warm) = _pair(qp, qp, w, warm_a=cold.iterate)[0]
    assert int(warm.status) == Status.SUCCESS
    for leaf in jax.tree.leaves((grad_warm, grad_warm_cold)):
        assert np.all(np.asarray(leaf) == 0.0)
    for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(grad_cold)):
        assert np.max(np.abs(a - b)) <= 1e-6 * max(1.0, float(np.max(np.abs(b))))


@pytest.mark.slow
def test_float32_gradient_matches_float64_at_the_same_tolerance():
    """float32 (GPU) derivatives: round-off costs 5e-6 relative (float64 at the same tolerance
    1e-5 as reference).  Against float64 at 1e-12 the difference is the interior-point smoothing
    O(mu / lambda^2) of rows with small multipliers (up to 20 % on this QP, lambda ~ 1e-3)."""
    qp = _qp(SIZE)
    loose = IPMOptions(max_iterations=100, tolerance=1e-5)

    def loss(q):
        it = solve_qp(q, None, loose).iterate
        return jnp.sum(jnp.sin(it.x)) + 0.5 * jnp.sum(it.u ** 2)

    grad = jax.grad(loss)
    ref = jax.jit(grad)(qp)
    got = jax.jit(grad)(jax.tree.map(lambda a: a.astype(jnp.float32), qp))
    for name, a, b in zip(OCPQP._fields, got, ref):
        assert a.dtype == jnp.float32
        err = float(jnp.max(jnp.abs(a.astype(jnp.float64) - b)) / jnp.max(jnp.abs(b)))
        assert err <= 5e-5, (name, err)


# ------------------------------------------------------------------------------------------
# Dense QP (the WBC's (17))
# ------------------------------------------------------------------------------------------


def test_dense_qp_gradient_matches_central_differences():
    rng = np.random.default_rng(7)
    n, m = 6, 8
    L = rng.normal(size=(n, n))
    qp = DenseQP(*(jnp.asarray(a) for a in (
        L @ L.T + np.eye(n), rng.normal(size=n), rng.normal(size=(m, n)),
        rng.uniform(-0.5, 1.0, m))))
    options = DenseIPMOptions(max_iterations=100, tolerance=1e-12)

    def loss(q):
        sol = solve_dense_qp(q, options)
        return jnp.sum(jnp.cos(sol.x)) + jnp.sum(sol.lam ** 2), sol

    value_and_grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
    (_, sol), grad = value_and_grad(qp)
    assert int(sol.status) == Status.SUCCESS and int(jnp.sum(sol.s < 1e-6)) > 0
    for field in DenseQP._fields:
        v = rng.normal(size=getattr(qp, field).shape)
        if field == "H":
            v = v + v.T
        v = jax.tree.map(jnp.zeros_like, qp)._replace(**{field: jnp.asarray(v)})
        fd = _central_difference(lambda q: value_and_grad(q)[0][0], qp, v, eps=1e-4)
        assert _rel(_dot(grad, v), fd) <= 1e-4, field


# ------------------------------------------------------------------------------------------
# RTI
# ------------------------------------------------------------------------------------------

RTI_TIGHT = rti.RTIOptions(qp=TIGHT)


@pytest.fixture(scope="module")
def rti_case():
    """Turning trot with a perturbed x0 (N = 10), its loss of the RTI output and the gradient
    w.r.t. (weights, stage data, model data, x0) in one compiled function."""
    p = problems.turning(10)
    state = rti.init_state(p.ocp, p.x0, p.guess)

    def loss(ocp, x0):
        _, res = rti.rti_step(ocp, state, x0, RTI_TIGHT)
        traj = res.trajectory
        value = (1e-4 * jnp.sum(traj.us[0] ** 2) + jnp.sum(traj.xs[:, 3:6] ** 2)
                 + jnp.sum(jnp.sin(traj.xs[:, 6:9])))
        return value, res

    fn = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))
    return p, fn


RTI_FIELDS = {
    # name: (getter, setter, scale of the random direction)
    "state_weights": (lambda o: o.weights.state,
                      lambda o, v: o._replace(weights=o.weights._replace(state=v)), 1.0),
    "force_weights": (lambda o: o.weights.force,
                      lambda o, v: o._replace(weights=o.weights._replace(force=v)), 1e-3),
    "x_ref": (lambda o: o.stage.x_ref,
              lambda o, v: o._replace(stage=o.stage._replace(x_ref=v)), 1.0),
    "u_ref": (lambda o: o.stage.u_ref,
              lambda o, v: o._replace(stage=o.stage._replace(u_ref=v)), 10.0),
    "foot_positions": (lambda o: o.stage.foot_positions,
                       lambda o, v: o._replace(stage=o.stage._replace(foot_positions=v)), 0.01),
    "mass": (lambda o: o.model.mass,
             lambda o, v: o._replace(model=o.model._replace(mass=v)), 1.0),
    "inertia": (lambda o: o.model.inertia,
                lambda o, v: o._replace(model=o.model._replace(inertia=v)), 0.1),
}


@pytest.mark.parametrize("name", list(RTI_FIELDS) + ["x0"])
def test_rti_gradient_matches_central_differences(rti_case, name):
    p, fn = rti_case
    (_, res), (g_ocp, g_x0) = fn(p.ocp, p.x0)
    assert int(res.status) == Status.SUCCESS
    rng = np.random.default_rng(zlib.crc32(name.encode()))   # the same direction every run
    if name == "x0":
        v = jnp.asarray(rng.normal(size=12)) * 0.01
        f = lambda e: float(fn(p.ocp, p.x0 + e * v)[0][0])  # noqa: E731
        grad = g_x0
    else:
        get, put, scale = RTI_FIELDS[name]
        base = get(p.ocp)
        v = jnp.asarray(rng.normal(size=base.shape)) * scale
        f = lambda e: float(fn(put(p.ocp, base + e * v), p.x0)[0][0])  # noqa: E731
        grad = get(g_ocp)
    analytic = float(jnp.vdot(grad, v))
    fd = (f(EPS) - f(-EPS)) / (2 * EPS)
    # Relative to the derivative along this direction, or to its typical size along a random
    # direction (|g| |v| / sqrt(n)) where this one happens to be nearly orthogonal to g: there
    # the difference quotient's own error, not the gradient's, would dominate a relative test.
    # Measured: errors of 1e-10 to 1e-6 of that size; a wrong gradient is off by far more.
    typical = float(jnp.linalg.norm(grad) * jnp.linalg.norm(v)) / np.sqrt(v.size)
    assert abs(analytic - fd) <= 1e-4 * max(abs(fd), typical), (analytic, fd, typical)


# ------------------------------------------------------------------------------------------
# Closed loop
# ------------------------------------------------------------------------------------------


def test_rotation_vector_derivative_at_identity():
    """The WBC's orientation error e(R_b^T R_d) is exactly zero when the plan starts at the
    measured state; its derivative there must be finite (it is the identity map)."""
    from nmpc_jax.rotations import rotation_matrix, rotation_vector

    f = lambda e: rotation_vector(rotation_matrix(e))  # noqa: E731
    for jac in (jax.jacfwd, jax.jacrev):
        np.testing.assert_allclose(jac(f)(jnp.zeros(3)), np.eye(3), atol=1e-12)
    e = jnp.asarray([0.1, -0.2, 0.3])
    fd = np.stack([(f(e + EPS * d) - f(e - EPS * d)) / (2 * EPS) for d in np.eye(3)], axis=1)
    np.testing.assert_allclose(jax.jacfwd(f)(e), fd, rtol=1e-8, atol=1e-9)


def _closed_loop_script():
    import sims_scripts

    return sims_scripts.load("closed_loop_gradient")


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_closed_loop_gradient_matches_central_differences(tmp_path, mode):
    """MJX closed loop (0.12 s of the crawl: LF lifts off, three stance contacts): d loss /
    d log(Q_v, R) by forward mode (MJX's 4-iteration solver) or reverse mode (1 iteration, no
    warm start) against central differences whose two runs share every discrete event.  Each
    mode compiles for several minutes on the 2-core CPU."""
    result = _closed_loop_script().main(
        ["--seconds", "0.12", "--mode", mode, "--groups", "Q_v", "R", "--eps", "1e-5",
         "--out", str(tmp_path)])
    assert not result["fell"] and result["rti_failures"] == 0 and result["wbc_qp_failures"] == 0
    assert result["contact_changes"] >= 1
    for check in result["checks"]:
        assert check["events_identical"], check
        assert check["rel_error"] <= 1e-6, check
    assert np.all(np.abs(result["gradient"]) > 0)
