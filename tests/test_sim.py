"""MJX closed loop (nmpc_jax.sim): standing, a short crawl, vmap = single trials, ZMP margin (9).

One jitted program per configuration is shared by all tests of the module (two compiles, about
35 s each on the 2-core CPU): a batch of two trials (standing / crawling, different friction,
mass and push) and the same program unbatched.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax import model
from nmpc_jax.reference import gait as gait_lib
from nmpc_jax.sim import metrics, rollout

TICKS = 75  # 3 s


@pytest.fixture(scope="module")
def setup():
    m = model.load_model("flat")
    run = rollout.make_rollout(m, rollout.SimConfig(ticks=TICKS, log_every=2))
    stand = rollout.default_controller(m, gait_lib.stand())
    walk = rollout.default_controller(m, gait_lib.walk())
    trials = [
        rollout.make_trial(((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), command_times=(0.0, 0.2)),
        rollout.make_trial(((0.0, 0.0, 0.0), (0.1, 0.0, 0.0)), command_times=(0.0, 0.2),
                           push_force=(0.0, 40.0, 0.0), push_start=1.5, push_duration=0.2,
                           friction=0.9, mass_scale=1.03),
    ]
    controllers = [stand, walk]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    batched = jax.jit(jax.vmap(run))(stack(trials), stack(controllers))
    jax.block_until_ready(batched)
    return m, jax.jit(run), trials, controllers, batched


def _trial(log, i):
    return jax.tree.map(lambda a: a[i], log)


def test_standing_holds_height(setup):
    _, _, _, _, batched = setup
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
    _, _, _, _, batched = setup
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


def test_vmap_equals_single_trials(setup):
    _, single, trials, controllers, batched = setup
    for i, (trial, controller) in enumerate(zip(trials, controllers)):
        alone = single(trial, controller)
        for name, a, b in zip(alone._fields, alone, _trial(batched, i)):
            np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-6,
                                       rtol=0, err_msg=f"trial {i}, {name}")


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
