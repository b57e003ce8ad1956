"""Pytrees shared across the pipeline.

Every float is a traced ``jax.Array`` (so weights, references and model data can change without
retracing and can be differentiated); shapes are listed in a column.  Time-major: stage arrays
have a leading axis ``N`` (stages ``0..N-1``), state trajectories ``N + 1``.  A batch of robots adds
one more leading axis by ``jax.vmap`` at the call site.

State  x (12) = (p_c world, v_c world, Phi = (roll, pitch, yaw) ZYX, omega in the CoM frame C).
Input  u (12) = (f_LF, f_RF, f_LH, f_RH), ground-reaction forces in the world frame.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array

NX = 12
NU = 12
NUM_FEET = 4
# Rows of the per-foot constraint block (friction pyramid (7a)-(7b) and normal bounds (7c)).
ROWS_PER_FOOT = 6
NC = NUM_FEET * ROWS_PER_FOOT


class RobotParams(NamedTuple):
    """Physical parameters of the single rigid body.

    mass:        total mass                                                     ()
    inertia:     inertia about the CoM, CoM frame                               (3, 3)
    hip_offsets: hip (HAA) positions from the CoM, CoM frame, LF, RF, LH, RH   (4, 3)
    gravity:     gravitational acceleration, world frame                        (3,)
    """

    mass: Array
    inertia: Array
    hip_offsets: Array
    gravity: Array


class ModelData(NamedTuple):
    """Per-stage model data of the SRBD prediction model (eq. 3-6).

    mass:        (N,)
    inertia:     (N, 3, 3)   CoM frame
    hip_offsets: (N, 4, 3)   CoM frame
    gravity:     (N, 3)      world frame
    dt:          (N,)        sampling time T_s of each control interval
    """

    mass: Array
    inertia: Array
    hip_offsets: Array
    gravity: Array
    dt: Array

    def stage_params(self) -> RobotParams:
        """The RobotParams of one stage (call on a slice with no leading axis)."""
        return RobotParams(self.mass, self.inertia, self.hip_offsets, self.gravity)


class Weights(NamedTuple):
    """Diagonals of the cost weights (2b)-(2d), per stage (Table 2).

    state:      Q_k diagonal, k = 0..N (the last row is the terminal Q_N)   (N + 1, 12)
    force:      R diagonal                                                   (N, 12)
    mobility:   M diagonal, (x, y, z) per leg                                (N, 12)
    robustness: P diagonal, (x, y, z) of each force in its contact frame K   (N, 12)
    rho:        regularisation factor of the force-robustness cost (2d)     (N,)
    """

    state: Array
    force: Array
    mobility: Array
    robustness: Array
    rho: Array


class StageData(NamedTuple):
    """What the reference generator supplies for one horizon (paper section V).

    x_ref:                (N + 1, 12)  state reference
    u_ref:                (N, 12)      force reference (m g / n_stance on f_z of stance feet)
    foot_positions:       (N, 4, 3)    p_f, world frame (model parameter a)
    contact_flags:        (N, 4)       delta in {0, 1} (model parameter a)
    contact_normals:      (N, 4, 3)    terrain normal at each foothold, world frame (unit)
    friction_coefficient: (N, 4)       mu
    force_min:            (N, 4)       lower bound of the normal force (contact frame)
    force_max:            (N, 4)       upper bound of the normal force (contact frame)
    hip_to_foot_ref:      (N, 4, 3)    C p_hf^ref of the mobility cost (2c), CoM frame
    """

    x_ref: Array
    u_ref: Array
    foot_positions: Array
    contact_flags: Array
    contact_normals: Array
    friction_coefficient: Array
    force_min: Array
    force_max: Array
    hip_to_foot_ref: Array


class OCPData(NamedTuple):
    """All traced data of the OCP (1)-(2), (7)."""

    model: ModelData
    weights: Weights
    stage: StageData

    @property
    def horizon(self) -> int:
        return self.stage.u_ref.shape[-2]


class Trajectory(NamedTuple):
    """xs: (N + 1, 12), us: (N, 12)."""

    xs: Array
    us: Array


class Status(enum.IntEnum):
    """Solver outcome; each member's ``message`` says what it means and what to try."""

    SUCCESS = 0
    MAX_ITERATIONS = 1
    NONFINITE = 2
    NOT_POSITIVE_DEFINITE = 3
    INFEASIBLE = 4

    @property
    def message(self) -> str:
        return _STATUS_MESSAGES[self]

    @staticmethod
    def where(pred: Array, a: Array, b: Array) -> Array:
        """Element-wise status selection that works under jit / vmap."""
        return jnp.where(pred, a, b)


_STATUS_MESSAGES = {
    Status.SUCCESS: "Converged to the requested tolerance.",
    Status.MAX_ITERATIONS: (
        "The iteration cap was reached before the tolerance; the last iterate is returned. "
        "Increase max_iterations or loosen the tolerance."
    ),
    Status.NONFINITE: (
        "The problem data or an iterate contained NaN or inf; the safe fallback is returned. "
        "Check the state estimate and the stage data."
    ),
    Status.NOT_POSITIVE_DEFINITE: (
        "A Riccati block was not positive definite (the cost Hessian is not convex on the "
        "dynamics); the safe fallback is returned. Check that the weights are non-negative "
        "and the force weights R positive."
    ),
    Status.INFEASIBLE: (
        "The inequality constraints appear infeasible (multipliers diverged or the primal "
        "residual stalled); the safe fallback is returned. Check the force bounds and mu."
    ),
}


class SolverStats(NamedTuple):
    """iterations, and the final residuals (max norms): primal (dynamics and inequalities), dual
    (stationarity) and complementarity (largest s * lambda)."""

    iterations: Array
    primal_residual: Array
    dual_residual: Array
    complementarity: Array
