"""Whole-body controller (paper section VI, Fig. 2): WBC interface, feed-forward and feedback
wrenches (14)-(15), GRF projection QP (16)-(17), torque mapping (18), swing trajectories (19),
leg inverse kinematics and the joint-space PD.

Frames: unless named otherwise every vector is in the world frame W (z up).  Wrenches
W = (force, torque) are about the CoM, in W.  SRBD states x = (p_c, v_c, Phi, C omega) as in
``nmpc_jax.types``; the angular part of (15) is expressed in W: with R_b, R_d the actual and
desired trunk rotations, the orientation error e(R_b^T R_d) (trunk frame) becomes
R_b e(R_b^T R_d), and the angular velocities are R_d C omega_d and R_b C omega.

Rates (designed for one ``lax.scan`` at 1 kHz): ``wbc_update`` is the 250 Hz part (plan
re-sampling, wrenches, QP, torque mapping, IK) and returns a ``WBCCommand`` pytree to hold in
the scan carry; ``total_torque`` is the 1 kHz part (joint PD around that command).  Every
function is pure and vmappable; the MJX model and the ``ModelIndices`` are closure constants /
static, everything else is traced.  The library never jits.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from nmpc_jax import kinematics, linalg
from nmpc_jax.model import BaseState, ModelIndices, SRBDParameters, base_state, srbd_state
from nmpc_jax.ocp import DEFAULT_FORCE_MAX, DEFAULT_FORCE_MIN, DEFAULT_FRICTION, constraint_matrices
from nmpc_jax.qp.dense import DenseIPMOptions, DenseQP, DenseQPSolution, solve_dense_qp
from nmpc_jax.rotations import rotation_matrix, rotation_vector, skew
from nmpc_jax.types import NUM_FEET, NX, Array, StageData

# Paper section VIII-A.
DEFAULT_STIFFNESS = (1500.0, 1500.0, 1500.0, 100.0, 100.0, 100.0)  # K of (15)
DEFAULT_DAMPING = (1000.0, 1000.0, 1000.0, 50.0, 50.0, 50.0)  # D of (15)
DEFAULT_WRENCH_WEIGHT = (5.0, 5.0, 10.0, 10.0, 10.0, 10.0)  # S of (17)
DEFAULT_FORCE_WEIGHT = 1000.0  # T = 1000 I of (17)
# Not given in the paper (our choices): swing apex height H_sw of (19) and the gains of the
# "low-impedance" joint-space PD (section VI-E); HyQ's 150 Nm torque limit (URDF).
DEFAULT_SWING_HEIGHT = 0.1
# Terrain clearance of the swing (our addition to (19), see ``swing_apex_height``): the foot
# sphere passes this far above the heightmap between lift-off and touchdown, with the apex
# height raised up to DEFAULT_SWING_HEIGHT_MAX where an edge needs it.
DEFAULT_SWING_CLEARANCE = 0.08
DEFAULT_SWING_HEIGHT_MAX = 0.25
SWING_TERRAIN_SAMPLES = 24
DEFAULT_JOINT_STIFFNESS = 200.0
DEFAULT_JOINT_DAMPING = 10.0
DEFAULT_TORQUE_LIMIT = 150.0


class WBCParams(NamedTuple):
    """Gains and limits of the WBC (all traced).

    stiffness:            K diagonal of (15), (linear, angular)                    (6,)
    damping:              D diagonal of (15)                                       (6,)
    wrench_weight:        S diagonal of (17)                                       (6,)
    force_weight:         T diagonal of (17)                                       (12,)
    friction_coefficient: mu of the QP's friction pyramids (17b), per foot         (4,)
    force_min:            lower bound of the normal force (contact frame)          (4,)
    force_max:            upper bound of the normal force                          (4,)
    swing_height:         H_sw of (19) (the smallest apex height)                 ()
    swing_clearance:      clearance of the swing above the heightmap [m]           ()
    swing_height_max:     largest apex height the clearance may ask for [m]        ()
    joint_stiffness:      joint PD proportional gains [Nm/rad]                     (12,)
    joint_damping:        joint PD derivative gains [Nm s/rad]                     (12,)
    torque_limit:         symmetric joint torque limit [Nm]                        (12,)
    """

    stiffness: Array
    damping: Array
    wrench_weight: Array
    force_weight: Array
    friction_coefficient: Array
    force_min: Array
    force_max: Array
    swing_height: Array
    swing_clearance: Array
    swing_height_max: Array
    joint_stiffness: Array
    joint_damping: Array
    torque_limit: Array


def default_params(dtype=jnp.float64) -> WBCParams:
    """Paper defaults (VIII-A; Table 1 for mu and the normal-force bounds), see the constants."""
    a = lambda v, shape=None: (  # noqa: E731
        jnp.broadcast_to(jnp.asarray(v, dtype), shape) if shape else jnp.asarray(v, dtype)
    )
    return WBCParams(
        stiffness=a(DEFAULT_STIFFNESS),
        damping=a(DEFAULT_DAMPING),
        wrench_weight=a(DEFAULT_WRENCH_WEIGHT),
        force_weight=a(DEFAULT_FORCE_WEIGHT, (3 * NUM_FEET,)),
        friction_coefficient=a(DEFAULT_FRICTION, (NUM_FEET,)),
        force_min=a(DEFAULT_FORCE_MIN, (NUM_FEET,)),
        force_max=a(DEFAULT_FORCE_MAX, (NUM_FEET,)),
        swing_height=a(DEFAULT_SWING_HEIGHT),
        swing_clearance=a(DEFAULT_SWING_CLEARANCE),
        swing_height_max=a(DEFAULT_SWING_HEIGHT_MAX),
        joint_stiffness=a(DEFAULT_JOINT_STIFFNESS, (3 * NUM_FEET,)),
        joint_damping=a(DEFAULT_JOINT_DAMPING, (3 * NUM_FEET,)),
        torque_limit=a(DEFAULT_TORQUE_LIMIT, (3 * NUM_FEET,)),
    )


# --- (a) WBC interface (section VI-A) -----------------------------------------------------------


class PlanSample(NamedTuple):
    """The plan re-sampled at one instant.

    state:  x^d, linear interpolation of the planned states            (12,)
    forces: u^d, zero-order hold of the planned forces                 (12,)
    stage:  index k of the control interval containing t               () int
    """

    state: Array
    forces: Array
    stage: Array


def sample_plan(xs: Array, us: Array, dt: Array, t: Array) -> PlanSample:
    """x^d(t), u^d(t) from an NMPC plan (section VI-A).

    xs (N+1, 12), us (N, 12), dt: T_s, scalar or per interval (N,), t: time since the plan's
    first state ().  Stage k spans [t_k, t_k + dt_k) with t_0 = 0; t is clipped to [0, t_N].
    """
    xs, us = jnp.asarray(xs), jnp.asarray(us)
    if xs.ndim != 2 or xs.shape[1] != NX or us.shape != (xs.shape[0] - 1, xs.shape[1]):
        raise ValueError(
            f"xs must have shape (N+1, {NX}) and us (N, {NX}), got {xs.shape} and {us.shape}."
        )
    n = us.shape[0]
    dt = jnp.broadcast_to(jnp.asarray(dt, xs.dtype), (n,))
    grid = jnp.concatenate([jnp.zeros((1,), xs.dtype), jnp.cumsum(dt)])
    t = jnp.clip(jnp.asarray(t, xs.dtype), 0.0, grid[-1])
    k = jnp.clip(jnp.searchsorted(grid, t, side="right") - 1, 0, n - 1)
    alpha = (t - grid[k]) / dt[k]
    state = (1.0 - alpha) * xs[k] + alpha * xs[k + 1]
    return PlanSample(state=state, forces=us[k], stage=k)


# --- (b), (c) wrenches (14)-(15) ----------------------------------------------------------------


def feedforward_wrench(forces: Array, foot_positions: Array, com_position: Array) -> Array:
    """W_ff^d of (14): (sum u_i, sum p_cf,i x u_i), p_cf,i = p_f,i - p_c^d.

    forces (12,) u^d, foot_positions (4, 3), com_position (3,) p_c^d  ->  (6,)
    """
    f = forces.reshape(NUM_FEET, 3)
    lever = foot_positions - com_position
    return jnp.concatenate([jnp.sum(f, axis=0), jnp.sum(jnp.cross(lever, f), axis=0)])


def feedback_wrench(desired: Array, actual: Array, params: WBCParams) -> Array:
    """W_fb^d of (15), world frame (see the module docstring).

    desired (12,) x^d, actual (12,) x  ->  (6,)
    """
    rot_d = rotation_matrix(desired[6:9])
    rot_b = rotation_matrix(actual[6:9])
    orientation_error = rot_b @ rotation_vector(rot_b.T @ rot_d)
    omega_error = rot_d @ desired[9:12] - rot_b @ actual[9:12]
    pose_error = jnp.concatenate([desired[0:3] - actual[0:3], orientation_error])
    twist_error = jnp.concatenate([desired[3:6] - actual[3:6], omega_error])
    return params.stiffness * pose_error + params.damping * twist_error


# --- (d) GRF projection QP (16)-(17) ------------------------------------------------------------


def wrench_matrix(foot_positions: Array, com_position: Array, contact_flags: Array) -> Array:
    """A of (16): [delta_i I; delta_i [p_cf,i x]] (6, 12); foot_positions (4, 3), p_c (3,),
    contact_flags (4,)."""
    lever = foot_positions - com_position
    blocks = jnp.concatenate(
        [jnp.broadcast_to(jnp.eye(3, dtype=lever.dtype), (NUM_FEET, 3, 3)), skew(lever)], axis=1
    )  # (4, 6, 3)
    blocks = blocks * contact_flags[:, None, None]
    return jnp.concatenate([blocks[i] for i in range(NUM_FEET)], axis=1)


def force_constraints(
    contact_flags: Array, contact_normals: Array, params: WBCParams
) -> tuple[Array, Array]:
    """(G, h) with G f + h >= 0 (17b): the six rows per foot of ``ocp.constraint_matrices`` —
    friction pyramid and normal bounds in the contact frame for stance feet, the box
    |f_j| <= f_max for swing feet (whose T term pulls them to u^d = 0).  G (24, 12), h (24,)."""
    dtype = contact_normals.dtype
    zeros = jnp.zeros((NUM_FEET, 3), dtype)
    stage = StageData(
        x_ref=jnp.zeros((NX,), dtype),
        u_ref=jnp.zeros((3 * NUM_FEET,), dtype),
        foot_positions=zeros,
        contact_flags=jnp.asarray(contact_flags, dtype),
        contact_normals=contact_normals,
        friction_coefficient=params.friction_coefficient,
        force_min=params.force_min,
        force_max=params.force_max,
        hip_to_foot_ref=zeros,
    )
    return constraint_matrices(stage)


def projection_qp(
    wrench_map: Array, wrench: Array, desired_forces: Array, contact_flags: Array,
    contact_normals: Array, params: WBCParams,
) -> DenseQP:
    """The QP (17): min ||A f - b||_S^2 + ||f - u^d||_T^2 s.t. (17b), as 1/2 f^T H f + g^T f.

    wrench_map A (6, 12), wrench b (6,), desired_forces u^d (12,), contact_flags (4,),
    contact_normals (4, 3) unit, world frame.
    """
    a, s, t = wrench_map, params.wrench_weight, params.force_weight
    hessian = 2.0 * (a.T @ (s[:, None] * a) + jnp.diag(t))
    gradient = -2.0 * (a.T @ (s * wrench) + t * desired_forces)
    g_mat, h_vec = force_constraints(contact_flags, contact_normals, params)
    return DenseQP(H=hessian, g=gradient, G=g_mat, h=h_vec)


# --- (e) torque mapping (18) ---------------------------------------------------------------------


def foot_jacobians(m: mjx.Model, d: mjx.Data, indices: ModelIndices) -> Array:
    """Translational Jacobians of the foot centres (sites) from MJX: (4, 3, nv), world frame.

    ``d`` must hold the kinematics of its qpos (``mjx.forward``, or ``mjx.kinematics`` and
    ``mjx.com_pos``).
    """
    rows = []
    for site, body in zip(indices.foot_sites, indices.foot_bodies):
        jacp, _ = mjx.jac(m, d, d.site_xpos[site], body)
        rows.append(jacp.T)
    return jnp.stack(rows)


def joint_torques(m: mjx.Model, d: mjx.Data, forces: Array, indices: ModelIndices) -> Array:
    """tau* = -J^T f^d + h(q, qdot) of (18) for the 12 leg joints.

    forces (12,) f^d: ground-reaction forces on the feet, world frame.  h = qfrc_bias (gravity,
    Coriolis, centrifugal) from ``d``, which must come from ``mjx.forward`` at the current
    (qpos, qvel).  Joint accelerations are neglected, as in the paper.  Returns (12,).
    """
    jac = foot_jacobians(m, d, indices)  # (4, 3, nv)
    generalized = d.qfrc_bias - jnp.einsum("fkv,fk->v", jac, forces.reshape(NUM_FEET, 3))
    return generalized[jnp.asarray(indices.joint_dofs)]


# --- (f) swing trajectory (19) -------------------------------------------------------------------


def swing_frame(lift_off: Array, touch_down: Array) -> Array:
    """Rotation (3, 3) of the swing frame S (Fig. 7), columns (X, Y, Z) in W: X along
    L_sw = touch_down - lift_off, Y perpendicular to X and world z, Z = X x Y.  For
    L_sw = 0 (stepping in place) X is world x; for a vertical L_sw, Y is world y."""
    step = touch_down - lift_off
    length = jnp.linalg.norm(step)
    ex = jnp.asarray([1.0, 0.0, 0.0], step.dtype)
    ez = jnp.asarray([0.0, 0.0, 1.0], step.dtype)
    x_axis = jnp.where(length > 1e-9, step / jnp.where(length > 1e-9, length, 1.0), ex)
    y_axis = jnp.cross(ez, x_axis)
    y_norm = jnp.linalg.norm(y_axis)
    y_axis = jnp.where(
        y_norm > 1e-9, y_axis / jnp.where(y_norm > 1e-9, y_norm, 1.0),
        jnp.asarray([0.0, 1.0, 0.0], step.dtype),
    )
    return jnp.stack([x_axis, y_axis, jnp.cross(x_axis, y_axis)], axis=-1)


def swing_trajectory(
    lift_off: Array, touch_down: Array, elapsed: Array, duration: Array, height: Array
) -> tuple[Array, Array]:
    """Foot position and velocity on the semi-ellipse (19), world frame.

    lift_off (3,), touch_down (3,), elapsed t_sw (), duration T_sw^d () (f_sw = 1 / T_sw^d),
    height H_sw ().  t_sw is clipped to [0, T_sw^d] (the foot rests at the ends).
    Returns p_f^sw (3,), pdot_f^sw (3,).
    """
    rot = swing_frame(lift_off, touch_down)
    length = jnp.linalg.norm(touch_down - lift_off)
    inside = (elapsed >= 0.0) & (elapsed <= duration)
    phase = jnp.pi * jnp.clip(elapsed, 0.0, duration) / duration
    rate = jnp.where(inside, jnp.pi / duration, 0.0)
    zero = jnp.zeros_like(phase)
    p_s = jnp.stack([0.5 * length * (1.0 - jnp.cos(phase)), zero, height * jnp.sin(phase)])
    v_s = rate * jnp.stack([0.5 * length * jnp.sin(phase), zero, height * jnp.cos(phase)])
    return lift_off + rot @ p_s, rot @ v_s


def swing_terrain_points(lift_off: Array, touch_down: Array, terrain_height,
                         foot_radius: float, samples: int = SWING_TERRAIN_SAMPLES) -> Array:
    """Heightmap points under the swing of one foot: ``samples`` points evenly on the
    horizontal segment between the foot centres ``lift_off`` and ``touch_down`` (3,), at least
    ``foot_radius`` from either end (the feet's own support), with z from ``terrain_height``
    (a function (K, 2) -> (K,), e.g. ``functools.partial(terrain.height, heightmap)``).

    Returns points (K, 3) and a mask (K,) (False where the horizontal step is shorter than
    two radii: nothing lies between the feet)."""
    step = touch_down[:2] - lift_off[:2]
    length = jnp.linalg.norm(step)
    margin = jnp.minimum(foot_radius / jnp.where(length > 0, length, 1.0), 0.5)
    u = margin + (1.0 - 2.0 * margin) * jnp.linspace(0.0, 1.0, samples, dtype=step.dtype)
    xy = lift_off[:2] + u[:, None] * step
    points = jnp.concatenate([xy, terrain_height(xy)[:, None]], axis=1)
    return points, jnp.broadcast_to(length > 2.0 * foot_radius, u.shape)


def swing_apex_height(lift_off: Array, touch_down: Array, points: Array, mask: Array,
                      height: Array, clearance: Array, height_max: Array,
                      foot_radius: float) -> Array:
    """Apex height H (19) of one swing that keeps the foot ``clearance`` above the terrain.

    Not in the paper.  The semi-ellipse (19) lies in the swing frame S (``swing_frame``),
    whose Z axis leans forward on a step down: with the paper's shape and a fixed H the foot
    comes down onto the lower ground moving backwards and, for a lift-off less than about
    0.2 m before a pallet's edge, its sphere crosses the edge at the pallet top's height
    (Fig. 9's falls).  In S a terrain point (X_k, Z_k) lies under the ellipse's arc at
    X_k, whose height is H s_k with s_k = sqrt(1 - (2 X_k / L - 1)^2); the foot centre clears
    it by ``foot_radius`` + ``clearance`` s_k (the clearance fades out at lift-off and
    touchdown, where the foot rests on the terrain) if

        H >= clearance + (Z_k + foot_radius) / s_k.

    H is the largest of ``height`` (H_sw) and these bounds over the ``points`` (K, 3) where
    ``mask`` holds, capped at ``height_max``.  On flat ground it is H_sw.
    """
    rot = swing_frame(lift_off, touch_down)
    length = jnp.linalg.norm(touch_down - lift_off)
    local = (points - lift_off) @ rot  # (K, 3): S coordinates (X, Y, Z)
    u = local[:, 0] / jnp.where(length > 0, length, 1.0)
    s = jnp.sqrt(jnp.clip(1.0 - (2.0 * u - 1.0) ** 2, 0.0, 1.0))
    inside = mask & (u > 0.0) & (u < 1.0)
    need = clearance + jnp.maximum(local[:, 2] + foot_radius, 0.0) / jnp.maximum(s, 1e-3)
    need = jnp.max(jnp.where(inside, need, 0.0))
    return jnp.clip(need, height, jnp.maximum(height, height_max))


def foot_references(
    contact_flags: Array, stance_positions: Array, lift_off: Array, touch_down: Array,
    elapsed: Array, duration: Array, height: Array,
) -> tuple[Array, Array]:
    """Desired foot positions and velocities (4, 3) for the IK: stance feet stay at
    ``stance_positions`` (zero velocity), swing feet follow (19).

    contact_flags (4,), stance_positions, lift_off, touch_down (4, 3), elapsed, duration (4,),
    height () or per foot (4,) (``swing_apex_height``).
    """
    heights = jnp.broadcast_to(height, (NUM_FEET,))
    swing_p, swing_v = [], []
    for i in range(NUM_FEET):
        p, v = swing_trajectory(lift_off[i], touch_down[i], elapsed[i], duration[i],
                                heights[i])
        swing_p.append(p)
        swing_v.append(v)
    stance = contact_flags[:, None] > 0.5
    position = jnp.where(stance, stance_positions, jnp.stack(swing_p))
    velocity = jnp.where(stance, 0.0, jnp.stack(swing_v))
    return position, velocity


# --- (g) leg inverse kinematics ------------------------------------------------------------------


def leg_inverse_kinematics(
    foot_positions: Array, foot_velocities: Array, base: BaseState, haa_in_trunk: Array
) -> tuple[Array, Array]:
    """q^d, qdot^d (12,) putting the feet at world positions / velocities (4, 3) for a trunk
    pose and twist ``base``; haa_in_trunk (4, 3).

    The trunk-frame foot position relative to the HAA joint is
    p = R_b^T (p_f - p_b) - p_haa, and its rate R_b^T (pdot_f - v_b) - C omega x (p + p_haa);
    qdot = J(q)^-1 pdot with J of ``kinematics.foot_jacobian``.
    """
    rel = (foot_positions - base.position) @ base.rotation  # rows R_b^T (p_f - p_b)
    rel_velocity = (foot_velocities - base.velocity) @ base.rotation - jnp.cross(
        base.omega_body, rel
    )
    legs = np.arange(NUM_FEET)
    q = kinematics.inverse_kinematics(rel - haa_in_trunk, legs)
    jac = kinematics.foot_jacobian(q, legs)
    qd = jax.vmap(linalg.solve)(jac, rel_velocity)  # the native batched solve on a CPU
    return q.reshape(-1), qd.reshape(-1)


# --- (h) joint-space PD and the 250 Hz update -----------------------------------------------------


def joint_pd(
    q_des: Array, qd_des: Array, q: Array, qd: Array, params: WBCParams
) -> Array:
    """tau_fb = K_p (q^d - q) + K_d (qdot^d - qdot) of section VI-E; all (12,)."""
    return params.joint_stiffness * (q_des - q) + params.joint_damping * (qd_des - qd)


class WBCCommand(NamedTuple):
    """Output of one 250 Hz WBC update, held for the following 1 kHz PD steps.

    feedforward_torque: tau* of (18)                                         (12,)
    joint_positions:    q^d                                                  (12,)
    joint_velocities:   qdot^d                                               (12,)
    forces:             f^d of (17), world frame                             (12,)
    wrench:             b = W_ff^d + W_fb^d of (16)                          (6,)
    qp_status:          ``Status`` of the QP (17)                            () int32
    qp_iterations:                                                           () int32
    """

    feedforward_torque: Array
    joint_positions: Array
    joint_velocities: Array
    forces: Array
    wrench: Array
    qp_status: Array
    qp_iterations: Array


class FootTargets(NamedTuple):
    """Where the joint PD should put the feet (from ``foot_references``).

    positions:  (4, 3) world
    velocities: (4, 3) world
    """

    positions: Array
    velocities: Array


def wbc_update(
    params: WBCParams,
    m: mjx.Model,
    d: mjx.Data,
    indices: ModelIndices,
    srbd: SRBDParameters,
    plan: PlanSample,
    contact_flags: Array,
    contact_normals: Array,
    feet: FootTargets,
    qp_options: DenseIPMOptions = DenseIPMOptions(),
    ik_base: BaseState | None = None,
) -> WBCCommand:
    """One WBC update (section VI) at the state of ``d`` (after ``mjx.forward``).

    plan: x^d, u^d from ``sample_plan``; contact_flags (4,) delta of the WBC (the plan's, or the
    detected contacts); contact_normals (4, 3) world.  Actual CoM state from the MuJoCo state
    (``model.srbd_state``), actual feet from the foot sites.  If the QP fails (status not
    SUCCESS / MAX_ITERATIONS) f^d falls back to u^d.  ``ik_base``: the trunk pose the IK of the
    joint targets uses; None = the actual one (stance-leg PD then only damps foot slip), or
    e.g. ``desired_base(plan.state, srbd)`` (stance-leg PD then also pulls the trunk to x^d).
    """
    x = srbd_state(d.qpos, d.qvel, srbd.com_in_trunk)
    feet_now = d.site_xpos[jnp.asarray(indices.foot_sites)]
    flags = jnp.asarray(contact_flags, x.dtype)
    w_ff = feedforward_wrench(plan.forces, feet_now, plan.state[0:3])  # (14)
    w_fb = feedback_wrench(plan.state, x, params)  # (15)
    wrench = w_ff + w_fb
    a = wrench_matrix(feet_now, x[0:3], flags)  # (16)
    qp = projection_qp(a, wrench, plan.forces * jnp.repeat(flags, 3), flags, contact_normals,
                       params)
    sol: DenseQPSolution = solve_dense_qp(qp, qp_options)  # (17)
    usable = sol.status <= 1  # SUCCESS or MAX_ITERATIONS
    forces = jnp.where(usable, sol.x, plan.forces)
    tau_ff = joint_torques(m, d, forces, indices)  # (18)
    q_des, qd_des = leg_inverse_kinematics(
        feet.positions, feet.velocities,
        base_state(d.qpos, d.qvel) if ik_base is None else ik_base, srbd.haa_in_trunk,
    )
    return WBCCommand(
        feedforward_torque=tau_ff,
        joint_positions=q_des,
        joint_velocities=qd_des,
        forces=forces,
        wrench=wrench,
        qp_status=sol.status,
        qp_iterations=sol.stats.iterations,
    )


def desired_base(state: Array, srbd: SRBDParameters) -> BaseState:
    """Trunk pose / twist of an SRBD state (12,) (inverse of ``model.srbd_state``)."""
    rot = rotation_matrix(state[6:9])
    c = srbd.com_in_trunk
    return BaseState(
        position=state[0:3] - rot @ c,
        rotation=rot,
        velocity=state[3:6] - rot @ jnp.cross(state[9:12], c),
        omega_body=state[9:12],
    )


def total_torque(
    command: WBCCommand, q: Array, qd: Array, params: WBCParams
) -> Array:
    """tau_d = tau* + tau_fb (Fig. 2), clipped to the torque limits; the 1 kHz part.

    q, qd: leg joint positions / velocities (12,) (``model.leg_joints``).
    """
    tau = command.feedforward_torque + joint_pd(
        command.joint_positions, command.joint_velocities, q, qd, params
    )
    return jnp.clip(tau, -params.torque_limit, params.torque_limit)


__all__ = [
    "FootTargets",
    "PlanSample",
    "WBCCommand",
    "WBCParams",
    "default_params",
    "desired_base",
    "feedback_wrench",
    "feedforward_wrench",
    "foot_jacobians",
    "foot_references",
    "swing_apex_height",
    "swing_terrain_points",
    "force_constraints",
    "joint_pd",
    "joint_torques",
    "leg_inverse_kinematics",
    "projection_qp",
    "sample_plan",
    "swing_frame",
    "swing_trajectory",
    "total_torque",
    "wbc_update",
]
