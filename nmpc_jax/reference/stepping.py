"""Robocentric stepping of section V-2: touchdown points (13), footholds over the horizon (12),
and a heightmap-based foothold adaptation.

Touchdown point (13) of leg i for a touchdown at sample j of the reference trajectory:

    p_td,(x,y) = h_j + alpha T_sw (v_j + (omega x p_bh,j)_(x,y)),    p_td,z = terrain height,

with h_j the hip (HAA) position of the reference base pose at sample j, v_j the reference CoM
velocity (the user command rotated by the reference yaw), omega = (0, 0, omega_z^usr),
p_bh,j = R_z(psi_j) C p_ch,i the hip offset from the CoM in the world frame (the CoM stands for
the base centre of the paper), T_sw = (1 - D_i) T_c the default swing duration and alpha the
empirical step scale (per leg).  The default is the neutral ``neutral_step_scale``:
alpha T_sw = D_i T_c / 2, which centres the stance phase on the hip at the commanded velocity.

Footholds over the horizon (12).  A foot keeps its touchdown point from lift-off until the next
lift-off: at a stance sample k the foot is where its current stance phase began (its measured
position if that stance phase is the current one), and at a swing sample it is already the
touchdown point of the swing in progress.  The paper's lift-off trigger is written
l_k = delta_k AND delta_{k+1}; the lift-off it describes is delta_k AND NOT delta_{k+1}, which is
what is used.  Touchdowns beyond the horizon use the terminal reference pose (sample N); those
footholds only appear in swing stages, where the OCP ignores them (force and mobility cost are
multiplied by delta).

Foothold adaptation (the role of the VFA module [53]).  Candidates are the nominal point shifted
by whole cells, nominal + resolution (a, b) with |a|, |b| <= ``search_radius``.  A candidate is
*safe* when its edge distance (see ``nmpc_jax.terrain``) is at least ``margin`` and its slope at
most ``max_slope``.  The adaptation returns the safe candidate closest (horizontally) to the
nominal point, ties broken towards the larger edge distance and then by a fixed scan order; the
nominal point itself is returned when it is safe.  If no candidate is safe, the nominal point is
returned with ``safe = False``.  Heights, normals and slopes are those of the bilinear surface.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nmpc_jax import terrain
from nmpc_jax.terrain import Heightmap
from nmpc_jax.types import NUM_FEET, Array

DEFAULT_EDGE_MARGIN = 0.05
# The 35-degree chimney walls of section VIII-B2 must stay admissible.
DEFAULT_MAX_SLOPE = math.radians(40.0)
DEFAULT_SEARCH_RADIUS = 4


class FootholdParams(NamedTuple):
    """Foothold adaptation limits.

    margin:    minimum distance of a foothold from an edge [m]   ()
    max_slope: maximum terrain inclination at a foothold [rad]   ()
    """

    margin: Array
    max_slope: Array


class Footholds(NamedTuple):
    """positions (..., 3) world; normals (..., 3) unit terrain normals; safe (...) bool."""

    positions: Array
    normals: Array
    safe: Array


def foothold_params(
    margin=DEFAULT_EDGE_MARGIN, max_slope=DEFAULT_MAX_SLOPE, dtype=jnp.float64
) -> FootholdParams:
    """FootholdParams with the defaults: 5 cm edge margin, 40 degree slope limit."""
    return FootholdParams(jnp.asarray(margin, dtype), jnp.asarray(max_slope, dtype))


def touchdown_xy(
    hip_xy: Array,
    velocity_xy: Array,
    yaw_rate: Array,
    hip_lever_xy: Array,
    swing_duration: Array,
    step_scale: Array,
) -> Array:
    """X-Y touchdown point of eq. (13).

    hip_xy:         h, hip position, world                     (..., 2)
    velocity_xy:    v_c^usr, commanded CoM velocity, world      (..., 2)
    yaw_rate:       omega_z^usr                                 () or (...)
    hip_lever_xy:   p_bh, hip relative to the base centre, world (..., 2)
    swing_duration: T_sw^d                                      () or (...)
    step_scale:     alpha                                       () or (4,) per leg
    returns         (..., 2)
    """
    yaw_rate = jnp.asarray(yaw_rate)[..., None]
    tangential = yaw_rate * jnp.stack([-hip_lever_xy[..., 1], hip_lever_xy[..., 0]], axis=-1)
    scale = (step_scale * jnp.asarray(swing_duration))[..., None]
    return hip_xy + scale * (velocity_xy + tangential)


def neutral_step_scale(gait) -> Array:
    """alpha of (13) with alpha T_sw = T_stance / 2 for each leg: D / (2 (1 - D)), 0 for legs that
    never swing (D = 1)  (4,)."""
    duty = jnp.asarray(gait.duty_factors)
    swing = 1.0 - duty
    return jnp.where(swing > 0, duty / (2.0 * jnp.where(swing > 0, swing, 1.0)), 0.0)


def _candidate_offsets(search_radius: int, dtype) -> Array:
    r = jnp.arange(-search_radius, search_radius + 1, dtype=dtype)
    a, b = jnp.meshgrid(r, r, indexing="ij")
    return jnp.stack([a.ravel(), b.ravel()], axis=-1)  # (C, 2) in cells


def _is_safe(heightmap: Heightmap, xy: Array, params: FootholdParams) -> tuple[Array, Array]:
    """Admissible footholds: edge distance >= margin and slope <= max_slope.
    (..., 2) -> ((...) bool, (...) edge distance)"""
    clearance, gradient = terrain.edge_distance_and_gradient(heightmap, xy)
    safe = (clearance >= params.margin) & terrain.gradient_at_most(*gradient, params.max_slope)
    return safe, clearance


def adapt_foothold(
    heightmap: Heightmap,
    nominal_xy: Array,
    params: FootholdParams,
    *,
    search_radius: int = DEFAULT_SEARCH_RADIUS,
) -> Footholds:
    """Move nominal footholds off edges and steep spots (rule in the module docstring).

    nominal_xy:    (..., 2) world x-y
    search_radius: static, window half-width in cells
    returns        Footholds with positions (..., 3) on the terrain surface
    """
    if np.shape(nominal_xy)[-1:] != (2,):
        raise ValueError(f"nominal_xy must have shape (..., 2), got {np.shape(nominal_xy)}.")
    if not isinstance(search_radius, int) or search_radius < 0:
        raise ValueError(f"search_radius must be a non-negative int (cells), got {search_radius}.")
    nominal_xy = jnp.asarray(nominal_xy)
    dtype = heightmap.heights.dtype
    offsets = _candidate_offsets(search_radius, dtype)
    candidates = nominal_xy[..., None, :] + heightmap.resolution * offsets  # (..., C, 2)
    safe, clearance = _is_safe(heightmap, candidates, params)
    # Squared offsets are integers (cells^2); the clearance term lies in [0, 0.49] and only breaks
    # ties between candidates at the same distance.
    cap = terrain.EDGE_DISTANCE_CAP_CELLS * heightmap.resolution
    cost = jnp.sum(offsets**2, axis=-1) - 0.49 * jnp.minimum(clearance, cap) / cap
    best = jnp.argmin(jnp.where(safe, cost, jnp.inf), axis=-1)
    any_safe = jnp.any(safe, axis=-1)
    chosen = jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    xy = jnp.where(any_safe[..., None], chosen, nominal_xy)
    z = terrain.height(heightmap, xy)
    return Footholds(
        positions=jnp.concatenate([xy, z[..., None]], axis=-1),
        normals=terrain.normal(heightmap, xy),
        safe=any_safe,
    )


def foothold_schedule(contact_flags: Array) -> tuple[Array, Array]:
    """Which touchdown sample sets each stage's foothold (eq. 12).

    contact_flags: delta (N, 4)
    returns        index (N, 4) into the samples 0..N, and use_current (N, 4): the stance phase
                   in progress now, where the measured foot position is kept
    """
    n = contact_flags.shape[0]
    stance = contact_flags > 0.5
    k = jnp.broadcast_to(jnp.arange(n)[:, None], stance.shape)
    touchdown = stance & jnp.concatenate([jnp.zeros_like(stance[:1]), ~stance[:-1]], axis=0)
    stance_start = jax.lax.cummax(jnp.where(touchdown, k, -1), axis=0)
    next_stance = jax.lax.cummin(jnp.where(stance, k, n), axis=0, reverse=True)
    use_current = stance & (stance_start < 0)
    index = jnp.where(stance, jnp.maximum(stance_start, 0), next_stance)
    return index, use_current


def _gather_samples(per_sample: Array, index: Array) -> Array:
    """per_sample (N+1, 4, d), index (N, 4) -> (N, 4, d)."""
    return jnp.take_along_axis(per_sample, index[..., None], axis=0)


def plan_footholds(
    x_ref: Array,
    contact_flags: Array,
    foot_positions: Array,
    hip_offsets: Array,
    yaw_rate: Array,
    swing_duration: Array,
    step_scale: Array,
    heightmap: Heightmap,
    params: FootholdParams,
    *,
    correction_xy: Array | None = None,
    locked_xy: Array | None = None,
    lock: Array | None = None,
    lock_distance: Array | float = 0.0,
    search_radius: int = DEFAULT_SEARCH_RADIUS,
) -> Footholds:
    """Footholds of every stage: (13) at every possible touchdown sample, plus
    ``correction_xy``, adapted to the terrain, then held as in (12).  A leg with ``lock`` set
    that is in swing at stage 0 keeps ``locked_xy`` as the touchdown point of that swing (the
    swing in progress; its later swings are planned as usual) where the new point would be
    more than ``lock_distance`` from it (a jump of the adaptation; closer points, which follow
    the hip, are taken).

    x_ref:          reference states; uses p_c x-y, v_c x-y and yaw       (N + 1, 12)
    contact_flags:  delta                                                 (N, 4)
    foot_positions: current (measured) feet, world                        (4, 3)
    hip_offsets:    C p_ch, hip (HAA) offsets from the CoM, CoM frame     (4, 3) or (N + 1, 4, 3)
    yaw_rate:       omega_z^usr                                           ()
    swing_duration: T_sw^d per leg                                        (4,)
    step_scale:     alpha, per leg                                        (4,) or ()
    correction_xy:  optional world x-y shift of every touchdown point, e.g. the velocity
                    feedback of ``generator`` (capture-point step adjustment)  (2,)
    locked_xy:      optional touchdown points of the swings in progress, world x-y (4, 2)
    lock:           which legs may keep them (bool (4,); needed with ``locked_xy``)
    lock_distance:  how far the new point must be from the locked one to be refused [m] ()
    returns         Footholds (N, 4, ...); feet in a stance phase that is already in progress
                    keep their measured position, with the terrain normal below them and
                    ``safe = True``
    """
    n = contact_flags.shape[0]
    if np.shape(x_ref) != (n + 1, 12):
        raise ValueError(f"x_ref must have shape ({n + 1}, 12), got {np.shape(x_ref)}.")
    if np.shape(foot_positions) != (NUM_FEET, 3):
        raise ValueError(f"foot_positions must have shape (4, 3), got {np.shape(foot_positions)}.")
    hip_offsets = jnp.broadcast_to(hip_offsets, (n + 1, NUM_FEET, 3))
    yaw = x_ref[:, 8]
    c, s = jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None]
    lever = jnp.stack(
        [c * hip_offsets[..., 0] - s * hip_offsets[..., 1],
         s * hip_offsets[..., 0] + c * hip_offsets[..., 1]],
        axis=-1,
    )  # (N+1, 4, 2): p_bh in the world frame
    hips = x_ref[:, None, 0:2] + lever
    nominal = touchdown_xy(
        hips, x_ref[:, None, 3:5], yaw_rate, lever, swing_duration, step_scale
    )
    if correction_xy is not None:
        nominal = nominal + jnp.asarray(correction_xy, nominal.dtype)
    planned = adapt_foothold(heightmap, nominal, params, search_radius=search_radius)
    index, use_current = foothold_schedule(contact_flags)
    if locked_xy is not None:
        if lock is None or np.shape(locked_xy) != (NUM_FEET, 2) or np.shape(lock) != (NUM_FEET,):
            raise ValueError("locked_xy (4, 2) needs lock (4,), got shapes "
                             f"{np.shape(locked_xy)} and {np.shape(lock)}.")
        locked_xy = jnp.asarray(locked_xy, nominal.dtype)
        # Sample of the touchdown that ends the swing in progress (index of a swing stage 0).
        first = index[0]
        new_xy = planned.positions[first, jnp.arange(NUM_FEET), 0:2]
        jump = jnp.linalg.norm(new_xy - locked_xy, axis=-1) > lock_distance
        current = (jnp.arange(n + 1)[:, None] == first[None, :]) & (
            jnp.asarray(lock) & jump & (contact_flags[0] < 0.5))[None, :]
        held = Footholds(
            positions=jnp.concatenate(
                [locked_xy, terrain.height(heightmap, locked_xy)[:, None]], axis=-1),
            normals=terrain.normal(heightmap, locked_xy),
            safe=_is_safe(heightmap, locked_xy, params)[0],
        )
        planned = jax.tree.map(
            lambda h, p: jnp.where(current.reshape(current.shape + (1,) * (p.ndim - 2)), h, p),
            held, planned)
    current_normals = terrain.normal(heightmap, foot_positions[:, 0:2])
    keep = use_current[..., None]
    return Footholds(
        positions=jnp.where(keep, foot_positions, _gather_samples(planned.positions, index)),
        normals=jnp.where(keep, current_normals, _gather_samples(planned.normals, index)),
        safe=use_current | _gather_samples(planned.safe[..., None], index)[..., 0],
    )


__all__ = [
    "DEFAULT_EDGE_MARGIN",
    "DEFAULT_MAX_SLOPE",
    "DEFAULT_SEARCH_RADIUS",
    "neutral_step_scale",
    "FootholdParams",
    "Footholds",
    "adapt_foothold",
    "foothold_params",
    "foothold_schedule",
    "plan_footholds",
    "touchdown_xy",
]
