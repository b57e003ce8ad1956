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


def test_gradient_at_most_is_the_slope_test_without_the_arctangent_and_one_query_serves_both():
    # Steep rough ground (slopes from 0 to beyond 60 degrees) and a chimney's 35-degree walls,
    # points inside and outside the maps; limits across the range, and the ends of it.
    maps = [terrain.rough(3, amplitude=0.12, correlation_length=0.05),
            terrain.v_chimney(start=0.0, entry_length=0.5, entry_width=0.6, floor_width=0.2)]
    rng = np.random.default_rng(4)
    limits = [-0.1, 0.0, 0.1, 0.35, math.radians(35.0) - 1e-9, 0.8, 1.2, 1.55, math.pi / 2, 2.0]
    for hm in maps:
        xy = jnp.asarray(np.stack([rng.uniform(-1.5, 4.5, 3000), rng.uniform(-2.0, 2.0, 3000)],
                                  axis=-1))
        slope = np.asarray(terrain.slope(hm, xy))
        _, gradient = terrain.edge_distance_and_gradient(hm, xy)
        at_most = jax.jit(terrain.gradient_at_most)
        assert slope.max() > 0.6  # steep spots among the points
        for limit in limits:
            fast = np.asarray(at_most(*gradient, limit))
            # equal away from the limit itself (the two tests round differently there)
            clear = np.abs(slope - limit) > 1e-12
            np.testing.assert_array_equal(fast[clear], (slope <= limit)[clear], err_msg=limit)
        assert np.all(np.asarray(terrain.gradient_at_most(*gradient, math.pi / 2)))
        assert not np.any(np.asarray(terrain.gradient_at_most(*gradient, -1e-3)))
        # the foothold search's query: the two fields from one interpolation, bit for bit
        distance, (dhdx, dhdy) = terrain.edge_distance_and_gradient(hm, xy)
        np.testing.assert_array_equal(distance, terrain.edge_distance(hm, xy))
        np.testing.assert_array_equal(np.stack([dhdx, dhdy], -1), terrain.gradient(hm, xy))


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


# ----------------------------------------------------------------------------------------------
# Seeded terrains (terrain.generate) and the plant's height field (model.terrain_scene)
# ----------------------------------------------------------------------------------------------

OPTIONS = terrain.TerrainOptions(x_range=(-1.0, 3.0), y_range=(-0.8, 0.8), num_boxes=3,
                                 pallet_start=0.6, clear_until=0.4, clear_ramp=0.3)


def _same(a: terrain.TerrainSample, b: terrain.TerrainSample) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_generate_is_a_function_of_kind_and_seed():
    first = {(k, s): terrain.generate(k, s, OPTIONS) for k in terrain.TERRAIN_TYPES
             for s in (0, 1, 7)}
    # Drawn again in another order (other terrains in between): identical.
    for (k, s) in reversed(list(first)):
        assert _same(terrain.generate(k, s, OPTIONS), first[(k, s)])
    for k in ("pallets", "rough"):
        assert not _same(first[(k, 0)], first[(k, 1)])
    flat = first[("flat", 0)]
    assert np.all(flat.hfield == 0) and np.all(flat.boxes.center[:, 0] >= terrain.PARKED_BOX_X)
    assert flat.hfield.shape == (201, 81)


def test_pallet_layouts_follow_the_options():
    for seed in range(5):
        boxes = terrain.generate("pallets", seed, OPTIONS).boxes
        assert boxes.center.shape == (3, 2)
        rear = boxes.center[:, 0] - 0.5 * boxes.size[:, 0]
        front = boxes.center[:, 0] + 0.5 * boxes.size[:, 0]
        assert rear[0] == pytest.approx(0.6)
        np.testing.assert_allclose(boxes.size, [[1.0, 1.6]] * 3)
        gaps = rear[1:] - front[:-1]
        assert np.all((gaps >= 0.2) & (gaps <= 0.7))
        assert np.all((boxes.height >= 0.13) & (boxes.height <= 0.17))
        assert np.all(terrain.generate("pallets", seed, OPTIONS).hfield == 0)


def test_rough_heights_are_a_periodic_gaussian_smoothing():
    # The same white noise smoothed by circular convolution in Fourier space (independent of
    # the sliding-window implementation), then normalised.
    shape, res, amp, corr = (60, 44), 0.02, 0.03, 0.08
    got = terrain.rough_heights(np.random.default_rng(3), shape, res, amp, corr)
    noise = np.random.default_rng(3).standard_normal(shape)
    sigma = corr / res
    r = int(math.ceil(3 * sigma))
    taps = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    taps /= taps.sum()
    kernel = np.zeros(shape)
    for a in range(-r, r + 1):
        for b in range(-r, r + 1):
            kernel[a % shape[0], b % shape[1]] += taps[a + r] * taps[b + r]
    want = np.real(np.fft.ifft2(np.fft.fft2(noise) * np.fft.fft2(kernel)))
    want = amp * (want - want.mean()) / (want - want.mean()).std()
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert abs(got.mean()) < 1e-12 and np.sqrt(np.mean(got**2)) == pytest.approx(amp)


def test_rough_terrain_has_a_flat_start_zone_and_limits():
    o = OPTIONS
    x = o.x_range[0] + o.resolution * np.arange(201)
    for seed in range(4):
        h = terrain.generate("rough", seed, o).hfield
        assert np.all(h[x <= o.clear_until] == 0.0)
        full = x >= o.clear_until + o.clear_ramp
        assert o.height_limits[0] <= h.min() < -0.02 and 0.02 < h.max() <= o.height_limits[1]
        assert np.sqrt(np.mean(h[full] ** 2)) == pytest.approx(o.rough_amplitude, rel=0.25)


def test_scene_heightmap_is_the_boxes_on_the_height_field():
    grid = OPTIONS.grid()
    rough = terrain.generate("rough", 2, OPTIONS)
    pallets = terrain.generate("pallets", 2, OPTIONS)
    hm = jax.jit(terrain.scene_heightmap)(grid, rough.hfield, pallets.boxes)
    want = terrain.add_boxes(terrain.with_heights(grid, jnp.asarray(rough.hfield)),
                             jax.tree.map(jnp.asarray, pallets.boxes))
    np.testing.assert_array_equal(hm.heights, want.heights)
    np.testing.assert_allclose(hm.edge_distance, want.edge_distance, atol=1e-12)
    # Parked boxes and an empty height field change nothing.
    flat = terrain.generate("flat", 0, OPTIONS)
    empty = terrain.scene_heightmap(grid, np.zeros((0, 0)), flat.boxes)
    np.testing.assert_array_equal(empty.heights, grid.heights)


def test_terrain_options_are_validated():
    with pytest.raises(ValueError, match="num_boxes"):
        terrain.TerrainOptions(num_boxes=-1)
    with pytest.raises(ValueError, match="low <= high"):
        terrain.TerrainOptions(pallet_gaps=(0.7, 0.2))
    with pytest.raises(ValueError, match="resolution"):
        terrain.TerrainOptions(resolution=0.0)
    with pytest.raises(ValueError, match="terrain type"):
        terrain.generate("lava", 0)
    with pytest.raises(ValueError, match="seed"):
        terrain.generate("rough", -3)


@pytest.fixture(scope="module")
def rough_plant():
    """A terrain scene with a rough height field, set as the MJX plant does, in MuJoCo C."""
    pytest.importorskip("mujoco")
    from nmpc_jax import model
    from nmpc_jax.sim import make_trial
    from nmpc_jax.sim.mujoco_c import plant_model

    sample = terrain.generate("rough", 4, OPTIONS)
    scene = model.terrain_scene(0, OPTIONS.grid())
    plant = plant_model(scene, make_trial(hfield=sample.hfield))
    return scene, plant, sample


def test_height_field_geometry_matches_the_heightmap_in_mujoco_c(rough_plant):
    # Rays straight down onto MuJoCo C's height field (robot moved away) hit the controller's
    # heightmap: exactly (float32 storage) at grid points, to the triangle-vs-bilinear
    # difference between them.
    import mujoco

    scene, plant, sample = rough_plant
    hm = terrain.scene_heightmap(OPTIONS.grid(), sample.hfield, None)
    d = mujoco.MjData(plant)
    d.qpos[0] = -50.0
    mujoco.mj_forward(plant, d)
    rng = np.random.default_rng(0)
    idx = np.stack([rng.integers(1, 200, 40), rng.integers(1, 80, 40)], -1)
    points = np.concatenate([np.asarray(hm.origin) + OPTIONS.resolution * idx,
                             rng.uniform([-0.9, -0.7], [2.9, 0.7], (200, 2))])
    hits = []
    for p in points:
        dist = mujoco.mj_ray(plant, d, np.array([p[0], p[1], 1.0]), np.array([0.0, 0.0, -1.0]),
                             None, 1, -1, np.zeros(1, np.int32))
        hits.append(1.0 - dist)
    hits = np.asarray(hits)
    want = np.asarray(terrain.height(hm, points))
    np.testing.assert_allclose(hits[:40], want[:40], atol=2e-7)
    assert np.max(np.abs(hits[40:] - want[40:])) < 1e-3
    assert np.ptp(want) > 0.08  # the terrain is rough
    # The scene itself (no trial) is flat ground at z = 0; its floor plane is lowered.
    d0 = mujoco.MjData(scene)
    d0.qpos[0] = -50.0
    mujoco.mj_forward(scene, d0)
    assert 1.0 - mujoco.mj_ray(scene, d0, np.array([1.3, 0.2, 1.0]), np.array([0.0, 0.0, -1.0]),
                               None, 1, -1, np.zeros(1, np.int32)) == pytest.approx(0.0, abs=1e-7)


def test_mjx_sphere_contacts_on_the_height_field_match_mujoco_c(rough_plant):
    # The collision pair of the feet: MJX (hfield_sphere, traced elevation data) against
    # MuJoCo C at random foot positions a little above / into the rough ground.  Both collide
    # the sphere with the prisms under it; MJX keeps at most 4 of C's contacts (its manifold
    # selection), each of them one of C's (same depth, point and normal up to the convex
    # solvers' tolerances), and the deepest within 0.2 mm of C's deepest.
    import mujoco
    from mujoco import mjx

    from nmpc_jax import model

    scene, plant, sample = rough_plant
    hm = terrain.scene_heightmap(OPTIONS.grid(), sample.hfield, None)
    foot = model.model_indices(scene).foot_geoms[0]
    radius = float(scene.geom_size[foot, 0])
    spec = mujoco.MjSpec()
    spec.option.timestep = 0.001
    pos, size, (nrow, ncol) = model.hfield_geometry(hm.origin, OPTIONS.resolution,
                                                    hm.heights.shape)
    spec.add_hfield(name="h", size=size, nrow=nrow, ncol=ncol, userdata=[0.0] * (nrow * ncol))
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="h", pos=pos,
                            contype=0, conaffinity=1, condim=3)
    body = spec.worldbody.add_body(pos=[0.0, 0.0, 0.5])
    body.add_freejoint()
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius, 0, 0], mass=1.0, contype=1,
                  conaffinity=0, condim=3)
    m = spec.compile()
    m.hfield_data[:] = plant.hfield_data
    mx = mjx.put_model(mujoco.MjModel.from_xml_string(spec.to_xml()))
    mx = mx.replace(hfield_data=jnp.asarray(model.hfield_data(sample.hfield)))

    @jax.jit
    def contacts(qpos):
        d = mjx.forward(mx, mjx.make_data(mx).replace(qpos=qpos))
        return d._impl.contact.dist, d._impl.contact.frame[:, 0], d._impl.contact.pos

    rng = np.random.default_rng(1)
    compared = 0
    for _ in range(30):
        xy = rng.uniform([0.8, -0.6], [2.8, 0.6])
        ground = float(terrain.height(hm, xy))
        q = np.array([xy[0], xy[1], ground + radius + rng.uniform(-0.004, 0.001), 1, 0, 0, 0])
        d = mujoco.MjData(m)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        dist, normal, pos = (np.asarray(a) for a in contacts(jnp.asarray(q)))
        if d.ncon == 0:
            assert np.all(dist > 0)
            continue
        c_dist = np.array([d.contact[i].dist for i in range(d.ncon)])
        c_normal = np.array([d.contact[i].frame[:3] for i in range(d.ncon)])
        c_pos = np.array([d.contact[i].pos for i in range(d.ncon)])
        assert dist.min() == pytest.approx(c_dist.min(), abs=2e-4)
        for i in np.flatnonzero(dist < 0):
            match = ((np.abs(c_dist - dist[i]) < 2e-5)
                     & np.all(np.abs(c_pos - pos[i]) < 1e-4, axis=-1)
                     & np.all(np.abs(c_normal - normal[i]) < 3e-3, axis=-1))
            assert match.any(), (dist[i], normal[i], c_dist, c_normal)
        compared += 1
    assert compared >= 20


def test_foot_distance_from_the_height_field_matches_mujoco_c(rough_plant):
    # The closed loop's contact detection on a height field (sim.rollout._hfield_distance)
    # against MuJoCo C's geom distance, for the LF foot placed 3 mm into to 10 mm above the
    # rough ground (the trunk moved so that the foot is there).
    import mujoco

    from nmpc_jax import model
    from nmpc_jax.sim import rollout

    scene, plant, sample = rough_plant
    idx = model.model_indices(scene)
    foot = idx.foot_geoms[0]
    radius = float(scene.geom_size[foot, 0])
    distance = jax.jit(rollout._hfield_distance(scene, radius))
    hm = terrain.scene_heightmap(OPTIONS.grid(), sample.hfield, None)
    d = mujoco.MjData(plant)
    rng = np.random.default_rng(2)
    errors, gaps = [], []
    for _ in range(60):
        xy = rng.uniform([0.8, -0.6], [2.8, 0.6])
        target = np.array([xy[0], xy[1], float(terrain.height(hm, xy)) + radius
                           + rng.uniform(-0.003, 0.01)])
        mujoco.mj_resetDataKeyframe(plant, d, 0)
        mujoco.mj_forward(plant, d)
        d.qpos[:3] += target - d.geom_xpos[foot]
        mujoco.mj_forward(plant, d)
        want = mujoco.mj_geomDistance(plant, d, idx.hfield_geom, foot, 0.05, np.zeros(6))
        got = float(distance(jnp.asarray(sample.hfield), jnp.tile(d.geom_xpos[foot], (4, 1)))[0])
        errors.append(got - want)
        gaps.append(want)
    assert np.max(np.abs(errors)) < 2.5e-3 and np.percentile(np.abs(errors), 90) < 1e-3
    assert min(gaps) < -1e-3 and max(gaps) > 5e-3
    assert rollout._hfield_distance(model.load_model("flat"), radius) is None


def test_box_outline_distance_matches_a_sampled_outline():
    # Yawed boxes: the distance to the nearest outline equals the distance to densely sampled
    # points of the four sides (within the sampling step), inside and outside the footprints.
    rng = np.random.default_rng(11)
    boxes = terrain.Box(center=rng.uniform(-1, 1, (3, 2)), size=rng.uniform(0.3, 1.2, (3, 2)),
                        height=rng.uniform(0.1, 0.2, 3), yaw=rng.uniform(-np.pi, np.pi, 3))
    outline = []
    for c, s, a in zip(boxes.center, boxes.size, boxes.yaw):
        u = np.linspace(-0.5, 0.5, 2001)
        local = np.concatenate([np.stack([u * s[0], np.full_like(u, sy * s[1] / 2)], -1)
                                for sy in (-1, 1)] +
                               [np.stack([np.full_like(u, sx * s[0] / 2), u * s[1]], -1)
                                for sx in (-1, 1)])
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        outline.append(local @ rot.T + c)
    outline = np.concatenate(outline)
    points = rng.uniform(-2, 2, (400, 2))
    brute = np.min(np.linalg.norm(points[:, None] - outline[None], axis=-1), axis=1)
    np.testing.assert_allclose(terrain.box_outline_distance(boxes, points), brute, atol=1e-3)
    one = terrain.Box(np.zeros(2), np.array([1.0, 0.5]), np.asarray(0.1), np.asarray(0.0))
    np.testing.assert_allclose(terrain.box_outline_distance(one, [[0.4, 0.0], [0.0, 0.6]]),
                               [0.1, 0.35])
    with pytest.raises(ValueError, match="xy"):
        terrain.box_outline_distance(one, np.zeros(3))
