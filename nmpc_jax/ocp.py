"""The OCP (1)-(2), (7): stage cost, terminal cost, discrete dynamics and contact constraints.

Costs are weighted least squares, sum_j w_j r_j^2, with

  r = (x - x_ref,                       w = Q         tracking (2b)
       u - u_ref,                           R
       C p_hf,i - C p_hf,i^ref,             delta_i M_i   mobility (2c), stance legs only
       K_i^T f_i)                           rho P_i       force robustness (2d), contact frame K_i

and the terminal cost ||x_N - x_N^ref||^2_{Q_N}.  C p_hf,i = R(Phi)^T (p_f,i - p_c) - C p_ch,i is
the hip-to-foot vector in the CoM frame (p_ch,i: hip offset from the CoM).

Constraints (7) are linear in the forces, written as G u + h >= 0 with six rows per foot in the
contact frame (f_K = K^T f):

  stance (delta = 1):  mu f_z -+ f_x >= 0, mu f_z -+ f_y >= 0, f_z - f_min >= 0, f_max - f_z >= 0
  swing  (delta = 0):  f_max -+ f_x >= 0, f_max -+ f_y >= 0, f_max -+ f_z >= 0

A swing foot's force does not enter the dynamics and its reference is zero, so its optimum is
f = 0; the box |f_j| <= f_max keeps that optimum strictly inside a set with non-empty interior.
Imposing the pyramid (whose apex is f = 0) or f = 0 itself would put the solution on a degenerate
vertex / an empty interior, which stalls interior-point methods.  A swing force also gets the weight
``SWING_FORCE_WEIGHT`` (1 N^-2) beside R: its optimum stays f = 0 (and the cost there 0), but with R
alone (~1e-3) its curvature is tiny against the box width 2 f_max, the Newton steps of these
decoupled variables overshoot from one side of the box to the other and Mehrotra's method cycles
(measured: 14 of 256 warm-started robots at the iteration cap, complementarity stuck near 1e3).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from nmpc_jax.dynamics import srbd_dynamics
from nmpc_jax.integrators import Integrator, discretize, discretize_with_jacobians
from nmpc_jax.robot import hyq_params
from nmpc_jax.rotations import contact_frame, rotation_matrix
from nmpc_jax.types import (
    NU,
    NUM_FEET,
    NX,
    Array,
    ModelData,
    OCPData,
    RobotParams,
    StageData,
    Trajectory,
    Weights,
)

# Table 1.
DEFAULT_HORIZON = 50
DEFAULT_DT = 0.04
DEFAULT_FRICTION = 0.7
DEFAULT_FORCE_MIN = 0.0
DEFAULT_FORCE_MAX = 500.0
DEFAULT_HIP_TO_FOOT = (0.0, 0.0, -0.55)
DEFAULT_RHO = 3e-5
SWING_FORCE_WEIGHT = 1.0  # extra weight on swing-foot forces (module docstring)
# Table 2 (diagonals): Q = (Q_pc, Q_v, Q_Phi, Q_omega), R, M, P per foot.
DEFAULT_Q = (0.0, 0.0, 0.0, 100.0, 100.0, 100.0, 0.0, 0.0, 100.0, 100.0, 100.0, 1000.0)
DEFAULT_R = (1e-3, 1e-3, 8e-4)
DEFAULT_M = (1e-4, 2e-3, 1000.0)
DEFAULT_P = (100.0, 100.0, 1.0)

# Stance-foot rows act on f_K = (f_x, f_y, f_z): coefficient of mu f_z, then of f_K.
_STANCE_MU = np.array([1.0, 1.0, 1.0, 1.0, 0.0, 0.0])
_STANCE_F = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, 1], [0, 0, -1]], float)
_SWING_F = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)


def default_weights(horizon: int = DEFAULT_HORIZON, dtype=jnp.float64) -> Weights:
    """Table 2 weights, the same at every stage; the terminal Q_N = Q."""
    n = horizon
    return Weights(
        state=jnp.tile(jnp.asarray(DEFAULT_Q, dtype), (n + 1, 1)),
        force=jnp.tile(jnp.asarray(DEFAULT_R * NUM_FEET, dtype), (n, 1)),
        mobility=jnp.tile(jnp.asarray(DEFAULT_M * NUM_FEET, dtype), (n, 1)),
        robustness=jnp.tile(jnp.asarray(DEFAULT_P * NUM_FEET, dtype), (n, 1)),
        rho=jnp.full((n,), DEFAULT_RHO, dtype),
    )


def make_model_data(
    robot: RobotParams | None = None, horizon: int = DEFAULT_HORIZON, dt=DEFAULT_DT
) -> ModelData:
    """Broadcast one robot's parameters and a (scalar or (N,)) sampling time over the horizon."""
    robot = hyq_params() if robot is None else robot
    dtype = jnp.asarray(robot.mass).dtype
    n = horizon
    return ModelData(
        mass=jnp.broadcast_to(jnp.asarray(robot.mass, dtype), (n,)),
        inertia=jnp.broadcast_to(jnp.asarray(robot.inertia, dtype), (n, 3, 3)),
        hip_offsets=jnp.broadcast_to(jnp.asarray(robot.hip_offsets, dtype), (n, NUM_FEET, 3)),
        gravity=jnp.broadcast_to(jnp.asarray(robot.gravity, dtype), (n, 3)),
        dt=jnp.broadcast_to(jnp.asarray(dt, dtype), (n,)),
    )


def force_reference(contact_flags: Array, mass: Array, gravity: Array) -> Array:
    """u_ref of section V: m g / n_stance on the vertical force of each stance foot, else 0.

    contact_flags (..., 4), mass (...,), gravity (..., 3) -> (..., 12)
    """
    n_stance = jnp.maximum(jnp.sum(contact_flags, axis=-1, keepdims=True), 1.0)
    fz = contact_flags * (mass[..., None] * -gravity[..., 2:3]) / n_stance
    zeros = jnp.zeros_like(fz)
    return jnp.stack([zeros, zeros, fz], axis=-1).reshape(fz.shape[:-1] + (3 * NUM_FEET,))


def make_stage_data(
    x_ref: Array,
    foot_positions: Array,
    contact_flags: Array,
    *,
    model: ModelData,
    u_ref: Array | None = None,
    contact_normals: Array | None = None,
    friction_coefficient=DEFAULT_FRICTION,
    force_min=DEFAULT_FORCE_MIN,
    force_max=DEFAULT_FORCE_MAX,
    hip_to_foot_ref=DEFAULT_HIP_TO_FOOT,
) -> StageData:
    """StageData with Table 1 defaults for everything not given.

    x_ref (N+1, 12), foot_positions (N, 4, 3), contact_flags (N, 4); normals default to world z,
    u_ref to m g / n_stance on stance feet.
    """
    x_ref = jnp.asarray(x_ref)
    dtype = x_ref.dtype
    n = x_ref.shape[0] - 1
    flags = jnp.asarray(contact_flags, dtype)
    if u_ref is None:
        u_ref = force_reference(flags, model.mass, model.gravity)
    if contact_normals is None:
        contact_normals = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], dtype), (n, NUM_FEET, 3))
    return StageData(
        x_ref=x_ref,
        u_ref=jnp.asarray(u_ref, dtype),
        foot_positions=jnp.asarray(foot_positions, dtype),
        contact_flags=flags,
        contact_normals=jnp.asarray(contact_normals, dtype),
        friction_coefficient=jnp.broadcast_to(jnp.asarray(friction_coefficient, dtype), (n, 4)),
        force_min=jnp.broadcast_to(jnp.asarray(force_min, dtype), (n, 4)),
        force_max=jnp.broadcast_to(jnp.asarray(force_max, dtype), (n, 4)),
        hip_to_foot_ref=jnp.broadcast_to(jnp.asarray(hip_to_foot_ref, dtype), (n, NUM_FEET, 3)),
    )


def hip_to_foot(x: Array, foot_positions: Array, hip_offsets: Array) -> Array:
    """C p_hf,i = R(Phi)^T (p_f,i - p_c) - C p_ch,i for the four legs  (4, 3)."""
    return (foot_positions - x[0:3]) @ rotation_matrix(x[6:9]) - hip_offsets


def _mobility_residual(x: Array, model: ModelData, stage: StageData) -> Array:
    """C p_hf,i - C p_hf,i^ref of (2c), flattened (12,)."""
    return (hip_to_foot(x, stage.foot_positions, model.hip_offsets)
            - stage.hip_to_foot_ref).reshape(-1)


def _contact_forces(frames: Array, u: Array) -> Array:
    """K_i^T f_i of (2d) per foot (4, 3), frames K_i (4, 3, 3)."""
    return jnp.einsum("fji,fj->fi", frames, u.reshape(NUM_FEET, 3))


def stage_residual_parts(x: Array, u: Array, model: ModelData,
                         stage: StageData) -> tuple[Array, Array]:
    """The stage residual split by what it depends on: (r_x (24,), r_u (24,)) with r_x the
    state tracking and the mobility (2c) (functions of x only) and r_u the force tracking and
    the robustness (2d) (functions of u only).  The cost (2) is separable in x and u, so its
    Gauss-Newton Hessian has no cross term (S = 0)."""
    forces_contact = _contact_forces(contact_frame(stage.contact_normals), u)
    return (jnp.concatenate([x - stage.x_ref, _mobility_residual(x, model, stage)]),
            jnp.concatenate([u - stage.u_ref, forces_contact.reshape(-1)]))


def stage_residual_weight_parts(weights: Weights, stage: StageData) -> tuple[Array, Array]:
    """Weights (24,), (24,) matching ``stage_residual_parts``; delta_i gates the mobility of
    leg i (2c)."""
    leg_gate = jnp.repeat(stage.contact_flags, 3)
    force = weights.force + (1.0 - leg_gate) * SWING_FORCE_WEIGHT
    return (jnp.concatenate([weights.state, weights.mobility * leg_gate]),
            jnp.concatenate([force, weights.rho * weights.robustness]))


def stage_gauss_newton(x: Array, u: Array, model: ModelData, weights: Weights,
                       stage: StageData) -> tuple[Array, Array, Array, Array]:
    """Gauss-Newton blocks of the stage cost sum_j w_j r_j^2: (Q (12, 12), R (12, 12),
    q (12,), r (12,)) = (2 J_x^T W J_x, 2 J_u^T W J_u, 2 J_x^T W r, 2 J_u^T W r), S = 0.

    The products use the residual's structure instead of forming J and J^T W J in full: the
    tracking residuals x - x_ref and u - u_ref have identity Jacobians (their terms are
    diagonal), the robustness residual K_i^T f_i is linear with Jacobian K_i^T per foot (its
    terms are the 3 x 3 blocks K_i diag(w_i) K_i^T), and only the mobility residual (2c) is
    differentiated, by ``jax.jacfwd``.  The same values as the full products (tests), with a
    12-row instead of a 24-row Gram matrix for Q and none for R.
    """
    w_x, w_u = stage_residual_weight_parts(weights, stage)
    w_track, w_mob = w_x[:NX], w_x[NX:]
    w_force, w_rob = w_u[:NU], w_u[NU:].reshape(NUM_FEET, 3)

    def mobility(x_):
        r_ = _mobility_residual(x_, model, stage)
        return r_, r_

    j_mob, r_mob = jax.jacfwd(mobility, has_aux=True)(x)
    q_mat = 2.0 * (jnp.diag(w_track) + j_mob.T @ (w_mob[:, None] * j_mob))
    q_vec = 2.0 * (w_track * (x - stage.x_ref) + j_mob.T @ (w_mob * r_mob))
    frames = contact_frame(stage.contact_normals)  # (4, 3, 3): K_i
    forces_contact = _contact_forces(frames, u)
    blocks = jnp.einsum("fai,fi,fbi->fab", frames, w_rob, frames)  # K_i diag(w_i) K_i^T
    eye = jnp.eye(NUM_FEET, dtype=x.dtype)
    block_diagonal = (eye[:, None, :, None] * blocks[:, :, None, :]).reshape(NU, NU)
    r_mat = 2.0 * (jnp.diag(w_force) + block_diagonal)
    r_vec = 2.0 * (w_force * (u - stage.u_ref)
                   + jnp.einsum("fai,fi->fa", frames, w_rob * forces_contact).reshape(-1))
    return q_mat, r_mat, q_vec, r_vec


def stage_residual(x: Array, u: Array, model: ModelData, stage: StageData) -> Array:
    """Stacked residual (48,) of one stage (a slice of ``stage_slices``): tracking x, tracking u,
    mobility, robustness."""
    r_x, r_u = stage_residual_parts(x, u, model, stage)
    return jnp.concatenate([r_x[:NX], r_u[:NU], r_x[NX:], r_u[NU:]])


def stage_residual_weights(weights: Weights, stage: StageData) -> Array:
    """Weights (48,) matching ``stage_residual``; delta_i gates the mobility of leg i (2c)."""
    w_x, w_u = stage_residual_weight_parts(weights, stage)
    return jnp.concatenate([w_x[:NX], w_u[:NU], w_x[NX:], w_u[NU:]])


def constraint_matrices(stage: StageData) -> tuple[Array, Array]:
    """(G, h) of one stage with G u + h >= 0: G (24, 12) block diagonal per foot, h (24,)."""
    dtype = stage.friction_coefficient.dtype
    frames = contact_frame(stage.contact_normals)  # (4, 3, 3), columns t1, t2, n
    mu = stage.friction_coefficient[:, None, None]
    delta = stage.contact_flags[:, None, None]
    stance_rows = jnp.asarray(_STANCE_F, dtype) + mu * jnp.asarray(_STANCE_MU, dtype)[:, None] * (
        jnp.asarray([0.0, 0.0, 1.0], dtype)
    )
    rows_k = delta * stance_rows + (1.0 - delta) * jnp.asarray(_SWING_F, dtype)  # (4, 6, 3)
    # Rows act on f_K = K^T f, so on the world force they are rows_k @ K^T.
    blocks = jnp.einsum("fri,fji->frj", rows_k, frames)
    g_mat = jax.scipy.linalg.block_diag(*[blocks[i] for i in range(NUM_FEET)])
    zero = jnp.zeros_like(stage.force_min)
    fmin, fmax = stage.force_min, stage.force_max
    h_stance = jnp.stack([zero, zero, zero, zero, -fmin, fmax], axis=-1)
    h_swing = jnp.broadcast_to(fmax[:, None], (NUM_FEET, 6))
    h = stage.contact_flags[:, None] * h_stance + (1.0 - stage.contact_flags[:, None]) * h_swing
    return g_mat, h.reshape(-1)


def _discrete(method, x, u, model: ModelData, stage: StageData, integrator, newton_iterations):
    args = (stage.foot_positions, stage.contact_flags, model.stage_params())
    return method(srbd_dynamics, x, u, args, model.dt, integrator, newton_iterations)


def step(
    x: Array,
    u: Array,
    model: ModelData,
    stage: StageData,
    integrator: Integrator = Integrator.IMPLICIT_MIDPOINT,
    newton_iterations: int = 4,
) -> Array:
    """x_{k+1} = f(x_k, u_k, a_k), eq. (6), with the stage's model data and parameters a_k."""
    return _discrete(discretize, x, u, model, stage, integrator, newton_iterations)


def step_jacobians(x: Array, u: Array, model: ModelData, stage: StageData,
                   integrator: Integrator = Integrator.IMPLICIT_MIDPOINT,
                   newton_iterations: int = 4) -> tuple[Array, Array, Array]:
    """(x_{k+1}, A_k, B_k): ``step`` and its Jacobians wrt x_k and u_k."""
    return _discrete(discretize_with_jacobians, x, u, model, stage, integrator,
                     newton_iterations)


def stage_slices(ocp: OCPData) -> tuple[ModelData, Weights, StageData]:
    """(model, weights, stage) with every leaf's leading axis N (the terminal rows of x_ref and
    Q dropped), ready for ``jax.vmap`` / ``lax.scan`` over the stages."""
    w, s = ocp.weights, ocp.stage
    return ocp.model, w._replace(state=w.state[:-1]), s._replace(x_ref=s.x_ref[:-1])


def objective(ocp: OCPData, traj: Trajectory) -> Array:
    """The NLP objective (1a): sum_k l(x_k, u_k, a_k) + l_T(x_N)."""
    model, weights, stage = stage_slices(ocp)

    def stage_cost(x, u, m, w, s):
        return jnp.sum(stage_residual_weights(w, s) * stage_residual(x, u, m, s) ** 2)

    costs = jax.vmap(stage_cost)(traj.xs[:-1], traj.us, model, weights, stage)
    terminal = jnp.sum(ocp.weights.state[-1] * (traj.xs[-1] - ocp.stage.x_ref[-1]) ** 2)
    return jnp.sum(costs) + terminal


def rollout(
    ocp: OCPData,
    x0: Array,
    us: Array,
    integrator: Integrator = Integrator.IMPLICIT_MIDPOINT,
    newton_iterations: int = 4,
) -> Array:
    """States (N + 1, 12) from x0 under the inputs us (N, 12) with the OCP's discrete model."""

    def body(x, inputs):
        u, m, s = inputs
        x_next = step(x, u, m, s, integrator, newton_iterations)
        return x_next, x_next

    model, _, stage = stage_slices(ocp)
    _, xs = jax.lax.scan(body, x0, (us, model, stage))
    return jnp.concatenate([x0[None], xs])


def constraint_values(ocp: OCPData, us: Array) -> Array:
    """G_k u_k + h_k for every stage (N, 24); feasible iff all >= 0."""

    def one(u, s):
        g_mat, h = constraint_matrices(s)
        return g_mat @ u + h

    return jax.vmap(one)(us, stage_slices(ocp)[2])


def make_ocp(
    stage: StageData,
    *,
    model: ModelData | None = None,
    weights: Weights | None = None,
) -> OCPData:
    """Assemble (and validate, outside jit) the OCP data; defaults are Tables 1-2 and HyQ."""
    n = jnp.shape(stage.u_ref)[0]
    dtype = jnp.asarray(stage.x_ref).dtype
    if model is None:
        model = make_model_data(hyq_params(dtype), n)
    if weights is None:
        weights = default_weights(n, dtype)
    ocp = OCPData(model=model, weights=weights, stage=stage)
    from nmpc_jax.validation import validate_ocp

    validate_ocp(ocp)
    return ocp


__all__ = [
    "NX",
    "constraint_matrices",
    "constraint_values",
    "default_weights",
    "force_reference",
    "hip_to_foot",
    "make_model_data",
    "make_ocp",
    "make_stage_data",
    "objective",
    "rollout",
    "stage_gauss_newton",
    "stage_residual",
    "stage_residual_parts",
    "stage_residual_weight_parts",
    "stage_residual_weights",
    "stage_slices",
    "step",
]
