"""ZYX Euler angles (paper Appendix A): rotation matrices, Euler-rate maps, rotation vector."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nmpc_jax.types import Array


def _jacobian_jvp(f):
    """``f`` with a JVP that applies its Jacobian, formed once at the primal point, by a product."""
    raw = f
    f = jax.custom_jvp(f)

    @f.defjvp
    def _jvp(primals, tangents):
        y = raw(*primals)
        jacs = jax.jacfwd(raw, argnums=tuple(range(len(primals))))(*primals)
        dy = sum(jnp.tensordot(j, t, axes=t.ndim) if t.ndim else j * t
                 for j, t in zip(jacs, tangents))
        return y, dy

    return f


@_jacobian_jvp
def rotation_matrix(euler: Array) -> Array:
    """R = Rz(yaw) Ry(pitch) Rx(roll): maps CoM-frame vectors to the world frame.

    euler: (roll, pitch, yaw)  (3,)  ->  (3, 3)
    """
    phi, theta, psi = euler[..., 0], euler[..., 1], euler[..., 2]
    cf, sf = jnp.cos(phi), jnp.sin(phi)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    cp, sp = jnp.cos(psi), jnp.sin(psi)
    rows = [
        [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
        [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
        [-st, ct * sf, ct * cf],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def yaw_matrix(yaw: Array) -> Array:
    """Rotation about world z by ``yaw``  (3, 3)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z, o = jnp.zeros_like(yaw), jnp.ones_like(yaw)
    return jnp.stack(
        [jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2
    )


def euler_rates_matrix(euler: Array) -> Array:
    """E(Phi) of (24): world-frame omega = E(Phi) Phi_dot."""
    theta, psi = euler[..., 1], euler[..., 2]
    ct, st = jnp.cos(theta), jnp.sin(theta)
    cp, sp = jnp.cos(psi), jnp.sin(psi)
    z, o = jnp.zeros_like(theta), jnp.ones_like(theta)
    return jnp.stack(
        [
            jnp.stack([ct * cp, -sp, z], -1),
            jnp.stack([ct * sp, cp, z], -1),
            jnp.stack([-st, z, o], -1),
        ],
        -2,
    )


def conjugate_euler_rates_matrix(euler: Array) -> Array:
    """E'(Phi) of (25): CoM-frame omega = E'(Phi) Phi_dot."""
    phi, theta = euler[..., 0], euler[..., 1]
    cf, sf = jnp.cos(phi), jnp.sin(phi)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    z, o = jnp.zeros_like(phi), jnp.ones_like(phi)
    return jnp.stack(
        [
            jnp.stack([o, z, -st], -1),
            jnp.stack([z, cf, ct * sf], -1),
            jnp.stack([z, -sf, ct * cf], -1),
        ],
        -2,
    )


@_jacobian_jvp
def euler_rates_from_body_omega(euler: Array, omega_body: Array) -> Array:
    """Phi_dot = E'^{-1}(Phi) C omega, eq. (27), in closed form (valid away from |pitch| = pi/2).

    Solving E' Phi_dot = omega row by row: the last two rows give, with c = cos(pitch),
    theta_dot = cf w_y - sf w_z and psi_dot = (sf w_y + cf w_z) / c, then
    phi_dot = w_x + sin(pitch) psi_dot.
    """
    phi, theta = euler[..., 0], euler[..., 1]
    cf, sf = jnp.cos(phi), jnp.sin(phi)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    wx, wy, wz = omega_body[..., 0], omega_body[..., 1], omega_body[..., 2]
    psi_dot = (sf * wy + cf * wz) / ct
    theta_dot = cf * wy - sf * wz
    phi_dot = wx + st * psi_dot
    return jnp.stack([phi_dot, theta_dot, psi_dot], axis=-1)


def euler_rates_from_world_omega(euler: Array, omega_world: Array) -> Array:
    """Phi_dot = E^{-1}(Phi) omega, eq. (26), in closed form (valid away from |pitch| = pi/2)."""
    theta, psi = euler[..., 1], euler[..., 2]
    ct, st = jnp.cos(theta), jnp.sin(theta)
    cp, sp = jnp.cos(psi), jnp.sin(psi)
    wx, wy, wz = omega_world[..., 0], omega_world[..., 1], omega_world[..., 2]
    phi_dot = (cp * wx + sp * wy) / ct
    theta_dot = -sp * wx + cp * wy
    psi_dot = wz + st * phi_dot
    return jnp.stack([phi_dot, theta_dot, psi_dot], axis=-1)


def skew(v: Array) -> Array:
    """[v x] such that skew(v) @ w = cross(v, w)."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def rotation_vector(rot: Array) -> Array:
    """e(R): the rotation vector (axis * angle) of a rotation matrix, angle in [0, pi).

    Uses the skew part w with the series angle / sin(angle) = 1 + |w|^2 / 6 for small angles, so
    it stays smooth at the identity, derivatives included (|w| is never evaluated at w = 0).
    """
    w = 0.5 * jnp.stack(
        [rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0],
         rot[..., 1, 0] - rot[..., 0, 1]],
        axis=-1,
    )
    cos_angle = jnp.clip(0.5 * (jnp.trace(rot, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    sin_squared = jnp.sum(w**2, axis=-1)
    small = sin_squared < 1e-12
    sin_angle = jnp.sqrt(jnp.where(small, 1.0, sin_squared))
    scale = jnp.where(small, 1.0 + sin_squared / 6.0,
                      jnp.arctan2(sin_angle, cos_angle) / sin_angle)
    return w * scale[..., None]


def contact_frame(normal: Array) -> Array:
    """Contact frame K (Fig. 3) as a rotation whose columns are (t1, t2, n) in the world frame.

    z is the unit terrain normal; x is world x projected onto the tangent plane (world y when the
    normal is nearly parallel to world x); y completes a right-handed frame.
    """
    n = normal / jnp.linalg.norm(normal, axis=-1, keepdims=True)
    ex = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0], n.dtype), n.shape)
    ey = jnp.broadcast_to(jnp.array([0.0, 1.0, 0.0], n.dtype), n.shape)
    use_y = jnp.abs(n[..., :1]) > 0.9
    a = jnp.where(use_y, ey, ex)
    t1 = a - jnp.sum(a * n, axis=-1, keepdims=True) * n
    t1 = t1 / jnp.linalg.norm(t1, axis=-1, keepdims=True)
    t2 = jnp.cross(n, t1)
    return jnp.stack([t1, t2, n], axis=-1)
