"""Whole-body controller (section VI) and the dense QP solver behind (17)."""

import casadi as ca
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from nmpc_jax import kinematics, model, terrain, wbc
from nmpc_jax.qp.dense import DenseIPMOptions, DenseQP, solve_dense_qp
from nmpc_jax.rotations import rotation_matrix
from nmpc_jax.types import Status


@pytest.fixture(scope="module")
def hyq():
    m = model.load_model("flat")
    return m, model.model_indices(m), model.srbd_parameters(m)


@pytest.fixture(scope="module")
def mjx_forward(hyq):
    m, _, _ = hyq
    mx = mjx.put_model(m)
    forward = jax.jit(lambda d: mjx.forward(mx, d))
    return mx, lambda data: forward(mjx.put_data(m, data))


_solve = jax.jit(solve_dense_qp)


def _qpoases(qp: DenseQP) -> np.ndarray:
    n, nc = qp.g.shape[0], qp.h.shape[0]
    solver = ca.conic("s", "qpoases", {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity.dense(nc, n)},
                      {"printLevel": "none"})
    out = solver(h=np.asarray(qp.H), g=np.asarray(qp.g), a=np.asarray(qp.G),
                 lba=-np.asarray(qp.h), uba=np.inf)
    return np.asarray(out["x"]).ravel()


def test_sample_plan_interpolates_and_holds():
    n, dt = 5, 0.04
    xs = jnp.arange((n + 1) * 12, dtype=float).reshape(n + 1, 12)
    us = jnp.arange(n * 12, dtype=float).reshape(n, 12) * 10.0
    s = wbc.sample_plan(xs, us, dt, 0.05)  # 1/4 into interval 1
    np.testing.assert_allclose(s.state, 0.75 * xs[1] + 0.25 * xs[2])
    np.testing.assert_allclose(s.forces, us[1])
    assert int(s.stage) == 1
    np.testing.assert_allclose(wbc.sample_plan(xs, us, dt, 0.0).state, xs[0])
    end = wbc.sample_plan(xs, us, dt, 1.0)  # past the horizon: last state, last force
    np.testing.assert_allclose(end.state, xs[-1])
    np.testing.assert_allclose(end.forces, us[-1])
    dts = jnp.array([0.01, 0.02, 0.03, 0.04, 0.05])
    s = wbc.sample_plan(xs, us, dts, 0.02)  # halfway through interval 1 [0.01, 0.03)
    np.testing.assert_allclose(s.state, 0.5 * (xs[1] + xs[2]))
    with pytest.raises(ValueError):
        wbc.sample_plan(xs, us[:-1], dt, 0.0)


def test_feedforward_wrench_by_hand():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(4, 3))
    feet = rng.normal(size=(4, 3))
    pc = rng.normal(size=3)
    w = wbc.feedforward_wrench(jnp.asarray(f.reshape(-1)), jnp.asarray(feet), jnp.asarray(pc))
    torque = sum(np.cross(feet[i] - pc, f[i]) for i in range(4))
    np.testing.assert_allclose(w, np.concatenate([f.sum(0), torque]), atol=1e-12)


def test_feedback_wrench_zero_and_signs():
    p = wbc.default_params()
    x = jnp.array([0.1, 0.2, 0.55, 0.1, 0, 0, 0.05, -0.02, 0.3, 0.1, 0.2, 0.3])
    np.testing.assert_allclose(wbc.feedback_wrench(x, x, p), 0.0, atol=1e-12)
    eps = 1e-3
    # Desired higher / faster / yawed further: force up, force forward, torque about +z.
    w = wbc.feedback_wrench(x.at[2].add(eps), x, p)
    np.testing.assert_allclose(w, jnp.zeros(6).at[2].set(1500 * eps), atol=1e-12)
    w = wbc.feedback_wrench(x.at[3].add(eps), x, p)
    np.testing.assert_allclose(w, jnp.zeros(6).at[0].set(1000 * eps), atol=1e-12)
    level = x.at[6:8].set(0.0).at[9:12].set(0.0)
    w = wbc.feedback_wrench(level.at[8].add(eps), level, p)
    np.testing.assert_allclose(w[:5], 0.0, atol=1e-9)
    np.testing.assert_allclose(w[5], 100 * eps, rtol=1e-6)
    # Body-frame omega error about trunk x appears along the world image of trunk x.
    w = wbc.feedback_wrench(x.at[9].add(eps), x, p)
    np.testing.assert_allclose(w[3:], 50 * eps * rotation_matrix(x[6:9])[:, 0], atol=1e-12)


def test_dense_qp_matches_qpoases():
    rng = np.random.default_rng(2)
    solve = _solve
    for _ in range(6):
        n, nc = 12, 24
        a = rng.normal(size=(n, n))
        qp = DenseQP(H=jnp.asarray(100 * (a @ a.T + 0.1 * np.eye(n))),
                     g=jnp.asarray(100 * rng.normal(size=n)),
                     G=jnp.asarray(rng.normal(size=(nc, n))),
                     h=jnp.asarray(rng.uniform(0.1, 5.0, nc)))
        sol = solve(qp)
        ref = _qpoases(qp)
        assert int(sol.status) == Status.SUCCESS
        np.testing.assert_allclose(sol.x, ref, atol=1e-8 * max(1.0, np.max(np.abs(ref))))
        assert np.min(np.asarray(qp.G) @ np.asarray(sol.x) + np.asarray(qp.h)) > -1e-9


def test_dense_qp_failures():
    qp = DenseQP(H=jnp.eye(2), g=jnp.zeros(2), G=jnp.array([[1.0, 0.0], [-1.0, 0.0]]),
                 h=jnp.array([-1.0, -1.0]))  # x >= 1 and x <= -1
    assert int(solve_dense_qp(qp).status) == Status.INFEASIBLE
    nan = qp._replace(g=jnp.array([jnp.nan, 0.0]))
    assert int(solve_dense_qp(nan).status) == Status.NONFINITE
    capped = solve_dense_qp(qp._replace(h=jnp.array([-1.0, 2.0])), DenseIPMOptions(max_iterations=1))
    assert int(capped.status) == Status.MAX_ITERATIONS
    with pytest.raises(ValueError):
        solve_dense_qp(qp._replace(h=jnp.zeros(3)))


def _stance_problem(rng, tilt=0.2):
    feet = jnp.array([[0.37, 0.32, 0.0], [0.37, -0.32, 0.0], [-0.37, 0.32, 0.0],
                      [-0.37, -0.32, 0.0]])
    pc = jnp.array([0.04, 0.01, 0.55])
    normals = jnp.asarray(rng.normal(scale=tilt, size=(4, 3)) + [0, 0, 1])
    normals = normals / jnp.linalg.norm(normals, axis=1, keepdims=True)
    return feet, pc, normals


def test_projection_qp_vs_reference_and_pyramid():
    rng = np.random.default_rng(3)
    p = wbc.default_params()
    for flags in ([1, 1, 1, 1], [1, 0, 0, 1], [0, 1, 1, 1]):
        flags = jnp.asarray(flags, float)
        feet, pc, normals = _stance_problem(rng)
        a = wbc.wrench_matrix(feet, pc, flags)
        u_d = jnp.asarray(rng.normal(scale=80, size=12)) + jnp.tile(jnp.array([0, 0, 200.0]), 4)
        b = jnp.asarray(rng.normal(scale=100, size=6)) + jnp.array([0, 0, 850.0, 0, 0, 0])
        qp = wbc.projection_qp(a, b, u_d * jnp.repeat(flags, 3), flags, normals, p)
        sol = _solve(qp)
        assert int(sol.status) == Status.SUCCESS
        ref = _qpoases(qp)
        np.testing.assert_allclose(sol.x, ref, atol=1e-8 * np.max(np.abs(ref)))
        from nmpc_jax.rotations import contact_frame

        f_k = np.einsum("fji,fj->fi", np.asarray(contact_frame(normals)),
                        np.asarray(sol.x).reshape(4, 3))
        stance = np.asarray(flags) > 0
        mu = 0.7
        tol = 1e-7
        assert np.all(np.abs(f_k[stance, 0]) <= mu * f_k[stance, 2] + tol)
        assert np.all(np.abs(f_k[stance, 1]) <= mu * f_k[stance, 2] + tol)
        assert np.all((f_k[stance, 2] >= -tol) & (f_k[stance, 2] <= 500 + tol))
        np.testing.assert_allclose(np.asarray(sol.x).reshape(4, 3)[~stance], 0.0, atol=1e-6)


def test_projection_qp_reproduces_feasible_wrench():
    # b = A u_d with u_d strictly inside the pyramids: f = u_d is the minimiser (zero cost).
    rng = np.random.default_rng(4)
    p = wbc.default_params()
    flags = jnp.ones(4)
    feet, pc, normals = _stance_problem(rng, tilt=0.0)
    u_d = jnp.tile(jnp.array([10.0, -5.0, 215.0]), 4) + jnp.asarray(rng.uniform(-5, 5, 12))
    a = wbc.wrench_matrix(feet, pc, flags)
    sol = _solve(wbc.projection_qp(a, a @ u_d, u_d, flags, normals, p))
    assert int(sol.status) == Status.SUCCESS
    np.testing.assert_allclose(a @ sol.x, a @ u_d, atol=1e-6)
    np.testing.assert_allclose(sol.x, u_d, atol=1e-6)


def test_torques_equal_mujoco_inverse_dynamics(hyq, mjx_forward):
    m, idx, srbd = hyq
    data = model.standing_data(m)
    rng = np.random.default_rng(5)
    data.qvel[:] = rng.normal(scale=0.3, size=m.nv)
    mujoco.mj_forward(m, data)
    forces = np.tile([0.0, 0.0, 86.756 * 9.81 / 4], 4) + rng.normal(scale=10, size=12)
    # MuJoCo C: qfrc_bias - sum_i J_i^T f_i (mj_jacSite).
    expected = data.qfrc_bias.copy()
    for i, site in enumerate(idx.foot_sites):
        jacp = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, data, jacp, None, site)
        expected -= jacp.T @ forces[3 * i: 3 * i + 3]
    mx, forward = mjx_forward
    torques = jax.jit(lambda d, f: wbc.joint_torques(mx, d, f, idx))
    tau = torques(forward(data), jnp.asarray(forces))
    np.testing.assert_allclose(tau, expected[list(idx.joint_dofs)], atol=1e-6)
    # Static standing (robot alone, no contacts): mj_inverse with zero acceleration gives
    # qfrc_bias; adding the foot forces as applied forces, tau = qfrc_inverse - qfrc_applied.
    alone = model.load_model("none")
    static = model.standing_data(alone)
    static.qacc[:] = 0.0
    for i, body in enumerate(idx.foot_bodies):
        mujoco.mj_applyFT(alone, static, forces[3 * i: 3 * i + 3], np.zeros(3),
                          static.site_xpos[idx.foot_sites[i]], body, static.qfrc_applied)
    mujoco.mj_inverse(alone, static)
    tau_static = torques(forward(model.standing_data(m)), jnp.asarray(forces))
    inverse = static.qfrc_inverse - static.qfrc_applied
    np.testing.assert_allclose(tau_static, inverse[list(idx.joint_dofs)], atol=1e-6)


def test_swing_trajectory_endpoints_and_apex():
    lo, td = jnp.array([0.3, 0.2, 0.0]), jnp.array([0.45, 0.25, 0.0])
    h, t_sw = 0.1, 0.4
    p0, v0 = wbc.swing_trajectory(lo, td, 0.0, t_sw, h)
    p1, v1 = wbc.swing_trajectory(lo, td, t_sw, t_sw, h)
    pm, vm = wbc.swing_trajectory(lo, td, t_sw / 2, t_sw, h)
    np.testing.assert_allclose(p0, lo, atol=1e-12)
    np.testing.assert_allclose(p1, td, atol=1e-12)
    np.testing.assert_allclose(pm, 0.5 * (lo + td) + jnp.array([0, 0, h]), atol=1e-12)
    np.testing.assert_allclose(v0[2], h * np.pi / t_sw)  # lifts off vertically
    np.testing.assert_allclose(v0[:2], 0.0, atol=1e-12)
    np.testing.assert_allclose(vm[2], 0.0, atol=1e-12)
    length = float(jnp.linalg.norm(td - lo))
    np.testing.assert_allclose(jnp.linalg.norm(vm), 0.5 * length * np.pi / t_sw)
    # Velocity is the time derivative of the position.
    t, e = 0.13, 1e-6
    pa, _ = wbc.swing_trajectory(lo, td, t - e, t_sw, h)
    pb, _ = wbc.swing_trajectory(lo, td, t + e, t_sw, h)
    _, v = wbc.swing_trajectory(lo, td, t, t_sw, h)
    np.testing.assert_allclose(v, (pb - pa) / (2 * e), atol=1e-6)
    # Stepping in place: straight up and down.
    pm, _ = wbc.swing_trajectory(lo, lo, t_sw / 2, t_sw, h)
    np.testing.assert_allclose(pm, lo + jnp.array([0, 0, h]), atol=1e-12)


def test_leg_ik_inverts_fk(hyq):
    _, _, srbd = hyq
    rng = np.random.default_rng(6)
    legs = np.arange(4)
    q = jnp.asarray(kinematics.STANDING_JOINT_ANGLES + rng.uniform(-0.2, 0.2, (4, 3)))
    qd = jnp.asarray(rng.normal(size=(4, 3)))
    euler = jnp.asarray(rng.uniform(-0.3, 0.3, 3))
    base = model.BaseState(position=jnp.array([0.2, -0.1, 0.6]), rotation=rotation_matrix(euler),
                           velocity=jnp.asarray(rng.normal(size=3)),
                           omega_body=jnp.asarray(rng.normal(size=3)))
    rel = kinematics.forward_kinematics(q, legs) + srbd.haa_in_trunk  # trunk frame
    rel_dot = jnp.einsum("fij,fj->fi", kinematics.foot_jacobian(q, legs), qd)
    feet = base.position + rel @ base.rotation.T
    feet_dot = base.velocity + (rel_dot + jnp.cross(base.omega_body, rel)) @ base.rotation.T
    q_ik, qd_ik = wbc.leg_inverse_kinematics(feet, feet_dot, base, srbd.haa_in_trunk)
    np.testing.assert_allclose(q_ik, q.reshape(-1), atol=1e-10)
    np.testing.assert_allclose(qd_ik, qd.reshape(-1), atol=1e-9)


def test_wbc_update_at_rest_is_gravity_compensation(hyq, mjx_forward):
    # Standing, desired = actual, u_d = m g / 4: the command reproduces u_d, the wrench is m g up,
    # the joint targets are the current angles and the PD adds nothing.
    m, idx, srbd = hyq
    mx, forward = mjx_forward
    dx = forward(model.standing_data(m))
    x = model.srbd_state(dx.qpos, dx.qvel, srbd.com_in_trunk)
    mg = float(srbd.robot.mass) * 9.81
    u_d = jnp.tile(jnp.array([0.0, 0.0, mg / 4]), 4)
    plan = wbc.PlanSample(state=x, forces=u_d, stage=jnp.asarray(0))
    feet = dx.site_xpos[jnp.asarray(idx.foot_sites)]
    targets = wbc.FootTargets(feet, jnp.zeros((4, 3)))
    p = wbc.default_params()
    cmd = jax.jit(
        lambda d: wbc.wbc_update(p, mx, d, idx, srbd, plan, jnp.ones(4),
                                 jnp.tile(jnp.array([0.0, 0.0, 1.0]), (4, 1)), targets)
    )(dx)
    assert int(cmd.qp_status) == Status.SUCCESS
    np.testing.assert_allclose(cmd.wrench[:3], [0, 0, mg], atol=1e-9)
    np.testing.assert_allclose(cmd.forces, u_d, atol=1e-3)
    q = model.leg_joints(dx.qpos, idx)
    np.testing.assert_allclose(cmd.joint_positions, q, atol=1e-10)
    np.testing.assert_allclose(cmd.joint_velocities, 0.0, atol=1e-10)
    tau = wbc.total_torque(cmd, q, jnp.zeros(12), p)
    np.testing.assert_allclose(tau, cmd.feedforward_torque, atol=1e-6)


def _box_distance(points, lo, hi):
    """Euclidean distance of points (K, 3) to the solid axis-aligned box [lo, hi]."""
    d = np.maximum(np.maximum(lo - points, points - hi), 0.0)
    return np.linalg.norm(d, axis=1)


_swing_path = jax.jit(jax.vmap(lambda lo, td, t, h: wbc.swing_trajectory(lo, td, t, 0.5, h)[0],
                               in_axes=(None, None, 0, None)))
_apex = jax.jit(lambda lo, td, hm, *args: wbc.swing_apex_height(
    lo, td, *wbc.swing_terrain_points(lo, td, lambda xy: terrain.height(hm, xy), args[-1]),
    *args))


def test_swing_apex_height_clears_pallet_edges():
    """Random steps down from and up onto a pallet: with the apex height of
    ``swing_apex_height`` (from the heightmap) the foot sphere of the semi-ellipse (19) stays
    off the box (distance checked against the box itself, not the map); with the fixed
    H_sw = 0.1 of (19) it hits the edge in some of the same steps; on flat ground H = H_sw."""
    radius, h_sw, clearance, h_max = 0.02, 0.1, 0.04, 0.25
    rng = np.random.default_rng(3)
    edge, hits_fixed = 1.0, 0
    for case in range(40):
        top = rng.uniform(0.13, 0.17)
        box = terrain.pallet_boxes(lengths=[1.0], heights=[top], gaps=[], start=edge - 1.0,
                                   width=1.6)
        hm = terrain.add_boxes(terrain.flat(x_range=(-0.5, 2.0), y_range=(-1, 1)), box)
        y = rng.uniform(-0.4, 0.4)
        on_top = np.array([edge - rng.uniform(0.08, 0.3), y, top + radius])
        below = np.array([edge + rng.uniform(0.06, 0.25), y + rng.uniform(-0.05, 0.05),
                          radius])
        # Even cases step down (forwards), odd ones step back up onto the pallet.
        lo, td = (on_top, below) if case % 2 == 0 else (below, on_top)
        lo, td = jnp.asarray(lo), jnp.asarray(td)
        h = float(_apex(lo, td, hm, h_sw, clearance, h_max, radius))
        assert h_sw <= h <= h_max
        times = np.linspace(0.0, 0.5, 401)
        lo_box = np.array([edge - 1.0, -0.8, -1.0])
        hi_box = np.array([edge, 0.8, top])
        for height, fixed in ((h, False), (h_sw, True)):
            path = np.asarray(_swing_path(lo, td, times, height))
            gap = _box_distance(path, lo_box, hi_box).min() - radius
            if fixed:
                hits_fixed += gap < -1e-3
            else:
                assert gap > -1e-6, (case, h, gap)
    assert hits_fixed > 0  # the check can fail: the paper's fixed height clips edges
    # Flat ground (and stepping in place): the apex height stays H_sw.
    hm = terrain.flat(x_range=(-0.5, 2.0), y_range=(-1, 1))
    for td in (jnp.array([0.3, 0.05, radius]), jnp.array([0.0, 0.0, radius])):
        lo = jnp.array([0.0, 0.0, radius])
        assert float(_apex(lo, td, hm, h_sw, clearance, h_max, radius)) == h_sw
