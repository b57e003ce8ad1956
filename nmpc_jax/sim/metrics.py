"""Closed-loop metrics: ZMP margin (9), fall detection, velocity tracking, friction-cone
violations.  Pure functions of logged arrays; they broadcast over leading axes with ``jax.vmap``
or work on single samples as documented.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp

from nmpc_jax.rotations import contact_frame
from nmpc_jax.types import NUM_FEET, Array

# Issue 5: "no fall (base height > 0.35 m, |roll|, |pitch| < 0.5 rad)".
FALL_HEIGHT = 0.35
FALL_ANGLE = 0.5

_PAIRS = tuple(itertools.combinations(range(NUM_FEET), 2))


def zero_moment_point(forces: Array, foot_positions: Array, contact_flags: Array,
                      plane_height: Array | None = None) -> Array:
    """ZMP (x, y) of contact forces on a horizontal plane: the point of that plane about which
    the horizontal moment of the contact forces vanishes,

        x = sum_i delta_i (f_z,i x_i - f_x,i (z_i - h)) / sum_i delta_i f_z,i   (and y alike),

    i.e. the centre of pressure when all feet lie on the plane z = h.

    forces (12,) or (4, 3) world; foot_positions (4, 3); contact_flags (4,); plane_height ()
    (default: the mean height of the stance feet).  Returns (2,); NaN when no vertical load.
    """
    f = jnp.reshape(forces, (NUM_FEET, 3)) * contact_flags[:, None]
    w = contact_flags / jnp.maximum(jnp.sum(contact_flags), 1.0)
    h = jnp.sum(w * foot_positions[:, 2]) if plane_height is None else plane_height
    dz = foot_positions[:, 2] - h
    fz = jnp.sum(f[:, 2])
    num = jnp.stack([jnp.sum(f[:, 2] * foot_positions[:, 0] - f[:, 0] * dz),
                     jnp.sum(f[:, 2] * foot_positions[:, 1] - f[:, 1] * dz)])
    return jnp.where(fz > 1e-9, num / jnp.where(fz > 1e-9, fz, 1.0), jnp.nan)


def polygon_margin(point: Array, vertices: Array, mask: Array) -> Array:
    """m_c of (9): the minimum over the support-polygon edges of the signed distance of
    ``point`` (2,) to the edge lines, positive inside.

    vertices (4, 2) foot positions (x, y), mask (4,) stance flags.  The polygon is the convex
    hull of the stance feet: an edge is a pair of stance feet with every other stance foot on one
    side of it.  With fewer than three stance feet there is no polygon: the result is minus the
    distance to the line through two feet (<= 0), or -inf with fewer than two.
    """
    stance = mask > 0.5
    n = jnp.sum(stance)
    dtype = vertices.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    edge_distances = []
    line_distances = []
    for i, j in _PAIRS:
        a, b = vertices[i], vertices[j]
        e = b - a
        length = jnp.linalg.norm(e)
        safe = jnp.where(length > 1e-9, length, 1.0)
        signed = (e[0] * (point[1] - a[1]) - e[1] * (point[0] - a[0])) / safe
        others = [k for k in range(NUM_FEET) if k not in (i, j)]
        sides = jnp.stack([(e[0] * (vertices[k, 1] - a[1]) - e[1] * (vertices[k, 0] - a[0]))
                           / safe for k in others])
        others_stance = stance[jnp.asarray(others)]
        left = jnp.all(jnp.where(others_stance, sides >= -1e-9, True))
        right = jnp.all(jnp.where(others_stance, sides <= 1e-9, True))
        pair = stance[i] & stance[j] & (length > 1e-9)
        edge_distances.append(jnp.where(pair & (n >= 3) & left, signed,
                                        jnp.where(pair & (n >= 3) & right, -signed, inf)))
        line_distances.append(jnp.where(pair, -jnp.abs(signed), inf))
    polygon = jnp.min(jnp.stack(edge_distances))
    line = jnp.min(jnp.stack(line_distances))
    return jnp.where(n >= 3, polygon, jnp.where(n == 2, line, -inf))


def zmp_margin(forces: Array, foot_positions: Array, contact_flags: Array) -> Array:
    """ZMP margin (9) of one sample: ``polygon_margin`` of ``zero_moment_point``.

    forces (12,) world, foot_positions (4, 3), contact_flags (4,)  ->  () [m]
    """
    zmp = zero_moment_point(forces, foot_positions, contact_flags)
    return polygon_margin(zmp, foot_positions[:, :2], contact_flags)


def fallen(base_height: Array, euler: Array) -> Array:
    """Fall test of issue 5 per sample: base height < 0.35 m or |roll| or |pitch| > 0.5 rad.

    base_height (...,) trunk origin z, euler (..., 3) (roll, pitch, yaw)  ->  (...,) bool
    """
    return (base_height < FALL_HEIGHT) | (jnp.abs(euler[..., 0]) > FALL_ANGLE) | (
        jnp.abs(euler[..., 1]) > FALL_ANGLE)


def first_fall_index(fell: Array) -> Array:
    """Index of the first True along the last axis, or -1 if none.  (..., T) -> (...,)"""
    any_fall = jnp.any(fell, axis=-1)
    return jnp.where(any_fall, jnp.argmax(fell, axis=-1), -1)


def horizontal_velocity(velocity: Array, yaw: Array) -> Array:
    """World velocity (..., 3) in the horizontal frame of yaw (...,)  ->  (..., 2)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * velocity[..., 0] + s * velocity[..., 1],
                      -s * velocity[..., 0] + c * velocity[..., 1]], axis=-1)


def velocity_tracking_error(velocity: Array, yaw: Array, omega_z: Array, command: Array) -> Array:
    """Command minus actual (v_x, v_y in the horizontal frame, omega_z)  (..., 3).

    velocity (..., 3) world CoM velocity, yaw (...,), omega_z (...,) world yaw rate,
    command (..., 3) (v_x, v_y, omega_z).
    """
    actual = jnp.concatenate([horizontal_velocity(velocity, yaw), omega_z[..., None]], axis=-1)
    return command - actual


def friction_cone_violation(forces: Array, contact_flags: Array, friction_coefficient: Array,
                            normals: Array | None = None) -> Array:
    """Largest violation of the friction pyramid (7) per foot [N]; 0 inside.

    max(|f_t1| - mu f_n, |f_t2| - mu f_n, -f_n, 0) in the contact frame K of
    ``rotations.contact_frame`` (the frame of the OCP's constraints) for stance feet, 0 for swing
    feet.  forces (..., 12) world, contact_flags (..., 4), friction_coefficient broadcastable to
    (..., 4), normals (..., 4, 3) (default world z).
    """
    f = jnp.reshape(forces, forces.shape[:-1] + (NUM_FEET, 3))
    if normals is None:
        normals = jnp.zeros_like(f).at[..., 2].set(1.0)
    local = jnp.einsum("...ji,...j->...i", contact_frame(normals), f)  # K^T f
    fn = local[..., 2]
    mu = friction_coefficient
    v = jnp.maximum(jnp.maximum(jnp.abs(local[..., 0]) - mu * fn, jnp.abs(local[..., 1]) - mu * fn),
                    jnp.maximum(-fn, 0.0))
    return jnp.where(contact_flags > 0.5, v, 0.0)


def foot_slip(foot_positions: Array, contacts: Array) -> Array:
    """Horizontal displacement of each foot between consecutive samples in which it is in
    contact at both [m]; 0 otherwise.  foot_positions (T, 4, 3), contacts (T, 4) -> (T - 1, 4)
    """
    step = jnp.linalg.norm(jnp.diff(foot_positions[..., :2], axis=0), axis=-1)
    both = (contacts[1:] > 0.5) & (contacts[:-1] > 0.5)
    return jnp.where(both, step, 0.0)


batched_zmp_margin = jax.vmap(zmp_margin)

__all__ = [
    "FALL_ANGLE",
    "FALL_HEIGHT",
    "batched_zmp_margin",
    "fallen",
    "first_fall_index",
    "foot_slip",
    "friction_cone_violation",
    "horizontal_velocity",
    "polygon_margin",
    "velocity_tracking_error",
    "zero_moment_point",
    "zmp_margin",
]
