"""The HyQ MJCF: loads in MuJoCo C and MJX, matches nmpc_jax.kinematics, SRBD parameters."""

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from nmpc_jax import kinematics, model, ocp, robot
from nmpc_jax.rotations import rotation_matrix


@pytest.fixture(scope="module")
def mj_model():
    return model.load_model("flat")


def test_loads_in_c_and_mjx(mj_model):
    assert (mj_model.nq, mj_model.nv, mj_model.nu) == (19, 18, 12)
    assert mj_model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    np.testing.assert_allclose(mj_model.actuator_ctrlrange, [[-150.0, 150.0]] * 12)
    mx = model.put_model(mj_model)
    assert mx.nv == 18
    data = model.standing_data(mj_model)
    # Standing keyframe: the four feet (and nothing else) touch the floor.
    geoms = {int(g) for c in data.contact[: data.ncon] for g in (c.geom1, c.geom2)}
    idx = model.model_indices(mj_model)
    floor = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    assert geoms == set(idx.foot_geoms) | {floor}


def test_only_feet_and_trunk_collide(mj_model):
    idx = model.model_indices(mj_model)
    colliding = {g for g in range(mj_model.ngeom) if mj_model.geom_contype[g]}
    trunk = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, "trunk")
    assert colliding == set(idx.foot_geoms) | {trunk}
    assert all(mj_model.geom_conaffinity[g] == 0 for g in colliding)


def test_standing_keyframe_matches_kinematics(mj_model):
    idx = model.model_indices(mj_model)
    data = model.standing_data(mj_model)
    q = data.qpos[list(idx.joint_qpos)].reshape(4, 3)
    np.testing.assert_allclose(q, kinematics.STANDING_JOINT_ANGLES)
    feet = data.site_xpos[list(idx.foot_sites)]
    np.testing.assert_allclose(feet[:, 2], robot.HYQ_FOOT_RADIUS, atol=1e-4)


def test_mujoco_fk_equals_kinematics(mj_model):
    rng = np.random.default_rng(0)
    idx = model.model_indices(mj_model)
    data = mujoco.MjData(mj_model)
    for _ in range(10):
        q = rng.uniform(kinematics.JOINT_LOWER, kinematics.JOINT_UPPER)
        euler = rng.uniform(-0.4, 0.4, 3)
        rot = np.asarray(rotation_matrix(jnp.asarray(euler)))
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, rot.reshape(-1))
        base = rng.uniform(-1, 1, 3)
        data.qpos[:3], data.qpos[3:7] = base, quat
        data.qpos[list(idx.joint_qpos)] = q.reshape(-1)
        mujoco.mj_kinematics(mj_model, data)
        feet = data.site_xpos[list(idx.foot_sites)]
        rel = np.asarray(kinematics.forward_kinematics(jnp.asarray(q), np.arange(4)))
        expected = base + (robot.HYQ_HAA_IN_TRUNK + rel) @ rot.T
        np.testing.assert_allclose(feet, expected, atol=1e-9)


def test_srbd_parameters_match_notes(mj_model):
    params = model.srbd_parameters(mj_model)
    r = params.robot
    # shared/NOTES-stack.md: 86.756 kg; inertia about the CoM at the standing pose.
    np.testing.assert_allclose(r.mass, 86.756, rtol=1e-9)
    notes = np.array([[4.08, 0.006, -0.369], [0.006, 11.39, -0.068], [-0.369, -0.068, 12.60]])
    np.testing.assert_allclose(np.diag(r.inertia), np.diag(notes), rtol=0.02)
    np.testing.assert_allclose(r.inertia, notes, atol=0.01)
    np.testing.assert_allclose(params.haa_in_trunk, robot.HYQ_HAA_IN_TRUNK, atol=1e-12)
    # Legs are symmetric in x-y about the trunk origin: only the trunk CoM shifts the CoM in x-y.
    np.testing.assert_allclose(params.com_in_trunk[:2], np.array([0.056, 0.0215]) * 60.96 / 86.756,
                               atol=2e-3)
    assert -0.06 < params.com_in_trunk[2] < -0.03  # legs hang below the trunk
    np.testing.assert_allclose(r.hip_offsets, params.haa_in_trunk - params.com_in_trunk)
    md = ocp.make_model_data(r, horizon=3)
    assert md.inertia.shape == (3, 3, 3) and md.hip_offsets.shape == (3, 4, 3)


def test_srbd_state_of_standing(mj_model):
    params = model.srbd_parameters(mj_model)
    data = model.standing_data(mj_model)
    data.qvel[:6] = [0.1, 0.0, 0.0, 0.0, 0.0, 0.3]
    x = np.asarray(model.srbd_state(jnp.asarray(data.qpos), jnp.asarray(data.qvel),
                                    params.com_in_trunk))
    mujoco.mj_forward(mj_model, data)
    np.testing.assert_allclose(x[0:3], data.subtree_com[1], atol=1e-12)
    c = np.asarray(params.com_in_trunk)
    np.testing.assert_allclose(x[3:6], [0.1 - 0.3 * c[1], 0.3 * c[0], 0.0], atol=1e-12)
    np.testing.assert_allclose(x[6:12], [0, 0, 0, 0, 0, 0.3], atol=1e-12)


def test_boxes_scene_builder():
    spec = model.scene_spec("flat")
    model.add_boxes(spec, [[1.0, 0.0, 0.1]], [[0.6, 0.4, 0.1]], yaws=[0.3])
    m = spec.compile()
    box = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "box0")
    assert box >= 0 and m.geom_conaffinity[box] == 1 and m.geom_contype[box] == 0
    with pytest.raises(ValueError):
        model.add_boxes(spec, [[1.0, 0.0]], [[0.6, 0.4]])


def test_robot_module_equals_mujoco_srbd(mj_model):
    # robot.py parses the MJCF with the stdlib; model.srbd_parameters asks MuJoCo: one source
    # (the XML), two independent computations.
    params = model.srbd_parameters(mj_model)
    r = robot.hyq_params()
    np.testing.assert_allclose(r.mass, params.robot.mass, rtol=1e-12)
    np.testing.assert_allclose(r.inertia, params.robot.inertia, atol=1e-10)
    np.testing.assert_allclose(r.hip_offsets, params.robot.hip_offsets, atol=1e-12)
    np.testing.assert_allclose(robot.HYQ_COM_IN_TRUNK, params.com_in_trunk, atol=1e-12)
    np.testing.assert_allclose(r.gravity, mj_model.opt.gravity)
    np.testing.assert_allclose(robot.HYQ_STANDING_JOINT_ANGLES, kinematics.STANDING_JOINT_ANGLES)
    idx = model.model_indices(mj_model)
    joints = [int(mj_model.dof_jntid[d]) for d in idx.joint_dofs]
    np.testing.assert_allclose(robot.HYQ_JOINT_LOWER.reshape(-1), mj_model.jnt_range[joints, 0])
    np.testing.assert_allclose(robot.HYQ_JOINT_UPPER.reshape(-1), mj_model.jnt_range[joints, 1])
    np.testing.assert_allclose(kinematics.JOINT_LOWER, robot.HYQ_JOINT_LOWER)
    np.testing.assert_allclose(kinematics.JOINT_UPPER, robot.HYQ_JOINT_UPPER)
    data = model.standing_data(mj_model)
    np.testing.assert_allclose(robot.HYQ_STANDING_HEIGHT + robot.HYQ_FOOT_RADIUS,
                               data.qpos[2], atol=1e-12)
    np.testing.assert_allclose(robot.HYQ_FOOT_RADIUS, mj_model.geom_size[idx.foot_geoms[0], 0])
