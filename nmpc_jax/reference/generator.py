"""Reference generator of section V: x_ref, u_ref, contact sequence, footholds, normals and mu.

State reference, eq. (10).  The user command (v_x, v_y) is given in the horizontal frame H of the
current pose (CoM frame with z along gravity, i.e. rotated by the current yaw only) and
omega^usr = (0, 0, omega_z).  Eq. (10) adds the tangential velocity omega^usr x p_c^ref to the
command; with p_c^ref measured from the current CoM and v^usr rotated into the world frame by the
current yaw, its solution is the command rotated by the reference yaw,

    v_ref,k = R_z(psi_k) H v^usr,

(d/dt (v + omega x p) = omega x (v + omega x p): the velocity rotates at omega_z), which is what is
used, so the velocity reference and the yaw reference rotate together exactly.  Position and yaw
are then integrated with explicit Euler in the world frame with the stage sampling times
``model.dt``:

    p_k+1 = p_k + dt_k v_ref,k,    psi_k+1 = psi_k + dt_k [E^-1(Phi_ref,k) omega^usr]_z,

starting from the current x-y position and yaw.  Roll and pitch references are 0 and the CoM
frame angular velocity reference is omega^usr (equal to R^T omega^usr since roll = pitch = 0).
The z reference and the vertical velocity reference are not tracked (weight 0, Table 2); x_ref z
holds the current height and v_z = 0, which keeps x_ref usable as an initial guess.  With
``height_above_feet`` = h > 0 (not the paper's NMPC: the terrain-relative height tracking that
its mobility cost replaces, section IV-A, for a baseline without it) x_ref z of stage k is the
mean height of the stage's stance footholds plus h (stage N repeats stage N - 1).

Force reference: m g / n_stance on f_z of each stance foot (``nmpc_jax.ocp.force_reference``).
Contact sequence: eq. (11) from the gait counter (``gait``); footholds, normals: (12)-(13) (with
the hips moved by ``foothold_offsets``, the nominal stance of the robot) and the
foothold adaptation (``stepping``); mu per foot from the parameters.

Velocity feedback of the footholds (not in the paper; off by default).  (13) steps with the
commanded velocity only, so a push that makes the CoM drift moves the footholds with the hips
but never beyond them.  With ``velocity_feedback`` = k > 0 every touchdown point moves by

    k (v_c - v_ref,0)    (measured minus reference horizontal CoM velocity, world x-y),

Raibert's foot-placement correction; k = sqrt(z_c / g) (about 0.24 s for HyQ) is the
capture-point offset of the linear inverted pendulum, where a foot must land to stop the CoM.

External-force estimate (offset-free NMPC; not in the paper).  The SRBD model (3) knows no
external force, so under a sustained push every plan expects the disturbance to vanish and
plans too little resistance: 200 N on the trunk for 1 s made HyQ drift 0.3 m onto its left feet
and roll over them.  ``update_disturbance`` integrates the one-step prediction error of the last
plan into an estimate d of a constant horizontal force on the CoM,

    d_k = clip(d_k-1 + beta m (v_c,k - v_pred,k) / T_s, -d_max, d_max),    (x-y only)

with v_pred,k the CoM velocity the plan of tick k-1 predicted for tick k (which already contained
d_k-1; with a plan of several ticks ago, T_s is the time since that plan), and ``with_external_force`` hands it to the NMPC as part of the model, a constant
acceleration d / m beside gravity in (3a) over the whole horizon (the integrating disturbance
model of offset-free MPC; Pannocchia and Rawlings 2003, Maeder et al. 2009).  beta =
``disturbance_gain`` (0, the default: the paper's NMPC; ``PUSH_DISTURBANCE_GAIN`` = 0.5 for
pushes), d_max = ``disturbance_limit``.  Vertical prediction errors are left out: they are
dominated by the unmodelled leg dynamics and the height regulation of the mobility cost.  Off by
default because the estimate also integrates the prediction errors of contacts the model does
not have: crossing a 0.16 m pallet with gain 0.5 the robot stumbled at the first edge (its
estimate then wound up to the 400 N bound) where gain 0 crosses (sims/pallet_crossing.py,
seed 0, one layout).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nmpc_jax.ocp import (
    DEFAULT_DT,
    DEFAULT_FORCE_MAX,
    DEFAULT_FORCE_MIN,
    DEFAULT_FRICTION,
    DEFAULT_HIP_TO_FOOT,
    force_reference,
    make_stage_data,
)
from nmpc_jax.reference import gait as gait_lib
from nmpc_jax.reference import stepping
from nmpc_jax.reference.gait import GaitParams, GaitState
from nmpc_jax.reference.stepping import FootholdParams
from nmpc_jax.rotations import euler_rates_from_world_omega
from nmpc_jax.terrain import Heightmap
from nmpc_jax.types import NUM_FEET, NX, Array, ModelData, StageData


# External-force estimate (module docstring): off by default (the paper's NMPC).  PUSH_GAIN =
# 0.5 takes half of each tick's prediction error (a time constant of about two ticks at 25 Hz);
# sims/push.py uses it (0.25 and 1.0 also kept HyQ walking under the Fig. 12 push).  At most
# 400 N per axis (about half of mu m g).
DEFAULT_DISTURBANCE_GAIN = 0.0
PUSH_DISTURBANCE_GAIN = 0.5
DEFAULT_DISTURBANCE_LIMIT = 400.0
# Touchdown points are held from half of a swing on against jumps of more than 4 cm
# (``_foothold_lock``; not in the paper): the adaptation's jumps across an edge's unsafe band
# are about 10 cm, while (13) follows the hip by v T_s per tick (1.2 cm at 0.3 m/s), which a
# late swing still takes (holding every point made 3 of 20 rough-terrain crawls at 0.3 m/s
# fall).
DEFAULT_FOOTHOLD_LOCK = 0.5
DEFAULT_FOOTHOLD_LOCK_DISTANCE = 0.04


class Command(NamedTuple):
    """User command.

    velocity: (v_x, v_y) of the CoM in the horizontal frame H [m/s]   (2,)
    yaw_rate: omega_z^usr [rad/s]                                      ()
    """

    velocity: Array
    yaw_rate: Array


class GeneratorParams(NamedTuple):
    """Traced parameters of the reference generator (the stage sampling times are ``model.dt``).

    gait:                 GaitParams (offsets, duty factors, cycle time)
    step_scale:           alpha of eq. (13), per leg                         (4,)
    footholds:            FootholdParams (edge margin, slope limit)
    friction_coefficient: mu of each foot                                    (4,)
    force_min:            lower bound of the normal force [N]                ()
    force_max:            upper bound of the normal force [N]                ()
    hip_to_foot_ref:      C p_hf^ref of the mobility cost (2c) [m]           (4, 3)
    control_period:       time between two calls [s] (gait counter advance)  ()
    sync_window:          early / late touchdown window, fraction of swing  ()
    foothold_offsets:     nominal foothold of each leg relative to its hip, x-y
                          in the CoM frame [m]: h of (13) becomes h + R_z(psi)
                          times this offset (0: the paper's foot under the hip) (4, 2)
    velocity_feedback:    k [s] of the capture-point step adjustment: every touchdown
                          point of (13) moves by k (v_c - v_ref) (measured minus
                          reference horizontal CoM velocity); 0 = (13) as written  ()
    disturbance_gain:     beta of the external-force estimate (module docstring);
                          0 = no estimate (the paper's NMPC)                       ()
    disturbance_limit:    d_max, bound of each component of the estimate [N]      ()
    foothold_lock:        fraction of a swing after which its touchdown point is
                          held (``generate``'s ``locked_footholds``); >= 1: never
                          (the paper's continuous update)                          ()
    foothold_lock_distance: a held point is replaced by a new one closer than this
                          (which follows the hip) but not by a farther one (a jump
                          of the adaptation) [m]                                   ()
    height_above_feet:    h > 0: x_ref z = mean stance-foothold height + h per stage
                          (module docstring); 0 = hold the current height (paper)  ()
    """

    gait: GaitParams
    step_scale: Array
    footholds: FootholdParams
    friction_coefficient: Array
    force_min: Array
    force_max: Array
    hip_to_foot_ref: Array
    control_period: Array
    sync_window: Array
    foothold_offsets: Array
    velocity_feedback: Array
    disturbance_gain: Array
    disturbance_limit: Array
    foothold_lock: Array
    foothold_lock_distance: Array
    height_above_feet: Array


def make_command(velocity=(0.0, 0.0), yaw_rate=0.0, dtype=jnp.float64) -> Command:
    return Command(jnp.asarray(velocity, dtype), jnp.asarray(yaw_rate, dtype))


def generator_params(
    gait: GaitParams | None = None,
    *,
    step_scale=None,
    edge_margin=stepping.DEFAULT_EDGE_MARGIN,
    max_slope=stepping.DEFAULT_MAX_SLOPE,
    friction_coefficient=DEFAULT_FRICTION,
    force_min=DEFAULT_FORCE_MIN,
    force_max=DEFAULT_FORCE_MAX,
    hip_to_foot_ref=DEFAULT_HIP_TO_FOOT,
    control_period=DEFAULT_DT,
    sync_window=gait_lib.DEFAULT_SYNC_WINDOW,
    foothold_offsets=(0.0, 0.0),
    velocity_feedback=0.0,
    disturbance_gain=DEFAULT_DISTURBANCE_GAIN,
    disturbance_limit=DEFAULT_DISTURBANCE_LIMIT,
    foothold_lock=DEFAULT_FOOTHOLD_LOCK,
    foothold_lock_distance=DEFAULT_FOOTHOLD_LOCK_DISTANCE,
    height_above_feet=0.0,
    dtype=jnp.float64,
) -> GeneratorParams:
    """GeneratorParams with the paper's defaults (walk gait, mu = 0.7, 0 <= f_z <= 500 N,
    p_hf^ref = (0, 0, -0.55) m, 25 Hz re-planning); see ``stepping`` for the limits.

    ``step_scale`` (alpha of (13), scalar or per leg) defaults to the neutral
    ``stepping.neutral_step_scale(gait)``: alpha T_sw = T_stance / 2, so a stance phase is centred
    on its hip when the robot moves at the commanded velocity."""
    gait = gait_lib.walk(dtype=dtype) if gait is None else gait
    if step_scale is None:
        step_scale = stepping.neutral_step_scale(gait)
    if np.shape(foothold_offsets) not in ((2,), (NUM_FEET, 2)):
        raise ValueError(f"foothold_offsets must have shape (2,) or ({NUM_FEET}, 2) (x-y per "
                         f"leg), got {np.shape(foothold_offsets)}.")
    params = GeneratorParams(
        gait=jax.tree.map(lambda a: jnp.asarray(a, dtype), gait),
        step_scale=jnp.broadcast_to(jnp.asarray(step_scale, dtype), (NUM_FEET,)),
        footholds=stepping.foothold_params(edge_margin, max_slope, dtype),
        friction_coefficient=jnp.broadcast_to(jnp.asarray(friction_coefficient, dtype), (4,)),
        force_min=jnp.asarray(force_min, dtype),
        force_max=jnp.asarray(force_max, dtype),
        hip_to_foot_ref=jnp.broadcast_to(jnp.asarray(hip_to_foot_ref, dtype), (NUM_FEET, 3)),
        control_period=jnp.asarray(control_period, dtype),
        sync_window=jnp.asarray(sync_window, dtype),
        foothold_offsets=jnp.broadcast_to(jnp.asarray(foothold_offsets, dtype), (NUM_FEET, 2)),
        velocity_feedback=jnp.asarray(velocity_feedback, dtype),
        disturbance_gain=jnp.asarray(disturbance_gain, dtype),
        disturbance_limit=jnp.asarray(disturbance_limit, dtype),
        foothold_lock=jnp.asarray(foothold_lock, dtype),
        foothold_lock_distance=jnp.asarray(foothold_lock_distance, dtype),
        height_above_feet=jnp.asarray(height_above_feet, dtype),
    )
    validate_params(params)
    return params


def _is_concrete(value) -> bool:
    return not isinstance(value, jax.core.Tracer)


def validate_params(params: GeneratorParams) -> None:
    """Raise ValueError on parameters of the wrong shape or (when concrete) value."""
    if not isinstance(params, GeneratorParams):
        raise ValueError(f"expected GeneratorParams, got {type(params).__name__}.")
    gait_lib.validate_gait(params.gait)
    shapes = {
        "step_scale": (params.step_scale, (NUM_FEET,)),
        "footholds.margin": (params.footholds.margin, ()),
        "footholds.max_slope": (params.footholds.max_slope, ()),
        "friction_coefficient": (params.friction_coefficient, (NUM_FEET,)),
        "force_min": (params.force_min, ()),
        "force_max": (params.force_max, ()),
        "hip_to_foot_ref": (params.hip_to_foot_ref, (NUM_FEET, 3)),
        "control_period": (params.control_period, ()),
        "sync_window": (params.sync_window, ()),
        "foothold_offsets": (params.foothold_offsets, (NUM_FEET, 2)),
        "velocity_feedback": (params.velocity_feedback, ()),
        "disturbance_gain": (params.disturbance_gain, ()),
        "disturbance_limit": (params.disturbance_limit, ()),
        "foothold_lock": (params.foothold_lock, ()),
        "foothold_lock_distance": (params.foothold_lock_distance, ()),
        "height_above_feet": (params.height_above_feet, ()),
    }
    for name, (value, shape) in shapes.items():
        if np.shape(value) != shape:
            raise ValueError(f"params.{name} must have shape {shape}, got {np.shape(value)}.")
    checks = (
        ("friction_coefficient", params.friction_coefficient, lambda v: v > 0, "positive"),
        ("force_min", params.force_min, lambda v: v >= 0, "non-negative"),
        ("control_period", params.control_period, lambda v: v > 0, "positive (s)"),
        ("footholds.margin", params.footholds.margin, lambda v: v >= 0, "non-negative (m)"),
        ("sync_window", params.sync_window, lambda v: (v >= 0) & (v <= 1), "in [0, 1]"),
        ("velocity_feedback", params.velocity_feedback, lambda v: v >= 0, "non-negative (s)"),
        ("disturbance_gain", params.disturbance_gain, lambda v: (v >= 0) & (v <= 1), "in [0, 1]"),
        ("disturbance_limit", params.disturbance_limit, lambda v: v >= 0, "non-negative (N)"),
        ("foothold_lock", params.foothold_lock, lambda v: v >= 0, "non-negative"),
        ("foothold_lock_distance", params.foothold_lock_distance, lambda v: v >= 0,
         "non-negative (m)"),
        ("height_above_feet", params.height_above_feet, lambda v: v >= 0,
         "non-negative (m; 0 = off)"),
    )
    for name, value, predicate, what in checks:
        if _is_concrete(value):
            v = np.asarray(value)
            if not (np.all(np.isfinite(v)) and np.all(predicate(v))):
                raise ValueError(f"params.{name} must be {what}, got {v}.")
    if _is_concrete(params.force_min) and _is_concrete(params.force_max):
        if not float(params.force_max) > float(params.force_min):
            raise ValueError("params.force_max must be greater than params.force_min.")


def _validate_inputs(x, foot_positions, command, gait_state, heightmap, model, horizon) -> None:
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be a positive Python int (static), got {horizon!r}.")
    if not isinstance(command, Command):
        raise ValueError(f"command must be a Command, got {type(command).__name__}.")
    if not isinstance(gait_state, GaitState):
        raise ValueError(f"gait_state must be a GaitState, got {type(gait_state).__name__}.")
    if not isinstance(heightmap, Heightmap):
        raise ValueError(
            f"heightmap must be a terrain.Heightmap (build one with terrain.flat / "
            f"make_heightmap), got {type(heightmap).__name__}."
        )
    if not isinstance(model, ModelData):
        raise ValueError(
            f"model must be ModelData (nmpc_jax.ocp.make_model_data), got {type(model).__name__}."
        )
    for name, value, shape in (
        ("x", x, (NX,)),
        ("foot_positions", foot_positions, (NUM_FEET, 3)),
        ("command.velocity", command.velocity, (2,)),
        ("command.yaw_rate", command.yaw_rate, ()),
        ("gait_state.phase", gait_state.phase, ()),
        ("model.dt", model.dt, (horizon,)),
        ("model.hip_offsets", model.hip_offsets, (horizon, NUM_FEET, 3)),
    ):
        if np.shape(value) != shape:
            hint = " (ModelData must be built for the same horizon)" if "model" in name else ""
            raise ValueError(f"{name} must have shape {shape}, got {np.shape(value)}{hint}.")


def state_reference(x: Array, command: Command, dt: Array) -> Array:
    """x_ref (N + 1, 12) of eq. (10) (module docstring).

    x:   current state (12,);  dt: stage sampling times (N,)
    """
    dtype = x.dtype
    omega = jnp.stack([jnp.zeros_like(command.yaw_rate), jnp.zeros_like(command.yaw_rate),
                       command.yaw_rate])
    # Explicit Euler, psi_{k+1} = psi_k + dt_k psi_dot and p_{k+1} = p_k + dt_k R_z(psi_k) v_usr,
    # as prefix sums rather than a scan of N steps (on a GPU a scan is N dependent launches).
    # With roll = pitch = 0 the Euler rate psi_dot = E^{-1} omega does not depend on psi.
    yaw_rate = euler_rates_from_world_omega(jnp.stack([jnp.zeros_like(x[8]),
                                                       jnp.zeros_like(x[8]), x[8]]), omega)[2]
    zero = jnp.zeros((1,), dtype)
    yaw = x[8] + jnp.concatenate([zero, jnp.cumsum(dt * yaw_rate)])
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    v_xy = jnp.stack([c * command.velocity[0] - s * command.velocity[1],
                      s * command.velocity[0] + c * command.velocity[1]], axis=-1)
    p_xy = x[0:2] + jnp.concatenate([jnp.zeros((1, 2), dtype),
                                     jnp.cumsum(dt[:, None] * v_xy[:-1], axis=0)])
    n1 = dt.shape[0] + 1
    zeros = jnp.zeros((n1,), dtype)
    return jnp.stack(
        [p_xy[:, 0], p_xy[:, 1], jnp.full((n1,), x[2], dtype),
         v_xy[:, 0], v_xy[:, 1], zeros,
         zeros, zeros, yaw,
         zeros + omega[0], zeros + omega[1], zeros + omega[2]],
        axis=-1,
    )


def generate(
    x: Array,
    foot_positions: Array,
    command: Command,
    gait_state: GaitState,
    heightmap: Heightmap,
    model: ModelData,
    params: GeneratorParams,
    *,
    horizon: int,
    measured_contacts: Array | None = None,
    locked_footholds: Array | None = None,
    search_radius: int = stepping.DEFAULT_SEARCH_RADIUS,
) -> tuple[StageData, GaitState]:
    """StageData of one horizon and the gait state for the next call (section V).

    x:                 current state estimate (p_c, v_c, Phi, C omega)           (12,)
    foot_positions:    current feet, world                                       (4, 3)
    command:           Command (horizontal-frame velocity, yaw rate)
    gait_state:        gait counter
    heightmap:         terrain.Heightmap
    model:             ModelData of the horizon (mass, gravity, hip offsets, dt)
    params:            GeneratorParams
    horizon:           N, static; must match model
    measured_contacts: optional (4,) haptic contacts; when given, the gait counter is first
                       re-synchronised (``gait.synchronize``, Fig. 6)
    locked_footholds:  optional (4, 3) touchdown points of the swings in progress (the last
                       plan's); a leg past ``params.foothold_lock`` of its swing keeps its
                       point (x-y; z from the map) instead of a new one from (13)
    search_radius:     static foothold-search half-width in cells
    returns            (StageData, gait state advanced by params.control_period); stage k of
                       the StageData starts at the (re-synchronised) phase of ``gait_state``
    """
    _validate_inputs(x, foot_positions, command, gait_state, heightmap, model, horizon)
    validate_params(params)
    x = jnp.asarray(x)
    foot_positions = jnp.asarray(foot_positions, x.dtype)
    if measured_contacts is not None:
        gait_state = gait_lib.synchronize(
            gait_state, params.gait, measured_contacts, window=params.sync_window
        )
    dt = model.dt
    contact_flags = gait_lib.contact_sequence(gait_state, params.gait, dt, horizon=horizon)
    x_ref = state_reference(x, command, dt)
    hip_offsets = jnp.concatenate([model.hip_offsets, model.hip_offsets[-1:]], axis=0)
    # Footholds are placed about the CoM: the hips' x-y centroid is moved onto it, so that the
    # support polygon of a gait cycle is centred under the CoM and the equal-load force reference
    # m g / n_stance is consistent with zero moment.  With the real hips (the CoM of HyQ lies a
    # few cm ahead of their centroid) every stance would be biased backwards and the NMPC, which
    # weighs force tracking against velocity tracking, settles at a slower speed than commanded.
    # The nominal footholds may sit beside the hips (``foothold_offsets``, e.g. the stance width
    # of the robot's default configuration); the offsets are in the CoM frame, like the hips.
    stepping_hips = hip_offsets - jnp.concatenate(
        [jnp.mean(hip_offsets[..., :2], axis=-2, keepdims=True),
         jnp.zeros_like(hip_offsets[..., :1, 2:])], axis=-1) + jnp.concatenate(
        [params.foothold_offsets, jnp.zeros_like(params.foothold_offsets[:, :1])], axis=-1)
    footholds = stepping.plan_footholds(
        x_ref,
        contact_flags,
        foot_positions,
        stepping_hips,
        command.yaw_rate,
        gait_lib.swing_duration(params.gait),
        params.step_scale,
        heightmap,
        params.footholds,
        correction_xy=params.velocity_feedback * (x[3:5] - x_ref[0, 3:5]),
        search_radius=search_radius,
        **_foothold_lock(locked_footholds, gait_state, params),
    )
    x_ref = _terrain_relative_height(x_ref, footholds.positions, contact_flags,
                                     params.height_above_feet)
    stage = make_stage_data(
        x_ref,
        footholds.positions,
        contact_flags,
        model=model,
        u_ref=force_reference(contact_flags, model.mass, model.gravity),
        contact_normals=footholds.normals,
        friction_coefficient=jnp.broadcast_to(params.friction_coefficient, (horizon, NUM_FEET)),
        force_min=params.force_min,
        force_max=params.force_max,
        hip_to_foot_ref=jnp.broadcast_to(params.hip_to_foot_ref, (horizon, NUM_FEET, 3)),
    )
    return stage, advance(gait_state, params)


def _terrain_relative_height(x_ref: Array, footholds: Array, contact_flags: Array,
                             height: Array) -> Array:
    """x_ref with z = mean stance-foothold height + ``height`` per stage when height > 0
    (stage N repeats stage N - 1; a stage without stance feet averages all four)."""
    n = jnp.sum(contact_flags, axis=-1)
    mean_z = jnp.where(n > 0, jnp.sum(contact_flags * footholds[..., 2], axis=-1)
                       / jnp.maximum(n, 1.0),
                       jnp.mean(footholds[..., 2], axis=-1))
    z = jnp.concatenate([mean_z, mean_z[-1:]]) + height
    return x_ref.at[:, 2].set(jnp.where(height > 0, z, x_ref[:, 2]))


def _foothold_lock(locked_footholds, gait_state: GaitState, params: GeneratorParams) -> dict:
    """``plan_footholds`` arguments that hold the touchdown points of late swings.

    Why (not in the paper): the foothold adaptation moves a touchdown point that the nominal
    (13) brings near an edge to the nearest safe cell, so as the hip advances the point jumps
    across the unsafe band (10 cm for a 5 cm margin).  Late in a swing the foot cannot follow:
    in Fig. 9 a front foot descending onto a pallet had its target jump 14 cm beyond the edge
    at 87 % of the swing, was pulled down short of the edge and landed on it.  Points that
    stay within ``foothold_lock_distance`` of the held one (the hip moving on) are taken."""
    if locked_footholds is None:
        return {}
    if np.shape(locked_footholds) != (NUM_FEET, 3):
        raise ValueError(f"locked_footholds must have shape (4, 3), got "
                         f"{np.shape(locked_footholds)}.")
    gait = params.gait
    progress = gait_lib.leg_phase(gait_state.phase, gait) * gait.cycle_time / jnp.maximum(
        gait_lib.swing_duration(gait), 1e-9)
    return dict(locked_xy=jnp.asarray(locked_footholds)[:, 0:2],
                lock=progress >= params.foothold_lock,
                lock_distance=params.foothold_lock_distance)


def update_disturbance(
    estimate: Array, x: Array, predicted: Array, mass: Array, elapsed: Array,
    params: GeneratorParams,
) -> Array:
    """The external-force estimate of the next tick (module docstring).

    estimate:  d_k-1, world force on the CoM [N]                                     (3,)
    x:         measured state at tick k                                              (12,)
    predicted: the state the last plan predicted for now                             (12,)
    mass:      m of the model [kg]                                                   ()
    elapsed:   time since that plan's first state [s] (T_s when re-planning every tick) ()
    returns    d_k (3,), zero vertical component
    """
    if np.shape(estimate) != (3,) or np.shape(x) != (NX,) or np.shape(predicted) != (NX,):
        raise ValueError(f"estimate must have shape (3,), x and predicted ({NX},); got "
                         f"{np.shape(estimate)}, {np.shape(x)}, {np.shape(predicted)}.")
    error = mass * (x[3:6] - predicted[3:6]) / elapsed
    # A non-finite state (e.g. after a fall) leaves the estimate as it was.
    error = jnp.where(jnp.isfinite(error), error, 0.0)
    horizontal = jnp.asarray([1.0, 1.0, 0.0], x.dtype)
    step = estimate + params.disturbance_gain * horizontal * error
    return jnp.clip(step, -params.disturbance_limit, params.disturbance_limit) * horizontal


def with_external_force(model: ModelData, force: Array) -> ModelData:
    """ModelData whose dynamics (3a) carry a constant world force ``force`` (3,) on the CoM
    over the whole horizon: gravity becomes g + force / m per stage."""
    if np.shape(force) != (3,):
        raise ValueError(f"force must have shape (3,), got {np.shape(force)}.")
    return model._replace(gravity=model.gravity + force / model.mass[:, None])


def advance(gait_state: GaitState, params: GeneratorParams) -> GaitState:
    """Advance the gait counter by one control period (``params.control_period``)."""
    return gait_lib.advance(gait_state, params.gait, params.control_period)


__all__ = [
    "Command",
    "GeneratorParams",
    "DEFAULT_DISTURBANCE_GAIN",
    "DEFAULT_DISTURBANCE_LIMIT",
    "PUSH_DISTURBANCE_GAIN",
    "advance",
    "generate",
    "generator_params",
    "make_command",
    "state_reference",
    "update_disturbance",
    "validate_params",
    "with_external_force",
]
