"""Reference generator (nmpc_jax.reference.generator): eq. (10) integrated independently in
numpy, u_ref, the StageData contract with the OCP core, batching and input checks."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax import ocp, terrain
from nmpc_jax.reference import gait
from nmpc_jax.reference.generator import (
    PUSH_DISTURBANCE_GAIN,
    Command,
    advance,
    generate,
    generator_params,
    make_command,
    state_reference,
    update_disturbance,
    with_external_force,
)
from nmpc_jax.robot import HYQ_HIP_OFFSETS, HYQ_MASS

jax.config.update("jax_enable_x64", True)

N, DT = 50, 0.04
generate_jit = jax.jit(generate, static_argnames="horizon")


@pytest.fixture(scope="module")
def setup():
    hm = terrain.flat(x_range=(-1.01, 3.01), y_range=(-1.51, 1.51), resolution=0.02)
    model = ocp.make_model_data(horizon=N)
    x = np.zeros(12)
    x[0:3] = (0.2, -0.1, 0.56)
    x[8] = 0.4
    feet = x[:3] + np.concatenate([HYQ_HIP_OFFSETS[:, :2], np.zeros((4, 1))], -1)
    feet[:, 2] = 0.0
    return hm, model, jnp.asarray(x), jnp.asarray(feet)


def euler_reference(x0, velocity, yaw_rate):
    """Eq. (10): v_ref = R_z(psi) v_usr, explicit Euler for p and psi, in plain numpy."""
    p, psi = np.array(x0[:2], float), float(x0[8])
    ps, psis, vs = [], [], []
    for _ in range(N + 1):
        c, s = math.cos(psi), math.sin(psi)
        v = np.array([c * velocity[0] - s * velocity[1], s * velocity[0] + c * velocity[1]])
        ps.append(p.copy()), psis.append(psi), vs.append(v)
        p, psi = p + DT * v, psi + DT * yaw_rate
    return np.array(ps), np.array(psis), np.array(vs)


def test_constant_command_integrates_exactly(setup):
    hm, model, x, feet = setup
    stage, _ = generate_jit(x, feet, make_command((0.25, 0.1), 0.0), gait.initial_state(0.3), hm,
                            model, generator_params(), horizon=N)
    x_ref = np.asarray(stage.x_ref)
    t = DT * np.arange(N + 1)
    c, s = math.cos(0.4), math.sin(0.4)
    v_world = np.array([c * 0.25 - s * 0.1, s * 0.25 + c * 0.1])
    np.testing.assert_allclose(x_ref[:, 0:2], np.asarray(x[:2]) + t[:, None] * v_world, atol=1e-12)
    np.testing.assert_allclose(x_ref[:, 3:5], np.broadcast_to(v_world, (N + 1, 2)), atol=1e-12)
    np.testing.assert_allclose(x_ref[:, 8], 0.4, atol=1e-12)
    np.testing.assert_allclose(x_ref[:, 2], 0.56)  # current height (z is not tracked)
    np.testing.assert_allclose(x_ref[:, [5, 6, 7, 9, 10, 11]], 0.0, atol=1e-15)


def test_yaw_rate_rotates_yaw_and_velocity_together(setup):
    hm, model, x, feet = setup
    velocity, yaw_rate = (0.3, -0.05), 0.4
    stage, _ = generate_jit(x, feet, make_command(velocity, yaw_rate), gait.initial_state(0.3), hm,
                            model, generator_params(), horizon=N)
    x_ref = np.asarray(stage.x_ref)
    p, psi, v = euler_reference(np.asarray(x), velocity, yaw_rate)
    np.testing.assert_allclose(x_ref[:, 0:2], p, atol=1e-12)
    np.testing.assert_allclose(x_ref[:, 8], psi, atol=1e-12)
    np.testing.assert_allclose(x_ref[:, 3:5], v, atol=1e-12)
    np.testing.assert_allclose(x_ref[:, 11], yaw_rate)
    # The velocity keeps its angle to the heading and its size.
    heading = np.arctan2(x_ref[:, 4], x_ref[:, 3]) - x_ref[:, 8]
    np.testing.assert_allclose(heading, math.atan2(velocity[1], velocity[0]), atol=1e-12)
    # Explicit Euler stays within O(dt) of the exact circular arc of eq. (10).
    psi0, speed = float(x[8]), math.hypot(*velocity)
    rel = math.atan2(velocity[1], velocity[0])
    t_end = N * DT
    arc = np.asarray(x[:2]) + speed / yaw_rate * np.array(
        [math.sin(psi0 + rel + yaw_rate * t_end) - math.sin(psi0 + rel),
         -math.cos(psi0 + rel + yaw_rate * t_end) + math.cos(psi0 + rel)])
    assert np.linalg.norm(x_ref[-1, 0:2] - arc) < speed * yaw_rate * DT * t_end


def test_state_reference_on_uneven_sampling_times():
    # Eq. (10)'s explicit Euler on random stage times and a random state, against a numpy loop.
    rng = np.random.default_rng(7)
    dt = rng.uniform(0.01, 0.08, size=N)
    x0 = rng.normal(size=12)
    velocity, yaw_rate = rng.normal(size=2), float(rng.normal())
    x_ref = np.asarray(jax.jit(state_reference)(jnp.asarray(x0),
                                                make_command(velocity, yaw_rate), jnp.asarray(dt)))
    p, psi = x0[:2].copy(), x0[8]
    for k in range(N + 1):
        v = np.array([math.cos(psi) * velocity[0] - math.sin(psi) * velocity[1],
                      math.sin(psi) * velocity[0] + math.cos(psi) * velocity[1]])
        np.testing.assert_allclose(x_ref[k, 0:2], p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(x_ref[k, 3:5], v, rtol=0, atol=1e-12)
        np.testing.assert_allclose(x_ref[k, 8], psi, rtol=0, atol=1e-12)
        if k < N:
            p, psi = p + dt[k] * v, psi + dt[k] * yaw_rate
    np.testing.assert_allclose(x_ref[:, 2], x0[2])
    np.testing.assert_allclose(x_ref[:, 11], yaw_rate)


def test_forces_contacts_and_ocp_defaults(setup):
    hm, model, x, feet = setup
    params = generator_params(gait.trot())
    stage, next_state = generate_jit(x, feet, make_command((0.2, 0.0), 0.1),
                                     gait.initial_state(0.1), hm, model, params, horizon=N)
    delta = np.asarray(stage.contact_flags)
    np.testing.assert_array_equal(
        delta, gait.contact_sequence(gait.initial_state(0.1), gait.trot(), DT, horizon=N))
    fz = np.asarray(stage.u_ref).reshape(N, 4, 3)
    n_stance = delta.sum(-1)
    np.testing.assert_allclose(fz[..., 2].sum(-1), HYQ_MASS * 9.81, rtol=1e-12)
    np.testing.assert_allclose(fz[..., 2], delta * (HYQ_MASS * 9.81 / n_stance)[:, None],
                               rtol=1e-12)
    np.testing.assert_allclose(fz[..., :2], 0.0)
    np.testing.assert_allclose(stage.friction_coefficient, 0.7)
    np.testing.assert_allclose(stage.force_min, 0.0)
    np.testing.assert_allclose(stage.force_max, 500.0)
    np.testing.assert_allclose(stage.hip_to_foot_ref, np.broadcast_to([0, 0, -0.55], (N, 4, 3)))
    np.testing.assert_allclose(stage.contact_normals[..., 2], 1.0)
    np.testing.assert_allclose(stage.foot_positions[..., 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(next_state.phase, 0.1 + DT / float(gait.trot().cycle_time))
    ocp.make_ocp(stage, model=model)  # the core accepts it (shapes, dtypes, values)


def test_measured_contacts_resynchronise_the_counter(setup):
    hm, model, x, feet = setup
    # Walk, LF late in its swing (leg phase 0.12 of 0.15) but already in contact.
    state = gait.GaitState(jnp.asarray(0.05 + 0.12))
    params = generator_params()
    stage, next_state = generate_jit(x, feet, make_command(), state, hm, model, params,
                                     horizon=N, measured_contacts=jnp.ones(4))
    assert float(stage.contact_flags[0, 0]) == 1.0
    np.testing.assert_allclose(next_state.phase, 0.2 + DT / float(params.gait.cycle_time),
                               atol=1e-5)
    plain, _ = generate_jit(x, feet, make_command(), state, hm, model, params, horizon=N)
    assert float(plain.contact_flags[0, 0]) == 0.0


def test_vmap_over_robots_equals_loop_and_no_retrace(setup):
    hm, model, x, feet = setup
    params = generator_params()
    xs = jnp.stack([x, x.at[0].add(0.5), x.at[8].set(-0.3)])
    commands = Command(jnp.array([[0.1, 0.0], [0.2, 0.05], [0.0, 0.0]]),
                       jnp.array([0.0, 0.2, -0.3]))
    states = gait.GaitState(jnp.array([0.0, 0.4, 0.77]))
    traces = []

    def one(xi, c, s):
        traces.append(1)
        return generate(xi, feet, c, s, hm, model, params, horizon=N)

    generate_batch = jax.jit(jax.vmap(one))
    batched = generate_batch(xs, commands, states)
    for k in range(3):
        single = generate_jit(xs[k], feet, jax.tree.map(lambda a: a[k], commands),
                              gait.GaitState(states.phase[k]), hm, model, params, horizon=N)
        for got, want in zip(jax.tree.leaves(batched), jax.tree.leaves(single)):
            np.testing.assert_allclose(got[k], want, atol=1e-12)
    # New values, same shapes: no retrace.
    generate_batch(xs + 0.1, commands._replace(yaw_rate=-commands.yaw_rate), states)
    assert len(traces) == 1


def test_advance_helper_moves_one_control_period():
    params = generator_params(control_period=0.02)
    state = advance(gait.initial_state(0.99), params)
    np.testing.assert_allclose(state.phase, (0.99 + 0.02 / 2.0) % 1.0)


def test_bad_input_raises_value_error(setup):
    hm, model, x, feet = setup
    params = generator_params()
    command = make_command()
    state = gait.initial_state()
    with pytest.raises(ValueError, match=r"x must have shape \(12,\)"):
        generate(x[:6], feet, command, state, hm, model, params, horizon=N)
    with pytest.raises(ValueError, match="ModelData must be built for the same horizon"):
        generate(x, feet, command, state, hm, model, params, horizon=20)
    with pytest.raises(ValueError, match="command must be a Command"):
        generate(x, feet, (0.1, 0.0), state, hm, model, params, horizon=N)
    with pytest.raises(ValueError, match=r"command.velocity must have shape \(2,\)"):
        generate(x, feet, Command(jnp.zeros(3), jnp.asarray(0.0)), state, hm, model, params,
                 horizon=N)
    with pytest.raises(ValueError, match="horizon must be a positive Python int"):
        generate(x, feet, command, state, hm, model, params, horizon=50.0)
    with pytest.raises(ValueError, match="friction_coefficient must be positive"):
        generator_params(friction_coefficient=-0.1)
    with pytest.raises(ValueError, match="heightmap must be a terrain.Heightmap"):
        generate(x, feet, command, state, np.zeros((10, 10)), model, params, horizon=N)


def test_foothold_offsets_move_swing_footholds(setup):
    # Straight walk (no yaw rate, reference yaw 0.4): a nominal foothold offset o (CoM frame)
    # moves every planned touchdown by R_z(0.4) o, and leaves stance feet in progress alone.
    hm, model, x, feet = setup
    offsets = np.array([[0.02, 0.11], [0.0, -0.12], [-0.03, 0.1], [0.01, -0.09]])
    base, _ = generate_jit(x, feet, make_command((0.1, 0.0), 0.0), gait.initial_state(0.0), hm,
                           model, generator_params(gait.walk()), horizon=N)
    moved, _ = generate_jit(x, feet, make_command((0.1, 0.0), 0.0), gait.initial_state(0.0), hm,
                            model, generator_params(gait.walk(), foothold_offsets=offsets),
                            horizon=N)
    c, s = math.cos(0.4), math.sin(0.4)
    shift = offsets @ np.array([[c, s], [-s, c]])  # rows R_z o
    delta = np.asarray(moved.foot_positions - base.foot_positions)
    flags = np.asarray(base.contact_flags)
    first_swing = np.argmax(flags < 0.5, axis=0)
    for leg in range(4):
        k = np.arange(N)
        later = k >= first_swing[leg]
        np.testing.assert_allclose(delta[later, leg, :2], np.broadcast_to(shift[leg], (
            later.sum(), 2)), atol=1e-9)
        np.testing.assert_allclose(delta[~later, leg], 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="foothold_offsets"):
        generator_params(foothold_offsets=np.zeros((4, 3)))


def _plan(hm, model, x, feet, command, **params):
    """generate() at the initial gait state with generator_params(walk, **params)."""
    return generate_jit(x, feet, command, gait.initial_state(0.0), hm, model,
                        generator_params(gait.walk(), **params), horizon=N)[0]


def test_height_above_feet_tracks_the_stance_footholds(setup):
    # height_above_feet = h > 0: x_ref z of stage k = mean z of its stance footholds + h
    # (numpy, on a pallet under the front feet' touchdowns); 0 (the paper's) holds the current
    # height; nothing else of the StageData changes.
    hm, model, x, feet = setup
    hm = terrain.add_boxes(hm, terrain.pallet_boxes(lengths=[1.0], heights=[0.15], gaps=[],
                                                    start=0.5, width=1.6))
    command = make_command((0.1, 0.0), 0.0)
    base = _plan(hm, model, x, feet, command)
    h = 0.55
    rel = _plan(hm, model, x, feet, command, height_above_feet=h)
    np.testing.assert_allclose(base.x_ref[:, 2], float(x[2]), atol=1e-12)
    flags = np.asarray(rel.contact_flags)
    z = np.asarray(rel.foot_positions[..., 2])
    assert np.ptp(z) > 0.1  # some footholds on the pallet, some on the floor
    expected = np.array([z[k, flags[k] > 0.5].mean() for k in range(N)]) + h
    np.testing.assert_allclose(rel.x_ref[:N, 2], expected, atol=1e-12)
    np.testing.assert_allclose(rel.x_ref[N, 2], expected[-1], atol=1e-12)
    np.testing.assert_allclose(np.delete(np.asarray(rel.x_ref), 2, axis=1),
                               np.delete(np.asarray(base.x_ref), 2, axis=1), atol=1e-12)
    np.testing.assert_allclose(rel.foot_positions, base.foot_positions, atol=1e-12)
    with pytest.raises(ValueError, match="height_above_feet"):
        generator_params(height_above_feet=-0.1)


def test_velocity_feedback_moves_touchdowns_by_the_velocity_error(setup):
    # Capture-point step adjustment: with gain k every planned touchdown moves by
    # k (v_c - v_ref) (world x-y); stance feet in progress stay where they are; k = 0 is (13).
    hm, model, x, feet = setup
    x = x.at[3:6].set(jnp.asarray([0.3, -0.45, 0.05]))
    command = make_command((0.1, 0.05), 0.0)
    base = _plan(hm, model, x, feet, command)
    k = 0.23
    moved = _plan(hm, model, x, feet, command, velocity_feedback=k)
    c, s = math.cos(0.4), math.sin(0.4)
    v_ref = np.array([c * 0.1 - s * 0.05, s * 0.1 + c * 0.05])  # command in the world frame
    shift = k * (np.array([0.3, -0.45]) - v_ref)
    delta = np.asarray(moved.foot_positions - base.foot_positions)
    first_swing = np.argmax(np.asarray(base.contact_flags) < 0.5, axis=0)
    for leg in range(4):
        later = np.arange(N) >= first_swing[leg]
        np.testing.assert_allclose(delta[later, leg, :2], np.broadcast_to(shift, (
            later.sum(), 2)), atol=1e-9)
        np.testing.assert_allclose(delta[..., 2], 0.0, atol=1e-12)  # flat ground
        np.testing.assert_allclose(delta[~later, leg], 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="velocity_feedback"):
        generator_params(velocity_feedback=-0.1)
    with pytest.raises(ValueError, match="velocity_feedback"):
        generator_params(velocity_feedback=(0.1, 0.2))


def test_disturbance_estimate_integrates_the_prediction_error():
    # d_k = clip(d_k-1 + beta m (v - v_pred) / elapsed) on x-y, zero z (numpy reference), and
    # the NMPC's model then carries d as a constant force on the CoM: the SRBD acceleration
    # (3a) with the modified gravity equals (sum f + d) / m + g, the angular part unchanged.
    from nmpc_jax import dynamics, ocp as ocp_lib
    rng = np.random.default_rng(3)
    params = generator_params(disturbance_gain=0.4, disturbance_limit=150.0)
    estimate = np.array([30.0, -20.0, 0.0])
    x, predicted = rng.normal(size=12), rng.normal(size=12)
    x[3:6] = predicted[3:6] + np.array([0.5, -0.02, 0.3])
    got = np.asarray(update_disturbance(jnp.asarray(estimate), jnp.asarray(x),
                                        jnp.asarray(predicted), 87.0, 0.08, params))
    want = estimate + 0.4 * 87.0 * np.array([0.5, -0.02, 0.0]) / 0.08
    np.testing.assert_allclose(got, np.clip(want, -150.0, 150.0) * [1, 1, 0], atol=1e-12)
    assert got[0] == 150.0  # clipped
    off = generator_params(disturbance_gain=0.0)
    np.testing.assert_allclose(update_disturbance(jnp.asarray(estimate), jnp.asarray(x),
                                                  jnp.asarray(predicted), 87.0, 0.04, off),
                               estimate, atol=0)
    model = ocp_lib.make_model_data(horizon=N)
    force = np.array([12.0, 200.0, -5.0])
    pushed = with_external_force(model, jnp.asarray(force))
    state, u = rng.normal(size=12), rng.normal(scale=100.0, size=12)
    feet, flags = rng.normal(size=(4, 3)), np.array([1.0, 0.0, 1.0, 1.0])
    for k in (0, N - 1):
        plain = jax.tree.map(lambda a: a[k], model).stage_params()
        moved = jax.tree.map(lambda a: a[k], pushed).stage_params()
        a0 = np.asarray(dynamics.srbd_dynamics(state, u, feet, flags, plain))
        a1 = np.asarray(dynamics.srbd_dynamics(state, u, feet, flags, moved))
        np.testing.assert_allclose(a1[3:6] - a0[3:6], force / float(model.mass[k]), atol=1e-12)
        np.testing.assert_allclose(np.delete(a1, [3, 4, 5]), np.delete(a0, [3, 4, 5]), atol=1e-12)
    x[4] = np.inf  # a non-finite measurement keeps the estimate
    np.testing.assert_allclose(update_disturbance(jnp.asarray(estimate), jnp.asarray(x),
                                                  jnp.asarray(predicted), 87.0, 0.04, params),
                               [min(estimate[0] + 0.4 * 87.0 * 0.5 / 0.04, 150.0), estimate[1],
                                0.0])
    with pytest.raises(ValueError, match="disturbance_gain"):
        generator_params(disturbance_gain=1.5)
    with pytest.raises(ValueError, match="force"):
        with_external_force(model, jnp.zeros(2))


@pytest.mark.slow
def test_external_force_estimate_keeps_hyq_walking_under_the_fig12_push():
    # Paper Fig. 12: 200 N lateral on the trunk for 1 s from 2 s while crawling at 0.1 m/s, in
    # MJX under the NMPC + WBC with the Table 2 weights.  The paper's NMPC as written
    # (disturbance_gain = 0) rolls over its left feet within the push; with the estimate it
    # keeps walking.  The estimate has the push's sign and size; it also holds the rest of the
    # one-step prediction error (e.g. the WBC realises less lateral force than planned): about
    # 260 N at the end of the push (measured).
    from nmpc_jax import model as model_lib
    from nmpc_jax.sim import rollout

    m = model_lib.load_model("flat")
    run = rollout.make_rollout(m, rollout.SimConfig(ticks=115))  # 4.6 s
    plain = rollout.default_controller(m, gait.walk())  # disturbance_gain 0 by default
    assert float(plain.generator.disturbance_gain) == 0.0
    paper = plain._replace(generator=plain.generator._replace(
        disturbance_gain=jnp.asarray(PUSH_DISTURBANCE_GAIN)))
    trial = rollout.make_trial(((0.0, 0.0, 0.0), (0.1, 0.0, 0.0)), command_times=(0.0, 0.2),
                               push_force=(0.0, 200.0, 0.0), push_start=2.0, push_duration=1.0)
    both = jax.tree.map(lambda *a: jnp.stack(a), paper, plain)
    logs = jax.jit(jax.vmap(run, in_axes=(None, 0)))(trial, both)
    with_estimate = rollout.summarize(jax.tree.map(lambda a: a[0], logs))
    without = rollout.summarize(jax.tree.map(lambda a: a[1], logs))
    assert without["fell"] and without["fall_time_s"] < 3.2
    assert not with_estimate["fell"]
    assert with_estimate["max_abs_roll"] < 0.2
    t = np.asarray(logs.tick_time[0])
    late = (t >= 2.5) & (t < 3.0)
    estimate = np.asarray(logs.external_force[0])[late]
    assert 150.0 < estimate[:, 1].mean() < 350.0 and np.all(estimate[:, 2] == 0.0)
    assert np.all(np.asarray(logs.external_force[1]) == 0.0)


def test_late_swing_keeps_its_locked_foothold(setup):
    # From foothold_lock (half) of a swing on, the touchdown point of the swing in progress is
    # the locked one (x-y; z and normal from the map) over that swing and the stance after it;
    # earlier in the swing, for legs in stance and for later swings the footholds are (13)'s.
    hm, model, x, feet = setup
    hm = terrain.add_boxes(hm, terrain.pallet_boxes(lengths=[1.0], heights=[0.15], gaps=[],
                                                    start=0.0, width=3.0))
    walk = gait.walk()
    params = generator_params(walk)
    command = make_command((0.1, 0.0), 0.0)
    swing = 0.15  # of the cycle: duty factor 0.85
    rng = np.random.default_rng(5)
    # (progress, shift of the locked point from the new one [m], held?): a jump of more than
    # foothold_lock_distance (4 cm) late in the swing is refused, a smaller change taken.
    for progress, shift, held in ((0.3, (0.09, 0.05), False), (0.6, (0.09, 0.05), True),
                                  (0.6, (0.02, -0.015), False)):
        state = gait.initial_state(0.05 + progress * swing)  # LF (offset 0.05) in swing
        free, _ = generate_jit(x, feet, command, state, hm, model, params, horizon=N)
        locked = np.concatenate([np.asarray(free.foot_positions[0, :, :2])
                                 + rng.uniform(-0.01, 0.01, (4, 2)), np.full((4, 1), 9.0)], 1)
        locked[0, :2] = np.asarray(free.foot_positions[0, 0, :2]) + np.asarray(shift)
        kept, _ = generate_jit(x, feet, command, state, hm, model, params, horizon=N,
                               locked_footholds=jnp.asarray(locked))
        flags = np.asarray(free.contact_flags)
        assert flags[0, 0] < 0.5 and np.all(flags[0, 1:] > 0.5)
        stance = np.flatnonzero(flags[:, 0] > 0.5)
        lift = stance[0] + np.argmax(flags[stance[0]:, 0] < 0.5)  # LF's next lift-off
        current = np.arange(N) < lift
        if held:
            np.testing.assert_allclose(kept.foot_positions[current, 0, :2],
                                       np.broadcast_to(locked[0, :2], (current.sum(), 2)))
            z = terrain.height(hm, jnp.asarray(locked[:1, :2]))[0]
            np.testing.assert_allclose(kept.foot_positions[current, 0, 2], z)
            assert abs(float(z) - 0.15) < 1e-12 or abs(float(z)) < 1e-12
            assert float(kept.contact_normals[0, 0, 2]) > 0.99  # off the pallet's edges
            np.testing.assert_allclose(kept.contact_normals[current, 0],
                                       np.broadcast_to(terrain.normal(
                                           hm, jnp.asarray(locked[:1, :2]))[0], (current.sum(), 3)))
            assert np.abs(np.asarray(free.foot_positions[current, 0, :2]) - locked[0, :2]).max() \
                > 0.01
        else:
            np.testing.assert_allclose(kept.foot_positions[current, 0],
                                       free.foot_positions[current, 0])
        np.testing.assert_allclose(kept.foot_positions[~current, 0],
                                   free.foot_positions[~current, 0])
        np.testing.assert_allclose(kept.foot_positions[:, 1:], free.foot_positions[:, 1:])
    never, _ = generate_jit(x, feet, command, gait.initial_state(0.05 + 0.9 * swing), hm, model,
                            generator_params(walk, foothold_lock=1.01), horizon=N,
                            locked_footholds=jnp.asarray(locked))
    free, _ = generate_jit(x, feet, command, gait.initial_state(0.05 + 0.9 * swing), hm, model,
                           params, horizon=N)
    np.testing.assert_allclose(never.foot_positions, free.foot_positions)
    with pytest.raises(ValueError, match="locked_footholds"):
        generate(x, feet, command, gait.initial_state(0.0), hm, model, params, horizon=N,
                 locked_footholds=jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="foothold_lock"):
        generator_params(foothold_lock=-0.5)
    with pytest.raises(ValueError, match="foothold_lock_distance"):
        generator_params(foothold_lock_distance=-0.01)


def test_footholds_equal_those_of_the_arctangent_slope_test(setup, monkeypatch):
    """The foothold search tests slopes as |grad h|^2 <= tan^2(max_slope); the plans equal,
    bit for bit, those of the direct test arctan |grad h| <= max_slope, on terrains with edges
    and steep walls and at random states and commands."""
    _, model, x0, feet0 = setup
    from nmpc_jax.reference import stepping

    def arctangent_test(heightmap, xy, params):
        clearance = terrain.edge_distance(heightmap, xy)
        slope = terrain.slope(heightmap, xy)
        return (clearance >= params.margin) & (slope <= params.max_slope), clearance

    rng = np.random.default_rng(11)
    params = generator_params(max_slope=math.radians(30.0))  # the chimney's walls are too steep
    for hm in (terrain.pallets(), terrain.v_chimney()):
        fast = jax.jit(generate, static_argnames="horizon")
        with monkeypatch.context() as m:
            m.setattr(stepping, "_is_safe", arctangent_test)
            direct = jax.jit(generate, static_argnames="horizon")
            states = []
            for _ in range(6):
                shift = np.array([rng.uniform(-0.3, 2.5), rng.uniform(-0.3, 0.3), 0.0])
                x = x0.at[0:3].add(shift).at[8].set(rng.uniform(-0.6, 0.6))
                command = make_command((rng.uniform(0.0, 0.5), rng.uniform(-0.2, 0.2)),
                                       rng.uniform(-0.4, 0.4))
                states.append((x, feet0 + shift, command))
            planned = [direct(x, f, c, gait.initial_state(0.3), hm, model, params, horizon=N)[0]
                       for x, f, c in states]
        moved = 0
        for (x, f, c), want in zip(states, planned):
            got = fast(x, f, c, gait.initial_state(0.3), hm, model, params, horizon=N)[0]
            for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
            nominal_z = np.asarray(got.foot_positions)[..., 2]
            moved += int(np.any(nominal_z > 1e-6))
        assert moved > 0  # some footholds lie on a pallet or a wall
