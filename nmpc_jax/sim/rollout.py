"""HyQ in MJX under the NMPC and the whole-body controller, as one ``lax.scan`` (issue 5).

Rates (paper section VIII-A): physics and joint PD at 1 kHz (the MJCF timestep), the WBC of
``nmpc_jax.wbc`` every ``wbc_every`` = 4 physics steps (250 Hz), one RTI step every
``wbc_per_tick`` = 10 WBC updates (25 Hz, the stage-0 sampling time 40 ms).  The scan is nested:
ticks (RTI) > WBC updates > physics steps, so every rate is exact and nothing is branched.

One control tick at time t_k:
  1. state estimate x = ``model.srbd_state`` of the simulator state; feet = foot-site positions
     minus the foot radius (the contact points on flat ground); measured contacts = foot geom
     within ``contact_threshold`` of the terrain (MJX contact distances);
  2. ``generator.generate(..., measured_contacts=...)`` (re-synchronises the gait counter,
     Fig. 6), the external-force estimate from the last plan's prediction error
     (``generator.update_disturbance``, gain ``GeneratorParams.disturbance_gain``; 0 = the
     paper's NMPC) put into the model, and ``rti.rti_step`` on the shifted previous plan;
  3. ten WBC updates at t_k + 4 ms j: the plan is re-sampled (``wbc.sample_plan``), the contact
     flags come from the (re-synchronised) gait counter at that instant, swing feet follow (19)
     from their lift-off point to the planned foothold (plus the foot radius), stance feet are
     held where they were first detected in contact (until then: at the planned foothold);
     the IK uses the desired trunk pose of the plan
     (``wbc.desired_base``) by default (see ``SimConfig.ik_desired_base``);
  4. four physics steps per WBC update with tau = tau* + PD, and the external push.

Everything that differs between trials is traced (``Trial``: command schedule, push, friction,
trunk mass scale; ``ControllerParams``: WBC gains, generator parameters, weights, heightmap), so
``jax.vmap(run)`` over trials is one program.  The library never jits.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from nmpc_jax import ocp as ocp_lib
from nmpc_jax import rti, terrain, wbc
from nmpc_jax.model import BoxGeometry, ModelIndices, SRBDParameters, as_box_geometry, leg_joints
from nmpc_jax.model import model_indices
from nmpc_jax.model import matrix_to_euler, quaternion_to_matrix, srbd_parameters, srbd_state
from nmpc_jax.model import hfield_data, hfield_grid_of, standing_data
from nmpc_jax.reference import gait as gait_lib
from nmpc_jax.reference import generator
from nmpc_jax.sim import metrics
from nmpc_jax.terrain import Heightmap
from nmpc_jax.types import NUM_FEET, Array, OCPData, StageData, Trajectory, Weights


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static options (hashable).

    ticks:             number of RTI ticks (simulated time = ticks * 40 ms)
    horizon:           N of the OCP
    wbc_every:         physics steps per WBC update (4 at 1 kHz: 250 Hz)
    wbc_per_tick:      WBC updates per RTI tick (10: 25 Hz)
    log_every:         WBC updates per log sample (must divide wbc_per_tick)
    contact_threshold: a foot is in contact when its distance to the terrain is at most this [m]
    ik_desired_base:   IK of the joint targets with the planned trunk pose (True) or the
                       actual one (False; with the paper's T >> S the stance PD then does not
                       correct the trunk and HyQ sinks, see wbc.wbc_update)
    replan_every:      ticks per re-planning (reference generator + RTI): 1 = 25 Hz (the
                       paper); 31 = 0.8 Hz (section VIII-B2: between re-plannings the WBC
                       follows the last plan open loop, its contact schedule included)
    rti:               RTIOptions
    wbc_qp:            options of the dense IPM of (17)
    """

    ticks: int
    horizon: int = 50
    wbc_every: int = 4
    wbc_per_tick: int = 10
    log_every: int = 1
    contact_threshold: float = 0.005
    ik_desired_base: bool = True
    replan_every: int = 1
    rti: rti.RTIOptions = rti.RTIOptions()
    wbc_qp: wbc.DenseIPMOptions = wbc.DenseIPMOptions(max_iterations=20, tolerance=1e-8)

    def __post_init__(self):
        for name in ("ticks", "horizon", "wbc_every", "wbc_per_tick", "log_every",
                     "replan_every"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive int, got {getattr(self, name)!r}.")
        if self.wbc_per_tick % self.log_every:
            raise ValueError(
                f"log_every ({self.log_every}) must divide wbc_per_tick ({self.wbc_per_tick}).")
        if self.contact_threshold < 0:
            raise ValueError("contact_threshold must be non-negative (m).")
        if self.replan_every >= self.horizon:
            raise ValueError(f"replan_every ({self.replan_every}) must be below the horizon "
                             f"({self.horizon}): a plan must cover the ticks until the next.")


class BoxMove(NamedTuple):
    """The plant's terrain boxes move during a trial (section VIII-C3: a pallet pushed in front
    of the walking robot).  From ``start`` to ``start + duration`` every box slides from its
    pose in ``Trial.boxes`` to its pose in ``boxes`` (positions and half sizes linear in time,
    orientation by normalised linear interpolation of the quaternions); a duration of 0 is a
    jump at ``start``.  The geoms are static: MuJoCo sees a box that is displaced a little at
    every physics step (no contact velocity).  The controller learns of it only through its
    heightmap (``ControllerParams.map_update``).

    start:    [s]                                                       ()
    duration: [s], >= 0                                                 ()
    boxes:    the poses after the move, same type and shapes as ``Trial.boxes``
    """

    start: Array
    duration: Array
    boxes: terrain.Box


def make_box_move(start, duration, boxes, dtype=jnp.float64) -> BoxMove:
    """A ``BoxMove`` (attach it with ``trial._replace(box_move=...)``); boxes: a ``terrain.Box``
    or ``model.BoxGeometry`` with the same leading axis B as the trial's boxes."""
    s, d = _concrete(start), _concrete(duration)
    if s is not None and not (np.ndim(s) == 0 and np.isfinite(s)):
        raise ValueError(f"start must be a finite scalar (s), got {s}.")
    if d is not None and not (np.ndim(d) == 0 and d >= 0):
        raise ValueError(f"duration must be a scalar >= 0 (s), got {d}.")
    return BoxMove(jnp.asarray(start, dtype), jnp.asarray(duration, dtype),
                   _checked_boxes(jax.tree.map(lambda v: jnp.asarray(v, dtype), boxes)))


def _concrete(value):
    return None if isinstance(value, jax.core.Tracer) else np.asarray(value)


def _checked_boxes(boxes):
    """ValueError unless ``boxes`` is a terrain.Box or model.BoxGeometry with leading axis B."""
    if isinstance(boxes, BoxGeometry):
        b = boxes.pos.shape[0] if boxes.pos.ndim == 2 else -1
        if (boxes.pos.shape, boxes.half_sizes.shape, boxes.quat.shape) != ((b, 3), (b, 3),
                                                                            (b, 4)):
            raise ValueError("boxes as a model.BoxGeometry need a leading axis B: pos (B, 3), "
                             "half_sizes (B, 3), quat (B, 4).")
        return boxes
    b = boxes.center.shape[0] if boxes.center.ndim == 2 else -1
    if (boxes.center.shape, boxes.size.shape, boxes.height.shape, boxes.yaw.shape) != (
            (b, 2), (b, 2), (b,), (b,)):
        raise ValueError("boxes must be a terrain.Box with a leading axis B: center (B, 2), "
                         "size (B, 2), height (B,), yaw (B,) (terrain.pallet_boxes), or a "
                         "model.BoxGeometry.")
    return boxes


def boxes_at(trial: Trial, t: Array) -> BoxGeometry:
    """The plant's box geometry at time t (``Trial.boxes``, moved by ``Trial.box_move``)."""
    before = as_box_geometry(trial.boxes)
    if trial.box_move is None:
        return before
    move = trial.box_move
    after = as_box_geometry(move.boxes)
    s = jnp.clip((t - move.start) / jnp.maximum(move.duration, 1e-9), 0.0, 1.0)
    s = jnp.where(t >= move.start + move.duration, 1.0, s)
    lerp = jax.tree.map(lambda a, b: a + s * (b - a), before, after)
    # Quaternions q and -q are the same rotation: interpolate towards the nearer one.
    flip = jnp.where(jnp.sum(before.quat * after.quat, -1, keepdims=True) < 0, -1.0, 1.0)
    quat = before.quat + s * (flip * after.quat - before.quat)
    return lerp._replace(quat=quat / jnp.linalg.norm(quat, axis=-1, keepdims=True))


class Trial(NamedTuple):
    """What differs between trials (all traced; vmap over a leading axis).

    command_times:  start time of each command segment [s], increasing, first 0      (K,)
    commands:       (v_x, v_y, omega_z) of each segment (horizontal frame)            (K, 3)
    push_force:     world-frame force on the trunk CoM [N]                             (3,)
    push_start:     [s]                                                                ()
    push_duration:  [s]                                                                ()
    friction:       sliding friction of every terrain and foot geom (MuJoCo takes the
                    max of a pair)                                                     ()
    mass_scale:     factor on the trunk mass and inertia of the plant (not of the MPC) ()
    boxes:          terrain boxes of the plant, a ``terrain.Box`` with leading axis B:
                    center (B, 2), size (B, 2), height (B,) top face on z = 0, yaw (B,);
                    or a ``model.BoxGeometry`` (pos (B, 3), half sizes (B, 3), quat (B, 4):
                    any orientation, e.g. the inclined walls of ``model.chimney_walls``);
                    B = the number of box geoms of the scene (``model.box_scene``), 0 for
                    scenes without boxes.  The controller's heightmap is separate
                    (``ControllerParams.heightmap``, e.g. ``terrain.add_boxes``).
    box_move:       None, or a ``BoxMove``: the boxes move during the trial (VIII-C3).
    hfield:         heights [m] of the plant's terrain height field at its grid points
                    (heightmap convention, i along x), (nx, ny) of ``model.terrain_scene``'s
                    grid; shape (0, 0) (``make_trial``'s default) or None for scenes without
                    a height field.
    """

    command_times: Array
    commands: Array
    push_force: Array
    push_start: Array
    push_duration: Array
    friction: Array
    mass_scale: Array
    boxes: terrain.Box
    hfield: Array | None = None
    box_move: BoxMove | None = None


def make_trial(commands=((0.0, 0.0, 0.0),), command_times=None, push_force=(0.0, 0.0, 0.0),
               push_start=0.0, push_duration=0.0, friction=1.0, mass_scale=1.0,
               boxes: terrain.Box | None = None, hfield=None, dtype=jnp.float64) -> Trial:
    """A Trial; ``command_times`` defaults to one segment per second (0, 1, 2, ...); ``boxes``
    (``terrain.Box``, leading axis B) default to none (B = 0); ``hfield`` (nx, ny) to none
    (shape (0, 0): scenes without a height field)."""
    commands = jnp.atleast_2d(jnp.asarray(commands, dtype))
    if commands.shape[-1] != 3:
        raise ValueError(f"commands must have shape (K, 3) (v_x, v_y, omega_z), got "
                         f"{commands.shape}.")
    k = commands.shape[0]
    times = jnp.arange(k, dtype=dtype) if command_times is None else jnp.asarray(
        command_times, dtype)
    if times.shape != (k,):
        raise ValueError(f"command_times must have shape ({k},), got {times.shape}.")
    a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    if boxes is None:
        boxes = terrain.Box(jnp.zeros((0, 2), dtype), jnp.zeros((0, 2), dtype),
                            jnp.zeros((0,), dtype), jnp.zeros((0,), dtype))
    boxes = _checked_boxes(jax.tree.map(a, boxes))
    hfield = jnp.zeros((0, 0), dtype) if hfield is None else a(hfield)
    if hfield.ndim != 2:
        raise ValueError(f"hfield must be a grid of heights (nx, ny), got shape {hfield.shape}.")
    return Trial(times, commands, a(push_force), a(push_start), a(push_duration), a(friction),
                 a(mass_scale), boxes, hfield)


class MapUpdate(NamedTuple):
    """A change of the controller's heightmap during a trial (the paper's map comes from
    perception, section II; VIII-C3: a pallet pushed in front of the robot appears in it):
    re-plannings at t >= ``time`` use ``heightmap`` (same grid) instead of
    ``ControllerParams.heightmap``.

    time:      [s]  ()
    heightmap: terrain.Heightmap
    """

    time: Array
    heightmap: Heightmap


class ControllerParams(NamedTuple):
    """Traced controller data: WBC gains, generator parameters, NMPC weights, heightmap, and
    optionally a ``MapUpdate`` of the heightmap during the trial."""

    wbc: wbc.WBCParams
    generator: generator.GeneratorParams
    weights: Weights
    heightmap: Heightmap
    map_update: MapUpdate | None = None


def heightmap_at(controller: ControllerParams, t: Array) -> Heightmap:
    """The heightmap the reference generator uses at time t (``ControllerParams.map_update``)."""
    update = controller.map_update
    if update is None:
        return controller.heightmap
    if np.shape(update.heightmap.heights) != np.shape(controller.heightmap.heights):
        raise ValueError(
            f"the map update's grid {np.shape(update.heightmap.heights)} must equal the "
            f"heightmap's {np.shape(controller.heightmap.heights)}.")
    return jax.tree.map(lambda a, b: jnp.where(t >= update.time, b, a), controller.heightmap,
                        update.heightmap)


class SimLog(NamedTuple):
    """Logs of one trial.  Per sample (every ``log_every`` WBC updates; leading axis S):

    time:              () [s]                                       (S,)
    qpos_base:         trunk position and quaternion (w, x, y, z)   (S, 7)
    qvel_base:         trunk linear velocity (world), angular (trunk) (S, 6)
    state:             actual SRBD state                             (S, 12)
    planned_state:     x^d re-sampled from the plan                  (S, 12)
    command:           (v_x, v_y, omega_z) in force                  (S, 3)
    wbc_forces:        f^d of the QP (17), world                     (S, 12)
    contact_forces:    simulated contact forces on the feet, world   (S, 12)
    foot_positions:    foot centres, world                           (S, 4, 3)
    foot_targets:      where the WBC's joint PD puts them: swing (19)
                       or stance targets, world                      (S, 4, 3)
    contact_flags:     planned (gait counter) flags used by the WBC  (S, 4)
    measured_contacts: detected contacts                             (S, 4)
    zmp_margin_wbc:    (9) of the WBC forces at the actual feet      (S,)
    wbc_qp_status:                                                   (S,)

    Per RTI tick (leading axis T = ticks):

    tick_time:         ()                                            (T,)
    planned_forces:    u_0 of the plan                               (T, 12)
    planned_flags:     stage-0 contact flags of the plan             (T, 4)
    planned_feet:      stage-0 footholds of the plan                 (T, 4, 3)
    zmp_margin_plan:   (9) of u_0 at the stage-0 footholds           (T,)
    rti_status:        ``Status`` code                               (T,)
    qp_iterations:     IPM iterations                                (T,)
    gait_phase:        gait counter after re-synchronisation         (T,)
    external_force:    estimate of the external force on the CoM the
                       plan used (``generator.update_disturbance``)  (T, 3)
    """

    time: Array
    qpos_base: Array
    qvel_base: Array
    state: Array
    planned_state: Array
    command: Array
    wbc_forces: Array
    contact_forces: Array
    foot_positions: Array
    foot_targets: Array
    contact_flags: Array
    measured_contacts: Array
    zmp_margin_wbc: Array
    wbc_qp_status: Array
    tick_time: Array
    planned_forces: Array
    planned_flags: Array
    planned_feet: Array
    zmp_margin_plan: Array
    rti_status: Array
    qp_iterations: Array
    gait_phase: Array
    external_force: Array | None = None


class _Feet(NamedTuple):
    anchor: Array  # lift-off point of a swing / held point of a stance (4, 3)
    touchdown: Array  # current swing target (4, 3)
    flags: Array  # flags of the previous WBC update (4,)
    anchored: Array  # 1 once a stance foot has been held where it touched down (4,)


class _TickPlan(NamedTuple):
    trajectory: Trajectory
    stage: StageData
    phase: Array  # gait counter at the planning tick (after re-synchronisation)
    command: Array  # (v_x, v_y, omega_z) in force
    age: Array  # ticks since the plan was made (int32; 0 with replan_every = 1)
    status: Array  # RTI status of the plan


class _Carry(NamedTuple):
    data: mjx.Data
    rti: rti.RTIState
    gait: gait_lib.GaitState
    feet: _Feet
    command: wbc.WBCCommand
    plan: _TickPlan
    disturbance: Array  # external-force estimate on the CoM, world (3,) (generator docstring)


class _Loop(NamedTuple):
    """The pieces of one trial's closed loop (shared by the MJX scan and the MuJoCo C path)."""

    model: mjx.Model  # the trial's plant
    carry0: _Carry
    tick_plan: Callable  # (carry, k) -> (carry, _TickPlan, tick log): re-plan or keep
    wbc_command: Callable  # (carry, j, k, _TickPlan) -> (WBCCommand, _Feet, log)
    torque: Callable  # (WBCCommand, qpos, qvel) -> tau (12,), the 1 kHz PD
    push: Callable  # t -> world force on the trunk (3,)
    model_at: Callable  # t -> the plant at time t (``Trial.box_move``)
    reference: Callable  # (gait, x, foot sites, measured contacts, t[, locked footholds])
    #                      -> (OCPData, gait')
    foot_radius: float


def default_controller(mj_model: mujoco.MjModel, gait: gait_lib.GaitParams | None = None,
                       heightmap: Heightmap | None = None, horizon: int = 50,
                       dtype=jnp.float64, stance: str = "keyframe") -> ControllerParams:
    """Paper defaults: WBC of section VIII-A, generator defaults (walk), Table 2 weights.

    The nominal stance comes from the MJCF's "stand" keyframe (HyQ's default configuration,
    Fig. 3): the mobility reference C p_hf^ref of (2c) is the hip-to-contact-point vector of the
    keyframe, (0, +-0.117, -0.599) m, instead of the paper's (0, 0, -0.55) m (HyQ's own
    stance; with -0.55 the NMPC lowers the trunk by 5 cm from the height it starts at), and the
    footholds (13) are placed at that stance width (``foothold_offsets`` = its x-y part): with
    the feet under the HAA joints the support polygon is 0.38 m wide instead of the standing
    0.65 m, which halves the lateral push HyQ can take.  ``stance='hip'``: footholds under the
    hips (the paper's (13) as written), mobility reference (0, 0, keyframe height).
    """
    if stance not in ("keyframe", "hip"):
        raise ValueError(f"stance must be 'keyframe' or 'hip', got {stance!r}.")
    idx = model_indices(mj_model)
    data = standing_data(mj_model)
    rot = data.xmat[idx.trunk_body].reshape(3, 3)
    haa = np.stack([data.xanchor[j] for j in idx.haa_joints])
    contact = data.site_xpos[list(idx.foot_sites)] - np.array(
        [0.0, 0.0, float(mj_model.geom_size[idx.foot_geoms[0], 0])])
    hip_to_foot = (contact - haa) @ rot  # trunk (= CoM) frame
    if stance == "hip":
        hip_to_foot = hip_to_foot * np.array([0.0, 0.0, 1.0])
    return ControllerParams(
        wbc=wbc.default_params(dtype),
        generator=generator.generator_params(
            gait, hip_to_foot_ref=hip_to_foot, foothold_offsets=hip_to_foot[:, :2], dtype=dtype),
        weights=ocp_lib.default_weights(horizon, dtype),
        heightmap=terrain.flat(dtype=dtype) if heightmap is None else heightmap,
    )


def _contact_slots(mj_model: mujoco.MjModel, indices: ModelIndices):
    """Static contact slots and efc addresses of each foot in MJX's fixed contact list: one slot
    per terrain geom (floor, boxes), (4, G) each, and the side of the foot in each pair, (4, G):
    +1 where the foot is geom2 (the contact normal points from the terrain to the foot, e.g.
    plane-sphere), -1 where it is geom1 (sphere-box: the normal points into the box)."""
    d = standing_data(mj_model)
    dx = jax.jit(mjx.forward)(mjx.put_model(mj_model), mjx.put_data(mj_model, d))
    contact = dx._impl.contact
    geom1 = np.asarray(contact.geom1)
    geom2 = np.asarray(contact.geom2)
    slots = [np.flatnonzero((geom1 == g) | (geom2 == g)) for g in indices.foot_geoms]
    counts = {len(h) for h in slots}
    if len(counts) != 1 or 0 in counts:
        raise ValueError(
            f"every foot must have the same number (>= 1) of contact slots, one per terrain "
            f"geom; found {[len(h) for h in slots]}.")
    slots = np.stack(slots)
    if not np.all(np.asarray(contact.dim)[slots] == 3):
        raise ValueError("foot contacts must have condim 3.")
    efc = np.asarray(contact.efc_address)[slots]
    sides = np.where(geom2[slots] == np.asarray(indices.foot_geoms)[:, None], 1.0, -1.0)
    return (tuple(map(tuple, slots.tolist())), tuple(map(tuple, efc.tolist())),
            tuple(map(tuple, sides.tolist())))


def _foot_contacts(d: mjx.Data, slots, efc_addresses, threshold, sides,
                   terrain_distance: Array | None = None):
    """Detected contacts (4,) (any terrain geom within ``threshold``) and the contact forces on
    the feet (12,) world (sum over the terrain geoms), pyramidal cones.  MuJoCo's contact force
    acts on geom2 (along the normal from geom1 to geom2): ``sides`` (``_contact_slots``) turns
    it into the force on the foot.  ``terrain_distance`` (4,): the feet's distances from a
    height field (``_hfield_distance``), which MJX reports exactly only for penetrating
    contacts."""
    contact = d._impl.contact
    idx = jnp.asarray(slots)  # (4, G)
    dist = contact.dist[idx]
    frame = contact.frame[idx]  # (4, G, 3, 3) rows: normal, tangent 1, tangent 2
    mu = contact.friction[idx, 0:2]
    efc = d._impl.efc_force
    rows = jnp.stack([efc[jnp.asarray(efc_addresses) + r] for r in range(4)], axis=-1)
    # Pyramid edges n +- mu_1 t_1, n +- mu_2 t_2 (MuJoCo's pyramidal cone, condim 3).
    normal = jnp.sum(rows, axis=-1)
    t1 = mu[..., 0] * (rows[..., 0] - rows[..., 1])
    t2 = mu[..., 1] * (rows[..., 2] - rows[..., 3])
    force = (normal[..., None] * frame[..., 0, :] + t1[..., None] * frame[..., 1, :]
             + t2[..., None] * frame[..., 2, :]) * jnp.asarray(sides, dist.dtype)[..., None]
    # The pyramid's efc rows hold a force only when the contact is active (dist < margin).
    measured = jnp.any(dist <= threshold, axis=-1)
    if terrain_distance is not None:
        measured = measured | (terrain_distance <= threshold)
    return measured.astype(dist.dtype), jnp.sum(force, axis=1).reshape(-1)


def _hfield_distance(mj_model: mujoco.MjModel, radius: float):
    """``distance(heights, centres) -> (4,)``: distance of the foot spheres (centres (4, 3),
    ``radius``) from the scene's height field with grid-point heights (nx, ny), or None
    without one.

    MJX's sphere-height-field collision returns exact distances only for contacts that
    penetrate; above the surface it reports a distance of one of the prisms it kept (up to
    2 cm for a foot 1 mm above a bump), so a foot resting within ``contact_threshold`` was
    often not detected, and the late-touchdown rewind of the gait counter (Fig. 6) then held
    its swing forever.  Here the surface is the bilinear interpolation of the grid points and
    the distance is that from its tangent plane below the centre, (z_c - h) n_z - r: within
    2 mm of MuJoCo C's ``mj_geomDistance`` on the rough terrains of ``terrain.generate``
    (tests/test_terrain.py), against a contact threshold of 5 mm."""
    shape, z_range = hfield_grid_of(mj_model)
    if z_range is None:
        return None
    g = model_indices(mj_model).hfield_geom
    h = int(mj_model.geom_dataid[g])
    rx, ry = (float(v) for v in mj_model.hfield_size[h, :2])
    origin = np.asarray(mj_model.geom_pos[g, :2]) - (rx, ry)
    resolution = 2.0 * rx / (shape[0] - 1)

    def distance(heights: Array, centres: Array) -> Array:
        heights = jnp.clip(heights, *z_range)
        grid = terrain.Heightmap(jnp.asarray(origin, heights.dtype),
                                 jnp.asarray(resolution, heights.dtype), heights,
                                 jnp.zeros_like(heights), jnp.asarray(jnp.inf, heights.dtype))
        xy = centres[:, 0:2]
        return (centres[:, 2] - terrain.height(grid, xy)) * terrain.normal(grid, xy)[:, 2] - radius

    return distance


def _command_at(trial: Trial, t: Array) -> Array:
    k = jnp.clip(jnp.searchsorted(trial.command_times, t, side="right") - 1, 0,
                 trial.commands.shape[0] - 1)
    return trial.commands[k]


def _first_swing_foothold(stage_flags: Array, stage_feet: Array, fallback: Array) -> Array:
    """Planned foothold of each leg's current or next swing: at a swing stage the plan already
    holds the touchdown point (``reference.stepping``).  (N, 4), (N, 4, 3), (4, 3) -> (4, 3)"""
    swing = stage_flags < 0.5
    k = jnp.argmax(swing, axis=0)
    chosen = stage_feet[k, jnp.arange(NUM_FEET)]
    return jnp.where(jnp.any(swing, axis=0)[:, None], chosen, fallback)


def _check_hfield(mj_model: mujoco.MjModel, trial: Trial):
    """The scene's height-field grid ((nx, ny), z_range); ValueError if the trial's
    ``hfield`` does not fit it."""
    shape, z_range = hfield_grid_of(mj_model)
    got = (0, 0) if trial.hfield is None else tuple(np.shape(trial.hfield))
    if got != shape:
        raise ValueError(
            f"the trial's hfield has shape {got}, the scene's height field {shape} "
            f"(model.terrain_scene; (0, 0): none).")
    return shape, z_range


def _cast_like(new, old):
    # mjx.step returns int64 where put_data gave int32 under x64 (NOTES-stack: scan carry).
    return jax.tree.map(lambda a, b: a.astype(b.dtype) if hasattr(b, "dtype") else a, new, old)


def _make_loop(mj_model: mujoco.MjModel, config: SimConfig,
               srbd: SRBDParameters | None = None) -> Callable[[Trial, ControllerParams], _Loop]:
    """``loop(trial, controller) -> _Loop``: the closed loop's pieces for one trial."""
    indices = model_indices(mj_model)
    srbd = srbd_parameters(mj_model) if srbd is None else srbd
    slots, efc_addresses, sides = _contact_slots(mj_model, indices)
    mx0 = mjx.put_model(mj_model)
    d_init = mjx.put_data(mj_model, standing_data(mj_model))
    foot_radius = float(mj_model.geom_size[indices.foot_geoms[0], 0])
    physics_dt = float(mj_model.opt.timestep)
    n = config.horizon
    robot = srbd.robot
    dtype = robot.mass.dtype
    model_data = ocp_lib.make_model_data(robot, n)
    tick_dt = ocp_lib.DEFAULT_DT
    if not np.isclose(config.wbc_every * config.wbc_per_tick * physics_dt, tick_dt):
        raise ValueError(
            f"wbc_every * wbc_per_tick * timestep = "
            f"{config.wbc_every * config.wbc_per_tick * physics_dt} s must equal the stage-0 "
            f"sampling time {tick_dt} s.")
    wbc_dt = config.wbc_every * physics_dt
    trunk = indices.trunk_body
    foot_sites = jnp.asarray(indices.foot_sites)
    up = jnp.asarray([0.0, 0.0, 1.0], dtype)

    def estimate(d: mjx.Data) -> Array:
        return srbd_state(d.qpos, d.qvel, srbd.com_in_trunk)

    boxes = jnp.asarray(indices.box_geoms, jnp.int32)

    def place_boxes(m: mjx.Model, geometry: BoxGeometry) -> mjx.Model:
        if not indices.box_geoms:
            return m
        pos, half, quat = geometry
        # rbound only matters for an optional broad phase; keep it consistent anyway.
        return m.replace(geom_pos=m.geom_pos.at[boxes].set(pos),
                         geom_size=m.geom_size.at[boxes].set(half),
                         geom_quat=m.geom_quat.at[boxes].set(quat),
                         geom_rbound=m.geom_rbound.at[boxes].set(jnp.linalg.norm(half, axis=-1)))

    def plant(trial: Trial) -> mjx.Model:
        friction = mx0.geom_friction.at[:, 0].set(trial.friction)
        mass = mx0.body_mass.at[trunk].multiply(trial.mass_scale)
        inertia = mx0.body_inertia.at[trunk].multiply(trial.mass_scale)
        m = mx0.replace(geom_friction=friction, body_mass=mass, body_inertia=inertia)
        geometry = as_box_geometry(trial.boxes)
        if geometry.pos.shape[0] != len(indices.box_geoms):
            raise ValueError(
                f"the trial has {geometry.pos.shape[0]} boxes, the scene "
                f"{len(indices.box_geoms)} box geoms (model.box_scene).")
        if trial.box_move is not None and (
                as_box_geometry(trial.box_move.boxes).pos.shape != geometry.pos.shape):
            raise ValueError("the box move must have as many boxes as Trial.boxes.")
        m = place_boxes(m, geometry)
        _, z_range = _check_hfield(mj_model, trial)
        if z_range is not None:
            data = hfield_data(trial.hfield, z_range).astype(mx0.hfield_data.dtype)
            m = m.replace(hfield_data=data)
        return m

    hfield_distance = _hfield_distance(mj_model, foot_radius)

    def loop(trial: Trial, controller: ControllerParams) -> _Loop:
        m = plant(trial)

        def contacts(d: mjx.Data):
            """Detected contacts and contact forces of the feet (``_foot_contacts``)."""
            extra = None if hfield_distance is None else hfield_distance(
                trial.hfield, d.site_xpos[foot_sites])
            return _foot_contacts(d, slots, efc_addresses, config.contact_threshold, sides,
                                  extra)

        gen = controller.generator
        gait = gen.gait
        d0 = mjx.forward(m, d_init)
        x0 = estimate(d0)
        feet0 = d0.site_xpos[foot_sites] - foot_radius * up
        stage0, _ = generator.generate(x0, feet0, generator.make_command(dtype=dtype),
                                       gait_lib.initial_state(0.0, dtype),
                                       heightmap_at(controller, 0.0), model_data, gen, horizon=n)
        rti0 = rti.init_state(OCPData(model_data, controller.weights, stage0), x0)
        zero_cmd = wbc.WBCCommand(
            feedforward_torque=jnp.zeros(12, dtype), joint_positions=leg_joints(d0.qpos, indices),
            joint_velocities=jnp.zeros(12, dtype), forces=jnp.zeros(12, dtype),
            wrench=jnp.zeros(6, dtype), qp_status=jnp.int32(0), qp_iterations=jnp.int32(0))
        flags0 = jnp.ones(NUM_FEET, dtype)
        sites0 = d0.site_xpos[foot_sites]
        plan0 = _TickPlan(rti0.trajectory, stage0, jnp.zeros((), dtype), jnp.zeros(3, dtype),
                          jnp.int32(0), jnp.int32(0))
        carry0 = _Carry(d0, rti0, gait_lib.initial_state(0.0, dtype),
                        _Feet(sites0, sites0, flags0, flags0), zero_cmd, plan0,
                        jnp.zeros(3, dtype))

        def torque(command: wbc.WBCCommand, qpos: Array, qvel: Array) -> Array:
            q = leg_joints(qpos, indices)
            qd = leg_joints(qvel, indices, "dof")
            tau = wbc.total_torque(command, q, qd, controller.wbc)
            # After a fall the IK targets can be out of reach (NaN); zero torque keeps the
            # simulation finite so the rest of the log (and the batch) stays readable.
            return jnp.where(jnp.isfinite(tau), tau, 0.0)

        def push(t: Array) -> Array:
            pushing = (t >= trial.push_start) & (t < trial.push_start + trial.push_duration)
            return jnp.where(pushing, trial.push_force, 0.0)

        def model_at(t: Array) -> mjx.Model:
            return m if trial.box_move is None else place_boxes(m, boxes_at(trial, t))

        def reference(gait_state, x: Array, sites: Array, measured: Array, t: Array,
                      locked: Array | None = None):
            """Reference generator at tick time t (section V) -> (OCPData, next gait state).
            ``locked``: the footholds of the swings in progress (the last plan's), held late
            in a swing (``GeneratorParams.foothold_lock``)."""
            command_now = _command_at(trial, t)
            stage, gait_next = generator.generate(
                x, sites - foot_radius * up, generator.Command(command_now[0:2], command_now[2]),
                gait_state, heightmap_at(controller, t), model_data, gen, horizon=n,
                measured_contacts=measured,
                locked_footholds=locked)
            return OCPData(model_data, controller.weights, stage), gait_next

        def wbc_command(carry: _Carry, j, tick_index, plan: _TickPlan):
            """WBC update j of tick ``tick_index`` at the state of ``carry.data`` (forwarded):
            the command for the next ``wbc_every`` physics steps, the new foot memory, logs."""
            stage, phase = plan.stage, plan.phase
            t0 = tick_index * tick_dt + j * wbc_dt
            tau_plan = plan.age * tick_dt + j * wbc_dt
            now = plan.age  # stage of the plan containing t0 (stage dt = tick period)
            d = carry.data
            sample = wbc.sample_plan(plan.trajectory.xs, plan.trajectory.us, model_data.dt,
                                     tau_plan)
            phase_now = jnp.mod(phase + tau_plan / gait.cycle_time, 1.0)
            flags = gait_lib.contact_flags(phase_now, gait)
            sites = d.site_xpos[foot_sites]
            # Stages before ``now`` are past; their swings are not the next ones.
            past = (jnp.arange(n) < now)[:, None]
            planned = _first_swing_foothold(jnp.where(past, 1.0, stage.contact_flags),
                                            stage.foot_positions,
                                            carry.feet.touchdown - foot_radius * up)
            touchdown = jnp.where((flags < 0.5)[:, None], planned + foot_radius * up,
                                  carry.feet.touchdown)
            measured, contact_forces = contacts(d)
            # A swing starts from where the foot is; a stance foot is held where it actually
            # touched down (x-y of the foot when first detected, z of the planned foothold):
            # holding it at the planned foothold instead makes the stance PD push the trunk by
            # the touchdown error (1-3 cm, ~30 N per leg).  Until it is detected, a planned
            # stance foot keeps moving to the planned foothold (late touchdown).
            lifting = (flags < 0.5) & (carry.feet.flags > 0.5)
            landing = (flags > 0.5) & (measured > 0.5) & (carry.feet.anchored < 0.5)
            landed_at = jnp.concatenate([sites[:, :2], touchdown[:, 2:]], axis=1)
            anchor = jnp.where(lifting[:, None], sites,
                               jnp.where(landing[:, None], landed_at, carry.feet.anchor))
            anchored = jnp.where(lifting, 0.0, jnp.where(landing, 1.0, carry.feet.anchored))
            stance_target = jnp.where((anchored > 0.5)[:, None], anchor, touchdown)
            elapsed = gait_lib.leg_phase(phase_now, gait) * gait.cycle_time
            duration = gait_lib.swing_duration(gait)
            # Apex heights of (19) that clear the controller's heightmap (``wbc``).
            hm = heightmap_at(controller, t0)
            wp = controller.wbc
            heights = jax.vmap(lambda lo, td: wbc.swing_apex_height(
                lo, td, *wbc.swing_terrain_points(lo, td, lambda xy: terrain.height(hm, xy),
                                                  foot_radius),
                wp.swing_height, wp.swing_clearance, wp.swing_height_max, foot_radius))(
                    anchor, touchdown)
            positions, velocities = wbc.foot_references(
                flags, stance_target, anchor, touchdown, elapsed, duration, heights)
            ik_base = wbc.desired_base(sample.state, srbd) if config.ik_desired_base else None
            cmd = wbc.wbc_update(controller.wbc, m, d, indices, srbd, sample, flags,
                                 stage.contact_normals[now],
                                 wbc.FootTargets(positions, velocities),
                                 config.wbc_qp, ik_base=ik_base)
            x = estimate(d)
            log = dict(
                time=t0, qpos_base=d.qpos[0:7], qvel_base=d.qvel[0:6], state=x,
                planned_state=sample.state, command=plan.command, wbc_forces=cmd.forces,
                contact_forces=contact_forces, foot_positions=sites, foot_targets=positions,
                contact_flags=flags,
                measured_contacts=measured,
                zmp_margin_wbc=metrics.zmp_margin(cmd.forces, sites, flags),
                wbc_qp_status=cmd.qp_status,
            )
            return cmd, _Feet(anchor, touchdown, flags, anchored), log

        def replan(carry: _Carry, k):
            """Reference generator + RTI at tick k from the state of ``carry.data``."""
            t = k * tick_dt
            d = carry.data  # forwarded at the end of the last WBC update
            x = estimate(d)
            measured, _ = contacts(d)
            command_now = _command_at(trial, t)
            problem, gait_next = reference(carry.gait, x, d.site_xpos[foot_sites], measured, t,
                                           carry.feet.touchdown - foot_radius * up)
            # External force on the CoM from the last plan's prediction error, into the model.
            last = carry.plan
            force = jnp.where(k > 0, generator.update_disturbance(
                carry.disturbance, x, last.trajectory.xs[jnp.minimum(last.age + 1, n)],
                model_data.mass[0], (last.age + 1).astype(dtype) * tick_dt, gen),
                carry.disturbance).astype(dtype)
            problem = problem._replace(model=generator.with_external_force(problem.model, force))
            stage = problem.stage
            phase = jnp.mod(gait_next.phase - gen.control_period / gait.cycle_time, 1.0)
            rti_state, result = rti.rti_step(problem, carry.rti, x, config.rti)
            plan = result.trajectory
            u0 = plan.us[0]
            tick_log = dict(
                tick_time=t, planned_forces=u0, planned_flags=stage.contact_flags[0],
                planned_feet=stage.foot_positions[0],
                zmp_margin_plan=metrics.zmp_margin(u0, stage.foot_positions[0],
                                                   stage.contact_flags[0]),
                rti_status=result.status, qp_iterations=result.stats.iterations,
                gait_phase=phase, external_force=force,
            )
            tick_plan = _TickPlan(plan, stage, phase, command_now, jnp.int32(0), result.status)
            nxt = carry._replace(rti=rti.shift(rti_state), gait=gait_next, plan=tick_plan,
                                 disturbance=force)
            return nxt, tick_plan, tick_log

        def keep(carry: _Carry, k):
            """No re-planning at tick k: the last plan, one tick older; the gait counter
            advances open loop and the RTI guess shifts with time."""
            plan = carry.plan._replace(age=carry.plan.age + 1)
            stage, a = plan.stage, plan.age
            u = plan.trajectory.us[a]
            tick_log = dict(
                tick_time=k * tick_dt, planned_forces=u, planned_flags=stage.contact_flags[a],
                planned_feet=stage.foot_positions[a],
                zmp_margin_plan=metrics.zmp_margin(u, stage.foot_positions[a],
                                                   stage.contact_flags[a]),
                rti_status=plan.status, qp_iterations=jnp.zeros_like(plan.status),
                gait_phase=jnp.mod(plan.phase + a * tick_dt / gait.cycle_time, 1.0),
                external_force=carry.disturbance,
            )
            nxt = carry._replace(rti=rti.shift(carry.rti), gait=generator.advance(carry.gait, gen),
                                 plan=plan)
            return nxt, plan, tick_log

        def tick_plan(carry: _Carry, k):
            if config.replan_every == 1:
                return replan(carry, k)
            return jax.lax.cond(k % config.replan_every == 0, replan, keep, carry, k)

        return _Loop(m, carry0, tick_plan, wbc_command, torque, push, model_at, reference,
                     foot_radius)

    return loop


def make_rollout(mj_model: mujoco.MjModel, config: SimConfig,
                 srbd: SRBDParameters | None = None) -> Callable[[Trial, ControllerParams], SimLog]:
    """``run(trial, controller) -> SimLog``: the closed loop from the "stand" keyframe.

    mj_model: a HyQ scene (``model.load_model('flat')``); srbd: the MPC's SRBD parameters
    (default: computed from ``mj_model``, so plant and MPC agree on mass and CoM).  ``run`` is
    pure: jit it, vmap it over trials (``in_axes=(0, None)``) or over both.
    """
    loop = _make_loop(mj_model, config, srbd)
    trunk = model_indices(mj_model).trunk_body
    physics_dt = float(mj_model.opt.timestep)
    tick_dt = ocp_lib.DEFAULT_DT
    wbc_dt = config.wbc_every * physics_dt

    def run(trial: Trial, controller: ControllerParams) -> SimLog:
        fns = loop(trial, controller)

        def physics_step(d: mjx.Data, t: Array, command: wbc.WBCCommand) -> mjx.Data:
            tau = fns.torque(command, d.qpos, d.qvel)
            xfrc = d.xfrc_applied.at[trunk, :3].set(fns.push(t))
            d_next = mjx.step(fns.model_at(t), d.replace(ctrl=tau, xfrc_applied=xfrc))
            return _cast_like(d_next, d)

        def wbc_update(carry: _Carry, j, tick_index, plan: _TickPlan):
            cmd, feet, log = fns.wbc_command(carry, j, tick_index, plan)
            t0 = tick_index * tick_dt + j * wbc_dt

            def step(dd, i):
                return physics_step(dd, t0 + i * physics_dt, cmd), None

            d, _ = jax.lax.scan(step, carry.data, jnp.arange(config.wbc_every))
            # Kinematics, bias forces and contacts of the new state for the next update / tick.
            d = _cast_like(mjx.forward(fns.model_at(t0 + wbc_dt), d), d)
            return carry._replace(data=d, feet=feet, command=cmd), log

        def tick(carry: _Carry, k):
            carry, plan, tick_log = fns.tick_plan(carry, k)

            def inner(c, j):
                return wbc_update(c, j, k, plan)

            c, logs = jax.lax.scan(inner, carry, jnp.arange(config.wbc_per_tick))
            logs = jax.tree.map(lambda a: a[::config.log_every], logs)
            return c, (logs, tick_log)

        _, (logs, tick_logs) = jax.lax.scan(tick, fns.carry0, jnp.arange(config.ticks))
        flat = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), logs)
        return SimLog(**flat, **tick_logs)

    return run


def compile_and_run(program, *args):
    """Lower, compile and run a jitted ``program`` once on ``args``: (output, ready; compile
    seconds; run seconds), the split every ``sims/`` script reports."""
    start = time.perf_counter()
    compiled = program.lower(*args).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    return out, compile_s, time.perf_counter() - start


def fall_over_terrain(log: SimLog, heightmap: Heightmap) -> tuple[np.ndarray, ...]:
    """(euler (S, 3), clearance (S,), fell (S,)) of one trial's log (NumPy; call outside jit):
    the trunk's ZYX angles, its height above ``heightmap`` under the CoM, and
    ``metrics.fallen`` of the two (a fall measured from the terrain, not from z = 0)."""
    euler = np.asarray(matrix_to_euler(quaternion_to_matrix(jnp.asarray(log.qpos_base[:, 3:7]))))
    ground = np.asarray(terrain.height(heightmap, jnp.asarray(np.asarray(log.state)[:, 0:2])))
    clearance = np.asarray(log.qpos_base[:, 2]) - ground
    fell = np.asarray(metrics.fallen(jnp.asarray(clearance), jnp.asarray(euler)))
    return euler, clearance, fell


def summarize(log: SimLog, friction_coefficient=0.7, settle_time: float = 1.0) -> dict:
    """Scalar checks of one trial's log (NumPy; call outside jit).

    fell / fall_time (issue 5 test), mean and RMS velocity tracking after ``settle_time``,
    base height range, friction-cone violations of the planned u_0, the WBC f^d and the
    simulated contact forces (stance feet, max in N), ZMP margins, solver failures, foot slip
    (horizontal motion of feet detected in contact, per leg, summed over the run).
    """
    t = np.asarray(log.time)
    base_z = np.asarray(log.qpos_base[:, 2])
    quat = np.asarray(log.qpos_base[:, 3:7])
    euler = np.asarray(matrix_to_euler(quaternion_to_matrix(jnp.asarray(quat))))
    fell = np.asarray(metrics.fallen(jnp.asarray(base_z), jnp.asarray(euler)))
    fall_index = int(np.argmax(fell)) if fell.any() else -1
    state = np.asarray(log.state)
    err = np.asarray(metrics.velocity_tracking_error(
        jnp.asarray(state[:, 3:6]), jnp.asarray(state[:, 8]),
        jnp.asarray(np.asarray(log.qvel_base[:, 5])), jnp.asarray(log.command)))
    after = t >= settle_time
    vel_h = np.asarray(metrics.horizontal_velocity(jnp.asarray(state[:, 3:6]),
                                                   jnp.asarray(state[:, 8])))
    viol_plan = np.asarray(metrics.friction_cone_violation(
        jnp.asarray(log.planned_forces), jnp.asarray(log.planned_flags), friction_coefficient))
    viol_wbc = np.asarray(metrics.friction_cone_violation(
        jnp.asarray(log.wbc_forces), jnp.asarray(log.contact_flags), friction_coefficient))
    viol_sim = np.asarray(metrics.friction_cone_violation(
        jnp.asarray(log.contact_forces), jnp.asarray(log.measured_contacts), 1.0))
    status = np.asarray(log.rti_status)
    slip = np.asarray(metrics.foot_slip(jnp.asarray(log.foot_positions),
                                        jnp.asarray(log.measured_contacts)))
    return {
        "simulated_s": float(t[-1] + (t[1] - t[0] if len(t) > 1 else 0.0)),
        "fell": bool(fell.any()),
        "fall_time_s": float(t[fall_index]) if fall_index >= 0 else None,
        "base_height_min": float(base_z.min()),
        "base_height_max": float(base_z.max()),
        "max_abs_roll": float(np.abs(euler[:, 0]).max()),
        "max_abs_pitch": float(np.abs(euler[:, 1]).max()),
        "mean_vx_after_settle": float(vel_h[after, 0].mean()) if after.any() else None,
        "mean_vy_after_settle": float(vel_h[after, 1].mean()) if after.any() else None,
        "rms_velocity_error_after_settle": (
            [float(v) for v in np.sqrt(np.mean(err[after] ** 2, axis=0))] if after.any()
            else None),
        "max_cone_violation_planned_N": float(viol_plan.max()),
        "max_cone_violation_wbc_N": float(viol_wbc.max()),
        "max_cone_violation_simulated_mu1_N": float(viol_sim.max()),
        "min_zmp_margin_plan_m": float(np.nanmin(np.asarray(log.zmp_margin_plan))),
        "min_zmp_margin_wbc_m": float(np.nanmin(np.asarray(log.zmp_margin_wbc))),
        "rti_failures": int(np.sum(status > 1)),
        "rti_max_iterations": int(np.sum(status == 1)),
        "mean_rti_qp_iterations": float(np.mean(np.asarray(log.qp_iterations))),
        "wbc_qp_failures": int(np.sum(np.asarray(log.wbc_qp_status) > 1)),
        "foot_slip_total_m": [float(v) for v in slip.sum(axis=0)],
        "foot_slip_max_per_sample_m": float(slip.max()) if slip.size else 0.0,
    }


__all__ = [
    "fall_over_terrain",
    "BoxMove",
    "ControllerParams",
    "MapUpdate",
    "SimConfig",
    "SimLog",
    "Trial",
    "boxes_at",
    "default_controller",
    "heightmap_at",
    "make_box_move",
    "make_rollout",
    "make_trial",
    "summarize",
]
