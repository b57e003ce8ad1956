"""Robocentric stepping (nmpc_jax.reference.stepping): eq. (12)-(13) on flat ground, footholds on
pallets, and the foothold adaptation against analytic edge distances."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax import terrain
from nmpc_jax.reference import gait, stepping
from nmpc_jax.robot import HYQ_HIP_OFFSETS

jax.config.update("jax_enable_x64", True)

N, DT, RES = 50, 0.04, 0.02
ALPHA = 0.8
# Cell centres at odd multiples of 0.01 m: pallet faces at even multiples lie midway between
# centres, so the heightmap's jump is exactly at the face.
X_RANGE, Y_RANGE = (-0.51, 3.51), (-0.61, 0.61)
PALLET_FACES = np.array([0.9, 1.9, 2.3, 3.3])  # two 1 m pallets with a 0.4 m gap
PALLET_HEIGHTS = (0.15, 0.13)

plan = jax.jit(stepping.plan_footholds, static_argnames="search_radius")
adapt = jax.jit(stepping.adapt_foothold, static_argnames="search_radius")


@pytest.fixture(scope="module")
def flat_map():
    return terrain.flat(x_range=X_RANGE, y_range=Y_RANGE, resolution=RES)


@pytest.fixture(scope="module")
def pallet_map():
    return terrain.pallets(lengths=(1.0, 1.0), heights=PALLET_HEIGHTS, gaps=(0.4,), start=0.9,
                           width=4.0, x_range=X_RANGE, y_range=Y_RANGE, resolution=RES)


def pallet_height(x):
    inside_first = (x > PALLET_FACES[0]) & (x < PALLET_FACES[1])
    inside_second = (x > PALLET_FACES[2]) & (x < PALLET_FACES[3])
    second = np.where(inside_second, PALLET_HEIGHTS[1], 0.0)
    return np.where(inside_first, PALLET_HEIGHTS[0], second)


def face_distance(x):
    return np.min(np.abs(np.asarray(x)[..., None] - PALLET_FACES), axis=-1)


def straight_reference(p0, velocity):
    t = DT * np.arange(N + 1)
    x_ref = np.zeros((N + 1, 12))
    x_ref[:, 0:2] = p0 + t[:, None] * velocity
    x_ref[:, 2] = 0.55
    x_ref[:, 3:5] = velocity
    return x_ref


def expected_footholds(delta, current, touchdowns):
    """Eq. (12) by direct scanning: a stance sample keeps the foothold of the touchdown that
    began its stance phase (the measured foot if that phase is the current one); a swing sample
    already holds the touchdown point of the swing in progress."""
    out = np.zeros((N, 4, 3))
    for leg in range(4):
        for k in range(N):
            j = k
            if delta[k, leg]:
                while j > 0 and delta[j - 1, leg]:
                    j -= 1
                out[k, leg] = current[leg] if j == 0 else touchdowns[j, leg]
            else:
                while j < N and not delta[j, leg]:
                    j += 1
                out[k, leg] = touchdowns[j, leg]
    return out


def test_flat_ground_footholds_follow_eq13(flat_map):
    params = gait.walk()
    delta = np.asarray(gait.contact_sequence(gait.initial_state(0.9), params, DT, horizon=N))
    velocity = np.array([0.2, -0.05])
    p0 = np.array([0.3, 0.1])
    current = np.concatenate([p0 + HYQ_HIP_OFFSETS[:, :2] - 0.03, np.zeros((4, 1))], -1)
    swing = np.asarray(gait.swing_duration(params))
    result = plan(straight_reference(p0, velocity), jnp.asarray(delta), jnp.asarray(current),
                  jnp.asarray(HYQ_HIP_OFFSETS), 0.0, swing, ALPHA, flat_map,
                  stepping.foothold_params())
    t = DT * np.arange(N + 1)
    hips = p0 + t[:, None, None] * velocity + HYQ_HIP_OFFSETS[:, :2]
    touchdowns = np.concatenate(
        [hips + ALPHA * swing[:, None] * velocity, np.zeros((N + 1, 4, 1))], -1)
    np.testing.assert_allclose(result.positions, expected_footholds(delta, current, touchdowns),
                               atol=1e-12)
    np.testing.assert_allclose(result.normals, np.broadcast_to([0, 0, 1.0], (N, 4, 3)), atol=1e-12)
    assert np.all(result.safe)
    # Two consecutive footholds of one leg are one stride v T_c apart.
    lf = np.unique(np.asarray(result.positions)[:, 0, 0].round(9))
    np.testing.assert_allclose(np.diff(lf[1:]), 0.2 * float(params.cycle_time), atol=1e-9)


def test_yaw_rate_adds_the_tangential_hip_velocity():
    lever = np.array([[0.35, 0.2], [0.35, -0.2], [-0.4, 0.2], [-0.4, -0.2]])
    got = stepping.touchdown_xy(jnp.zeros((4, 2)), jnp.zeros((4, 2)), 0.5, jnp.asarray(lever),
                                jnp.full(4, 0.3), ALPHA)
    omega = np.array([0.0, 0.0, 0.5])
    lever3 = np.concatenate([lever, np.zeros((4, 1))], -1)
    np.testing.assert_allclose(got, ALPHA * 0.3 * np.cross(omega, lever3)[:, :2], atol=1e-15)


def test_footholds_land_on_the_pallet_surface(pallet_map):
    params = gait.walk()
    p0 = np.array([0.55, 0.0])
    velocity = np.array([0.3, 0.0])
    delta = np.asarray(gait.contact_sequence(gait.initial_state(0.2), params, DT, horizon=N))
    current = np.concatenate([p0 + HYQ_HIP_OFFSETS[:, :2], np.zeros((4, 1))], -1)
    margin = 0.06
    result = plan(straight_reference(p0, velocity), jnp.asarray(delta), jnp.asarray(current),
                  jnp.asarray(HYQ_HIP_OFFSETS), 0.0, gait.swing_duration(params), ALPHA,
                  pallet_map, stepping.foothold_params(margin=margin), search_radius=5)
    feet = np.asarray(result.positions)
    planned = feet[np.any(feet != current[None], axis=-1)]  # footholds from touchdowns
    assert len(np.unique(planned[:, 0].round(6))) >= 4  # one touchdown per leg in 2 s
    assert np.any(planned[:, 2] > 0.1)  # some footholds are on a pallet
    np.testing.assert_allclose(planned[:, 2], pallet_height(planned[:, 0]), atol=1e-12)
    assert np.all(face_distance(planned[:, 0]) >= margin)
    np.testing.assert_allclose(np.asarray(result.normals)[..., 2], 1.0, atol=1e-12)


def test_adaptation_never_returns_a_foothold_within_the_margin(pallet_map):
    margin, radius = 0.07, 3  # a 6 cm window: next to a face no candidate is safe
    rng = np.random.default_rng(0)
    nominal = np.stack([rng.uniform(0.7, 3.5, 400), rng.uniform(-0.3, 0.3, 400)], -1)
    result = adapt(pallet_map, jnp.asarray(nominal), stepping.foothold_params(margin=margin),
                   search_radius=radius)
    chosen = np.asarray(result.positions)
    offsets = RES * np.arange(-radius, radius + 1)
    # A candidate (the nominal point shifted by whole cells) that is safe with a cell to spare.
    safe_exists = np.array(
        [np.any(face_distance(x + offsets) >= margin + RES) for x in nominal[:, 0]])
    assert 0 < np.mean(safe_exists) < 1
    ok = np.asarray(result.safe)
    assert np.all(ok[safe_exists])
    assert np.all(face_distance(chosen[ok, 0]) >= margin)
    np.testing.assert_allclose(chosen[ok, 2], pallet_height(chosen[ok, 0]), atol=1e-12)
    # Without a safe candidate the nominal point is returned, flagged.
    np.testing.assert_allclose(chosen[~ok, :2], nominal[~ok], atol=1e-12)
    # Nominal points that are safe stay where they are.
    clear = face_distance(nominal[:, 0]) >= margin + RES
    np.testing.assert_allclose(chosen[clear, :2], nominal[clear], atol=1e-12)
    # Moved points moved as little as the grid of candidates allows.
    moved = ok & ~clear
    best = np.array([np.min(np.abs(offsets[face_distance(x + offsets) >= margin + RES]),
                            initial=np.inf) for x in nominal[moved, 0]])
    assert np.all(np.linalg.norm(chosen[moved, :2] - nominal[moved], axis=-1) <= best + 1e-9)


def test_adaptation_avoids_steep_spots():
    # A 0.4 m wide ramp at 50 degrees in the middle of flat ground (no height jumps per cell
    # above the 5 cm threshold: the slope criterion alone must move the foothold).
    hm = terrain.flat(x_range=X_RANGE, y_range=Y_RANGE, resolution=RES)
    x = np.asarray(terrain.cell_centers(hm))[..., 0]
    ramp = math.tan(math.radians(50.0)) * np.clip(x - 1.0, 0.0, 0.04)
    hm = terrain.with_heights(hm, jnp.asarray(ramp))
    params = stepping.foothold_params(margin=0.0, max_slope=math.radians(30.0))
    nominal = jnp.array([[1.02, 0.0], [1.2, 0.0], [0.5, 0.0]])
    result = adapt(hm, nominal, params, search_radius=4)
    chosen = np.asarray(result.positions)
    assert np.all(result.safe)
    assert chosen[0, 0] < 1.0 or chosen[0, 0] > 1.04
    np.testing.assert_allclose(chosen[1:, :2], nominal[1:], atol=1e-12)
    # Nothing safe inside a window on the ramp: the nominal point comes back, flagged unsafe.
    steep = terrain.with_heights(hm, jnp.asarray(math.tan(math.radians(50.0)) * x))
    lost = adapt(steep, nominal[:1], params, search_radius=2)
    assert not bool(lost.safe[0])
    np.testing.assert_allclose(lost.positions[0, :2], nominal[0], atol=1e-12)


def test_chimney_footholds_carry_the_wall_normal():
    hm = terrain.v_chimney(start=0.0, entry_length=0.5, entry_width=0.6, floor_width=0.2,
                           x_range=X_RANGE, y_range=Y_RANGE, resolution=RES)
    nominal = jnp.array([[1.51, 0.31], [2.01, -0.25]])
    result = adapt(hm, nominal, stepping.foothold_params(), search_radius=4)
    # The default slope limit (40 degrees) admits the 35-degree walls: nothing moves.
    assert np.all(result.safe)
    np.testing.assert_allclose(result.positions[:, :2], nominal, atol=1e-12)
    tan = math.tan(math.radians(35.0))
    np.testing.assert_allclose(result.positions[:, 2], tan * (np.abs(nominal[:, 1]) - 0.1),
                               atol=1e-12)
    side = np.sign(np.asarray(nominal[:, 1]))
    wall = np.stack([np.zeros(2), -side * tan, np.ones(2)], -1) / math.sqrt(1 + tan**2)
    np.testing.assert_allclose(result.normals, wall, atol=1e-12)


def test_foothold_schedule_by_hand():
    delta = jnp.array([[1, 0], [0, 0], [0, 1], [1, 1], [1, 0], [0, 0]], float)
    delta = jnp.concatenate([delta, jnp.ones((6, 2))], axis=1)
    index, use_current = stepping.foothold_schedule(delta)
    np.testing.assert_array_equal(index[:, 0], [0, 3, 3, 3, 3, 6])
    np.testing.assert_array_equal(use_current[:, 0], [1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(index[:, 1], [2, 2, 2, 2, 6, 6])
    np.testing.assert_array_equal(use_current[:, 1], [0, 0, 0, 0, 0, 0])
    assert np.all(use_current[:, 2:])


def test_vmap_over_robots_equals_loop(pallet_map):
    nominal = jnp.array([[[0.88, 0.0]], [[1.5, 0.1]], [[2.25, -0.2]]])
    params = stepping.foothold_params(margin=0.05)
    batched = jax.jit(jax.vmap(lambda p: stepping.adapt_foothold(pallet_map, p, params)))(nominal)
    for k in range(3):
        single = adapt(pallet_map, nominal[k], params, search_radius=stepping.DEFAULT_SEARCH_RADIUS)
        for got, want in zip(batched, single):
            np.testing.assert_allclose(got[k], want, atol=1e-12)


def test_bad_input_raises_value_error(flat_map):
    params = stepping.foothold_params()
    with pytest.raises(ValueError, match=r"nominal_xy must have shape \(\.\.\., 2\)"):
        stepping.adapt_foothold(flat_map, jnp.zeros(3), params)
    with pytest.raises(ValueError, match="search_radius must be a non-negative int"):
        stepping.adapt_foothold(flat_map, jnp.zeros(2), params, search_radius=1.5)
    with pytest.raises(ValueError, match=r"x_ref must have shape \(51, 12\)"):
        stepping.plan_footholds(jnp.zeros((50, 12)), jnp.ones((N, 4)), jnp.zeros((4, 3)),
                                jnp.zeros((4, 3)), 0.0, jnp.ones(4), 1.0, flat_map, params)
    with pytest.raises(ValueError, match=r"foot_positions must have shape \(4, 3\)"):
        stepping.plan_footholds(jnp.zeros((N + 1, 12)), jnp.ones((N, 4)), jnp.zeros((3, 3)),
                                jnp.zeros((4, 3)), 0.0, jnp.ones(4), 1.0, flat_map, params)
