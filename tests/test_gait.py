"""Gait scheduler (nmpc_jax.reference.gait) against eq. (11) written out in numpy, and the gait
counter's fast-forward / rewind of Fig. 6."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax.reference import gait

jax.config.update("jax_enable_x64", True)

DT = 0.04
sequence = jax.jit(functools.partial(gait.contact_sequence, dt=DT), static_argnames="horizon")
synchronize = jax.jit(gait.synchronize)
LF, RF, LH, RH = range(4)


def eq11(s, offsets, duty):
    """Eq. (11) literally: stance iff s < o or s > ((o + (1 - D)) mod 1)."""
    s = np.asarray(s)[:, None]
    o, d = np.asarray(offsets), np.asarray(duty)
    return ((s < o) | (s > np.mod(o + (1.0 - d), 1.0))).astype(float)


def phases(s0, cycle_time, n):
    return np.mod(s0 + np.arange(n) * DT / cycle_time, 1.0)


@pytest.mark.parametrize("preset", [gait.walk, gait.trot, gait.pace, gait.stand])
def test_contact_sequence_equals_eq11_over_two_cycles(preset):
    params = preset()
    tc = float(params.cycle_time)
    n = int(round(2 * tc / DT))
    # A start phase off the sampling lattice, so no sample falls exactly on a switching instant.
    s0 = 0.0137
    got = sequence(gait.initial_state(s0), params, horizon=n)
    want = eq11(phases(s0, tc, n), params.offsets, params.duty_factors)
    np.testing.assert_array_equal(got, want)
    swing_fraction = 1.0 - np.mean(want, axis=0)
    np.testing.assert_allclose(swing_fraction, 1.0 - np.asarray(params.duty_factors), atol=DT / tc)


def test_paper_walk_parameters():
    params = gait.walk()
    np.testing.assert_allclose(params.offsets, [0.05, 0.3, 0.55, 0.8])
    np.testing.assert_allclose(params.duty_factors, 0.85)
    np.testing.assert_allclose(gait.swing_duration(params), 0.15 * float(params.cycle_time))


def test_swings_that_wrap_past_the_cycle_end():
    # Eq. (11) assumes o + 1 - D < 1; a swing that wraps must equal eq. (11) evaluated at the
    # phase shifted by the leg's offset (where it does not wrap).
    params = gait.make_gait((0.9, 0.5, 0.75, 0.0), (0.7, 0.5, 0.6, 0.5), 1.0)
    n = 50
    s = phases(0.0137, 1.0, n)
    got = np.asarray(sequence(gait.initial_state(0.0137), params, horizon=n))
    for leg in range(4):
        o, d = float(params.offsets[leg]), float(params.duty_factors[leg])
        want = eq11(np.mod(s - o, 1.0), [0.0], [d])[:, 0]
        np.testing.assert_array_equal(got[:, leg], want)


def test_advance_shifts_the_sequence_by_one_sample():
    params = gait.trot()
    state = gait.initial_state(0.33)
    now = np.asarray(sequence(state, params, horizon=30))
    later = gait.advance(state, params, DT)
    np.testing.assert_allclose(later.phase, 0.33 + DT / float(params.cycle_time))
    np.testing.assert_array_equal(np.asarray(sequence(later, params, horizon=30))[:-1], now[1:])


def test_early_touchdown_fast_forwards_to_the_planned_touchdown():
    # Fig. 6 top: LF (o = 0.05, swing 0.15 cycle) touches down at leg phase 0.12 of its swing.
    params = gait.walk()
    state = gait.GaitState(jnp.asarray(0.05 + 0.12))
    synced = synchronize(state, params, jnp.array([1.0, 1.0, 1.0, 1.0]))
    shift = float(synced.phase - state.phase)
    assert 0.03 < shift < 0.03 + 1e-5
    delta = np.asarray(sequence(synced, params, horizon=60))
    assert delta[0, LF] == 1.0
    # The whole schedule moved by the same shift: the other legs' lift-offs come earlier too.
    want = eq11(phases(float(synced.phase), float(params.cycle_time), 60), params.offsets,
                params.duty_factors)
    np.testing.assert_array_equal(delta, want)


def test_late_touchdown_rewinds_and_holds_the_counter():
    # Fig. 6 bottom: LF should have landed at leg phase 0.15 but is still in the air at 0.16.
    params = gait.walk()
    tc = float(params.cycle_time)
    state = gait.GaitState(jnp.asarray(0.05 + 0.16))
    contacts = jnp.array([0.0, 1.0, 1.0, 1.0])
    for _ in range(5):
        state = synchronize(state, params, contacts)
        delta = np.asarray(sequence(state, params, horizon=3))
        assert delta[0, LF] == 0.0 and delta[1, LF] == 1.0  # touchdown planned for the next sample
        np.testing.assert_allclose(state.phase, 0.05 + 0.15, atol=1e-5)
        state = gait.advance(state, params, DT)
    # The foot lands: the counter runs on from the touchdown.
    landed = synchronize(state, params, jnp.ones(4))
    np.testing.assert_allclose(landed.phase, 0.2 + DT / tc, atol=1e-5)
    assert np.asarray(sequence(landed, params, horizon=1))[0, LF] == 1.0


@pytest.mark.parametrize(
    "leg_phase, contacts",
    [
        (0.10, [0.0, 1.0, 1.0, 1.0]),  # in sync: swinging foot in the air
        (0.01, [1.0, 1.0, 1.0, 1.0]),  # just after lift-off the foot still touches the ground
        (0.42, [0.0, 1.0, 1.0, 1.0]),  # contact lost in mid-stance: not a late touchdown
        (0.42, [1.0, 1.0, 1.0, 1.0]),  # in sync: all feet in stance
    ],
)
def test_counter_unchanged_outside_the_touchdown_windows(leg_phase, contacts):
    params = gait.walk()
    state = gait.GaitState(jnp.asarray(0.05 + leg_phase))
    synced = synchronize(state, params, jnp.asarray(contacts))
    assert float(synced.phase) == pytest.approx(float(state.phase), abs=1e-15)


def test_trot_fast_forward_stops_before_an_airborne_partner():
    # LF and RH swing together (o = 0, swing 0.4 cycle); LF lands early, RH is still in the air.
    params = gait.trot()
    state = gait.GaitState(jnp.asarray(0.35))
    synced = synchronize(state, params, jnp.array([1.0, 1.0, 1.0, 0.0]))
    delta = np.asarray(sequence(synced, params, horizon=2))
    assert delta[0, RH] == 0.0
    assert float(synced.phase) <= 0.4
    # Both land: fast-forward to the touchdown.
    both = synchronize(state, params, jnp.ones(4))
    assert np.asarray(sequence(both, params, horizon=1))[0].tolist() == [1.0, 1.0, 1.0, 1.0]


def test_vmap_over_robots_equals_loop():
    params = gait.walk()
    phase = jnp.array([0.17, 0.21, 0.5, 0.93, 0.02])
    contacts = jnp.array([[1, 1, 1, 1], [0, 1, 1, 1], [1, 1, 1, 0], [1, 1, 1, 1], [1, 1, 1, 1.0]])

    def tick(p, c):
        state = gait.synchronize(gait.GaitState(p), params, c)
        return state.phase, gait.contact_sequence(state, params, DT, horizon=20)

    batched = jax.jit(jax.vmap(tick))(phase, contacts)
    for k in range(5):
        single = jax.jit(tick)(phase[k], contacts[k])
        np.testing.assert_allclose(batched[0][k], single[0], atol=1e-15)
        np.testing.assert_array_equal(batched[1][k], single[1])
    assert len({float(p) for p in batched[0]}) == 5


def test_bad_gait_input_raises_value_error():
    with pytest.raises(ValueError, match=r"offsets must lie in \[0, 1\)"):
        gait.make_gait((0.0, 0.5, 1.2, 0.0), 0.6, 1.0)
    with pytest.raises(ValueError, match=r"duty factors must lie in \(0, 1\]"):
        gait.make_gait((0.0, 0.5, 0.5, 0.0), 0.0, 1.0)
    with pytest.raises(ValueError, match="cycle_time must be positive"):
        gait.make_gait((0.0, 0.5, 0.5, 0.0), 0.6, -1.0)
    with pytest.raises(ValueError, match="offsets must have shape"):
        gait.make_gait((0.0, 0.5), 0.6, 1.0)
    with pytest.raises(ValueError, match="measured_contacts must have shape"):
        gait.synchronize(gait.initial_state(), gait.walk(), jnp.ones(3))
    with pytest.raises(ValueError, match="dt must be a scalar"):
        gait.contact_sequence(gait.initial_state(), gait.walk(), jnp.ones(4), horizon=5)
