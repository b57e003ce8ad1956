"""Single-rigid-body dynamics in the CoM frame, eq. (3)-(5)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nmpc_jax.precision import full_precision
from nmpc_jax.rotations import euler_rates_from_body_omega, rotation_matrix
from nmpc_jax.types import Array, RobotParams


def inverse_3x3(m: Array) -> Array:
    """Closed-form inverse of a 3x3 matrix (adjugate / determinant): a handful of fused
    element-wise operations instead of a LAPACK call per stage and tangent."""
    cof = jnp.stack(
        [jnp.cross(m[1], m[2]), jnp.cross(m[2], m[0]), jnp.cross(m[0], m[1])], axis=-1
    )
    return cof / jnp.dot(m[0], cof[:, 0])


@full_precision
def srbd_dynamics(
    x: Array, u: Array, foot_positions: Array, contact_flags: Array, params: RobotParams
) -> Array:
    """x_dot = g(x, u, a) of eq. (4).

    x:              (12,)  (p_c, v_c, Phi, C omega)
    u:              (12,)  world-frame forces of LF, RF, LH, RH
    foot_positions: (4, 3) world frame
    contact_flags:  (4,)   delta_i multiplies f_i, so swing-foot forces have no effect
    returns         (12,)
    """
    with jax.named_scope("srbd_dynamics"):
        p, v, euler, omega = x[0:3], x[3:6], x[6:9], x[9:12]
        forces = u.reshape(4, 3) * contact_flags[:, None]
        rot = rotation_matrix(euler)
        # (3a): m v_dot = m g + sum delta_i f_i.
        v_dot = jnp.sum(forces, axis=0) / params.mass + params.gravity
        # (3b) in the CoM frame: I w_dot + w x I w = sum delta_i C p_cf,i x C f_i, which is
        # C (sum delta_i p_cf,i x f_i): a rotation commutes with the cross product, so the
        # world-frame torque is rotated once instead of the 8 levers and forces.
        torque = jnp.sum(jnp.cross(foot_positions - p, forces), axis=0) @ rot
        inertia_omega = params.inertia @ omega
        omega_dot = inverse_3x3(params.inertia) @ (torque - jnp.cross(omega, inertia_omega))
        euler_dot = euler_rates_from_body_omega(euler, omega)
        return jnp.concatenate([v, v_dot, euler_dot, omega_dot])
