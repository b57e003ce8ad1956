"""Test problems as nmpc_jax OCPData: flat trot, crawl (the paper's walk), turning, inclined planes.

Each builder returns a ``Problem(name, ocp, x0, guess)`` with the default weights (Table 2) and
HyQ model (Table 1), built with ``nmpc_jax.ocp.make_model_data / make_stage_data / make_ocp``.

Gait (eq. 11): stride phase s = (phase0 + t / T_c) mod 1; leg i swings for o_i <= s <= o_i + 1 - D_i
(mod 1) and stands otherwise.  Eq. (11) read literally (stance iff s < o_i or s > (o_i + 1 - D_i)
mod 1) is right only when o_i + 1 - D_i < 1; when the swing wraps past s = 1 the two conditions
must be joined by "and" instead (``contact_flag_eq11``).  phase0 is chosen so that no sample lies
on a phase boundary.

Footholds: every stance phase of leg i has one foothold, the reference hip position (x-y) at the
middle of that stance phase, on the leg's terrain plane; during a swing the foot position is the
next touchdown point (as the reference generator of section V does, eq. 12), so stance feet are
fixed and each swing moves the foothold by one stride.

Reference (section V): body-frame velocity command (v_x, v_y) and yaw rate w_z; yaw integrated,
x-y position integrated in closed form, z at the nominal height above the terrain (not tracked:
Q_pc = 0), roll = pitch = 0, C omega_ref = (0, 0, w_z).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from nmpc_jax.ocp import make_model_data, make_ocp, make_stage_data
from nmpc_jax.robot import hyq_params
from nmpc_jax.types import OCPData, Trajectory

NOMINAL_HEIGHT = 0.55  # = -C p_hf,z^ref (Table 1): base height above the feet of highest mobility
DT = 0.04


class Gait(NamedTuple):
    offsets: tuple[float, float, float, float]  # o_i, legs LF, RF, LH, RH
    duty: tuple[float, float, float, float]  # D_i
    cycle_time: float  # T_c [s]
    phase0: float  # stride phase at t = 0


# Diagonal pairs LF+RH and RF+LH; the LF/RH swing (0.8 -> 0.2) wraps past s = 1.
TROT = Gait((0.8, 0.3, 0.3, 0.8), (0.6,) * 4, 0.8, 0.025)
# The paper's walk (Fig. 6): o = (0.05, 0.3, 0.55, 0.8), D = 0.85; no swing wraps.
CRAWL = Gait((0.05, 0.3, 0.55, 0.8), (0.85,) * 4, 1.6, 0.0125)


class Command(NamedTuple):
    vx: float = 0.1  # body-frame forward velocity [m/s]
    vy: float = 0.0
    yaw_rate: float = 0.0  # [rad/s]


class Plane(NamedTuple):
    """z = z0 + a x + b y; normal (-a, -b, 1) / norm."""

    a: float = 0.0
    b: float = 0.0
    z0: float = 0.0

    def height(self, x, y):
        return self.z0 + self.a * x + self.b * y

    def normal(self):
        n = np.array([-self.a, -self.b, 1.0])
        return n / np.linalg.norm(n)


FLAT = (Plane(),) * 4


class Problem(NamedTuple):
    name: str
    ocp: OCPData
    x0: jnp.ndarray  # (12,)
    guess: Trajectory


def contact_flag_eq11(s: float, offset: float, duty: float) -> int:
    """delta_i of eq. (11), with the wrap-around case (o_i + 1 - D_i > 1) handled."""
    end = (offset + (1.0 - duty)) % 1.0
    if offset + (1.0 - duty) < 1.0:
        return int(s < offset or s > end)
    return int(end < s < offset)


def _stride(gait: Gait, t: np.ndarray) -> np.ndarray:
    """Unwrapped stride phase S(t) = phase0 + t / T_c."""
    return gait.phase0 + np.asarray(t) / gait.cycle_time


def contact_flags(gait: Gait, t: np.ndarray) -> np.ndarray:
    """(len(t), 4) contact flags: swing iff 0 <= frac(S - o_i) <= 1 - D_i."""
    S = _stride(gait, t)[:, None]
    o, D = np.asarray(gait.offsets), np.asarray(gait.duty)
    r = S - o
    return ((r - np.floor(r)) > 1.0 - D).astype(float)


def stance_mid_times(gait: Gait, t: np.ndarray) -> np.ndarray:
    """(len(t), 4): time of the middle of the current (stance) or next (swing) stance phase."""
    S = _stride(gait, t)[:, None]
    o, D = np.asarray(gait.offsets), np.asarray(gait.duty)
    s_mid = o + np.floor(S - o) + 1.0 - D / 2.0
    return (s_mid - gait.phase0) * gait.cycle_time


def _yaw(psi):
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def reference_pose(t: float, cmd: Command, yaw0: float = 0.0):
    """(p_xy (2,), yaw) of the reference at time t (closed-form integral of Rz(yaw) v_body)."""
    w = cmd.yaw_rate
    psi = yaw0 + w * t
    vb = np.array([cmd.vx, cmd.vy])
    if abs(w) < 1e-12:
        disp = _yaw(yaw0)[:2, :2] @ vb * t
    else:
        # int_0^t Rz(yaw0 + w tau) dtau = [[sin, cos], [-cos, sin]] differences / w
        s1, c1, s0, c0 = math.sin(psi), math.cos(psi), math.sin(yaw0), math.cos(yaw0)
        integral = np.array([[s1 - s0, c1 - c0], [-(c1 - c0), s1 - s0]]) / w
        disp = integral @ vb
    return disp, psi


def _hip_xy(t: float, cmd: Command, hip: np.ndarray) -> np.ndarray:
    p_xy, psi = reference_pose(t, cmd)
    return p_xy + (_yaw(psi) @ hip)[:2]


def reference_state(t: float, cmd: Command, planes, hips: np.ndarray) -> np.ndarray:
    """x_ref(t); its height is NOMINAL_HEIGHT above the mean terrain height under the hips."""
    p_xy, psi = reference_pose(t, cmd)
    ground = np.mean([pl.height(*_hip_xy(t, cmd, h)) for pl, h in zip(planes, hips)])
    v = _yaw(psi) @ np.array([cmd.vx, cmd.vy, 0.0])
    return np.concatenate(
        [[p_xy[0], p_xy[1], ground + NOMINAL_HEIGHT], v, [0.0, 0.0, psi], [0.0, 0.0, cmd.yaw_rate]]
    )


def build(
    name: str,
    gait: Gait,
    N: int,
    cmd: Command = Command(),
    planes=FLAT,
    x0_perturbation=None,
    dt: float = DT,
) -> Problem:
    hips = np.asarray(hyq_params().hip_offsets, float)  # (4, 3) CoM frame
    t = dt * np.arange(N + 1)
    x_ref = np.stack([reference_state(tk, cmd, planes, hips) for tk in t])
    flags = contact_flags(gait, t[:N])
    mids = stance_mid_times(gait, t[:N])
    feet = np.zeros((N, 4, 3))
    for k in range(N):
        for i in range(4):
            hip_xy = _hip_xy(mids[k, i], cmd, hips[i])
            feet[k, i] = [hip_xy[0], hip_xy[1], planes[i].height(*hip_xy)]
    normals = np.broadcast_to(np.stack([pl.normal() for pl in planes]), (N, 4, 3))
    model = make_model_data(horizon=N, dt=dt)
    stage = make_stage_data(
        jnp.asarray(x_ref), jnp.asarray(feet), jnp.asarray(flags), model=model,
        contact_normals=jnp.asarray(normals),
    )
    ocp = make_ocp(stage, model=model)
    x0 = x_ref[0].copy()
    if x0_perturbation is not None:
        x0 = x0 + np.asarray(x0_perturbation, float)
    guess_xs = x_ref.copy()
    guess_xs[0] = x0
    guess = Trajectory(jnp.asarray(guess_xs), jnp.asarray(stage.u_ref))
    return Problem(name, ocp, jnp.asarray(x0), guess)


def flat_trot(N: int = 20) -> Problem:
    return build("flat_trot", TROT, N)


def crawl(N: int = 25) -> Problem:
    return build("crawl", CRAWL, N)


# Velocity, orientation and angular-velocity errors of a few percent of their scale.
TURN_PERTURBATION = (0.0, 0.0, -0.02, 0.05, -0.03, 0.0, 0.04, -0.03, 0.06, 0.1, -0.1, 0.05)


def turning(N: int = 25) -> Problem:
    return build("turning", TROT, N, Command(vx=0.1, yaw_rate=0.3),
                 x0_perturbation=TURN_PERTURBATION)


# Left feet on a plane rising 20 deg outward (+y) and right feet on one rising 15 deg outward (-y),
# both rising 10 deg forward: a V-shaped chimney going uphill; tilts 22.3 and 17.9 deg.
INCLINED_PLANES = (
    Plane(math.tan(math.radians(10)), math.tan(math.radians(20)), -0.2 * math.tan(math.radians(20))),
    Plane(math.tan(math.radians(10)), -math.tan(math.radians(15)),
          -0.2 * math.tan(math.radians(15))),
    Plane(math.tan(math.radians(10)), math.tan(math.radians(20)), -0.2 * math.tan(math.radians(20))),
    Plane(math.tan(math.radians(10)), -math.tan(math.radians(15)),
          -0.2 * math.tan(math.radians(15))),
)


def inclined(N: int = 20) -> Problem:
    return build("inclined", CRAWL, N, planes=INCLINED_PLANES)


BUILDERS = {"flat_trot": flat_trot, "crawl": crawl, "turning": turning, "inclined": inclined}
