"""Heightmap queries and builders (nmpc_jax.terrain) against analytic geometry and numpy."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax import terrain

jax.config.update("jax_enable_x64", True)

RES = 0.02
# Cell centres at odd multiples of 0.01 m, so box faces at even multiples lie midway between
# two centres and the heightmap's jump is exactly at the face.
X_RANGE = (-0.51, 2.51)
Y_RANGE = (-0.41, 0.41)

height = jax.jit(terrain.height)
normal = jax.jit(terrain.normal)
edge_distance = jax.jit(terrain.edge_distance)
move_box = jax.jit(terrain.move_box)


def _plane_map(a, b, c):
    nx, ny = 41, 31
    origin = np.array([-0.3, 0.2])
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    x, y = origin[0] + 0.05 * i, origin[1] + 0.05 * j
    return terrain.make_heightmap(a * x + b * y + c, origin=origin, resolution=0.05), (x, y)


def test_bilinear_reproduces_a_plane_and_its_normal():
    hm, _ = _plane_map(0.3, -0.2, 0.1)
    rng = np.random.default_rng(0)
    xy = rng.uniform([-0.3, 0.2], [1.7, 1.7], size=(50, 2))
    np.testing.assert_allclose(height(hm, xy), 0.3 * xy[:, 0] - 0.2 * xy[:, 1] + 0.1, atol=1e-12)
    expected = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    np.testing.assert_allclose(normal(hm, xy), np.broadcast_to(expected, (50, 3)), atol=1e-12)
    np.testing.assert_allclose(terrain.slope(hm, xy), math.atan(math.hypot(0.3, 0.2)), atol=1e-12)


def test_bilinear_matches_numpy_interpolation_and_clamps_outside():
    rng = np.random.default_rng(1)
    heights = rng.normal(size=(41, 31))
    hm = terrain.make_heightmap(heights, origin=(1.0, -2.0), resolution=0.1)
    xy = rng.uniform([1.0, -2.0], [4.9, 0.9], size=(50, 2))
    u, v = (xy[:, 0] - 1.0) / 0.1, (xy[:, 1] + 2.0) / 0.1
    i, j = np.floor(u).astype(int), np.floor(v).astype(int)
    tu, tv = u - i, v - j
    expected = ((1 - tu) * (1 - tv) * heights[i, j] + tu * (1 - tv) * heights[i + 1, j]
                + (1 - tu) * tv * heights[i, j + 1] + tu * tv * heights[i + 1, j + 1])
    np.testing.assert_allclose(height(hm, xy), expected, atol=1e-12)
    centres = 1.0 * np.array([[1.0 + 0.1 * 3, -2.0 + 0.1 * 5]] * 50)
    np.testing.assert_allclose(height(hm, centres), np.full(50, heights[3, 5]), atol=1e-12)
    outside = np.array([[-5.0, -9.0], [9.0, 9.0]] * 25)
    np.testing.assert_allclose(height(hm, outside), [heights[0, 0], heights[-1, -1]] * 25,
                               atol=1e-12)
    np.testing.assert_allclose(normal(hm, outside), [[0, 0, 1]] * 50, atol=1e-12)


def test_edge_distance_field_matches_brute_force():
    rng = np.random.default_rng(2)
    heights = (rng.uniform(size=(41, 31)) > 0.97) * 0.2
    hm = terrain.make_heightmap(heights, resolution=0.05, edge_threshold=0.1)
    jumps_x = np.abs(np.diff(heights, axis=0)) > 0.1
    jumps_y = np.abs(np.diff(heights, axis=1)) > 0.1
    edges = np.zeros_like(heights, bool)
    edges[:-1] |= jumps_x
    edges[1:] |= jumps_x
    edges[:, :-1] |= jumps_y
    edges[:, 1:] |= jumps_y
    np.testing.assert_array_equal(terrain.edge_mask(jnp.asarray(heights), 0.1), edges)
    cells = np.argwhere(edges)
    i, j = np.meshgrid(np.arange(41), np.arange(31), indexing="ij")
    brute = np.sqrt(((i[..., None] - cells[:, 0]) ** 2 + (j[..., None] - cells[:, 1]) ** 2).min(-1))
    cap = terrain.EDGE_DISTANCE_CAP_CELLS
    np.testing.assert_allclose(hm.edge_distance, 0.05 * np.minimum(brute, cap), atol=1e-12)


def test_pallets_heights_and_conservative_edge_distance():
    hm = terrain.pallets(lengths=(1.0, 0.6), heights=(0.15, 0.13), gaps=(0.4,), start=0.0,
                         width=4.0, x_range=X_RANGE, y_range=Y_RANGE, resolution=RES)
    pts = np.array([[0.5, 0.0], [1.2, 0.1], [1.7, -0.2], [-0.3, 0.0], [2.3, 0.3]])
    np.testing.assert_allclose(height(hm, pts), [0.15, 0.0, 0.13, 0.0, 0.0], atol=1e-12)
    faces = np.array([0.0, 1.0, 1.4, 2.0])
    rng = np.random.default_rng(3)
    xy = np.stack([rng.uniform(-0.5, 2.5, 300), rng.uniform(-0.4, 0.4, 300)], -1)
    true = np.minimum(np.abs(xy[:, :1] - faces).min(-1), terrain.EDGE_DISTANCE_CAP_CELLS * RES)
    d = np.asarray(edge_distance(hm, xy))
    # Never above the distance to the real face (up to the cap), at most half a cell plus one
    # cell of interpolation below it.
    assert np.all(d <= true + 1e-9)
    assert np.all(d >= true - RES / 2 - RES - 1e-9)


def test_v_chimney_walls_are_inclined_35_degrees():
    hm = terrain.v_chimney(start=0.0, entry_length=0.5, entry_width=0.6, floor_width=0.2,
                           x_range=X_RANGE, y_range=Y_RANGE, resolution=RES)
    tan = math.tan(math.radians(35.0))
    y = np.array([0.2, 0.35, -0.3, -0.39])
    xy = np.stack([np.full(4, 1.0), y], -1)
    np.testing.assert_allclose(height(hm, xy), tan * (np.abs(y) - 0.1), atol=1e-12)
    n = np.asarray(normal(hm, xy + np.array([0.0, 0.005])))
    np.testing.assert_allclose(np.degrees(np.arccos(n[:, 2])), 35.0, atol=1e-9)
    np.testing.assert_allclose(height(hm, np.array([[1.0, 0.05], [-0.3, 0.5]])), 0.0, atol=1e-12)
    # A 35-degree slope changes the height by tan(35) * 0.02 = 0.014 m per cell: no edges past
    # the entrance face at x = 0.
    inside = np.asarray(terrain.cell_centers(hm))[..., 0] > 0.05
    assert not np.any(np.asarray(terrain.edge_mask(hm.heights, hm.edge_threshold))[inside])


def test_rough_terrain_is_seeded_and_vmappable():
    kwargs = dict(amplitude=0.03, correlation_length=0.1, x_range=X_RANGE, y_range=Y_RANGE,
                  resolution=RES)
    build = jax.jit(lambda seed: terrain.rough(seed, **kwargs).heights)
    a, b, c = (build(s) for s in (5, 5, 6))
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 1e-3
    np.testing.assert_allclose([np.mean(a), np.sqrt(np.mean(a**2))], [0.0, 0.03], atol=1e-12)
    batched = jax.jit(jax.vmap(build))(jnp.array([5, 6]))
    np.testing.assert_allclose(batched, np.stack([a, c]), atol=1e-12)


def test_move_box_under_jit():
    ground = terrain.flat(x_range=X_RANGE, y_range=Y_RANGE, resolution=RES)
    box = terrain.make_box((0.5, 0.0), (0.8, 0.4), 0.13)
    hm = terrain.add_boxes(ground, box)
    moved, new_box = move_box(hm, box, jnp.array([1.6, 0.1]), jnp.array(0.3))
    corner_side = [1.6 + 0.35 * math.cos(0.3), 0.1 + 0.35 * math.sin(0.3)]  # inside, rotated
    pts = np.array([[0.5, 0.0], [1.6, 0.1], corner_side])
    np.testing.assert_allclose(height(hm, pts), [0.13, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(height(moved, pts), [0.0, 0.13, 0.13], atol=1e-12)
    np.testing.assert_allclose(new_box.center, [1.6, 0.1])
    # The edge field follows the box: near the old face no edge, near the new one an edge.
    assert float(edge_distance(moved, jnp.array([0.1, 0.0]))) > 0.3
    assert float(edge_distance(moved, jnp.array([1.2, 0.1]))) < 0.03
    again, _ = move_box(hm, box, jnp.array([0.9, -0.1]), jnp.array(0.0))
    np.testing.assert_allclose(height(again, np.array([[0.9, -0.1]])), 0.13)


def test_queries_vmap_over_maps_equal_loop():
    build = jax.jit(lambda seed: terrain.rough(seed, x_range=X_RANGE, y_range=Y_RANGE,
                                               resolution=RES))
    maps = [build(s) for s in (1, 2, 3)]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *maps)
    xy = jnp.array([[0.21, 0.13], [0.4, 0.3], [0.05, 0.35]])
    batched = jax.jit(jax.vmap(lambda m, p: (terrain.height(m, p), terrain.normal(m, p),
                                             terrain.edge_distance(m, p))))(stacked, xy)
    for k, m in enumerate(maps):
        for got, want in zip(batched, (height(m, xy[k]), normal(m, xy[k]),
                                       edge_distance(m, xy[k]))):
            np.testing.assert_allclose(got[k], want, atol=1e-12)


def test_bad_input_raises_value_error():
    hm = terrain.flat(x_range=X_RANGE, y_range=Y_RANGE, resolution=RES)
    with pytest.raises(ValueError, match="2-D grid"):
        terrain.make_heightmap(np.zeros(5), resolution=0.1)
    with pytest.raises(ValueError, match="resolution must be positive"):
        terrain.make_heightmap(np.zeros((3, 3)), resolution=-0.1)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\)"):
        terrain.height(hm, np.zeros(3))
    with pytest.raises(ValueError, match="increasing"):
        terrain.flat(x_range=(1, 0))
    with pytest.raises(ValueError, match="gaps"):
        terrain.pallets(lengths=(1.0, 1.0), heights=(0.1, 0.1), gaps=())
    with pytest.raises(ValueError, match="keep the grid shape"):
        terrain.with_heights(hm, np.zeros((2, 2)))
