"""HyQ leg kinematics (nmpc_jax.kinematics) against the URDF joint chain evaluated in numpy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax import kinematics

jax.config.update("jax_enable_x64", True)

LEGS = jnp.arange(4)
fk = jax.jit(kinematics.forward_kinematics)
ik = jax.jit(kinematics.inverse_kinematics)
jacobian = jax.jit(kinematics.foot_jacobian)

# Joint origins (rpy, xyz) of hyq_no_sensors.urdf relative to the HAA joint; all joint axes z.
HAA_RPY = {0: (0, np.pi / 2, np.pi), 1: (0, np.pi / 2, 0), 2: (0, np.pi / 2, np.pi),
           3: (0, np.pi / 2, 0)}
HFE_RPY = {0: (np.pi / 2, 0, 0), 1: (-np.pi / 2, 0, 0), 2: (np.pi / 2, 0, 0), 3: (-np.pi / 2, 0, 0)}


def _rpy(r, p, y):
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _transform(xyz, rot):
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rot, xyz
    return t


def urdf_foot(q, leg):
    chain = (
        _transform([0, 0, 0], _rpy(*HAA_RPY[leg])) @ _transform([0, 0, 0], _rpy(0, 0, q[0]))
        @ _transform([0.08, 0, 0], _rpy(*HFE_RPY[leg])) @ _transform([0, 0, 0], _rpy(0, 0, q[1]))
        @ _transform([0.35, 0, 0], np.eye(3)) @ _transform([0, 0, 0], _rpy(0, 0, q[2]))
        @ _transform([0.346, 0, 0], np.eye(3))
    )
    return chain[:3, 3]


def random_joints(rng, n):
    return rng.uniform(kinematics.JOINT_LOWER, kinematics.JOINT_UPPER, size=(n, 4, 3))


def test_forward_kinematics_matches_urdf_chain():
    rng = np.random.default_rng(0)
    q = random_joints(rng, 25)
    got = np.asarray(fk(q, LEGS))
    want = np.array([[urdf_foot(q[k, leg], leg) for leg in range(4)] for k in range(25)])
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_standing_pose_puts_feet_at_the_srdf_height():
    feet = np.asarray(fk(kinematics.STANDING_JOINT_ANGLES, LEGS))
    # SRDF standing pose: trunk 0.5775 m above the feet (HAA joints at trunk height z = 0).
    np.testing.assert_allclose(feet[:, 2], -0.5775, atol=1e-3)
    assert np.all(feet[[0, 2], 1] > 0) and np.all(feet[[1, 3], 1] < 0)  # HAA -0.2: feet outward


def test_ik_inverts_fk_over_the_joint_limited_workspace():
    rng = np.random.default_rng(1)
    q = random_joints(rng, 400)
    below_hip = np.array([[urdf_foot(q[k, leg], leg)[2] < 0.0 for leg in range(4)]
                          for k in range(400)])
    assert below_hip.mean() > 0.9
    q_back = np.asarray(ik(fk(q, LEGS), LEGS))
    # With the foot below the hip, the "X" branch inside the limits is the only solution.
    np.testing.assert_allclose(q_back[below_hip], q[below_hip], atol=1e-9)
    assert np.all(kinematics.within_limits(q_back[below_hip], np.nonzero(below_hip)[1]))


def test_fk_of_ik_is_identity_on_reachable_points():
    rng = np.random.default_rng(2)
    # Feet below the hip, at distances from the HFE joint the leg can reach.
    p = rng.uniform([-0.3, -0.25, -0.65], [0.3, 0.25, -0.3], size=(300, 4, 3))
    np.testing.assert_allclose(fk(ik(p, LEGS), LEGS), p, atol=1e-10)


def test_jacobian_matches_central_finite_differences():
    rng = np.random.default_rng(3)
    q = random_joints(rng, 10)
    got = np.asarray(jacobian(q, LEGS))
    h = 1e-6
    for k in range(10):
        for leg in range(4):
            fd = np.stack(
                [(urdf_foot(q[k, leg] + h * e, leg) - urdf_foot(q[k, leg] - h * e, leg)) / (2 * h)
                 for e in np.eye(3)], axis=-1)
            np.testing.assert_allclose(got[k, leg], fd, atol=1e-8)


def test_x_configuration_and_limits():
    q = kinematics.inverse_kinematics(jnp.array([[0.0, 0.0, -0.55]] * 4), LEGS)
    assert np.all(q[:2, 2] < 0) and np.all(q[2:, 2] > 0)  # front knees back, hind knees forward
    assert np.all(kinematics.within_limits(q, LEGS))
    outside = kinematics.STANDING_JOINT_ANGLES.copy()
    outside[1, 0] = 0.6  # RF HAA above 0.4363 rad
    np.testing.assert_array_equal(kinematics.within_limits(outside, LEGS),
                                  [True, False, True, True])


def test_bad_input_raises_value_error():
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        kinematics.forward_kinematics(jnp.zeros(2), 0)
    with pytest.raises(ValueError, match="leg must be an integer index 0..3"):
        kinematics.inverse_kinematics(jnp.zeros(3), 4)
    with pytest.raises(ValueError, match="leg must be an integer index 0..3"):
        kinematics.foot_jacobian(jnp.zeros(3), 1.5)
