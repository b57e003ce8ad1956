"""Gait scheduler of section V-1: eq. (11), the gait counter and its re-synchronisation (Fig. 6).

The gait counter is the stride phase s in [0, 1) (time normalised by the cycle time T_c).  Leg i
lifts off at s = o_i and swings for the fraction 1 - D_i of the cycle; eq. (11) gives

    delta_i(s) = 1  if  s < o_i  or  s > (o_i + (1 - D_i)) mod 1,   else 0.

Eq. (11) is written for swings that do not wrap past s = 1; here it is evaluated through the
phase of leg i since its lift-off, phi_i = (s - o_i) mod 1, as "swing iff phi_i <= 1 - D_i".
Both forms mark the same closed swing interval [o_i, o_i + 1 - D_i] when it does not wrap, and the
second also covers swings that wrap (e.g. o_i = 0.5, D_i = 0.5).  A duty factor of 1 never swings.

Re-synchronisation (Fig. 6 right).  ``synchronize`` compares the planned contact state with the
measured one and shifts the counter so that the planned touchdown equals the actual one:

* early touchdown (planned swing, foot already in contact, in the last ``window`` fraction of the
  swing): fast-forward the counter to just after that leg's planned touchdown;
* late touchdown (planned stance, foot still in the air, within ``window`` of the swing duration
  after the planned touchdown): rewind the counter to just before that touchdown, so the next
  planned sample is the touchdown.  Repeated every tick, this holds the counter at the touchdown
  until the foot lands.

A rewind takes precedence (a foot in the air must not be planned in stance); a fast-forward is
limited so that no other leg that is in the air is moved past its own planned touchdown.  Feet
that lose contact in mid-stance or still touch the ground just after their planned lift-off are
outside the windows and do not move the counter.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nmpc_jax.types import NUM_FEET, Array

# Phase margin [cycles] placed between a re-synchronised counter and the touchdown instant, so
# that the touchdown sample is unambiguous in float32 as well.
SYNC_EPSILON = 1e-6
DEFAULT_SYNC_WINDOW = 0.5


class GaitParams(NamedTuple):
    """Gait timing of eq. (11), legs LF, RF, LH, RH.

    offsets:       o_i, stride phase of each lift-off, in [0, 1)   (4,)
    duty_factors:  D_i, stance fraction of the cycle, in (0, 1]     (4,)
    cycle_time:    T_c [s]                                           ()
    """

    offsets: Array
    duty_factors: Array
    cycle_time: Array


class GaitState(NamedTuple):
    """phase: the gait counter, stride phase s in [0, 1)  ()"""

    phase: Array


def make_gait(offsets, duty_factors, cycle_time, dtype=jnp.float64) -> GaitParams:
    """GaitParams from offsets (4,), duty factors (4,) (or a scalar for all legs) and T_c."""
    offsets = jnp.asarray(offsets, dtype)
    duty_factors = jnp.broadcast_to(jnp.asarray(duty_factors, dtype), (NUM_FEET,))
    params = GaitParams(offsets, duty_factors, jnp.asarray(cycle_time, dtype))
    validate_gait(params)
    return params


def walk(cycle_time=2.0, dtype=jnp.float64) -> GaitParams:
    """The paper's walk (crawl) of Fig. 6: o = (0.05, 0.3, 0.55, 0.8) for LF, RF, LH, RH, D = 0.85.

    The paper does not give T_c; 2 s makes each swing 0.3 s.
    """
    return make_gait((0.05, 0.3, 0.55, 0.8), 0.85, cycle_time, dtype)


def trot(cycle_time=0.8, dtype=jnp.float64) -> GaitParams:
    """Trot: diagonal pairs LF+RH (o = 0) and RF+LH (o = 0.5), D = 0.6 (two four-leg support
    phases of 0.1 cycle each, a common choice for slow trots of heavy quadrupeds)."""
    return make_gait((0.0, 0.5, 0.5, 0.0), 0.6, cycle_time, dtype)


def pace(cycle_time=0.8, dtype=jnp.float64) -> GaitParams:
    """Pace: lateral pairs LF+LH (o = 0) and RF+RH (o = 0.5), D = 0.6 (as for ``trot``)."""
    return make_gait((0.0, 0.5, 0.0, 0.5), 0.6, cycle_time, dtype)


def stand(cycle_time=1.0, dtype=jnp.float64) -> GaitParams:
    """All feet in stance all the time (D = 1)."""
    return make_gait((0.0, 0.0, 0.0, 0.0), 1.0, cycle_time, dtype)


def validate_gait(params: GaitParams) -> None:
    """Raise ValueError on unusable gait parameters (values are checked when concrete)."""
    if not isinstance(params, GaitParams):
        raise ValueError(f"expected GaitParams, got {type(params).__name__}.")
    for name, value, shape in (
        ("offsets", params.offsets, (NUM_FEET,)),
        ("duty_factors", params.duty_factors, (NUM_FEET,)),
        ("cycle_time", params.cycle_time, ()),
    ):
        if np.shape(value) != shape:
            raise ValueError(f"gait {name} must have shape {shape}, got {np.shape(value)}.")
    if any(isinstance(v, jax.core.Tracer) for v in params):
        return
    o, d, tc = (np.asarray(v) for v in params)
    if not np.all((o >= 0) & (o < 1)):
        raise ValueError(f"gait offsets must lie in [0, 1) (stride phase), got {o}.")
    if not np.all((d > 0) & (d <= 1)):
        raise ValueError(f"gait duty factors must lie in (0, 1], got {d}.")
    if not (np.isfinite(tc) and tc > 0):
        raise ValueError(f"gait cycle_time must be positive (seconds), got {tc}.")


def initial_state(phase=0.0, dtype=jnp.float64) -> GaitState:
    """Gait counter at stride phase ``phase`` (wrapped into [0, 1))."""
    return GaitState(jnp.mod(jnp.asarray(phase, dtype), 1.0))


def swing_duration(params: GaitParams) -> Array:
    """Default swing duration T_sw^d = (1 - D_i) T_c of each leg [s] (used in eq. 13)  (4,)"""
    return (1.0 - params.duty_factors) * params.cycle_time


def leg_phase(phase: Array, params: GaitParams) -> Array:
    """phi_i = (s - o_i) mod 1, the stride phase since leg i's lift-off.  (...,) -> (..., 4)"""
    return jnp.mod(phase[..., None] - params.offsets, 1.0)


def contact_flags(phase: Array, params: GaitParams) -> Array:
    """delta of eq. (11) at stride phases ``phase`` (...,) -> (..., 4), 1.0 stance / 0.0 swing."""
    swing = (leg_phase(phase, params) <= 1.0 - params.duty_factors) & (params.duty_factors < 1.0)
    return jnp.where(swing, 0.0, 1.0).astype(params.duty_factors.dtype)


def sample_phases(state: GaitState, params: GaitParams, dt, horizon: int) -> Array:
    """Stride phase at the start of each of the next ``horizon`` samples  (horizon,).

    dt: sampling time (), or one per sample (horizon,); sample k starts sum_{j<k} dt_j from now.
    """
    dt = jnp.broadcast_to(jnp.asarray(dt, params.cycle_time.dtype), (horizon,))
    start_times = jnp.cumsum(dt) - dt
    return jnp.mod(state.phase + start_times / params.cycle_time, 1.0)


def contact_sequence(state: GaitState, params: GaitParams, dt, *, horizon: int) -> Array:
    """Contact sequence delta (horizon, 4) of eq. (11) for the next samples, starting now."""
    if np.ndim(dt) not in (0, 1) or (np.ndim(dt) == 1 and np.shape(dt) != (horizon,)):
        raise ValueError(f"dt must be a scalar or have shape ({horizon},), got {np.shape(dt)}.")
    validate_gait(params)
    return contact_flags(sample_phases(state, params, dt, horizon), params)


def advance(state: GaitState, params: GaitParams, elapsed) -> GaitState:
    """Move the gait counter forward by ``elapsed`` seconds (one control period per tick)."""
    return GaitState(jnp.mod(state.phase + elapsed / params.cycle_time, 1.0))


def synchronize(
    state: GaitState,
    params: GaitParams,
    measured_contacts: Array,
    *,
    window=DEFAULT_SYNC_WINDOW,
) -> GaitState:
    """Fast-forward / rewind the gait counter on early / late touchdowns (Fig. 6, right).

    measured_contacts: (4,) haptic contact state of LF, RF, LH, RH (true / > 0.5 = in contact)
    window:            () fraction of each swing duration, before and after the planned
                       touchdown, in which a mismatch counts as an early / late touchdown
    See the module docstring for the rules.
    """
    if np.shape(measured_contacts) != (NUM_FEET,):
        raise ValueError(
            f"measured_contacts must have shape ({NUM_FEET},), got {np.shape(measured_contacts)}."
        )
    dtype = params.cycle_time.dtype
    contact = jnp.asarray(measured_contacts).astype(dtype) > 0.5
    phi = leg_phase(state.phase, params)
    swing_length = 1.0 - params.duty_factors
    swings = params.duty_factors < 1.0
    planned_swing = (phi <= swing_length) & swings
    after_touchdown = phi - swing_length
    early = planned_swing & contact & (phi >= (1.0 - window) * swing_length)
    late = ~planned_swing & ~contact & swings & (after_touchdown <= window * swing_length)
    inf = jnp.asarray(jnp.inf, dtype)
    to_touchdown = swing_length - phi
    # Largest rewind that puts every late leg just before its touchdown.
    rewind = jnp.min(jnp.where(late, to_touchdown - SYNC_EPSILON, inf))
    # Fast-forward to just after the latest early touchdown, but keep every leg that is in the
    # air before its own planned touchdown.
    forward = jnp.max(jnp.where(early, to_touchdown + SYNC_EPSILON, -inf))
    airborne = planned_swing & ~contact
    limit = jnp.min(jnp.where(airborne, to_touchdown - SYNC_EPSILON, inf))
    forward = jnp.maximum(jnp.minimum(forward, limit), 0.0)
    shift = jnp.where(jnp.any(late), rewind, jnp.where(jnp.any(early), forward, 0.0))
    return GaitState(jnp.mod(state.phase + shift, 1.0))


__all__ = [
    "DEFAULT_SYNC_WINDOW",
    "GaitParams",
    "GaitState",
    "advance",
    "contact_flags",
    "contact_sequence",
    "initial_state",
    "leg_phase",
    "make_gait",
    "pace",
    "sample_phases",
    "stand",
    "swing_duration",
    "synchronize",
    "trot",
    "validate_gait",
    "walk",
]
