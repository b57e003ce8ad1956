"""HyQ parameters for the single-rigid-body model (paper section III-B, VIII-A).

Sources of the numbers: the public HyQ URDF (Gepetto/example-robot-data,
``robots/hyq_description/robots/hyq_no_sensors.urdf``; upstream iit-DLSLab/hyq-description,
Apache-2.0) and its SRDF standing pose, as summarised in ``shared/NOTES-stack.md``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from nmpc_jax.types import RobotParams

NUM_LEGS = 4
LEG_NAMES = ("LF", "RF", "LH", "RH")

# Paper section VIII-A: "HyQ robot of mass m = 87 kg" (URDF total 86.756 kg).
HYQ_MASS = 87.0

# Whole-body inertia about the CoM in the default (standing) configuration of Fig. 3, CoM frame
# [kg m^2]: composite of the URDF links at the SRDF standing pose (HAA -0.2, HFE +-0.75,
# KFE -+1.5).  Close to the single-rigid-body HyQ of orsoromeo/towr (3.94, 11.17, 12.52).
HYQ_INERTIA = np.array(
    [[4.08, 0.006, -0.369],
     [0.006, 11.39, -0.068],
     [-0.369, -0.068, 12.60]]
)

# HAA joint positions in the trunk frame (URDF): (+-0.3735, +-0.207, 0), order LF, RF, LH, RH.
HYQ_HAA_IN_TRUNK = np.array(
    [[0.3735, 0.207, 0.0],
     [0.3735, -0.207, 0.0],
     [-0.3735, 0.207, 0.0],
     [-0.3735, -0.207, 0.0]]
)
# Whole-body CoM in the trunk frame.  The legs are placed symmetrically about the trunk origin in
# x and y, so only the trunk (60.96 kg, CoM (0.056, 0.0215, 0.00358)) shifts the CoM in x-y; the
# vertical shift from the legs hanging below the trunk is neglected here (a few cm).
HYQ_COM_IN_TRUNK = np.array([0.056 * 60.96 / 86.756, 0.0215 * 60.96 / 86.756, 0.0])
HYQ_HIP_OFFSETS = HYQ_HAA_IN_TRUNK - HYQ_COM_IN_TRUNK

# Link lengths (URDF): HAA->HFE 0.08 m, thigh 0.35 m, shank 0.346 m to the foot centre.
HYQ_HAA_TO_HFE = 0.08
HYQ_THIGH_LENGTH = 0.35
HYQ_SHANK_LENGTH = 0.346
HYQ_FOOT_RADIUS = 0.02175
# SRDF standing pose: trunk height 0.5775 m.
HYQ_STANDING_HEIGHT = 0.5775

GRAVITY = np.array([0.0, 0.0, -9.81])


def hyq_params(dtype=jnp.float64) -> RobotParams:
    """HyQ defaults (paper VIII-A and the public URDF); see the module docstring for sources."""
    return RobotParams(
        mass=jnp.asarray(HYQ_MASS, dtype),
        inertia=jnp.asarray(HYQ_INERTIA, dtype),
        hip_offsets=jnp.asarray(HYQ_HIP_OFFSETS, dtype),
        gravity=jnp.asarray(GRAVITY, dtype),
    )
