"""2.5D heightmap of the terrain (paper section II and V-2): height, normal and edge distance.

The map is a regular grid of heights sampled at cell centres,

    centre of cell (i, j) = origin + resolution * (i, j),    heights[i, j] = terrain z there,

and queries interpolate bilinearly between the four surrounding centres.  Outside the grid the
map is extended with its border values (constant height, normal = world z).

Edges.  A vertical wall (pallet side, step) is the jump between two neighbouring cells.  Bilinear
interpolation turns it into a ramp one cell wide between the two centres, so ``height`` is
continuous and ``normal`` is steeply tilted on that ramp.  For foothold selection the jump itself
is what matters: a cell is an *edge cell* when its height differs from one of its 4 neighbours by
more than ``edge_threshold``; both cells of a jump are edge cells.  ``Heightmap.edge_distance``
stores, per cell, the Euclidean distance from its centre to the nearest edge-cell centre
(computed once when the map is built, by a separable squared-distance transform, exact up to
``EDGE_DISTANCE_CAP_CELLS`` cells and capped there); ``edge_distance`` interpolates it
bilinearly.  For a straight jump line the stored value is half a cell *less* than the distance
from the centre to the jump line, so a foothold accepted with ``edge_distance >= margin`` is at
least ``margin`` from the real edge (up to the small interpolation error near corners).

All functions are pure JAX: heights, origin, resolution and box poses are traced (the grid shape
is static), so a map can be rebuilt or modified inside ``jit`` and batched with ``vmap``.
Builders (``flat``, ``pallets``, ``v_chimney``, ``rough``) take Python numbers for the grid extent.

Seeded terrains (``generate``, for sweeps and the rough-terrain scenario): a terrain of type
``kind`` in ``TERRAIN_TYPES`` is a function of (kind, seed, ``TerrainOptions``) alone, drawn
with ``numpy.random.default_rng([seed, TERRAIN_TYPES.index(kind)])``:

  flat     no box, zero height field;
  pallets  ``num_boxes`` pallets in a row (section VIII-B1): length ``pallet_length``, heights
           U(pallet_heights), gaps U(pallet_gaps), the first rear face at ``pallet_start``;
  rough    the plant's height field h = w(x) * clip(g, height_limits), g a Gaussian random
           field (white noise on the grid convolved with a Gaussian of standard deviation
           ``rough_correlation``, periodic, scaled to zero mean and RMS ``rough_amplitude``),
           w(x) = smoothstep((x - clear_until) / clear_ramp) a flat start zone where the robot
           stands at t = 0.

A ``TerrainSample`` holds the plant's terrain (boxes with a fixed slot count, unused slots
parked off the map, and the height field at the grid points) and ``scene_heightmap`` turns it
into the controller's map: heights max(h, box tops inside their footprints), one edge field.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nmpc_jax.types import Array

DEFAULT_RESOLUTION = 0.02
DEFAULT_EDGE_THRESHOLD = 0.05
# Edge distances are exact up to this many cells and capped beyond (far larger than any margin).
EDGE_DISTANCE_CAP_CELLS = 16
# Section VIII-B1: pallets 1 m long, 0.13-0.17 m high, gaps 0.2-0.7 m.
DEFAULT_PALLET_LENGTHS = (1.0, 1.0, 1.0, 1.0)
DEFAULT_PALLET_HEIGHTS = (0.15, 0.13, 0.17, 0.14)
DEFAULT_PALLET_GAPS = (0.4, 0.2, 0.7)
# Section VIII-B2: walls inclined at 35 degrees.
DEFAULT_CHIMNEY_INCLINE = math.radians(35.0)


class Heightmap(NamedTuple):
    """A 2.5D grid map.

    origin:         world x-y of the centre of cell (0, 0)                          (2,)
    resolution:     cell size [m]                                                    ()
    heights:        terrain height at the cell centres, world z                      (nx, ny)
    edge_distance:  distance from each centre to the nearest edge-cell centre [m]    (nx, ny)
    edge_threshold: height jump between neighbouring cells that makes an edge [m]    ()
    """

    origin: Array
    resolution: Array
    heights: Array
    edge_distance: Array
    edge_threshold: Array


class Box(NamedTuple):
    """A box standing on the terrain (a pallet), yawed about world z.

    center: world x-y of the box centre   (2,)
    size:   length (box x), width (box y)  (2,)
    height: world z of the top face        ()
    yaw:    rotation about world z [rad]   ()
    """

    center: Array
    size: Array
    height: Array
    yaw: Array


def _check_heights(heights) -> None:
    shape = np.shape(heights)
    if len(shape) != 2 or shape[0] < 2 or shape[1] < 2:
        raise ValueError(
            f"heights must be a 2-D grid (nx, ny) with nx, ny >= 2, got shape {shape}."
        )


def _concrete(value):
    return None if isinstance(value, jax.core.Tracer) else np.asarray(value)


def edge_mask(heights: Array, threshold) -> Array:
    """Edge cells: |heights[c] - heights[neighbour]| > threshold for one of the 4 neighbours.

    heights (nx, ny) -> bool (nx, ny)
    """
    jump_x = jnp.abs(jnp.diff(heights, axis=0)) > threshold  # (nx-1, ny): between i and i+1
    jump_y = jnp.abs(jnp.diff(heights, axis=1)) > threshold  # (nx, ny-1)
    no_x = jnp.zeros_like(jump_x[:1])
    no_y = jnp.zeros_like(jump_y[:, :1])
    mask = jnp.concatenate([jump_x, no_x], 0) | jnp.concatenate([no_x, jump_x], 0)
    return mask | jnp.concatenate([jump_y, no_y], 1) | jnp.concatenate([no_y, jump_y], 1)


def edge_distance_field(heights: Array, resolution, threshold) -> Array:
    """Euclidean distance [m] from every cell centre to the nearest edge-cell centre, exact up
    to ``EDGE_DISTANCE_CAP_CELLS`` cells and capped there (a cap below the true distance, so
    still a safe lower bound).

    Separable squared-distance transform: the squared distance along x to the nearest edge cell
    of the same column (forward / backward running max / min of edge indices), then the minimum
    over y offsets |o| <= cap of that plus o^2.  Cost and memory O(nx ny cap).

    heights (nx, ny) -> (nx, ny)
    """
    mask = edge_mask(heights, threshold)
    nx, ny = heights.shape
    dtype = heights.dtype
    cap = EDGE_DISTANCE_CAP_CELLS
    far = float(4 * (nx + cap))
    rows = jnp.broadcast_to(jnp.arange(nx, dtype=dtype)[:, None], (nx, ny))
    previous = jax.lax.cummax(jnp.where(mask, rows, -far), axis=0)
    following = jax.lax.cummin(jnp.where(mask, rows, far), axis=0, reverse=True)
    g = jnp.minimum(jnp.minimum(rows - previous, following - rows), cap) ** 2
    offsets = np.arange(-cap, cap + 1)
    padded = jnp.pad(g, ((0, 0), (cap, cap)), constant_values=float(cap**2))
    shifted = padded[:, np.arange(ny)[:, None] + cap + offsets[None, :]]  # (nx, ny, 2 cap + 1)
    d = jnp.min(shifted + jnp.asarray(offsets**2, dtype), axis=-1)
    return jnp.sqrt(jnp.minimum(d, float(cap**2))) * resolution


def make_heightmap(
    heights,
    *,
    origin=(0.0, 0.0),
    resolution=DEFAULT_RESOLUTION,
    edge_threshold=DEFAULT_EDGE_THRESHOLD,
) -> Heightmap:
    """Heightmap from a grid of heights, with its edge-distance field.

    heights:        (nx, ny) terrain z at the cell centres
    origin:         (2,) world x-y of the centre of cell (0, 0)
    resolution:     () cell size [m], > 0
    edge_threshold: () height jump between neighbouring cells counted as an edge [m], > 0
    """
    _check_heights(heights)
    heights = jnp.asarray(heights)
    if not jnp.issubdtype(heights.dtype, jnp.floating):
        raise ValueError(f"heights must be floating point, got dtype {heights.dtype}.")
    dtype = heights.dtype
    if np.shape(origin) != (2,):
        raise ValueError(f"origin must have shape (2,), got {np.shape(origin)}.")
    for name, value in (("resolution", resolution), ("edge_threshold", edge_threshold)):
        if np.shape(value) != ():
            raise ValueError(f"{name} must be a scalar, got shape {np.shape(value)}.")
        v = _concrete(value)
        if v is not None and not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be positive and finite, got {v}.")
    resolution = jnp.asarray(resolution, dtype)
    edge_threshold = jnp.asarray(edge_threshold, dtype)
    return Heightmap(
        origin=jnp.asarray(origin, dtype),
        resolution=resolution,
        heights=heights,
        edge_distance=edge_distance_field(heights, resolution, edge_threshold),
        edge_threshold=edge_threshold,
    )


def with_heights(hm: Heightmap, heights: Array) -> Heightmap:
    """The same grid with new heights (same shape); the edge-distance field is recomputed."""
    if np.shape(heights) != np.shape(hm.heights):
        raise ValueError(
            f"heights must keep the grid shape {np.shape(hm.heights)}, got {np.shape(heights)}."
        )
    heights = jnp.asarray(heights, hm.heights.dtype)
    return hm._replace(
        heights=heights,
        edge_distance=edge_distance_field(heights, hm.resolution, hm.edge_threshold),
    )


def _centers(origin, resolution, shape, dtype) -> Array:
    nx, ny = shape
    i = jnp.broadcast_to(jnp.arange(nx, dtype=dtype)[:, None], (nx, ny))
    j = jnp.broadcast_to(jnp.arange(ny, dtype=dtype)[None, :], (nx, ny))
    return jnp.stack([origin[0] + resolution * i, origin[1] + resolution * j], axis=-1)


def cell_centers(hm: Heightmap) -> Array:
    """World x-y of all cell centres  (nx, ny, 2)."""
    return _centers(hm.origin, hm.resolution, hm.heights.shape, hm.heights.dtype)


def _check_points(xy) -> None:
    shape = np.shape(xy)
    if len(shape) < 1 or shape[-1] != 2:
        raise ValueError(f"query points must have shape (..., 2) (world x-y), got {shape}.")


def _interpolation(hm: Heightmap, xy: Array):
    """Lower-left cell index, fractional offsets and the 'inside the grid' flags of xy."""
    nx, ny = hm.heights.shape
    u = (xy[..., 0] - hm.origin[0]) / hm.resolution
    v = (xy[..., 1] - hm.origin[1]) / hm.resolution
    inside_u = (u >= 0) & (u <= nx - 1)
    inside_v = (v >= 0) & (v <= ny - 1)
    u = jnp.clip(u, 0.0, nx - 1.0)
    v = jnp.clip(v, 0.0, ny - 1.0)
    i0 = jnp.clip(jnp.floor(u), 0, nx - 2).astype(jnp.int32)
    j0 = jnp.clip(jnp.floor(v), 0, ny - 2).astype(jnp.int32)
    return i0, j0, u - i0, v - j0, inside_u, inside_v


def _corners(field: Array, i0: Array, j0: Array):
    return field[i0, j0], field[i0 + 1, j0], field[i0, j0 + 1], field[i0 + 1, j0 + 1]


def _bilinear(field: Array, hm: Heightmap, xy: Array, interpolation=None) -> Array:
    i0, j0, tu, tv, _, _ = _interpolation(hm, xy) if interpolation is None else interpolation
    f00, f10, f01, f11 = _corners(field, i0, j0)
    return (1 - tu) * (1 - tv) * f00 + tu * (1 - tv) * f10 + (1 - tu) * tv * f01 + tu * tv * f11


def height(hm: Heightmap, xy: Array) -> Array:
    """Bilinear terrain height at world x-y points.  xy (..., 2) -> (...)"""
    _check_points(xy)
    return _bilinear(hm.heights, hm, jnp.asarray(xy))


def gradient(hm: Heightmap, xy: Array) -> Array:
    """(dh/dx, dh/dy) of the bilinear surface (zero outside the grid).  xy (..., 2) -> (..., 2)

    On a cell boundary the one-sided derivative of the cell with the larger index is returned.
    """
    _check_points(xy)
    return jnp.stack(_gradient_components(hm, jnp.asarray(xy)), axis=-1)


def _gradient_components(hm: Heightmap, xy: Array, interpolation=None) -> tuple[Array, Array]:
    i0, j0, tu, tv, inside_u, inside_v = (_interpolation(hm, xy) if interpolation is None
                                          else interpolation)
    f00, f10, f01, f11 = _corners(hm.heights, i0, j0)
    dhdx = ((1 - tv) * (f10 - f00) + tv * (f11 - f01)) / hm.resolution
    dhdy = ((1 - tu) * (f01 - f00) + tu * (f11 - f10)) / hm.resolution
    return jnp.where(inside_u, dhdx, 0.0), jnp.where(inside_v, dhdy, 0.0)


def normal(hm: Heightmap, xy: Array) -> Array:
    """Unit upward surface normal (-h_x, -h_y, 1) / |.| of the bilinear surface.

    xy (..., 2) -> (..., 3)
    """
    g = gradient(hm, xy)
    n = jnp.concatenate([-g, jnp.ones_like(g[..., :1])], axis=-1)
    return n / jnp.linalg.norm(n, axis=-1, keepdims=True)


def slope(hm: Heightmap, xy: Array) -> Array:
    """Inclination of the surface from the horizontal [rad].  xy (..., 2) -> (...)"""
    g = gradient(hm, xy)
    return jnp.arctan(jnp.linalg.norm(g, axis=-1))


def gradient_at_most(dhdx: Array, dhdy: Array, max_slope: Array) -> Array:
    """Whether the surface with gradient (dhdx, dhdy) is inclined at most ``max_slope`` [rad]:
    |grad h|^2 <= tan^2(max_slope), the set of ``arctan |grad h| <= max_slope`` up to rounding
    at the limit itself; every gradient passes for max_slope >= pi / 2, none for max_slope < 0.
    (...), (...), () -> (...) bool"""
    max_slope = jnp.asarray(max_slope, jnp.result_type(dhdx, dhdy))
    steep, negative = max_slope >= math.pi / 2, max_slope < 0
    tangent = jnp.tan(jnp.where(steep | negative, 0.0, max_slope))
    limit = jnp.where(steep, jnp.inf, jnp.where(negative, -1.0, tangent * tangent))
    return dhdx * dhdx + dhdy * dhdy <= limit


def edge_distance_and_gradient(hm: Heightmap, xy: Array) -> tuple[Array, tuple[Array, Array]]:
    """``edge_distance(hm, xy)`` and the components of ``gradient(hm, xy)`` from one
    interpolation (the foothold search's query of each candidate).
    xy (..., 2) -> ((...), ((...), (...)))"""
    _check_points(xy)
    xy = jnp.asarray(xy)
    interpolation = _interpolation(hm, xy)
    return (_bilinear(hm.edge_distance, hm, xy, interpolation),
            _gradient_components(hm, xy, interpolation))


def edge_distance(hm: Heightmap, xy: Array) -> Array:
    """Distance [m] to the nearest edge cell, bilinear in the precomputed field (module docstring).

    xy (..., 2) -> (...)
    """
    _check_points(xy)
    return _bilinear(hm.edge_distance, hm, jnp.asarray(xy))


def _grid(x_range, y_range, resolution):
    (x0, x1), (y0, y1) = x_range, y_range
    if not (resolution > 0):
        raise ValueError(f"resolution must be positive, got {resolution}.")
    if not (x1 > x0 and y1 > y0):
        raise ValueError(
            f"x_range and y_range must be increasing (min, max) pairs, got {x_range}, {y_range}."
        )
    nx = int(round((x1 - x0) / resolution)) + 1
    ny = int(round((y1 - y0) / resolution)) + 1
    if nx < 2 or ny < 2:
        raise ValueError("the map must span at least two cells in x and in y; enlarge the ranges.")
    return nx, ny, (x0, y0)


def flat(
    *,
    x_range=(-1.0, 4.0),
    y_range=(-1.5, 1.5),
    resolution=DEFAULT_RESOLUTION,
    ground_height=0.0,
    edge_threshold=DEFAULT_EDGE_THRESHOLD,
    dtype=jnp.float64,
) -> Heightmap:
    """Flat ground at ``ground_height`` over x_range x y_range (cell centres at both ends)."""
    nx, ny, origin = _grid(x_range, y_range, resolution)
    return make_heightmap(
        jnp.full((nx, ny), ground_height, dtype), origin=origin, resolution=resolution,
        edge_threshold=edge_threshold,
    )


def make_box(center, size, height, yaw=0.0, dtype=jnp.float64) -> Box:
    """Box with centre (2,), size (length, width) (2,), top height () and yaw ()."""
    if np.shape(center) != (2,) or np.shape(size) != (2,):
        raise ValueError(
            f"box center and size must have shape (2,), got {np.shape(center)}, {np.shape(size)}."
        )
    s = _concrete(size)
    if s is not None and not np.all(s > 0):
        raise ValueError(f"box size must be positive, got {s}.")
    return Box(
        center=jnp.asarray(center, dtype),
        size=jnp.asarray(size, dtype),
        height=jnp.asarray(height, dtype),
        yaw=jnp.asarray(yaw, dtype),
    )


def box_footprint(hm: Heightmap, box: Box) -> Array:
    """Cells whose centre lies inside the box footprint  bool (nx, ny)."""
    rel = cell_centers(hm) - box.center
    c, s = jnp.cos(box.yaw), jnp.sin(box.yaw)
    local_x = c * rel[..., 0] + s * rel[..., 1]
    local_y = -s * rel[..., 0] + c * rel[..., 1]
    return (jnp.abs(local_x) <= 0.5 * box.size[0]) & (jnp.abs(local_y) <= 0.5 * box.size[1])


def box_outline_distance(boxes: Box, xy) -> np.ndarray:
    """Horizontal distance of x-y points to the nearest footprint outline of ``boxes`` (the
    exact geometry, not the map): inside a footprint the distance to its nearest side, outside
    the distance to the rectangle.  boxes with a leading axis (n,) or none; xy (..., 2) ->
    (...) (numpy; for analysis, e.g. how far touchdowns land from pallet edges)."""
    xy = np.asarray(xy, float)
    if xy.shape[-1:] != (2,):
        raise ValueError(f"xy must have shape (..., 2), got {xy.shape}.")
    center = np.atleast_2d(np.asarray(boxes.center, float))
    size = np.atleast_2d(np.asarray(boxes.size, float))
    yaw = np.atleast_1d(np.asarray(boxes.yaw, float))
    best = np.full(xy.shape[:-1], np.inf)
    for c, s, a in zip(center, size, yaw):
        d = xy - c
        local = np.stack([np.cos(a) * d[..., 0] + np.sin(a) * d[..., 1],
                          -np.sin(a) * d[..., 0] + np.cos(a) * d[..., 1]], axis=-1)
        excess = np.abs(local) - 0.5 * s  # > 0 outside along that axis
        outside = np.linalg.norm(np.maximum(excess, 0.0), axis=-1)
        inside = -np.max(excess, axis=-1)
        best = np.minimum(best, np.where(np.all(excess <= 0.0, axis=-1), inside, outside))
    return best


def add_boxes(hm: Heightmap, boxes: Box) -> Heightmap:
    """Place boxes on the map: inside a footprint the height becomes max(height, box top).

    boxes: a Box whose fields have a leading axis (n,) (or none, for a single box).
    """
    return with_heights(hm, _with_box_tops(hm, hm.heights, boxes))


def _with_box_tops(hm: Heightmap, heights: Array, boxes: Box) -> Array:
    """max(heights, top of every box whose footprint holds the cell centre)  (nx, ny)."""
    stacked = jax.tree.map(jnp.atleast_1d, boxes)
    stacked = stacked._replace(
        center=stacked.center.reshape(-1, 2), size=stacked.size.reshape(-1, 2)
    )
    if stacked.center.shape[0] == 0:
        return heights
    inside = jax.vmap(lambda b: box_footprint(hm, b))(stacked)  # (n, nx, ny)
    tops = jnp.where(inside, stacked.height[:, None, None], -jnp.inf)
    return jnp.maximum(heights, jnp.max(tops, axis=0))


def move_box(
    hm: Heightmap, box: Box, center: Array, yaw: Array | None = None, *, floor_height=0.0
) -> tuple[Heightmap, Box]:
    """Move a box that stands on flat ground at ``floor_height`` (section VIII-C3: a pallet
    pushed in front of the robot).  Jittable; recomputes the edge field, O(nx ny (nx + ny)).

    The old footprint is reset to ``floor_height`` (cells of other objects inside it are lost),
    then the box is placed at ``center`` (2,) with ``yaw`` () (unchanged when None).
    Returns the new map and the moved box.
    """
    if np.shape(center) != (2,):
        raise ValueError(f"center must have shape (2,), got {np.shape(center)}.")
    dtype = hm.heights.dtype
    moved = box._replace(
        center=jnp.asarray(center, dtype),
        yaw=box.yaw if yaw is None else jnp.asarray(yaw, dtype),
    )
    cleared = jnp.where(box_footprint(hm, box), jnp.asarray(floor_height, dtype), hm.heights)
    inside = box_footprint(hm, moved)
    return with_heights(hm, jnp.where(inside, jnp.maximum(cleared, moved.height), cleared)), moved


def pallet_boxes(
    *,
    lengths=DEFAULT_PALLET_LENGTHS,
    heights=DEFAULT_PALLET_HEIGHTS,
    gaps=DEFAULT_PALLET_GAPS,
    start=1.0,
    width=2.0,
    y_center=0.0,
    dtype=jnp.float64,
) -> Box:
    """Pallets in a row along world x (section VIII-B1), stacked as a Box with leading axis (n,).

    lengths: (n,) box lengths along x; heights: (n,) top heights; gaps: (n-1,) free ground between
    consecutive pallets; start: x of the first pallet's rear face; width: extent in y.
    """
    lengths, heights, gaps = (np.atleast_1d(np.asarray(a, float)) for a in (lengths, heights, gaps))
    n = lengths.shape[0]
    if heights.shape != (n,) or gaps.shape != (max(n - 1, 0),):
        raise ValueError(
            f"expected {n} heights and {n - 1} gaps for {n} pallets, got {heights.shape[0]} "
            f"heights and {gaps.shape[0]} gaps."
        )
    if np.any(lengths <= 0) or np.any(gaps < 0) or width <= 0:
        raise ValueError("pallet lengths and width must be positive and gaps non-negative.")
    rear = start + np.concatenate([[0.0], np.cumsum(lengths[:-1] + gaps)])
    centers = np.stack([rear + 0.5 * lengths, np.full(n, y_center)], axis=-1)
    sizes = np.stack([lengths, np.full(n, width)], axis=-1)
    return Box(
        center=jnp.asarray(centers, dtype),
        size=jnp.asarray(sizes, dtype),
        height=jnp.asarray(heights, dtype),
        yaw=jnp.zeros(n, dtype),
    )


def pallets(
    *,
    lengths=DEFAULT_PALLET_LENGTHS,
    heights=DEFAULT_PALLET_HEIGHTS,
    gaps=DEFAULT_PALLET_GAPS,
    start=1.0,
    width=2.0,
    x_range=(-1.0, 8.0),
    y_range=(-1.5, 1.5),
    resolution=DEFAULT_RESOLUTION,
    edge_threshold=DEFAULT_EDGE_THRESHOLD,
    dtype=jnp.float64,
) -> Heightmap:
    """Flat ground (z = 0) with the pallets of ``pallet_boxes`` (defaults: 1 m long,
    0.13-0.17 m high, gaps 0.2-0.7 m, as in section VIII-B1)."""
    boxes = pallet_boxes(
        lengths=lengths, heights=heights, gaps=gaps, start=start, width=width, dtype=dtype
    )
    ground = flat(
        x_range=x_range, y_range=y_range, resolution=resolution, edge_threshold=edge_threshold,
        dtype=dtype,
    )
    return add_boxes(ground, boxes)


def v_chimney(
    *,
    start=0.5,
    entry_length=1.5,
    entry_width=1.2,
    floor_width=0.2,
    incline=DEFAULT_CHIMNEY_INCLINE,
    wall_height=0.6,
    x_range=(-1.0, 4.0),
    y_range=(-1.0, 1.0),
    resolution=DEFAULT_RESOLUTION,
    edge_threshold=DEFAULT_EDGE_THRESHOLD,
    dtype=jnp.float64,
) -> Heightmap:
    """V-shaped chimney along world x (section VIII-B2): two walls inclined ``incline`` (35 deg).

    In every cross-section x = const the height is tan(incline) * max(|y| - w(x)/2, 0), capped at
    ``wall_height``: a flat floor of width w(x) between two planes rising at ``incline`` in the
    y-z plane.  Before ``start`` the ground is flat; over ``entry_length`` the floor narrows
    linearly from ``entry_width`` to ``floor_width`` (a funnel, where the steepest slope is
    atan(tan(incline) * sqrt(1 + (w'/2)^2)), slightly above ``incline``); beyond, the walls are
    parallel.  Where |y| > entry_width / 2 the walls start with a vertical face at x = start.
    """
    if not (0 < incline < math.pi / 2):
        raise ValueError(f"incline must be in (0, pi/2) rad, got {incline}.")
    if not (entry_width >= floor_width >= 0 and entry_length > 0 and wall_height > 0):
        raise ValueError(
            "need entry_width >= floor_width >= 0, entry_length > 0 and wall_height > 0."
        )
    nx, ny, origin = _grid(x_range, y_range, resolution)
    xy = _centers(origin, resolution, (nx, ny), dtype)
    progress = jnp.clip((xy[..., 0] - start) / entry_length, 0.0, 1.0)
    width = entry_width + (floor_width - entry_width) * progress
    walls = jnp.minimum(math.tan(incline) * jnp.maximum(jnp.abs(xy[..., 1]) - 0.5 * width, 0.0),
                        wall_height)
    return make_heightmap(
        jnp.where(xy[..., 0] >= start, walls, 0.0), origin=origin, resolution=resolution,
        edge_threshold=edge_threshold,
    )


def rough(
    seed,
    *,
    amplitude=0.04,
    correlation_length=0.15,
    x_range=(-1.0, 4.0),
    y_range=(-1.5, 1.5),
    resolution=DEFAULT_RESOLUTION,
    edge_threshold=DEFAULT_EDGE_THRESHOLD,
    dtype=jnp.float64,
) -> Heightmap:
    """Seeded random rough terrain: white noise smoothed by a Gaussian of standard deviation
    ``correlation_length`` (periodic boundary), shifted to zero mean and scaled to RMS height
    ``amplitude``.

    seed: Python int, integer array (traced: vmap over seeds) or a jax.random key.
    """
    if not (amplitude >= 0 and correlation_length > 0):
        raise ValueError("amplitude must be >= 0 and correlation_length > 0.")
    nx, ny, origin = _grid(x_range, y_range, resolution)
    seed_dtype = jnp.asarray(seed).dtype if not isinstance(seed, jax.core.Tracer) else seed.dtype
    key = seed if jnp.issubdtype(seed_dtype, jax.dtypes.prng_key) else jax.random.key(seed)
    noise = jax.random.normal(key, (nx, ny), dtype)
    kernel = _gaussian_kernel(correlation_length / resolution)
    radius = kernel.shape[0] // 2
    kernel = jnp.asarray(kernel, dtype)
    padded = jnp.pad(noise, radius, mode="wrap")
    smooth = jax.scipy.signal.convolve(padded, kernel[:, None], mode="valid")
    smooth = jax.scipy.signal.convolve(smooth, kernel[None, :], mode="valid")
    smooth = smooth - jnp.mean(smooth)
    smooth = amplitude * smooth / jnp.maximum(jnp.std(smooth), jnp.finfo(dtype).tiny)
    return make_heightmap(
        smooth, origin=origin, resolution=resolution, edge_threshold=edge_threshold
    )


def _gaussian_kernel(sigma_cells: float) -> np.ndarray:
    """Normalised Gaussian taps of standard deviation ``sigma_cells``, radius ceil(3 sigma)."""
    radius = max(1, int(math.ceil(3.0 * sigma_cells)))
    taps = np.arange(-radius, radius + 1)
    kernel = np.exp(-0.5 * (taps / sigma_cells) ** 2)
    return kernel / kernel.sum()


# ----------------------------------------------------------------------------------------------
# Seeded terrains (module docstring): the plant's terrain of one trial and its heightmap
# ----------------------------------------------------------------------------------------------

TERRAIN_TYPES = ("flat", "pallets", "rough")
# Where unused box slots are parked: off every map, away from the robot.
PARKED_BOX_X = 100.0


@dataclasses.dataclass(frozen=True)
class TerrainOptions:
    """Static options of ``generate`` (Python numbers; hashable).

    x_range, y_range, resolution: the grid of the height field and of the controller's map
    num_boxes:          box slots of the plant (pallets per layout)
    pallet_*:           pallet layouts (section VIII-B1: 1 m long, 0.13-0.17 m, gaps 0.2-0.7 m)
    rough_amplitude:    RMS height of the rough field [m]
    rough_correlation:  standard deviation of its Gaussian smoothing [m]
    clear_until, clear_ramp: flat start zone x < clear_until, full roughness from
                        clear_until + clear_ramp on [m]
    height_limits:      rough heights are clipped to these [m] (inside the scene's height-field
                        range, ``model.DEFAULT_HFIELD_Z_RANGE``)
    edge_threshold:     of the controller's map
    """

    x_range: tuple = (-1.0, 4.0)
    y_range: tuple = (-1.0, 1.0)
    resolution: float = DEFAULT_RESOLUTION
    num_boxes: int = 3
    pallet_length: float = 1.0
    pallet_heights: tuple = (0.13, 0.17)
    pallet_gaps: tuple = (0.2, 0.7)
    pallet_start: float = 0.7
    pallet_width: float = 1.6
    rough_amplitude: float = 0.03
    rough_correlation: float = 0.15
    clear_until: float = 0.5
    clear_ramp: float = 0.4
    height_limits: tuple = (-0.12, 0.12)
    edge_threshold: float = DEFAULT_EDGE_THRESHOLD

    def __post_init__(self):
        for name in ("x_range", "y_range", "pallet_heights", "pallet_gaps", "height_limits"):
            v = tuple(float(a) for a in getattr(self, name))
            if len(v) != 2 or not all(math.isfinite(a) for a in v) or v[1] < v[0]:
                raise ValueError(f"TerrainOptions.{name} must be a (low, high) pair with "
                                 f"low <= high, got {getattr(self, name)!r}.")
            object.__setattr__(self, name, v)
        if isinstance(self.num_boxes, bool) or not isinstance(self.num_boxes, int) or \
                self.num_boxes < 0:
            raise ValueError(f"TerrainOptions.num_boxes must be an int >= 0, got "
                             f"{self.num_boxes!r}.")
        positive = ("resolution", "pallet_length", "pallet_width", "rough_correlation",
                    "clear_ramp", "edge_threshold")
        for name in positive + ("rough_amplitude", "pallet_start", "clear_until"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"TerrainOptions.{name} must be a finite number, got {v!r}.")
            if name in positive and v <= 0:
                raise ValueError(f"TerrainOptions.{name} must be positive, got {v!r}.")
        if self.rough_amplitude < 0 or self.pallet_gaps[0] < 0 or self.pallet_heights[0] <= 0:
            raise ValueError("TerrainOptions: rough_amplitude and pallet gaps must be >= 0, "
                             "pallet heights > 0.")
        _grid(self.x_range, self.y_range, self.resolution)

    def grid(self, dtype=jnp.float64) -> Heightmap:
        """Flat map on the options' grid (the template of every sample's heightmap)."""
        return flat(x_range=self.x_range, y_range=self.y_range, resolution=self.resolution,
                    edge_threshold=self.edge_threshold, dtype=dtype)


class TerrainSample(NamedTuple):
    """One seeded terrain (NumPy arrays).

    boxes:  the plant's boxes, ``num_boxes`` slots (unused ones parked at x >= PARKED_BOX_X)
    hfield: the plant's height field at the grid points  (nx, ny)
    """

    boxes: Box
    hfield: np.ndarray


def _check_kind(kind) -> str:
    if kind not in TERRAIN_TYPES:
        raise ValueError(f"terrain type must be one of {TERRAIN_TYPES}, got {kind!r}.")
    return kind


def parked_boxes(n: int) -> Box:
    """``n`` box slots parked off the map (NumPy)."""
    center = np.stack([PARKED_BOX_X + 2.0 * np.arange(n), np.zeros(n)], axis=-1)
    return Box(center, np.full((n, 2), 0.1), np.full(n, 0.05), np.zeros(n))


def rough_heights(rng: np.random.Generator, shape, resolution: float, amplitude: float,
                  correlation_length: float) -> np.ndarray:
    """Gaussian random field on a grid (NumPy): white noise convolved (periodically) with a
    Gaussian of standard deviation ``correlation_length``, zero mean, RMS ``amplitude``."""
    field = rng.standard_normal(shape)
    kernel = _gaussian_kernel(correlation_length / resolution)
    radius = kernel.shape[0] // 2
    for axis in (0, 1):
        padded = np.pad(field, [(radius, radius) if a == axis else (0, 0) for a in (0, 1)],
                        mode="wrap")
        windows = np.lib.stride_tricks.sliding_window_view(padded, kernel.shape[0], axis=axis)
        field = windows @ kernel
    field = field - field.mean()
    return amplitude * field / max(float(np.std(field)), np.finfo(float).tiny)


def generate(kind: str, seed: int, options: TerrainOptions = TerrainOptions()) -> TerrainSample:
    """The terrain of type ``kind`` (``TERRAIN_TYPES``) and integer ``seed`` >= 0 (module
    docstring); deterministic, independent of any other terrain drawn."""
    _check_kind(kind)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"terrain seed must be an integer >= 0, got {seed!r}.")
    o = options
    nx, ny, origin = _grid(o.x_range, o.y_range, o.resolution)
    rng = np.random.default_rng([int(seed), TERRAIN_TYPES.index(kind)])
    boxes = parked_boxes(o.num_boxes)
    hfield = np.zeros((nx, ny))
    if kind == "pallets" and o.num_boxes:
        n = o.num_boxes
        placed = pallet_boxes(
            lengths=np.full(n, o.pallet_length), heights=rng.uniform(*o.pallet_heights, n),
            gaps=rng.uniform(*o.pallet_gaps, n - 1), start=o.pallet_start, width=o.pallet_width)
        boxes = Box(*(np.asarray(a) for a in placed))
    elif kind == "rough":
        g = np.clip(rough_heights(rng, (nx, ny), o.resolution, o.rough_amplitude,
                                  o.rough_correlation), *o.height_limits)
        x = origin[0] + o.resolution * np.arange(nx)
        t = np.clip((x - o.clear_until) / o.clear_ramp, 0.0, 1.0)
        hfield = (t * t * (3.0 - 2.0 * t))[:, None] * g
    return TerrainSample(boxes, hfield)


def scene_heightmap(grid: Heightmap, hfield: Array | None, boxes: Box | None) -> Heightmap:
    """The controller's map of a plant terrain: on ``grid`` (origin, resolution, shape,
    edge threshold), heights max(hfield, box tops) (``hfield`` None or of size 0: zero).
    Jittable (``boxes`` and ``hfield`` traced), one edge-field computation."""
    heights = grid.heights if hfield is None or np.size(hfield) == 0 else jnp.asarray(
        hfield, grid.heights.dtype)
    if boxes is not None:
        heights = _with_box_tops(grid, heights, boxes)
    return with_heights(grid, heights)


__all__ = [
    "Box",
    "Heightmap",
    "TERRAIN_TYPES",
    "TerrainOptions",
    "TerrainSample",
    "add_boxes",
    "box_footprint",
    "box_outline_distance",
    "cell_centers",
    "edge_distance",
    "edge_distance_and_gradient",
    "edge_distance_field",
    "edge_mask",
    "flat",
    "generate",
    "gradient",
    "gradient_at_most",
    "height",
    "make_box",
    "make_heightmap",
    "move_box",
    "normal",
    "pallet_boxes",
    "pallets",
    "parked_boxes",
    "rough",
    "rough_heights",
    "scene_heightmap",
    "slope",
    "v_chimney",
    "with_heights",
]
