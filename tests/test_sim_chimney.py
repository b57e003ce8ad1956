"""Issue 6 scenarios in MJX: the V-chimney (VIII-B2) and the repositioned pallet (VIII-C3).

The plant's inclined chimney walls (``model.chimney_walls``) are checked against the
controller's heightmap (``terrain.v_chimney``) by MuJoCo C ray casts; box moves
(``rollout.boxes_at``) against a NumPy interpolation.  One jitted program (a ``box_scene(4)``,
two trials, 4 s) serves the closed-loop tests: HyQ walking into a short chimney (walls per
trial as ``model.BoxGeometry``) and HyQ walking at a pallet pushed in front of it
(``rollout.BoxMove`` + ``rollout.MapUpdate``).  The real-time replay (``sim.budget``) is
checked on the chimney trial (slow): it reproduces the logged plans.
"""

import contextlib
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from nmpc_jax import model, terrain
from nmpc_jax.reference import gait as gait_lib
from nmpc_jax.rotations import contact_frame
from nmpc_jax.sim import budget, rollout

TICKS = 100  # 4 s
SPEED = 0.1
# Walls (parallel after a 5 cm entry face) 8 cm in front of the front feet (x = 0.37).
CHIMNEY = dict(start=0.45, entry_length=0.05, entry_width=1.2, floor_width=0.3,
               incline=math.radians(35.0))
MAP = dict(x_range=(-1.0, 2.6), y_range=(-1.0, 2.2))
PALLET_HEIGHT = 0.13
PALLET = terrain.make_box((0.55 + 0.4, 1.6), (0.8, 1.0), PALLET_HEIGHT)  # rear face x = 0.55
MOVE = (0.5, 0.5, 1.1)  # push starts, lasts; map update [s]
NEVER = 1e9


def _parked(n):
    return model.BoxGeometry(jnp.tile(jnp.asarray([0.0, 0.0, model.PARKED_BOX_Z]), (n, 1)),
                             jnp.full((n, 3), 0.01), jnp.tile(jnp.asarray([1.0, 0, 0, 0]), (n, 1)))


def _with_parked(box: terrain.Box):
    one = model.box_geometry(*jax.tree.map(lambda a: a[None], box))
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), one, _parked(3))


@contextlib.contextmanager
def _not_persisted():
    """Programs compiled inside are not written to the session's persistent compilation cache.
    This module's program is its own (no other test runs it), and on an AMD EPYC test machine
    jaxlib 0.9.2 crashed three times (sessions 19-20: a segfault inside
    ``executable.serialize()``, called by the cache write) serializing it late in the full
    suite, but not when the module ran alone (also not with a 1 MiB main-thread stack)."""
    key = "jax_persistent_cache_min_compile_time_secs"
    old = getattr(jax.config, key)
    jax.config.update(key, math.inf)
    try:
        yield
    finally:
        jax.config.update(key, old)


@pytest.fixture(scope="module")
def scenario():
    m = model.box_scene(4)
    walls = model.chimney_walls(**CHIMNEY, end=MAP["x_range"][1], reach=1.0)
    chimney_map = terrain.v_chimney(**CHIMNEY, wall_height=10.0, **MAP)
    command = ((0.0, 0.0, 0.0), (SPEED, 0.0, 0.0))
    chimney = rollout.make_trial(command, command_times=(0.0, 0.2), friction=0.7, boxes=walls)
    chimney = chimney._replace(box_move=rollout.make_box_move(NEVER, 0.0, walls))
    seen_before = terrain.add_boxes(terrain.flat(**MAP), PALLET)
    seen_after, moved = terrain.move_box(seen_before, PALLET, jnp.asarray([PALLET.center[0],
                                                                           0.0]))
    pallet = rollout.make_trial(command, command_times=(0.0, 0.2), boxes=_with_parked(PALLET))
    pallet = pallet._replace(box_move=rollout.make_box_move(MOVE[0], MOVE[1],
                                                            _with_parked(moved)))
    walk = lambda hm: rollout.default_controller(m, gait_lib.walk(), heightmap=hm)  # noqa: E731
    controllers = [
        walk(chimney_map)._replace(map_update=rollout.MapUpdate(jnp.asarray(NEVER),
                                                                chimney_map)),
        walk(seen_before)._replace(map_update=rollout.MapUpdate(jnp.asarray(MOVE[2]),
                                                                seen_after)),
    ]
    config = rollout.SimConfig(ticks=TICKS, log_every=5)
    run = rollout.make_rollout(m, config)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    with _not_persisted():
        logs = jax.jit(jax.vmap(run))(stack([chimney, pallet]), stack(controllers))
        logs = jax.tree.map(np.asarray, jax.block_until_ready(logs))
    return dict(m=m, config=config, trials=[chimney, pallet], controllers=controllers,
                maps=[chimney_map, seen_after], logs=[jax.tree.map(lambda a: a[i], logs)
                                                      for i in range(2)], moved=moved)


def test_chimney_walls_match_the_heightmap():
    # MuJoCo C ray casts onto the four wall boxes vs the bilinear heightmap of the same chimney
    # (two inclines / floors); they differ only by the interpolation at the floor line.
    rng = np.random.default_rng(3)
    for incline, floor in ((35.0, 0.2), (25.0, 0.0)):
        g = dict(CHIMNEY, incline=math.radians(incline), floor_width=floor, entry_length=0.6)
        walls = model.chimney_walls(**g, end=3.0, reach=1.0)
        spec = model.scene_spec("none")
        for i, (p, h, q) in enumerate(zip(*(np.asarray(a) for a in walls))):
            spec.worldbody.add_geom(name=f"wall{i}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=p,
                                    size=h, quat=q, group=3)
        mj = spec.compile()
        data = mujoco.MjData(mj)
        mujoco.mj_forward(mj, data)
        hm = terrain.v_chimney(**g, wall_height=10.0, x_range=(-1.0, 3.0), y_range=(-1.0, 1.0))
        xy = np.stack([rng.uniform(-0.5, 2.9, 400), rng.uniform(-0.9, 0.9, 400)], -1)
        xy = xy[np.abs(xy[:, 0] - g["start"]) > 0.03]  # the heightmap's vertical entry face
        z = []
        for x, y in xy:
            geom = np.array([-1], np.int32)
            dist = mujoco.mj_ray(mj, data, np.array([x, y, 5.0]), np.array([0.0, 0.0, -1.0]),
                                 np.array([0, 0, 0, 1, 0, 0], np.uint8), 1, -1, geom)
            # The floor (z = 0) covers the parts of the boxes below it.
            z.append(max(5.0 - dist, 0.0) if geom[0] >= 0 else 0.0)
        expected = np.asarray(terrain.height(hm, jnp.asarray(xy)))
        interp = math.tan(math.radians(incline)) * hm.resolution / 4 + 1e-9
        np.testing.assert_allclose(z, expected, atol=float(interp))
        assert np.mean(np.asarray(z) > 0.05) > 0.3  # the rays did hit walls


def test_boxes_at_interpolates_the_move():
    before = model.box_geometry(*jax.tree.map(lambda a: a[None], PALLET))
    after = model.BoxGeometry(jnp.asarray([[2.0, -1.0, 0.3]]), jnp.asarray([[0.2, 0.3, 0.4]]),
                              jnp.asarray([[math.cos(0.4), 0.0, math.sin(0.4), 0.0]]))
    trial = rollout.make_trial(boxes=before)._replace(
        box_move=rollout.make_box_move(1.0, 2.0, after))
    for t, s in ((0.0, 0.0), (1.0, 0.0), (1.5, 0.25), (2.9, 0.95), (3.0, 1.0), (7.0, 1.0)):
        g = rollout.boxes_at(trial, jnp.asarray(t))
        np.testing.assert_allclose(g.pos, (1 - s) * np.asarray(before.pos)
                                   + s * np.asarray(after.pos), atol=1e-12)
        q = (1 - s) * np.asarray(before.quat) + s * np.asarray(after.quat)
        np.testing.assert_allclose(g.quat, q / np.linalg.norm(q), atol=1e-12)
    jump = trial._replace(box_move=rollout.make_box_move(1.0, 0.0, after))
    np.testing.assert_allclose(rollout.boxes_at(jump, jnp.asarray(0.999)).pos, before.pos)
    np.testing.assert_allclose(rollout.boxes_at(jump, jnp.asarray(1.0)).pos, after.pos)
    with pytest.raises(ValueError, match="duration"):
        rollout.make_box_move(1.0, -0.5, after)
    with pytest.raises(ValueError, match="BoxGeometry"):
        rollout.make_trial(boxes=model.BoxGeometry(jnp.zeros((2, 3)), jnp.ones((2, 3)),
                                                   jnp.zeros((1, 4))))


def test_map_update_switches_the_heightmap():
    a, b = terrain.flat(), terrain.add_boxes(terrain.flat(), PALLET)
    m = model.load_model("flat")
    c = rollout.default_controller(m, heightmap=a)._replace(
        map_update=rollout.MapUpdate(jnp.asarray(2.0), b))
    np.testing.assert_array_equal(rollout.heightmap_at(c, 1.96).heights, a.heights)
    np.testing.assert_array_equal(rollout.heightmap_at(c, 2.0).heights, b.heights)
    small = terrain.flat(x_range=(0.0, 1.0))
    with pytest.raises(ValueError, match="grid"):
        rollout.heightmap_at(c._replace(map_update=rollout.MapUpdate(jnp.asarray(2.0), small)),
                             0.0)


def test_chimney_walk_forces_inside_the_wall_cone(scenario):
    log, hm = scenario["logs"][0], scenario["maps"][0]
    assert not np.any(log.rti_status > 1)
    assert log.qpos_base[:, 2].min() > 0.5 and np.abs(log.qpos_base[:, 4]).max() < 0.1
    feet = log.foot_positions[:, 0]  # LF
    normals = np.asarray(terrain.normal(hm, jnp.asarray(feet[:, :2])))
    on_wall = (log.measured_contacts[:, 0] > 0.5) & (normals[:, 2] < math.cos(math.radians(30)))
    assert on_wall.sum() >= 10 and feet[on_wall, 2].max() > 0.05  # LF stands on the wall
    # WBC and simulated LF forces in the wall's contact frame: inside mu f_n (pyramid (7)).
    frames = np.asarray(contact_frame(jnp.asarray(normals)))
    for forces in (log.wbc_forces[:, 0:3], log.contact_forces[:, 0:3]):
        local = np.einsum("sji,sj->si", frames, forces)[on_wall]
        loaded = local[:, 2] > 20.0
        assert loaded.sum() >= 5
        ratio = np.max(np.abs(local[loaded, :2]), axis=-1) / (0.7 * local[loaded, 2])
        assert ratio.max() <= 1.0 + 1e-3, ratio.max()
    # The plan's cones and robustness cost are in the wall's frame (heightmap normals of the
    # footholds): its LF force leans into the chimney (f_y < 0 on the left wall), away from the
    # vertical force that a world-z frame would give (|f_t| / (mu f_n) = tan 35 / 0.7 = 1.0003).
    plan_feet = log.planned_feet[:, 0]
    plan_normals = np.asarray(terrain.normal(hm, jnp.asarray(plan_feet[:, :2])))
    wall_ticks = (log.planned_flags[:, 0] > 0.5) & (plan_normals[:, 2] < math.cos(
        math.radians(30)))
    f = log.planned_forces[wall_ticks, 0:3]
    local = np.einsum("sji,sj->si", np.asarray(contact_frame(jnp.asarray(
        plan_normals[wall_ticks]))), f)
    loaded = local[:, 2] > 20.0
    assert loaded.sum() >= 5 and np.all(f[loaded, 1] < 0.0)
    ratio = np.linalg.norm(local[loaded, :2], axis=-1) / (0.7 * local[loaded, 2])
    assert np.median(ratio) < 0.9, ratio


def test_moved_pallet_footholds_and_pitch(scenario):
    log, moved = scenario["logs"][1], scenario["moved"]
    r = float(scenario["m"].geom_size[model.model_indices(scenario["m"]).foot_geoms[0], 0])
    assert not np.any(log.rti_status > 1)
    t = log.time
    # Before the map update the planned front footholds are on the floor; a front foot then
    # lands on the moved pallet (the plant's box did move there) off its rear edge.
    rear = float(moved.center[0] - 0.5 * moved.size[0])
    swing = log.planned_flags[:, :2] < 0.5
    early = swing & (log.tick_time[:, None] < MOVE[2])
    assert np.all(log.planned_feet[:, :2, 2][early] < 0.01)
    landed = (log.measured_contacts[:, :2] > 0.5) & (log.foot_positions[:, :2, 2]
                                                     > PALLET_HEIGHT + r - 0.01)
    assert landed.any()
    first = np.argmax(landed.any(axis=1))
    leg = int(np.argmax(landed[first]))
    assert log.foot_positions[first, leg, 0] > rear + 0.04
    # The plan pitches nose up (pitch < 0) before that touchdown, after the map update.
    window = (t > MOVE[2]) & (t < t[first])
    assert np.degrees(log.planned_state[window, 7]).min() < -1.0
    assert np.abs(np.degrees(log.planned_state[t < MOVE[0], 7])).max() < 1.0


@pytest.mark.slow
def test_replay_timing_reproduces_the_plans(scenario):
    # Slow: three more jitted programs (initial state, reference generator, RTI step).
    result = budget.replay_timing(scenario["m"], scenario["config"], scenario["trials"][0],
                                  scenario["controllers"][0], scenario["logs"][0], ticks=8)
    assert result["ticks_timed"] == 8 and result["period_ms"] == 40.0
    assert result["max_u0_deviation_N"] < 1e-6
    assert 0 < result["rti_step_ms"]["median"] <= result["rti_step_ms"]["max"]


def test_replay_timing_rejects_open_loop_configs():
    with pytest.raises(ValueError, match="replan_every"):
        budget.replay_timing(None, rollout.SimConfig(ticks=2, replan_every=2), None, None,
                             None)
