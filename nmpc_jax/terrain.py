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
"""

from __future__ import annotations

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


def _bilinear(field: Array, hm: Heightmap, xy: Array) -> Array:
    i0, j0, tu, tv, _, _ = _interpolation(hm, xy)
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
    i0, j0, tu, tv, inside_u, inside_v = _interpolation(hm, jnp.asarray(xy))
    f00, f10, f01, f11 = _corners(hm.heights, i0, j0)
    dhdx = ((1 - tv) * (f10 - f00) + tv * (f11 - f01)) / hm.resolution
    dhdy = ((1 - tu) * (f01 - f00) + tu * (f11 - f10)) / hm.resolution
    return jnp.stack([jnp.where(inside_u, dhdx, 0.0), jnp.where(inside_v, dhdy, 0.0)], axis=-1)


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


def add_boxes(hm: Heightmap, boxes: Box) -> Heightmap:
    """Place boxes on the map: inside a footprint the height becomes max(height, box top).

    boxes: a Box whose fields have a leading axis (n,) (or none, for a single box).
    """
    stacked = jax.tree.map(jnp.atleast_1d, boxes)
    stacked = stacked._replace(
        center=stacked.center.reshape(-1, 2), size=stacked.size.reshape(-1, 2)
    )
    inside = jax.vmap(lambda b: box_footprint(hm, b))(stacked)  # (n, nx, ny)
    tops = jnp.where(inside, stacked.height[:, None, None], -jnp.inf)
    return with_heights(hm, jnp.maximum(hm.heights, jnp.max(tops, axis=0)))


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
    sigma = correlation_length / resolution
    radius = max(1, int(math.ceil(3.0 * sigma)))
    taps = np.arange(-radius, radius + 1)
    kernel = np.exp(-0.5 * (taps / sigma) ** 2)
    kernel = jnp.asarray(kernel / kernel.sum(), dtype)
    padded = jnp.pad(noise, radius, mode="wrap")
    smooth = jax.scipy.signal.convolve(padded, kernel[:, None], mode="valid")
    smooth = jax.scipy.signal.convolve(smooth, kernel[None, :], mode="valid")
    smooth = smooth - jnp.mean(smooth)
    smooth = amplitude * smooth / jnp.maximum(jnp.std(smooth), jnp.finfo(dtype).tiny)
    return make_heightmap(
        smooth, origin=origin, resolution=resolution, edge_threshold=edge_threshold
    )


__all__ = [
    "Box",
    "Heightmap",
    "add_boxes",
    "box_footprint",
    "cell_centers",
    "edge_distance",
    "edge_distance_field",
    "edge_mask",
    "flat",
    "gradient",
    "height",
    "make_box",
    "make_heightmap",
    "move_box",
    "normal",
    "pallet_boxes",
    "pallets",
    "rough",
    "slope",
    "v_chimney",
    "with_heights",
]
