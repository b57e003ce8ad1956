"""Mobility factor (8) of section IV-A and the hip-to-foot vector that maximises it.

    m_f = beta V / V_bar - gamma E / E_bar,     beta = 1, gamma = 4,

with V the volume and E the eccentricity of the manipulability ellipsoid v^T (J J^T)^-1 v = 1 of
the foot Jacobian J (``nmpc_jax.kinematics``), normalised by their ranges over the leg workspace.
The paper's text leaves several choices open; each is a field of ``MobilityReading`` (static):

volume
  ``"eigenvalue_product"``  V = prod eig((J J^T)^-1) = 1 / det(J J^T)   (the text, literally)
  ``"ellipsoid_volume"``    V = prod sqrt(eig(J J^T)) = |det J|, the ellipsoid's volume up to
                            4 pi / 3 (Yoshikawa's manipulability)
eccentricity
  ``"eigenvalue_ratio"``    E = max / min eigenvalue of (J J^T)^-1 = cond(J)^2   (the text)
  ``"axis_ratio"``          E = longest / shortest semi-axis of the ellipsoid = cond(J)
normalization  (V_bar, E_bar from the minimum and maximum over the workspace samples)
  ``"range"``               V / (V_max - V_min)        (the text: "normalized by their ranges")
  ``"max"``                 V / V_max
  ``"minmax"``              (V - V_min) / (V_max - V_min)
hip  (origin of the hip-to-foot vector, CoM-frame axes)
  ``"haa"``                 the HAA joint, the hip of the OCP's mobility cost (2c) (robot.py)
  ``"hfe"``                 the HFE joint, 0.08 m further along the hip link
workspace  (where V_min, V_max, E_min, E_max are taken, and which feet count as reachable)
  ``"joint_limits"``        every configuration inside the URDF joint limits (a uniform grid of
                            the joint box); it contains singular configurations (the foot folded
                            up onto the HAA axis), where V and E of some readings blow up
  ``"joint_circle"``        any joint angles of the "X" knee branch (HAA in [-pi/2, pi/2],
                            HFE in [-pi, pi], |KFE| in (0, pi)), no limits; the extremes sit at
                            singular configurations and grow with the grid density
  ``"search_box"``          the hip-to-foot vectors of the search grid (``DEFAULT_BOUNDS``, the
                            region from 0.1 m below the hip down to full reach) that the leg
                            reaches within its joint limits

Every normalisation is scale invariant, so the 4 pi / 3 of the volume does not matter.  Values of
V and E at points between the workspace samples may fall slightly outside the sampled extremes.

The default reading, ``MobilityReading()``, follows these rules: V is the volume of the ellipsoid
the paper names (the literal eigenvalue product is 1 / volume^2, largest at singular
configurations, the opposite of mobility); E and the normalisation are taken literally; the hip
is the HAA joint, the origin of C p_hf in the cost (2c); and the workspace must give finite
ranges that do not depend on the sampling, which rules out the joint-space workspaces (they
contain singular configurations, where E is unbounded).  That gives
(ellipsoid_volume, eigenvalue_ratio, range, haa, search_box).

m_f depends on a hip-to-foot vector only through x and sqrt(y^2 + z^2) (see
``maximize_mobility``), so maximisers are arcs about the HAA axis; they are reported in the plane
y = 0.  ``sims/mobility_fig5.py`` evaluates every reading against the paper's (0, 0, -0.55) m,
m_f = 0.41, and plots Fig. 5.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from nmpc_jax import kinematics
from nmpc_jax.types import Array

VOLUMES = ("eigenvalue_product", "ellipsoid_volume")
ECCENTRICITIES = ("eigenvalue_ratio", "axis_ratio")
NORMALIZATIONS = ("range", "max", "minmax")
HIPS = ("haa", "hfe")
WORKSPACES = ("joint_limits", "joint_circle", "search_box")
# Section IV-A.
DEFAULT_BETA = 1.0
DEFAULT_GAMMA = 4.0
# The paper's maximiser (Table 1, Fig. 5), the default p_hf^ref of the OCP.
PAPER_HIP_TO_FOOT = (0.0, 0.0, -0.55)
PAPER_MOBILITY_FACTOR = 0.41
# Search box for hip-to-foot vectors [m], containing the HyQ leg workspace below the hip.
DEFAULT_BOUNDS = ((-0.5, 0.5), (-0.5, 0.5), (-0.8, -0.1))
# Leg index of the right-front leg, the leg of Fig. 4 and 5.
RF = 1


class MobilityReading(NamedTuple):
    """One reading of the definitions of V, E and their normalisation (module docstring)."""

    volume: str = "ellipsoid_volume"
    eccentricity: str = "eigenvalue_ratio"
    normalization: str = "range"
    hip: str = "haa"
    workspace: str = "search_box"


# The text taken literally throughout, for comparison with the default.
LITERAL_READING = MobilityReading(
    "eigenvalue_product", "eigenvalue_ratio", "range", "haa", "joint_limits"
)


class MobilityRanges(NamedTuple):
    """Extremes of V and E over the workspace samples, each ()."""

    volume_min: Array
    volume_max: Array
    eccentricity_min: Array
    eccentricity_max: Array


class MobilityMaximum(NamedTuple):
    """hip_to_foot (3,) maximiser; value () its m_f; volume, eccentricity () normalised terms."""

    hip_to_foot: Array
    value: Array
    volume: Array
    eccentricity: Array


def validate_reading(reading: MobilityReading) -> None:
    """Raise ValueError unless every field of the reading is one of the listed options."""
    if not isinstance(reading, MobilityReading):
        raise ValueError(f"expected a MobilityReading, got {type(reading).__name__}.")
    for name, allowed in (("volume", VOLUMES), ("eccentricity", ECCENTRICITIES),
                          ("normalization", NORMALIZATIONS), ("hip", HIPS),
                          ("workspace", WORKSPACES)):
        if getattr(reading, name) not in allowed:
            raise ValueError(
                f"reading.{name} must be one of {allowed}, got {getattr(reading, name)!r}."
            )


def manipulability(joint_angles: Array, leg, reading: MobilityReading) -> tuple[Array, Array]:
    """Unnormalised (V, E) of the reading at joint angles (..., 3) -> ((...), (...))."""
    validate_reading(reading)
    jac = kinematics.foot_jacobian(joint_angles, leg)
    # Eigenvalues of J J^T are the squared semi-axes of the ellipsoid; those of (J J^T)^-1 are
    # their inverses.
    sq_axes = jnp.linalg.eigvalsh(jac @ jnp.swapaxes(jac, -1, -2))
    sq_axes = jnp.maximum(sq_axes, jnp.finfo(sq_axes.dtype).tiny)
    if reading.volume == "eigenvalue_product":
        volume = jnp.prod(1.0 / sq_axes, axis=-1)
    else:
        volume = jnp.sqrt(jnp.prod(sq_axes, axis=-1))
    ratio = sq_axes[..., -1] / sq_axes[..., 0]
    eccentricity = ratio if reading.eccentricity == "eigenvalue_ratio" else jnp.sqrt(ratio)
    return volume, eccentricity


def workspace_joint_grid(leg: int, workspace: str, samples_per_joint: int = 21) -> Array:
    """Uniform grid of joint angles of a joint-space workspace  (samples_per_joint^3, 3)."""
    n = samples_per_joint
    if workspace == "joint_limits":
        lower, upper = kinematics.JOINT_LOWER[leg], kinematics.JOINT_UPPER[leg]
        axes = [np.linspace(lower[j], upper[j], n) for j in range(3)]
    elif workspace == "joint_circle":
        knee = kinematics.KNEE_SIGN[leg] * (np.arange(n) + 0.5) * math.pi / n
        axes = [np.linspace(-math.pi / 2, math.pi / 2, n), np.linspace(-math.pi, math.pi, n), knee]
    else:
        raise ValueError(f"{workspace!r} is not a joint-space workspace.")
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return jnp.asarray(grid)


def mobility_ranges(
    leg: int,
    reading: MobilityReading,
    *,
    samples_per_joint: int = 21,
    bounds=None,
    resolution: float = 0.02,
) -> MobilityRanges:
    """Minimum and maximum of V and E over the reading's workspace: ``workspace_joint_grid``
    (joint-space workspaces) or the reachable points of the grid of ``bounds`` (default
    ``DEFAULT_BOUNDS``) at ``resolution`` (``"search_box"``)."""
    validate_reading(reading)
    if reading.workspace == "search_box":
        points = _box_grid(DEFAULT_BOUNDS if bounds is None else bounds, resolution)
        foot = foot_from_haa(points, leg, reading.hip)
        q = kinematics.inverse_kinematics(foot, leg)
        inside = _reachable(q, foot, leg, reading)
    else:
        q = workspace_joint_grid(leg, reading.workspace, samples_per_joint)
        inside = jnp.ones(q.shape[0], bool)
    volume, eccentricity = manipulability(q, leg, reading)
    big = jnp.asarray(jnp.inf, volume.dtype)
    return MobilityRanges(
        jnp.min(jnp.where(inside, volume, big)), jnp.max(jnp.where(inside, volume, -big)),
        jnp.min(jnp.where(inside, eccentricity, big)),
        jnp.max(jnp.where(inside, eccentricity, -big)),
    )


def _reachable(q: Array, foot: Array, leg, reading: MobilityReading) -> Array:
    reached = jnp.linalg.norm(kinematics.forward_kinematics(q, leg) - foot, axis=-1) < 1e-6
    if reading.workspace == "joint_circle":
        return reached
    return reached & kinematics.within_limits(q, leg)


def _normalize(value: Array, low: Array, high: Array, mode: str) -> Array:
    if mode == "range":
        return value / (high - low)
    if mode == "max":
        return value / high
    return (value - low) / (high - low)


def foot_from_haa(hip_to_foot: Array, leg, hip: str) -> Array:
    """Foot relative to the HAA joint for a hip-to-foot vector from the chosen hip  (..., 3).

    For the HFE hip the HAA angle follows from the vector itself: the HFE -> foot vector lies in
    the leg plane, whose rotation about x is atan2(p_y, -p_z).
    """
    p = jnp.asarray(hip_to_foot)
    if hip == "haa":
        return p
    theta = jnp.arctan2(p[..., 1], -p[..., 2])
    return p + kinematics.hfe_position(jnp.asarray(kinematics.HAA_SIGN)[leg] * theta, leg)


def mobility_factor(
    hip_to_foot: Array,
    leg,
    ranges: MobilityRanges,
    reading: MobilityReading,
    *,
    beta=DEFAULT_BETA,
    gamma=DEFAULT_GAMMA,
) -> tuple[Array, Array, Array, Array]:
    """m_f of eq. (8) at hip-to-foot vectors (..., 3) (CoM-frame axes, from ``reading.hip``).

    returns (m_f, V / V_bar, E / E_bar, reachable), each (...); m_f = -inf where the foot is out
    of reach or (except for the ``"joint_circle"`` workspace) needs joints outside their limits.
    """
    validate_reading(reading)
    if np.shape(hip_to_foot)[-1:] != (3,):
        raise ValueError(f"hip_to_foot must have shape (..., 3), got {np.shape(hip_to_foot)}.")
    foot = foot_from_haa(hip_to_foot, leg, reading.hip)
    q = kinematics.inverse_kinematics(foot, leg)
    reachable = _reachable(q, foot, leg, reading)
    volume, eccentricity = manipulability(q, leg, reading)
    v = _normalize(volume, ranges.volume_min, ranges.volume_max, reading.normalization)
    e = _normalize(eccentricity, ranges.eccentricity_min, ranges.eccentricity_max,
                   reading.normalization)
    m_f = jnp.where(reachable, beta * v - gamma * e, -jnp.inf)
    return m_f, v, e, reachable


def _box_grid(bounds, resolution) -> Array:
    axes = [np.linspace(lo, hi, int(round((hi - lo) / resolution)) + 1) for lo, hi in bounds]
    return jnp.asarray(np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3))


def maximize_mobility(
    leg: int = RF,
    reading: MobilityReading = MobilityReading(),
    ranges: MobilityRanges | None = None,
    *,
    bounds=DEFAULT_BOUNDS,
    resolution: float = 0.01,
    refinements: int = 2,
    beta=DEFAULT_BETA,
    gamma=DEFAULT_GAMMA,
) -> MobilityMaximum:
    """Hip-to-foot vector maximising m_f.

    m_f depends on a hip-to-foot vector only through x and its distance sqrt(y^2 + z^2) from the
    HAA axis: rotating the leg plane about that axis (the HAA joint) rotates J without changing
    its singular values.  The maximisers therefore form arcs about the HAA axis (cut by the HAA
    limits, which contain the vertical plane y = 0); the search runs in that sagittal plane:
    a grid over the x and z ``bounds`` at ``resolution`` [m], then ``refinements`` times a grid 5x
    finer over +-1 previous step around the best point (clipped to the bounds).  Grids are static
    (Python numbers); the ranges default to ``mobility_ranges`` of the reading (for
    ``"search_box"`` over ``bounds``).
    """
    validate_reading(reading)
    if ranges is None:
        ranges = mobility_ranges(leg, reading, bounds=bounds)
    plane = [bounds[0], (0.0, 0.0), bounds[2]]
    step = resolution

    def best_of(points):
        m_f, _, _, _ = mobility_factor(points, leg, ranges, reading, beta=beta, gamma=gamma)
        return points[jnp.argmax(m_f)]

    best = best_of(_box_grid(plane, step))
    for _ in range(refinements):
        step = step / 5.0
        centre = np.asarray(best)
        window = [
            (max(lo, c - 5 * step), min(hi, c + 5 * step))
            for (lo, hi), c in zip(plane, centre)
        ]
        best = best_of(_box_grid(window, step))
    m_f, v, e, _ = mobility_factor(best, leg, ranges, reading, beta=beta, gamma=gamma)
    return MobilityMaximum(best, m_f, v, e)


__all__ = [
    "DEFAULT_BETA",
    "DEFAULT_BOUNDS",
    "DEFAULT_GAMMA",
    "ECCENTRICITIES",
    "HIPS",
    "LITERAL_READING",
    "MobilityMaximum",
    "MobilityRanges",
    "MobilityReading",
    "NORMALIZATIONS",
    "PAPER_HIP_TO_FOOT",
    "PAPER_MOBILITY_FACTOR",
    "VOLUMES",
    "WORKSPACES",
    "foot_from_haa",
    "manipulability",
    "maximize_mobility",
    "mobility_factor",
    "mobility_ranges",
    "validate_reading",
    "workspace_joint_grid",
]
