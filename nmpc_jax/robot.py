"""HyQ parameters for the single-rigid-body model (paper section III-B, VIII-A), read from the MJCF.

One source of truth: every number here is computed from ``nmpc_jax/assets/hyq.xml`` (which cites
the public HyQ URDF it was copied from), parsed with the standard library so the core package
does not need MuJoCo.  ``nmpc_jax.model.srbd_parameters`` computes the same quantities with
MuJoCo (``mj_forward`` at the keyframe); ``tests/test_hyq_model.py`` checks that both agree.

Composite rigid body at the "stand" keyframe (the default configuration of Fig. 3): forward
kinematics of the body tree, body pose  T_child = T_parent * (pos, R(euler)) * R_z(q) for a
hinge about the body's z axis (every joint of hyq.xml), then

    m = sum m_b,   c = sum m_b x_b / m,
    I_c = sum R_b I_b R_b^T + m_b (|r_b|^2 I - r_b r_b^T),   r_b = x_b - c,

with x_b, R_b the world position / orientation of body b's inertial frame and I_b its
``fullinertia``.  Everything is expressed in the trunk frame (identity in the keyframe).  The
MJCF's ``eulerseq="XYZ"`` (upper case: fixed axes) gives R(euler) = R_z(c) R_y(b) R_x(a).

Paper section VIII-A gives "m = 87 kg"; the URDF (and so the MJCF) sums to 86.756 kg, which is
what the model uses so the NMPC and the MJX plant agree.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ElementTree

import jax.numpy as jnp
import numpy as np

from nmpc_jax.types import RobotParams

NUM_LEGS = 4
LEG_NAMES = ("LF", "RF", "LH", "RH")
HYQ_XML = os.path.join(os.path.dirname(__file__), "assets", "hyq.xml")
STAND_KEYFRAME = "stand"
# MuJoCo's default gravity (hyq.xml does not override it).
GRAVITY = np.array([0.0, 0.0, -9.81])


def _floats(text: str) -> np.ndarray:
    return np.asarray([float(v) for v in text.split()])


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _full_inertia(values: np.ndarray) -> np.ndarray:
    ixx, iyy, izz, ixy, ixz, iyz = values
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def _body_rotation(body, compiler) -> np.ndarray:
    if "euler" not in body.attrib:
        return np.eye(3)
    if compiler.get("eulerseq") != "XYZ" or compiler.get("angle") != "radian":
        raise ValueError("robot.py expects hyq.xml with compiler angle='radian' eulerseq='XYZ'.")
    a, b, c = _floats(body.get("euler"))
    return _rot_z(c) @ _rot_y(b) @ _rot_x(a)


def parse_mjcf(path: str = HYQ_XML) -> dict:
    """Composite rigid body and leg geometry of a HyQ MJCF at its "stand" keyframe (module
    docstring).  Returns a dict of NumPy arrays / floats (trunk frame)."""
    root = ElementTree.parse(path).getroot()
    compiler = root.find("compiler")
    key = next((k for k in root.iter("key") if k.get("name") == STAND_KEYFRAME), None)
    if key is None:
        raise ValueError(f"{path} has no keyframe {STAND_KEYFRAME!r}.")
    qpos = _floats(key.get("qpos"))
    trunk = next(b for b in root.iter("body") if b.get("name") == "trunk")
    foot_default = next(d for d in root.iter("default") if d.get("class") == "foot")
    foot_radius = float(foot_default.find("geom").get("size"))

    masses, coms, inertias = [], [], []
    joints, anchors, bodies = {}, {}, {}
    qpos_index = [7]  # after the free joint (3 position + 4 quaternion)

    def visit(body, rot, pos):
        joint = body.find("joint")
        if joint is not None:
            q = qpos[qpos_index[0]]
            qpos_index[0] += 1
            joints[joint.get("name")] = (q, _floats(joint.get("range", "nan nan")))
            anchors[joint.get("name")] = pos.copy()
            rot = rot @ _rot_z(q)
        bodies[body.get("name")] = (rot, pos)
        inertial = body.find("inertial")
        masses.append(float(inertial.get("mass")))
        coms.append(pos + rot @ _floats(inertial.get("pos")))
        inertias.append(rot @ _full_inertia(_floats(inertial.get("fullinertia"))) @ rot.T)
        for child in body.findall("body"):
            child_pos = pos + rot @ _floats(child.get("pos"))
            visit(child, rot @ _body_rotation(child, compiler), child_pos)

    # Trunk frame = world frame of the keyframe, up to the trunk position (quaternion 1 0 0 0).
    if not np.allclose(qpos[3:7], [1.0, 0.0, 0.0, 0.0]):
        raise ValueError("the 'stand' keyframe must have the identity trunk orientation.")
    visit(trunk, np.eye(3), np.zeros(3))
    m = np.asarray(masses)
    x = np.asarray(coms)
    mass = float(m.sum())
    com = (m[:, None] * x).sum(0) / mass
    r = x - com
    inertia = sum(inertias) + np.einsum("b,bij->ij", m, (r * r).sum(1)[:, None, None] * np.eye(3)
                                        - r[:, :, None] * r[:, None, :])

    def site_pos(leg):
        site = next(s for s in root.iter("site") if s.get("name") == f"{leg}_foot")
        return _floats(site.get("pos"))

    leg_joints = [f"{leg}_{j}" for leg in LEG_NAMES for j in ("HAA", "HFE", "KFE")]
    q_stand = np.asarray([joints[n][0] for n in leg_joints]).reshape(NUM_LEGS, 3)
    ranges = np.asarray([joints[n][1] for n in leg_joints]).reshape(NUM_LEGS, 3, 2)
    haa = np.stack([anchors[f"{leg}_HAA"] for leg in LEG_NAMES])
    thigh = _floats(next(b for b in root.iter("body") if b.get("name") == "LF_thigh").get("pos"))
    shank = _floats(next(b for b in root.iter("body") if b.get("name") == "LF_shank").get("pos"))
    return {
        "mass": mass,
        "com_in_trunk": com,
        "inertia": 0.5 * (inertia + inertia.T),
        "haa_in_trunk": haa,
        "haa_to_hfe": float(np.linalg.norm(thigh)),
        "thigh_length": float(np.linalg.norm(shank)),
        "shank_length": float(np.linalg.norm(site_pos("LF"))),
        "foot_radius": foot_radius,
        "standing_trunk_height": float(qpos[2]),
        "standing_joint_angles": q_stand,
        "joint_lower": ranges[..., 0],
        "joint_upper": ranges[..., 1],
    }


_HYQ = parse_mjcf()

HYQ_MASS = _HYQ["mass"]
# Whole-body inertia about the CoM in the default (standing) configuration of Fig. 3, CoM frame.
HYQ_INERTIA = _HYQ["inertia"]
# HAA joint positions in the trunk frame, order LF, RF, LH, RH.
HYQ_HAA_IN_TRUNK = _HYQ["haa_in_trunk"]
# Whole-body CoM in the trunk frame (legs included, so it lies a few cm below the trunk origin).
HYQ_COM_IN_TRUNK = _HYQ["com_in_trunk"]
HYQ_HIP_OFFSETS = HYQ_HAA_IN_TRUNK - HYQ_COM_IN_TRUNK
HYQ_HAA_TO_HFE = _HYQ["haa_to_hfe"]
HYQ_THIGH_LENGTH = _HYQ["thigh_length"]
HYQ_SHANK_LENGTH = _HYQ["shank_length"]
HYQ_FOOT_RADIUS = _HYQ["foot_radius"]
# Trunk height with the foot centres at z = 0 (the SRDF standing height; the keyframe stands
# the foot spheres on the floor, one radius higher).
HYQ_STANDING_HEIGHT = _HYQ["standing_trunk_height"] - HYQ_FOOT_RADIUS
HYQ_STANDING_JOINT_ANGLES = _HYQ["standing_joint_angles"]
HYQ_JOINT_LOWER = _HYQ["joint_lower"]
HYQ_JOINT_UPPER = _HYQ["joint_upper"]


def hyq_params(dtype=jnp.float64) -> RobotParams:
    """HyQ SRBD parameters of the MJCF (module docstring): mass, inertia about the CoM and hip
    offsets from the CoM in the CoM (= trunk) frame, gravity."""
    return RobotParams(
        mass=jnp.asarray(HYQ_MASS, dtype),
        inertia=jnp.asarray(HYQ_INERTIA, dtype),
        hip_offsets=jnp.asarray(HYQ_HIP_OFFSETS, dtype),
        gravity=jnp.asarray(GRAVITY, dtype),
    )
