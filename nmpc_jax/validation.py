"""Checks of user input at the API boundary: clear ``ValueError``s before anything is traced.

Shapes and dtypes are always checked; value ranges only on concrete arrays (inside a user's jit the
data is traced and the solver's status flags take over).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from nmpc_jax.types import NUM_FEET, NU, NX, ModelData, OCPData, StageData, Trajectory, Weights


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_shape(name: str, value, shape: tuple[int, ...]) -> None:
    actual = tuple(jnp.shape(value))
    if actual != shape:
        raise ValueError(f"{name} must have shape {shape}, got {actual}.")


def _check_float(name: str, value, dtype) -> None:
    dt = jnp.asarray(value).dtype if _is_concrete(value) else value.dtype
    if not jnp.issubdtype(dt, jnp.floating):
        raise ValueError(f"{name} must be a floating-point array, got dtype {dt}.")
    if dt != dtype:
        raise ValueError(
            f"{name} has dtype {dt} but the problem uses {dtype}; cast all data to one dtype "
            "(e.g. with jax.tree.map(lambda a: a.astype(dtype), data))."
        )


def _values(value):
    return np.asarray(value) if _is_concrete(value) else None


def validate_ocp(ocp: OCPData) -> None:
    """Raise ValueError if shapes, dtypes or values of the OCP data are unusable."""
    if not isinstance(ocp, OCPData):
        raise ValueError(f"expected OCPData, got {type(ocp).__name__}.")
    stage, model, weights = ocp.stage, ocp.model, ocp.weights
    if not isinstance(stage, StageData) or not isinstance(model, ModelData) or not isinstance(
        weights, Weights
    ):
        raise ValueError("OCPData must hold ModelData, Weights and StageData.")
    u_ref_shape = jnp.shape(stage.u_ref)
    if len(u_ref_shape) != 2:
        raise ValueError(
            f"stage.u_ref must have shape (N, 12) (no batch axis; vmap for batches), got "
            f"{u_ref_shape}."
        )
    n = u_ref_shape[0]
    if n < 1:
        raise ValueError(f"the horizon N must be at least 1, got N = {n}.")
    dtype = jnp.asarray(stage.x_ref).dtype if _is_concrete(stage.x_ref) else stage.x_ref.dtype
    expected = {
        "stage.x_ref": (stage.x_ref, (n + 1, NX)),
        "stage.u_ref": (stage.u_ref, (n, NU)),
        "stage.foot_positions": (stage.foot_positions, (n, NUM_FEET, 3)),
        "stage.contact_flags": (stage.contact_flags, (n, NUM_FEET)),
        "stage.contact_normals": (stage.contact_normals, (n, NUM_FEET, 3)),
        "stage.friction_coefficient": (stage.friction_coefficient, (n, NUM_FEET)),
        "stage.force_min": (stage.force_min, (n, NUM_FEET)),
        "stage.force_max": (stage.force_max, (n, NUM_FEET)),
        "stage.hip_to_foot_ref": (stage.hip_to_foot_ref, (n, NUM_FEET, 3)),
        "model.mass": (model.mass, (n,)),
        "model.inertia": (model.inertia, (n, 3, 3)),
        "model.hip_offsets": (model.hip_offsets, (n, NUM_FEET, 3)),
        "model.gravity": (model.gravity, (n, 3)),
        "model.dt": (model.dt, (n,)),
        "weights.state": (weights.state, (n + 1, NX)),
        "weights.force": (weights.force, (n, NU)),
        "weights.mobility": (weights.mobility, (n, 3 * NUM_FEET)),
        "weights.robustness": (weights.robustness, (n, 3 * NUM_FEET)),
        "weights.rho": (weights.rho, (n,)),
    }
    for name, (value, shape) in expected.items():
        _check_shape(name, value, shape)
        _check_float(name, value, dtype)

    def check(name, value, predicate, what):
        v = _values(value)
        if v is None:
            return
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} contains NaN or inf.")
        if not np.all(predicate(v)):
            raise ValueError(f"{name} must be {what}.")

    check("model.mass", model.mass, lambda v: v > 0, "positive (kg)")
    check("model.dt", model.dt, lambda v: v > 0, "positive (s)")
    check("stage.friction_coefficient", stage.friction_coefficient, lambda v: v > 0,
          "positive (mu <= 0 leaves no friction pyramid)")
    check("stage.contact_flags", stage.contact_flags, lambda v: (v == 0) | (v == 1),
          "0 (swing) or 1 (stance)")
    check("stage.force_min", stage.force_min, lambda v: v >= 0,
          "non-negative (contacts can only push)")
    fmin, fmax = _values(stage.force_min), _values(stage.force_max)
    if fmin is not None and fmax is not None and not np.all(fmax > fmin):
        raise ValueError("stage.force_max must be greater than stage.force_min for every foot.")
    check("stage.contact_normals", stage.contact_normals,
          lambda v: np.linalg.norm(v, axis=-1) > 1e-6, "non-zero vectors")
    inertia = _values(model.inertia)
    if inertia is not None:
        if not np.all(np.isfinite(inertia)):
            raise ValueError("model.inertia contains NaN or inf.")
        if not np.allclose(inertia, np.swapaxes(inertia, -1, -2), rtol=1e-6, atol=1e-9):
            raise ValueError("model.inertia must be symmetric.")
        if not np.all(np.linalg.eigvalsh(inertia) > 0):
            raise ValueError("model.inertia must be positive definite.")
    for name, value in (("weights.state", weights.state), ("weights.force", weights.force),
                        ("weights.mobility", weights.mobility),
                        ("weights.robustness", weights.robustness), ("weights.rho", weights.rho)):
        check(name, value, lambda v: v >= 0, "non-negative")
    check("weights.force", weights.force, lambda v: v > 0,
          "positive (R > 0 keeps every QP strictly convex in the forces)")
    for name in ("x_ref", "u_ref", "foot_positions", "hip_to_foot_ref"):
        check(f"stage.{name}", getattr(stage, name), lambda v: np.ones_like(v, bool), "finite")


def validate_state(x0, dtype, name: str = "x0") -> None:
    _check_shape(name, x0, (NX,))
    _check_float(name, x0, dtype)


def validate_trajectory(traj: Trajectory, n: int, dtype) -> None:
    if not isinstance(traj, Trajectory):
        raise ValueError(f"expected a Trajectory, got {type(traj).__name__}.")
    _check_shape("trajectory.xs", traj.xs, (n + 1, NX))
    _check_shape("trajectory.us", traj.us, (n, NU))
    _check_float("trajectory.xs", traj.xs, dtype)
    _check_float("trajectory.us", traj.us, dtype)
