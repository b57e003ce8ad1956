"""MJX closed loop (nmpc_jax.sim): standing, a short crawl onto a pallet, terrain boxes per
trial, vmap = single trials, the MuJoCo C path = the MJX path, ZMP margin (9).

One jitted program per configuration is shared by all tests of the module (two compiles, about
35-60 s each on the 2-core CPU): a batch of two trials in a scene with two terrain boxes
(standing with the boxes parked / crawling onto a 6 cm pallet, different friction, mass and
push) and the same program unbatched.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax import model, terrain
from nmpc_jax.reference import gait as gait_lib
from nmpc_jax.sim import metrics, rollout

TICKS = 75  # 3 s
PALLET_HEIGHT = 0.06
# Two box slots: a pallet 1 m x 1.2 m whose rear face is 5 cm in front of the front feet, and
# boxes parked far away (off the map).
PALLET = terrain.Box(jnp.asarray([[0.92, 0.0], [100.0, 0.0]]),
                     jnp.asarray([[1.0, 1.2], [0.1, 0.1]]),
                     jnp.asarray([PALLET_HEIGHT, 0.05]), jnp.zeros(2))
PARKED = terrain.Box(jnp.asarray([[100.0, 0.0], [101.0, 0.0]]), jnp.full((2, 2), 0.1),
                     jnp.full((2,), 0.05), jnp.zeros(2))


def _stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


@pytest.fixture(scope="module")
def setup():
    m = model.box_scene(2)
    run = rollout.make_rollout(m, rollout.SimConfig(ticks=TICKS, log_every=2))
    ground = terrain.flat(x_range=(-1.0, 3.0))
    stand = rollout.default_controller(m, gait_lib.stand(), heightmap=ground)
    walk = rollout.default_controller(
        m, gait_lib.walk(), heightmap=terrain.add_boxes(ground, jax.tree.map(lambda a: a[:1],
                                                                             PALLET)))
    trials = [
        rollout.make_trial(((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), command_times=(0.0, 0.2),
                           boxes=PARKED),
        rollout.make_trial(((0.0, 0.0, 0.0), (0.1, 0.0, 0.0)), command_times=(0.0, 0.2),
                           push_force=(0.0, 40.0, 0.0), push_start=1.5, push_duration=0.2,
                           friction=0.9, mass_scale=1.03, boxes=PALLET),
    ]
    controllers = [stand, walk]
    program = jax.jit(jax.vmap(run))
    batched = program(_stack(trials), _stack(controllers))
    jax.block_until_ready(batched)
    return m, jax.jit(run), trials, controllers, batched, program


def _trial(log, i):
    return jax.tree.map(lambda a: a[i], log)


def test_standing_holds_height(setup):
    _, _, _, _, batched, _ = setup
    log = _trial(batched, 0)
    z = np.asarray(log.qpos_base[:, 2])
    nominal = z[0]
    assert np.max(np.abs(z - nominal)) < 0.02
    s = rollout.summarize(log)
    assert not s["fell"]
    assert s["rti_failures"] == 0 and s["wbc_qp_failures"] == 0
    assert np.all(np.asarray(log.measured_contacts) == 1.0)
    assert s["max_cone_violation_wbc_N"] <= 1e-6


def test_short_crawl_walks_without_falling(setup):
    _, _, _, _, batched, _ = setup
    log = _trial(batched, 1)
    s = rollout.summarize(log)
    assert not s["fell"], s
    assert s["rti_failures"] == 0 and s["wbc_qp_failures"] == 0
    x = np.asarray(log.state[:, 0])
    assert x[-1] - x[0] > 0.1  # 0.1 m/s for 2.8 s; at least 0.1 m forward
    # Feet lift off and land: every leg has swung at least once by 3 s (walk cycle 2 s).
    measured = np.asarray(log.measured_contacts)
    assert np.all(measured.min(axis=0) == 0.0)
    assert s["max_cone_violation_planned_N"] <= 1e-6
    assert s["max_cone_violation_wbc_N"] <= 1e-6


def test_terrain_boxes_per_trial(setup):
    # One vmapped program, two box layouts: the crawler's front feet stand on its pallet (and
    # the plan put them there), the standing robot's parked boxes change nothing.
    m, single, _, controllers, batched, _ = setup
    crawl, standing = _trial(batched, 1), _trial(batched, 0)
    r = float(m.geom_size[model.model_indices(m).foot_geoms[0], 0])
    feet_z = np.asarray(crawl.foot_positions[-1, :, 2])
    on_pallet = np.asarray(crawl.measured_contacts[-1, :2]) > 0.5
    assert on_pallet.any()
    np.testing.assert_allclose(feet_z[:2][on_pallet], PALLET_HEIGHT + r, atol=5e-3)
    np.testing.assert_allclose(feet_z[2:], r, atol=5e-3)
    # Stage-0 footholds: the measured contact point of a stance foot, the heightmap of a swing.
    np.testing.assert_allclose(np.asarray(crawl.planned_feet[-1, :2, 2]), PALLET_HEIGHT,
                               atol=5e-3)
    np.testing.assert_allclose(np.asarray(standing.foot_positions[:, :, 2]), r, atol=5e-3)
    with pytest.raises(ValueError, match="box geoms"):
        jax.eval_shape(single, rollout.make_trial(), controllers[0])


def test_batch_order_does_not_change_a_trial(setup):
    # The same compiled batch program on the trials in the other order: each robot's log is
    # its own, whatever robot shares its batch (the standing robot and the pushed crawler).
    _, _, trials, controllers, batched, program = setup
    swapped = program(_stack(trials[::-1]), _stack(controllers[::-1]))
    for i in range(2):
        for name, a, b in zip(batched._fields, _trial(batched, i), _trial(swapped, 1 - i)):
            np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-9,
                                       rtol=0, err_msg=f"trial {i}, {name}")


@pytest.mark.slow
def test_vmap_equals_single_trials(setup):
    # Slow: compiles the unbatched closed loop, a second program as large as the batch's (about
    # 100 s on a 2-core CI machine); test_batch_order_does_not_change_a_trial covers cross-talk
    # within a batch on the fixture's program.
    _, single, trials, controllers, batched, _ = setup
    for i, (trial, controller) in enumerate(zip(trials, controllers)):
        alone = single(trial, controller)
        for name, a, b in zip(alone._fields, alone, _trial(batched, i)):
            np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-6,
                                       rtol=0, err_msg=f"trial {i}, {name}")


@pytest.mark.slow
def test_mujoco_c_path_equals_mjx(setup):
    # Slow: four more jitted programs (RTI tick, WBC update, PD, init) and a Python loop.
    # Same controller, MuJoCo C physics (mj_step) instead of mjx.step: over 0.24 s of the
    # crawl trial (friction 0.9, trunk mass x 1.03) the logs agree with the MJX batch.
    from nmpc_jax.sim.mujoco_c import make_mujoco_rollout

    m, _, trials, controllers, batched, _ = setup
    ticks = 6
    run_c = make_mujoco_rollout(m, rollout.SimConfig(ticks=TICKS, log_every=2))
    log_c = run_c(trials[1], controllers[1], ticks=ticks)
    mjx_single = _trial(batched, 1)
    samples = ticks * 5
    assert log_c.time.shape == (samples,)
    for name, a in zip(log_c._fields, log_c):
        b = getattr(mjx_single, name)
        b = b[:ticks] if name in ("tick_time", "planned_forces", "planned_flags", "planned_feet",
                                  "zmp_margin_plan", "rti_status", "qp_iterations",
                                  "gait_phase", "external_force") else b[:samples]
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-8,
                                   err_msg=name)
    # The push reaches the C trunk (world force at its CoM) inside its window only.
    applied = []
    pushed = trials[1]._replace(push_start=jnp.asarray(0.01), push_duration=jnp.asarray(0.02))
    run_c(pushed, controllers[1], ticks=1,
          callback=lambda d, t: applied.append(d.xfrc_applied[1, :3].copy()))
    applied = np.asarray(applied)
    np.testing.assert_allclose(applied[10:30], np.broadcast_to([0.0, 40.0, 0.0], (20, 3)))
    assert np.all(applied[:10] == 0.0) and np.all(applied[30:] == 0.0)


def test_sim_config_checks():
    with pytest.raises(ValueError, match="replan_every"):
        rollout.SimConfig(ticks=10, replan_every=50)
    with pytest.raises(ValueError, match="replan_every"):
        rollout.SimConfig(ticks=10, replan_every=0)
    with pytest.raises(ValueError, match="log_every"):
        rollout.SimConfig(ticks=10, log_every=3)
    with pytest.raises(ValueError, match="boxes"):
        rollout.make_trial(boxes=terrain.Box(jnp.zeros((2, 2)), jnp.ones((2, 2)), jnp.ones(3),
                                             jnp.zeros(2)))


def test_zmp_margin_hand_computed_polygons():
    feet = jnp.asarray([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    # Triangle LF, RF, LH (RH swinging), ZMP at (0.2, 0.2): distances 0.2 (x = 0), 0.2 (y = 0),
    # (1 - 0.4) / sqrt 2 (hypotenuse x + y = 1)  ->  0.2.
    tri = jnp.asarray([1.0, 1.0, 1.0, 0.0])
    assert float(metrics.polygon_margin(jnp.asarray([0.2, 0.2]), feet[:, :2], tri)) == \
        pytest.approx(0.2)
    assert float(metrics.polygon_margin(jnp.asarray([0.45, 0.45]), feet[:, :2], tri)) == \
        pytest.approx(0.1 / np.sqrt(2.0))
    # Outside (beyond the hypotenuse): negative.
    assert float(metrics.polygon_margin(jnp.asarray([0.6, 0.6]), feet[:, :2], tri)) == \
        pytest.approx(-0.2 / np.sqrt(2.0))
    # Forces: vertical loads 100, 100, 200 on LF, RF, LH give the ZMP (0.25, 0.5); RH's force
    # is ignored (swing).  Margin min(0.25, 0.5, (1 - 0.75) / sqrt 2).
    f = jnp.asarray([[0, 0, 100.0], [0, 0, 100.0], [0, 0, 200.0], [0, 0, 999.0]]).reshape(-1)
    np.testing.assert_allclose(metrics.zero_moment_point(f, feet, tri), [0.25, 0.5])
    assert float(metrics.zmp_margin(f, feet, tri)) == pytest.approx(0.25 / np.sqrt(2.0))
    # Four feet (unit square), ZMP (0.3, 0.6): min(0.3, 0.6, 0.7, 0.4) = 0.3; a horizontal force
    # at a raised foot moves the ZMP: f_x = 40 N at z = 0.1 on LF, sum f_z = 400 N:
    # x = (sum f_z x - f_x dz) / 400 with dz measured from the mean foot height 0.025.
    four = jnp.ones(4)
    assert float(metrics.polygon_margin(jnp.asarray([0.3, 0.6]), feet[:, :2], four)) == \
        pytest.approx(0.3)
    raised = feet.at[0, 2].set(0.1)
    f4 = jnp.asarray([[40.0, 0, 100.0], [0, 0, 100.0], [0, 0, 100.0], [0, 0, 100.0]]).reshape(-1)
    expected_x = (100.0 * 2 - 40.0 * (0.1 - 0.025)) / 400.0
    np.testing.assert_allclose(metrics.zero_moment_point(f4, raised, four), [expected_x, 0.5])
    # Two stance feet (diagonal LF-RH): minus the distance to the diagonal.
    diag = jnp.asarray([1.0, 0.0, 0.0, 1.0])
    assert float(metrics.polygon_margin(jnp.asarray([0.5, 0.0]), feet[:, :2], diag)) == \
        pytest.approx(-0.5 / np.sqrt(2.0))


def test_friction_cone_violation_and_fall_flags():
    mu = 0.7
    forces = jnp.asarray([[0.0, 0.0, 100.0], [80.0, 0.0, 100.0], [0.0, -75.0, 100.0],
                          [50.0, 0.0, 0.0]]).reshape(-1)
    flags = jnp.asarray([1.0, 1.0, 1.0, 0.0])
    np.testing.assert_allclose(metrics.friction_cone_violation(forces, flags, mu),
                               [0.0, 10.0, 5.0, 0.0], atol=1e-12)
    fell = metrics.fallen(jnp.asarray([0.5, 0.34, 0.5, 0.5]),
                          jnp.asarray([[0, 0, 3.0], [0, 0, 0], [0.51, 0, 0], [0, -0.6, 0]]))
    assert fell.tolist() == [False, True, True, True]
    assert int(metrics.first_fall_index(fell)) == 1
    feet = jnp.zeros((3, 4, 3)).at[1, 0, 0].set(0.01).at[2, 0, 0].set(0.04).at[2, 1, 1].set(0.5)
    contacts = jnp.ones((3, 4)).at[2, 1].set(0.0)
    slip = metrics.foot_slip(feet, contacts)
    np.testing.assert_allclose(slip[:, 0], [0.01, 0.03], atol=1e-12)
    np.testing.assert_allclose(slip[:, 1], [0.0, 0.0])  # RF lifted off: not slip


@pytest.mark.slow
def test_standing_five_seconds():
    m = model.load_model("flat")
    run = jax.jit(rollout.make_rollout(m, rollout.SimConfig(ticks=125, log_every=5)))
    log = run(rollout.make_trial(), rollout.default_controller(m, gait_lib.stand()))
    z = np.asarray(log.qpos_base[:, 2])
    assert np.max(np.abs(z - z[0])) < 0.02
    assert not rollout.summarize(log)["fell"]


def test_fall_over_terrain_measures_height_from_the_map():
    # A trunk 0.5 m above the floor is standing; the same height over a 0.2 m pallet is a fall
    # (0.3 m clearance < 0.35 m); a 0.6 rad roll is a fall anywhere.  Angles from the quaternion.
    import types
    hm = terrain.add_boxes(terrain.flat(x_range=(-1.0, 3.0), y_range=(-1.0, 1.0)),
                           terrain.pallet_boxes(lengths=[1.0], heights=[0.2], gaps=[],
                                                start=1.0, width=1.0))
    roll = 0.6
    quats = np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0],
                      [np.cos(roll / 2), np.sin(roll / 2), 0, 0]])
    xy = np.array([[0.0, 0.0], [1.5, 0.0], [0.0, 0.0]])
    qpos = np.concatenate([xy, np.full((3, 1), 0.5), quats], axis=1)
    state = np.zeros((3, 12))
    state[:, 0:2] = xy
    log = types.SimpleNamespace(qpos_base=qpos, state=state)
    euler, clearance, fell = rollout.fall_over_terrain(log, hm)
    np.testing.assert_allclose(clearance, [0.5, 0.3, 0.5], atol=1e-12)
    np.testing.assert_allclose(euler[:, 0], [0.0, 0.0, roll], atol=1e-12)
    assert fell.tolist() == [False, True, True]
