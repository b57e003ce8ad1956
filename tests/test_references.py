"""Checks of the independent references (nmpc_jax.peers.casadi_nlp, tests/references) themselves.

The CasADi model is compared with the paper's definitions where they can be checked on their own
(E' of (25) against R(Phi) of the ZYX sequence, the contact frame) and with nmpc_jax's model
functions (objective, discrete dynamics, constraints), which it must agree with to round-off.
The QP references are checked against the KKT conditions, written out stage by stage.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import problems
from nmpc_jax import ocp as nocp
from nmpc_jax.dynamics import srbd_dynamics
from nmpc_jax.peers import casadi_nlp as cn
from nmpc_jax.rotations import contact_frame
from nmpc_jax.types import Trajectory
from references import casadi_qp as cq


def _random_normals(rng, N):
    """Unit normals within ~50 deg of vertical, and one foot with |n_x| > 0.9 (the branch of the
    contact frame that starts from world y)."""
    n = rng.normal(size=(N, 4, 3)) * np.array([0.5, 0.5, 0.0]) + np.array([0.0, 0.0, 1.0])
    n[:, 3] = [0.95, 0.1, 0.3]
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


@pytest.fixture(scope="module")
def mixed_problem():
    """Inclined crawl (mixed contact flags) with random non-vertical normals, varied mu and
    bounds, and a non-zero hip-to-foot reference in x-y."""
    rng = np.random.default_rng(7)
    prob = problems.inclined(N=12)
    s = prob.ocp.stage
    N = prob.ocp.horizon
    flags = np.asarray(s.contact_flags)
    assert 0 < flags.sum() < flags.size
    stage = s._replace(
        contact_normals=jnp.asarray(_random_normals(rng, N)),
        friction_coefficient=jnp.asarray(rng.uniform(0.4, 1.0, (N, 4))),
        force_min=jnp.asarray(rng.uniform(0.0, 20.0, (N, 4))),
        force_max=jnp.asarray(rng.uniform(300.0, 600.0, (N, 4))),
        hip_to_foot_ref=s.hip_to_foot_ref + jnp.asarray(0.05 * rng.normal(size=(N, 4, 3))),
    )
    weights = prob.ocp.weights
    # Non-uniform weights so that a swapped index would show.
    weights = jax.tree.map(lambda w: w * jnp.asarray(rng.uniform(0.5, 2.0, w.shape)), weights)
    ocp = nocp.make_ocp(stage, model=prob.ocp.model, weights=weights)
    return prob._replace(ocp=ocp)


def _random_trajectory(prob, rng):
    N = prob.ocp.horizon
    xs = np.asarray(prob.guess.xs) + rng.normal(size=(N + 1, 12)) * np.array(
        [0.05] * 3 + [0.2] * 3 + [0.2] * 3 + [0.5] * 3)
    us = np.asarray(prob.guess.us) + 60.0 * rng.normal(size=(N, 12))
    return xs, us


# ------------------------------------------------------------------------------------------
# Paper definitions, checked on their own
# ------------------------------------------------------------------------------------------


def test_conjugate_euler_rates_match_rotation():
    """E'(Phi) Phi_dot (25) equals C omega from R^T dR/dt = [C omega x] for R = Rz Ry Rx."""
    import casadi as ca

    rng = np.random.default_rng(0)
    t = ca.SX.sym("t")
    for _ in range(5):
        phi0, rate = rng.uniform(-0.6, 0.6, 3), rng.normal(size=3)
        euler = ca.DM(phi0) + t * ca.DM(rate)
        rot = cn.rotation(euler)
        skew = ca.mtimes(rot.T, ca.jacobian(ca.vec(rot), t).reshape((3, 3)))
        f = ca.Function("w", [t], [ca.vertcat(skew[2, 1], skew[0, 2], skew[1, 0]),
                                   ca.mtimes(cn.conjugate_euler_rates(euler), ca.DM(rate))])
        omega_from_rot, omega_from_e = (np.asarray(v).ravel() for v in f(0.0))
        np.testing.assert_allclose(omega_from_e, omega_from_rot, rtol=0, atol=1e-14)


def test_rotation_is_zyx():
    """R(0, 0, psi) rotates world x toward y; R(0, theta, 0) tips the x axis down for theta > 0."""
    import casadi as ca

    r = np.asarray(ca.evalf(cn.rotation(ca.DM([0.0, 0.0, 0.5]))))
    np.testing.assert_allclose(r[:, 0], [np.cos(0.5), np.sin(0.5), 0.0], atol=1e-15)
    r = np.asarray(ca.evalf(cn.rotation(ca.DM([0.0, 0.3, 0.0]))))
    np.testing.assert_allclose(r[:, 0], [np.cos(0.3), 0.0, -np.sin(0.3)], atol=1e-15)
    rng = np.random.default_rng(1)
    e = rng.uniform(-1, 1, 3)
    r = np.asarray(ca.evalf(cn.rotation(ca.DM(e))))
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-15)


@pytest.mark.parametrize("normal", [[0, 0, 1], [0.3, -0.2, 0.9], [0.95, 0.1, 0.3], [-1, 0, 0.05]])
def test_contact_frame(normal):
    k = cn.contact_frame_np(np.asarray(normal, float))
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    np.testing.assert_allclose(k.T @ k, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(k), 1.0, atol=1e-15)
    np.testing.assert_allclose(k[:, 2], n, atol=1e-15)
    a = np.array([0.0, 1.0, 0.0]) if abs(n[0]) > 0.9 else np.array([1.0, 0.0, 0.0])
    assert np.dot(k[:, 0], a) > 0 and abs(np.dot(k[:, 1], a)) < 1e-15  # t1 in span(a, n)
    np.testing.assert_allclose(k, np.asarray(contact_frame(jnp.asarray(normal, float))), atol=1e-15)


# ------------------------------------------------------------------------------------------
# CasADi NLP vs nmpc_jax's model functions
# ------------------------------------------------------------------------------------------


def test_continuous_dynamics_match(mixed_problem):
    rng = np.random.default_rng(2)
    d = cn.numeric_ocp(mixed_problem.ocp)
    for k in range(0, d.N, 3):
        xs, us = _random_trajectory(mixed_problem, rng)
        p = d.stage(k)
        ref = cn.continuous_dynamics_casadi(xs[k], us[k], p)
        model = mixed_problem.ocp.model
        params = jax.tree.map(lambda a: a[k], model).stage_params()
        got = srbd_dynamics(jnp.asarray(xs[k]), jnp.asarray(us[k]), jnp.asarray(p.feet),
                            jnp.asarray(p.flags), params)
        np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_objective_matches(mixed_problem, seed):
    xs, us = _random_trajectory(mixed_problem, np.random.default_rng(seed))
    ref = cn.objective_casadi(mixed_problem.ocp, xs, us)
    got = float(nocp.objective(mixed_problem.ocp, Trajectory(jnp.asarray(xs), jnp.asarray(us))))
    assert ref > 0
    assert abs(got - ref) <= 1e-12 * abs(ref)


@pytest.mark.parametrize("name", list(problems.BUILDERS))
def test_objective_matches_problems(name):
    prob = problems.BUILDERS[name]()
    xs, us = _random_trajectory(prob, np.random.default_rng(3))
    ref = cn.objective_casadi(prob.ocp, xs, us)
    got = float(nocp.objective(prob.ocp, Trajectory(jnp.asarray(xs), jnp.asarray(us))))
    assert abs(got - ref) <= 1e-12 * abs(ref)


@pytest.mark.parametrize(
    "integrator, newton, tol",
    [("implicit_midpoint", 6, 1e-10), ("euler", 0, 1e-12), ("rk4", 0, 1e-12)],
)
def test_dynamics_residual_at_nmpc_rollout(mixed_problem, integrator, newton, tol):
    _, us = _random_trajectory(mixed_problem, np.random.default_rng(4))
    xs = nocp.rollout(mixed_problem.ocp, mixed_problem.x0, jnp.asarray(us), integrator,
                      newton_iterations=max(newton, 1))
    res = cn.dynamics_residual_casadi(mixed_problem.ocp, np.asarray(xs), us, integrator)
    assert res.shape == (mixed_problem.ocp.horizon, 12)
    assert np.max(np.abs(res)) <= tol


def test_casadi_rollout_matches_nmpc_rollout(mixed_problem):
    _, us = _random_trajectory(mixed_problem, np.random.default_rng(5))
    ref = cn.rollout_casadi(mixed_problem.ocp, mixed_problem.x0, us)
    got = nocp.rollout(mixed_problem.ocp, mixed_problem.x0, jnp.asarray(us), newton_iterations=6)
    np.testing.assert_allclose(np.asarray(got), ref, rtol=0, atol=1e-10)


def test_constraint_values_match_in_order(mixed_problem):
    """Per foot the six rows: stance mu fz -+ fx, mu fz -+ fy, fz - fmin, fmax - fz; swing
    fmax +- fx, fmax +- fy, fmax +- fz (contact frame)."""
    _, us = _random_trajectory(mixed_problem, np.random.default_rng(6))
    ref = cn.constraint_values_casadi(mixed_problem.ocp, us)
    got = np.asarray(nocp.constraint_values(mixed_problem.ocp, jnp.asarray(us)))
    assert got.shape == ref.shape == (mixed_problem.ocp.horizon, 24)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10)
    assert (ref < 0).any() and (ref > 0).any()  # the random forces violate some rows


def test_ipopt_solution(mixed_problem):
    """IPOPT converges; its solution is consistent with nmpc_jax's rollout and objective, and a
    solve from a perturbed guess finds the same point."""
    prob = mixed_problem
    xs, us, info = cn.solve_ocp_ipopt(prob.ocp, prob.x0, prob.guess.xs, prob.guess.us)
    assert info["success"], info["status"]
    assert info["solve_time"] < 5.0
    assert info["max_dynamics_residual"] <= 1e-12
    assert info["min_constraint"] >= -1e-9
    assert np.all(info["lam"] >= -1e-10)
    np.testing.assert_allclose(xs[0], np.asarray(prob.x0), rtol=0, atol=1e-14)
    rolled = nocp.rollout(prob.ocp, prob.x0, jnp.asarray(us), newton_iterations=6)
    np.testing.assert_allclose(np.asarray(rolled), xs, rtol=0, atol=1e-10)
    obj = float(nocp.objective(prob.ocp, Trajectory(jnp.asarray(xs), jnp.asarray(us))))
    assert abs(obj - info["objective"]) <= 1e-12 * abs(obj)
    rng = np.random.default_rng(8)
    xs2, us2, info2 = cn.solve_ocp_ipopt(prob.ocp, prob.x0, xs + 0.01 * rng.normal(size=xs.shape),
                                         us + 5.0 * rng.normal(size=us.shape))
    assert info2["success"]
    assert np.max(np.abs(xs2 - xs)) <= 1e-8 * max(np.max(np.abs(xs)), 1.0)
    assert np.max(np.abs(us2 - us)) <= 1e-8 * max(np.max(np.abs(us)), 1.0)


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_ipopt_other_integrators(integrator):
    prob = problems.flat_trot(N=10)
    xs, us, info = cn.solve_ocp_ipopt(prob.ocp, prob.x0, prob.guess.xs, prob.guess.us,
                                      integrator=integrator)
    assert info["success"], info["status"]
    rolled = nocp.rollout(prob.ocp, prob.x0, jnp.asarray(us), integrator)
    np.testing.assert_allclose(np.asarray(rolled), xs, rtol=0, atol=1e-10)


# ------------------------------------------------------------------------------------------
# Test problems
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("gait", [problems.TROT, problems.CRAWL], ids=["trot", "crawl"])
def test_gait_matches_eq11(gait):
    """The vectorised schedule equals eq. (11) (with its wrap-around fix) away from boundaries,
    each leg stands a fraction D of the cycle, and the trot's LF swing does wrap past s = 1."""
    t = (np.arange(4000) + 0.5) / 4000 * gait.cycle_time
    flags = problems.contact_flags(gait, t)
    s = (gait.phase0 + t / gait.cycle_time) % 1.0
    for i in range(4):
        eq11 = [problems.contact_flag_eq11(si, gait.offsets[i], gait.duty[i]) for si in s]
        np.testing.assert_array_equal(flags[:, i], eq11)
        assert abs(flags[:, i].mean() - gait.duty[i]) < 1e-3
    if gait is problems.TROT:
        assert gait.offsets[0] + 1 - gait.duty[0] > 1
        np.testing.assert_array_equal(flags[:, 0], flags[:, 3])
        np.testing.assert_array_equal(flags[:, 1], flags[:, 2])
        # Literal eq. (11) would keep a wrapping leg in stance all the time.
        literal = [int(si < gait.offsets[0] or si > (gait.offsets[0] + 1 - gait.duty[0]) % 1)
                   for si in s]
        assert all(literal) and not flags[:, 0].all()


@pytest.mark.parametrize("name", list(problems.BUILDERS))
def test_problem_footholds(name):
    prob = problems.BUILDERS[name]()
    s = prob.ocp.stage
    feet, flags = np.asarray(s.foot_positions), np.asarray(s.contact_flags)
    normals = np.asarray(s.contact_normals)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0, atol=1e-15)
    planes = problems.INCLINED_PLANES if name == "inclined" else problems.FLAT
    moved = 0
    for i in range(4):
        np.testing.assert_allclose(feet[:, i, 2], planes[i].height(feet[:, i, 0], feet[:, i, 1]),
                                   atol=1e-15)
        for k in range(1, prob.ocp.horizon):
            if flags[k, i] and flags[k - 1, i]:
                np.testing.assert_array_equal(feet[k, i], feet[k - 1, i])  # stance: fixed
            elif np.any(feet[k, i] != feet[k - 1, i]):
                moved += 1
                assert 0.02 < np.linalg.norm(feet[k, i] - feet[k - 1, i]) < 0.2
    assert moved > 0
    # Hips over the feet at the reference: C p_hf close to (0, 0, -0.55) at stage 0 (on the
    # inclined planes only horizontally: the feet's heights follow the planes).
    hf = np.asarray(nocp.hip_to_foot(jnp.asarray(s.x_ref[0]), s.foot_positions[0],
                                     prob.ocp.model.hip_offsets[0]))
    axes = slice(0, 2) if name == "inclined" else slice(0, 3)
    np.testing.assert_allclose(hf[:, axes], np.tile([0.0, 0.0, -0.55], (4, 1))[:, axes], atol=0.1)


# ------------------------------------------------------------------------------------------
# QP references
# ------------------------------------------------------------------------------------------

QP_SIZES = [(1, 2, 1, 2), (5, 4, 2, 4), (10, 6, 3, 5), (8, 12, 12, 24)]


@pytest.mark.parametrize("size", QP_SIZES, ids=lambda s: "N%d-nx%d-nu%d-nc%d" % s)
def test_dense_kkt_solve_satisfies_kkt(size):
    qp = cq.random_qp(np.random.default_rng(10), *size, active=False)
    xs, us, pi, lam = cq.solve_eq_qp_dense(qp)
    r = cq.kkt_residuals(qp, xs, us, pi, lam)
    assert r["stationarity"] <= 1e-12 and r["equality"] <= 1e-12
    assert r["inequality"] == 0.0  # active=False: the unconstrained optimum is strictly feasible
    s = np.einsum("kcx,kx->kc", np.asarray(qp.C), xs[:-1]) + np.einsum(
        "kcu,ku->kc", np.asarray(qp.D), us) + np.asarray(qp.d)
    assert s.min() >= 1.0 - 1e-9


@pytest.mark.parametrize("active", [False, True])
@pytest.mark.parametrize("size", QP_SIZES, ids=lambda s: "N%d-nx%d-nu%d-nc%d" % s)
def test_dense_qp_reference(size, active):
    rng = np.random.default_rng(11)
    qp = cq.random_qp(rng, *size, active=active)
    xs, us, pi, lam, info = cq.solve_qp_dense(qp, return_info=True)
    assert info["polished"] and info["polish_consistent"]
    r = cq.kkt_residuals(qp, xs, us, pi, lam)
    for key in ("stationarity", "equality", "inequality", "dual", "complementarity"):
        assert r[key] <= 1e-11, (key, r)
    if active:
        assert info["n_active"] >= 1 and lam.max() > 1e-6
        xe, ue, _, _ = cq.solve_eq_qp_dense(qp)
        assert cq.kkt_residuals(qp, xe, ue, pi * 0, lam * 0)["inequality"] > 0.1
    else:
        assert info["n_active"] == 0 and np.all(lam == 0)
        xe, ue, pe, _ = cq.solve_eq_qp_dense(qp)
        np.testing.assert_allclose(xs, xe, atol=1e-12)
        np.testing.assert_allclose(pi, pe, atol=1e-11)


def test_dense_qp_reference_dtype_and_unpolished():
    """float32 data is accepted; qpOASES' own (unpolished) answer agrees with the polished one."""
    qp = cq.random_qp(np.random.default_rng(12), 6, 4, 2, 4, active=True, dtype=jnp.float32)
    assert qp.A.dtype == jnp.float32
    ref = cq.solve_qp_dense(qp)
    raw = cq.solve_qp_dense(qp, polish=False)
    for a, b in zip(ref, raw):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-8 * max(1.0, np.max(np.abs(a))))
