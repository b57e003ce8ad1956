"""Rotations (Appendix A), SRBD dynamics (eq. 3-5) and the discretisations (section VIII-A1)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax import rotations
from nmpc_jax.dynamics import srbd_dynamics
from nmpc_jax.integrators import Integrator, discretize, discretize_with_jacobians
from nmpc_jax.robot import hyq_params

RNG = np.random.default_rng(7)


def _random_euler(rng):
    return jnp.asarray(rng.uniform([-0.5, -0.5, -np.pi], [0.5, 0.5, np.pi]))


def _vee(m):
    return np.array([m[2, 1], m[0, 2], m[1, 0]])


def _axis_rotation(axis, angle):
    c, s = np.cos(angle), np.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_rotation_matrix_is_zyx_composition():
    for _ in range(5):
        e = np.asarray(_random_euler(RNG))
        expected = _axis_rotation("z", e[2]) @ _axis_rotation("y", e[1]) @ _axis_rotation("x", e[0])
        np.testing.assert_allclose(rotations.rotation_matrix(jnp.asarray(e)), expected, atol=1e-14)


def test_euler_rate_matrices_match_rotation_derivative():
    """omega_world = E Phi_dot (22) and C omega = E' Phi_dot (23), with omega from dR/dt R^T."""
    h = 1e-6
    for _ in range(5):
        e = _random_euler(RNG)
        rate = jnp.asarray(RNG.standard_normal(3))
        r_dot = (rotations.rotation_matrix(e + h * rate) - rotations.rotation_matrix(e - h * rate)) / (
            2 * h
        )
        rot = np.asarray(rotations.rotation_matrix(e))
        omega_world = _vee(np.asarray(r_dot) @ rot.T)
        np.testing.assert_allclose(rotations.euler_rates_matrix(e) @ rate, omega_world, atol=1e-8)
        np.testing.assert_allclose(
            rotations.conjugate_euler_rates_matrix(e) @ rate, rot.T @ omega_world, atol=1e-8
        )
        np.testing.assert_allclose(
            rotations.euler_rates_from_body_omega(e, rot.T @ omega_world), rate, atol=1e-7
        )
        np.testing.assert_allclose(
            rotations.euler_rates_from_world_omega(e, omega_world), rate, atol=1e-7
        )


def test_rotation_vector_inverts_axis_angle():
    for angle in (1e-9, 1e-3, 0.5, 2.0, 3.0):
        axis = RNG.standard_normal(3)
        axis /= np.linalg.norm(axis)
        k = np.asarray(rotations.skew(jnp.asarray(axis)))
        rot = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k  # Rodrigues
        np.testing.assert_allclose(rotations.rotation_vector(jnp.asarray(rot)), angle * axis, atol=1e-9)


def test_contact_frame_is_orthonormal_with_normal_as_z():
    for normal in ([0.0, 0.0, 1.0], [0.3, -0.2, 0.9], [0.95, 0.1, 0.2], [0.0, -0.57, 0.82]):
        frame = np.asarray(rotations.contact_frame(jnp.asarray(normal)))
        np.testing.assert_allclose(frame.T @ frame, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(frame), 1.0, atol=1e-12)
        np.testing.assert_allclose(frame[:, 2], np.asarray(normal) / np.linalg.norm(normal), atol=1e-12)


def _random_problem(rng, flags=None):
    params = hyq_params()
    x = jnp.asarray(
        np.concatenate([
            rng.standard_normal(3) * 0.1 + [0, 0, 0.55],
            rng.standard_normal(3) * 0.3,
            np.asarray(_random_euler(rng)) * 0.5,
            rng.standard_normal(3) * 0.5,
        ])
    )
    u = jnp.asarray(rng.standard_normal(12) * 30 + np.tile([0, 0, 210.0], 4))
    feet = jnp.asarray(np.asarray(params.hip_offsets) * [1, 1, 0] + rng.standard_normal((4, 3)) * 0.05)
    flags = jnp.asarray(rng.integers(0, 2, 4).astype(float) if flags is None else flags)
    return x, u, feet, flags, params


def test_srbd_matches_newton_euler_in_the_world_frame():
    """Independent check of (3): d/dt (m v) = m g + sum f and d/dt (R I R^T omega_w) = sum r x f,
    differentiated numerically along the model's own flow."""
    h = 1e-6
    for _ in range(5):
        x, u, feet, flags, params = _random_problem(RNG)

        def momenta(x_):
            rot = rotations.rotation_matrix(x_[6:9])
            return params.mass * x_[3:6], rot @ params.inertia @ x_[9:12]

        xdot = srbd_dynamics(x, u, feet, flags, params)
        lin_p, ang_p = momenta(x + h * xdot)
        lin_m, ang_m = momenta(x - h * xdot)
        forces = np.asarray(u).reshape(4, 3) * np.asarray(flags)[:, None]
        levers = np.asarray(feet) - np.asarray(x[0:3])
        np.testing.assert_allclose(
            (lin_p - lin_m) / (2 * h), forces.sum(0) + params.mass * np.asarray(params.gravity), atol=1e-5
        )
        np.testing.assert_allclose(
            (ang_p - ang_m) / (2 * h), np.cross(levers, forces).sum(0), atol=1e-5
        )
        np.testing.assert_allclose(xdot[0:3], x[3:6])


def test_swing_forces_have_no_effect():
    x, u, feet, _, params = _random_problem(RNG)
    flags = jnp.asarray([1.0, 0.0, 1.0, 0.0])
    u2 = u.reshape(4, 3).at[1].set(123.0).at[3].set(-55.0).reshape(-1)
    np.testing.assert_array_equal(
        srbd_dynamics(x, u, feet, flags, params), srbd_dynamics(x, u2, feet, flags, params)
    )


@jax.jit(static_argnames=("method",))
def _integrate(method, x, u, args, total, steps):
    dt = total / steps
    return jax.lax.fori_loop(
        0, steps, lambda _, x_: discretize(srbd_dynamics, x_, u, args, dt, method, 6), x
    )


@pytest.mark.parametrize("method,order", [(Integrator.IMPLICIT_MIDPOINT, 2), (Integrator.RK4, 4),
                                          (Integrator.EULER, 1)])
def test_integrator_convergence_order(method, order):
    x, u, feet, flags, params = _random_problem(np.random.default_rng(3), flags=[1.0, 1.0, 1.0, 0.0])
    args = (feet, flags, params)
    total = 0.32
    reference = _integrate(Integrator.RK4, x, u, args, total, 512)
    errors = [float(jnp.max(jnp.abs(_integrate(method, x, u, args, total, n) - reference)))
              for n in (8, 16, 32)]
    rates = np.log2(np.asarray(errors[:-1]) / np.asarray(errors[1:]))
    assert np.all(np.abs(rates - order) < 0.3), (errors, rates)


def test_implicit_midpoint_solves_its_equation():
    x, u, feet, flags, params = _random_problem(RNG)
    dt = jnp.asarray(0.04)
    z = discretize(srbd_dynamics, x, u, (feet, flags, params), dt, Integrator.IMPLICIT_MIDPOINT, 4)
    residual = z - x - dt * srbd_dynamics(0.5 * (x + z), u, feet, flags, params)
    assert float(jnp.max(jnp.abs(residual))) < 1e-13


@pytest.mark.parametrize("method", list(Integrator))
def test_discrete_jacobians_match_finite_differences(method):
    x, u, feet, flags, params = _random_problem(RNG)
    dt = jnp.asarray(0.04)

    @jax.jit
    def f(x_, u_, mass):
        p = params._replace(mass=mass)
        return discretize(srbd_dynamics, x_, u_, (feet, flags, p), dt, method, 4)

    a_mat, b_mat, dmass = jax.jacfwd(f, argnums=(0, 1, 2))(x, u, params.mass)
    # Reverse mode through the implicit-function rule must agree with forward mode.
    a_rev = jax.jacrev(f, argnums=0)(x, u, params.mass)
    np.testing.assert_allclose(a_rev, a_mat, atol=1e-12)
    h = 1e-6
    eye_x, eye_u = np.eye(12), np.eye(12)
    fd_a = np.stack([(f(x + h * eye_x[i], u, params.mass) - f(x - h * eye_x[i], u, params.mass)) / (2 * h)
                     for i in range(12)], axis=1)
    fd_b = np.stack([(f(x, u + h * 100 * eye_u[i], params.mass) - f(x, u - h * 100 * eye_u[i], params.mass))
                     / (200 * h) for i in range(12)], axis=1)
    fd_m = (f(x, u, params.mass + 1e-4) - f(x, u, params.mass - 1e-4)) / 2e-4
    np.testing.assert_allclose(a_mat, fd_a, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(b_mat, fd_b, rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(dmass, fd_m, rtol=1e-5, atol=1e-10)
    # The explicit (x_next, A, B) of the RTI's linearisation: the same step and derivatives.
    z, a_exp, b_exp = jax.jit(lambda x_, u_: discretize_with_jacobians(
        srbd_dynamics, x_, u_, (feet, flags, params), dt, method, 4))(x, u)
    np.testing.assert_allclose(z, f(x, u, params.mass), rtol=0, atol=1e-14)
    np.testing.assert_allclose(a_exp, a_mat, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b_exp, b_mat, rtol=0, atol=1e-14)
    np.testing.assert_allclose(a_exp, fd_a, rtol=1e-6, atol=1e-8)


def test_stage_gauss_newton_equals_the_full_least_squares_products():
    """``ocp.stage_gauss_newton`` against 2 J^T W J and 2 J^T W r formed from jax.jacfwd of
    the whole stacked residual (48 rows, both arguments), on random stages: tilted contact
    normals, mixed contact flags, random weights, off-reference states and forces."""
    from nmpc_jax import ocp as ocp_lib

    rng = np.random.default_rng(11)
    n = 6
    model = ocp_lib.make_model_data(hyq_params(), n)
    normals = rng.normal([0.0, 0.0, 1.0], 0.3, size=(n, 4, 3))
    stage = ocp_lib.make_stage_data(
        jnp.asarray(rng.normal(size=(n + 1, 12))),
        jnp.asarray(rng.normal([0.0, 0.0, -0.5], 0.3, size=(n, 4, 3))),
        jnp.asarray(rng.integers(0, 2, size=(n, 4))), model=model,
        contact_normals=jnp.asarray(normals),
    )
    base = ocp_lib.default_weights(n)
    weights = base._replace(**{
        name: jnp.asarray(rng.uniform(0.1, 10.0, np.shape(getattr(base, name))))
        for name in ("state", "force", "mobility", "robustness", "rho")})
    ocp = ocp_lib.make_ocp(stage, model=model, weights=weights)
    m, w, s = ocp_lib.stage_slices(ocp)
    xs = jnp.asarray(np.concatenate([rng.normal(size=(n, 6)), _random_euler(rng)[None].repeat(n, 0),
                                     rng.normal(size=(n, 3))], axis=1))
    us = jnp.asarray(rng.normal(0.0, 100.0, size=(n, 12)))

    def reference(x, u, m_, w_, s_):
        r = ocp_lib.stage_residual(x, u, m_, s_)
        jx, ju = jax.jacfwd(ocp_lib.stage_residual, argnums=(0, 1))(x, u, m_, s_)
        wt = ocp_lib.stage_residual_weights(w_, s_)
        return (2 * jx.T @ (wt[:, None] * jx), 2 * ju.T @ (wt[:, None] * ju),
                2 * jx.T @ (wt * r), 2 * ju.T @ (wt * r), 2 * ju.T @ (wt[:, None] * jx))

    ours = jax.jit(jax.vmap(ocp_lib.stage_gauss_newton))(xs, us, m, w, s)
    ref = jax.jit(jax.vmap(reference))(xs, us, m, w, s)
    for a, b in zip(ours, ref[:4]):
        scale = float(np.max(np.abs(b)))
        assert scale > 0
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * scale)
    # The cost is separable: no cross term S.
    assert float(np.max(np.abs(ref[4]))) <= 1e-13 * float(np.max(np.abs(ref[0])))
