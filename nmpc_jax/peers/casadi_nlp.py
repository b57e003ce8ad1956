"""Independent CasADi/IPOPT model of the NLP (1) that nmpc_jax solves.

Built from the paper's equations (Rathod et al. 2021, sections III, IV-C, VIII-A, Appendix A), not
from nmpc_jax's model or cost code: only the data layout of ``nmpc_jax.types.OCPData`` is shared.
Every array of the OCP is read with ``np.asarray`` and cast to float64.

  dynamics (4):   p' = v,  v' = (1/m) sum_i delta_i f_i + g,  Phi' = E'(Phi)^-1 w  (25), (27),
                  w' = I^-1 (-w x I w + sum_i delta_i (R^T (p_f,i - p_c)) x (R^T f_i)),
                  R(Phi) = Rz(yaw) Ry(pitch) Rx(roll)  (ZYX, Appendix A)
  discretisation: implicit midpoint  x_{k+1} = x_k + dt g((x_k + x_{k+1}) / 2, u_k)  (VIII-A1),
                  imposed as an equality constraint; explicit Euler and RK4 for comparison
  cost (2):       sum_k ||x_k - x_ref||_Q^2 + ||u_k - u_ref||_R^2
                        + sum_i delta_i ||R^T (p_f,i - p_c) - p_hip,i - p_hf,i^ref||_M_i^2
                        + rho sum_i ||K_i^T f_i||_P_i^2
                  + ||x_N - x_ref,N||_Q_N^2
  constraints (7) in the contact frame K_i (columns t1, t2, n), f_K = K_i^T f_i, six rows per foot:
                  stance: mu fz - fx, mu fz + fx, mu fz - fy, mu fz + fy, fz - f_min, f_max - fz >= 0
                  swing:  f_max + fx, f_max - fx, f_max + fy, f_max - fy, f_max + fz, f_max - fz >= 0

The model functions take one stage's data either as numbers or as CasADi symbols
(``StageParams``, ``StageTerms``), so one symbolic NLP (``build_nlp``) with the problem data as
its parameter vector (``parameters``) serves every problem of a horizon: the closed-loop peers in
``nmpc_jax.peers.casadi_rti`` and the benchmarks build their CasADi functions once.

CasADi is an optional dependency (it is in the ``dev`` extra): ``import nmpc_jax`` never imports
this module.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np

try:
    import casadi as ca
except ImportError as err:  # pragma: no cover - exercised only without casadi
    raise ImportError(
        "nmpc_jax.peers needs CasADi: pip install casadi (it is part of the 'dev' extra)."
    ) from err

from nmpc_jax.ocp import SWING_FORCE_WEIGHT  # a weight of the OCP's definition, like its data

NX = 12
NU = 12
NUM_FEET = 4
ROWS_PER_FOOT = 6
NC_PER_STAGE = NUM_FEET * ROWS_PER_FOOT
INTEGRATORS = ("implicit_midpoint", "euler", "rk4")
_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


def _dm(a):
    """A CasADi matrix: symbols pass through, numbers become DM (float64)."""
    return a if isinstance(a, _CASADI_TYPES) else ca.DM(np.asarray(a, float))


def _is_numeric(a) -> bool:
    return not isinstance(a, (ca.SX, ca.MX))


def _scalar(a):
    return float(a) if _is_numeric(a) else a


# ----------------------------------------------------------------------------------------------
# Kinematics (Appendix A) and the contact frame (Fig. 3, section IV-C)
# ----------------------------------------------------------------------------------------------


def _rot_x(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))


def _rot_y(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))


def _rot_z(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


def rotation(euler):
    """R(Phi) = Rz(psi) Ry(theta) Rx(phi): CoM frame -> world (ZYX sequence, Phi = (roll, pitch,
    yaw))."""
    return ca.mtimes([_rot_z(euler[2]), _rot_y(euler[1]), _rot_x(euler[0])])


def conjugate_euler_rates(euler):
    """E'(Phi) of (25): C omega = E'(Phi) Phi_dot."""
    phi, theta = euler[0], euler[1]
    return ca.vertcat(
        ca.horzcat(1, 0, -ca.sin(theta)),
        ca.horzcat(0, ca.cos(phi), ca.cos(theta) * ca.sin(phi)),
        ca.horzcat(0, -ca.sin(phi), ca.cos(theta) * ca.cos(phi)),
    )


def contact_frames_np(normals: np.ndarray) -> np.ndarray:
    """K (..., 3, 3) with columns (t1, t2, n): n the unit normal, t1 world x projected on the
    tangent plane (world y if |n_x| > 0.9), t2 = n x t1.  normals: (..., 3)."""
    n = np.asarray(normals, float)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    a = np.where(np.abs(n[..., :1]) > 0.9, [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    t1 = a - np.sum(a * n, axis=-1, keepdims=True) * n
    t1 = t1 / np.linalg.norm(t1, axis=-1, keepdims=True)
    t2 = np.cross(n, t1)
    return np.stack([t1, t2, n], axis=-1)


def contact_frame_np(normal: np.ndarray) -> np.ndarray:
    """K (3, 3) of one normal (3,), see ``contact_frames_np``."""
    return contact_frames_np(np.asarray(normal, float)[None])[0]


# ----------------------------------------------------------------------------------------------
# SRBD dynamics (3)-(4) and discretisations
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StageParams:
    """Model parameters of one stage: float64 numbers, or CasADi symbols of the same shapes
    (then ``feet`` and ``flags`` are sequences of four (3, 1) / scalar symbols)."""

    mass: float
    inertia: np.ndarray  # (3, 3) CoM frame
    gravity: np.ndarray  # (3,) world
    feet: np.ndarray  # (4, 3) world
    flags: np.ndarray  # (4,)
    dt: float
    inertia_inverse: np.ndarray | None = None  # (3, 3); computed from ``inertia`` if None


def _inertia_inverse(p: StageParams):
    if p.inertia_inverse is not None:
        return _dm(p.inertia_inverse)
    if _is_numeric(p.inertia):
        return ca.DM(np.linalg.inv(np.asarray(p.inertia, float)))
    return ca.inv(p.inertia)


def srbd_rhs(x, u, p: StageParams):
    """x_dot = g(x, u, a) of eq. (4) as a CasADi expression (x, u: SX/MX/DM column vectors)."""
    pc, vc, euler, omega = x[0:3], x[3:6], x[6:9], x[9:12]
    rot = rotation(euler)
    inertia = _dm(p.inertia)
    force_sum = ca.DM.zeros(3, 1)
    torque = ca.DM.zeros(3, 1)
    for i in range(NUM_FEET):
        f_i = u[3 * i : 3 * i + 3]
        lever_body = ca.mtimes(rot.T, _dm(p.feet[i]) - pc)  # C p_cf,i
        force_body = ca.mtimes(rot.T, f_i)  # C f_i
        force_sum = force_sum + p.flags[i] * f_i
        torque = torque + p.flags[i] * ca.cross(lever_body, force_body)
    v_dot = force_sum / p.mass + _dm(p.gravity)  # (3a)
    euler_dot = ca.solve(conjugate_euler_rates(euler), omega)  # (27)
    gyro = ca.cross(omega, ca.mtimes(inertia, omega))
    omega_dot = ca.mtimes(_inertia_inverse(p), torque - gyro)  # (3b)
    return ca.vertcat(vc, v_dot, euler_dot, omega_dot)


def discrete_residual(x, u, x_next, p: StageParams, integrator: str):
    """Residual of x_{k+1} = f(x_k, u_k, a_k) (6); zero on a consistent stage."""
    dt = p.dt
    if integrator == "implicit_midpoint":
        return x_next - x - dt * srbd_rhs(0.5 * (x + x_next), u, p)
    if integrator == "euler":
        return x_next - (x + dt * srbd_rhs(x, u, p))
    if integrator == "rk4":
        k1 = srbd_rhs(x, u, p)
        k2 = srbd_rhs(x + 0.5 * dt * k1, u, p)
        k3 = srbd_rhs(x + 0.5 * dt * k2, u, p)
        k4 = srbd_rhs(x + dt * k3, u, p)
        return x_next - (x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))
    raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")


# ----------------------------------------------------------------------------------------------
# Cost (2) and constraints (7) of one stage
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StageTerms:
    """What the cost and constraints of one stage read: numbers, or CasADi symbols (then the
    per-foot fields are sequences of four symbols)."""

    x_ref: np.ndarray  # (12,)
    u_ref: np.ndarray  # (12,)
    Q: np.ndarray  # (12,)
    R: np.ndarray  # (12,)
    M: np.ndarray  # (12,) three per foot
    P: np.ndarray  # (12,) three per foot
    rho: float
    hip_offsets: np.ndarray  # (4, 3) CoM frame
    hf_ref: np.ndarray  # (4, 3)
    feet: np.ndarray  # (4, 3) world
    flags: np.ndarray  # (4,)
    frames: np.ndarray  # (4, 3, 3) contact frames K_i
    mu: np.ndarray  # (4,)
    fmin: np.ndarray  # (4,)
    fmax: np.ndarray  # (4,)


def stage_residuals(x, u, t: StageTerms):
    """(r, w) with l(x_k, u_k, a_k) = sum_j w_j r_j^2 of (2a)-(2d): tracking of x and u (2b),
    mobility (2c) on stance feet, force robustness (2d) in the contact frames."""
    rot = rotation(x[6:9])
    r = [x - _dm(t.x_ref), u - _dm(t.u_ref)]
    # Swing feet: R plus the swing-force weight (their optimum f = 0 is unchanged by it).
    swing = ca.vertcat(*[(1 - _scalar(t.flags[i])) * ca.DM.ones(3, 1) for i in range(NUM_FEET)])
    w = [_dm(t.Q), _dm(t.R) + SWING_FORCE_WEIGHT * swing]
    for i in range(NUM_FEET):
        hip_to_foot = ca.mtimes(rot.T, _dm(t.feet[i]) - x[0:3]) - _dm(t.hip_offsets[i])
        r.append(hip_to_foot - _dm(t.hf_ref[i]))
        w.append(_scalar(t.flags[i]) * _dm(t.M)[3 * i : 3 * i + 3])
    for i in range(NUM_FEET):
        r.append(ca.mtimes(_dm(t.frames[i]).T, u[3 * i : 3 * i + 3]))
        w.append(_scalar(t.rho) * _dm(t.P)[3 * i : 3 * i + 3])
    return ca.vertcat(*r), ca.vertcat(*w)


def stage_cost(x, u, t: StageTerms):
    """l(x_k, u_k, a_k) = l_t + l_m + l_r of (2a)-(2d)."""
    r, w = stage_residuals(x, u, t)
    return ca.sum1(w * r**2)


def terminal_cost(x, x_ref, q):
    return ca.sum1(_dm(q) * (x - _dm(x_ref)) ** 2)


def stage_constraints(u, t: StageTerms):
    """The 24 rows h_k(u) >= 0 of (7) in the contact frames, order as in the module docstring."""
    rows = []
    for i in range(NUM_FEET):
        fx, fy, fz = ca.vertsplit(ca.mtimes(_dm(t.frames[i]).T, u[3 * i : 3 * i + 3]))
        mu, fmin, fmax, flag = t.mu[i], t.fmin[i], t.fmax[i], t.flags[i]
        stance = ca.vertcat(mu * fz - fx, mu * fz + fx, mu * fz - fy, mu * fz + fy, fz - fmin,
                            fmax - fz)
        swing = ca.vertcat(fmax + fx, fmax - fx, fmax + fy, fmax - fy, fmax + fz, fmax - fz)
        if _is_numeric(flag):
            if flag not in (0, 1):
                raise ValueError(f"contact flag must be 0 or 1, got {flag}")
            rows.append(stance if flag == 1 else swing)
        else:
            rows.append(flag * stance + (1 - flag) * swing)
    return ca.vertcat(*rows)


# ----------------------------------------------------------------------------------------------
# The OCP in numbers, and as a parameter vector
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NumericOCP:
    """The OCPData's arrays as float64 numpy (shapes as in nmpc_jax.types)."""

    N: int
    mass: np.ndarray
    inertia: np.ndarray
    hip_offsets: np.ndarray
    gravity: np.ndarray
    dt: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    M: np.ndarray
    P: np.ndarray
    rho: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray
    feet: np.ndarray
    flags: np.ndarray
    normals: np.ndarray
    mu: np.ndarray
    fmin: np.ndarray
    fmax: np.ndarray
    hf_ref: np.ndarray

    def stage(self, k: int) -> StageParams:
        return StageParams(
            float(self.mass[k]), self.inertia[k], self.gravity[k], self.feet[k], self.flags[k],
            float(self.dt[k]),
        )

    def frames(self, k: int) -> np.ndarray:
        return contact_frames_np(self.normals[k])

    def terms(self, k: int) -> StageTerms:
        return StageTerms(
            x_ref=self.x_ref[k], u_ref=self.u_ref[k], Q=self.Q[k], R=self.R[k], M=self.M[k],
            P=self.P[k], rho=float(self.rho[k]), hip_offsets=self.hip_offsets[k],
            hf_ref=self.hf_ref[k], feet=self.feet[k], flags=self.flags[k],
            frames=self.frames(k), mu=self.mu[k], fmin=self.fmin[k], fmax=self.fmax[k],
        )


def numeric_ocp(ocp) -> NumericOCP:
    f = lambda a: np.asarray(a, dtype=np.float64)  # noqa: E731
    m, w, s = ocp.model, ocp.weights, ocp.stage
    return NumericOCP(
        N=int(np.shape(s.u_ref)[0]),
        mass=f(m.mass), inertia=f(m.inertia), hip_offsets=f(m.hip_offsets), gravity=f(m.gravity),
        dt=f(m.dt), Q=f(w.state), R=f(w.force), M=f(w.mobility), P=f(w.robustness), rho=f(w.rho),
        x_ref=f(s.x_ref), u_ref=f(s.u_ref), feet=f(s.foot_positions), flags=f(s.contact_flags),
        normals=f(s.contact_normals), mu=f(s.friction_coefficient), fmin=f(s.force_min),
        fmax=f(s.force_max), hf_ref=f(s.hip_to_foot_ref),
    )


# Per-stage parameter layout: name, shape.  3x3 matrices are stored column-major (CasADi's
# reshape), the rows of (4, 3) per-foot fields one after the other.
_STAGE_LAYOUT = (
    ("mass", ()), ("inertia", (3, 3)), ("inertia_inverse", (3, 3)), ("gravity", (3,)),
    ("dt", ()), ("feet", (4, 3)), ("flags", (4,)), ("x_ref", (12,)), ("u_ref", (12,)),
    ("Q", (12,)), ("R", (12,)), ("M", (12,)), ("P", (12,)), ("rho", ()),
    ("hip_offsets", (4, 3)), ("hf_ref", (4, 3)), ("frames", (4, 3, 3)), ("mu", (4,)),
    ("fmin", (4,)), ("fmax", (4,)),
)
STAGE_PARAMETERS = sum(int(np.prod(shape)) for _, shape in _STAGE_LAYOUT)
TERMINAL_PARAMETERS = 2 * NX  # x_ref,N and Q_N


def _stage_columns(d: NumericOCP) -> dict[str, np.ndarray]:
    """Every field of _STAGE_LAYOUT for all stages, (N, size) each."""
    N = d.N
    frames = contact_frames_np(d.normals)  # (N, 4, 3, 3)
    values = {
        "mass": d.mass, "inertia": d.inertia, "inertia_inverse": np.linalg.inv(d.inertia),
        "gravity": d.gravity, "dt": d.dt, "feet": d.feet, "flags": d.flags,
        "x_ref": d.x_ref[:N], "u_ref": d.u_ref, "Q": d.Q[:N], "R": d.R, "M": d.M, "P": d.P,
        "rho": d.rho, "hip_offsets": d.hip_offsets, "hf_ref": d.hf_ref, "frames": frames,
        "mu": d.mu, "fmin": d.fmin, "fmax": d.fmax,
    }
    out = {}
    for name, shape in _STAGE_LAYOUT:
        v = np.asarray(values[name], float).reshape((N,) + shape)
        if shape[-2:] == (3, 3):  # column-major per matrix
            v = np.swapaxes(v, -1, -2)
        out[name] = v.reshape(N, -1)
    return out


def stage_parameters(d: NumericOCP) -> np.ndarray:
    """The stage parameters (STAGE_PARAMETERS, N) of ``stage_symbols``, one column per stage."""
    cols = _stage_columns(d)
    return np.concatenate([cols[name] for name, _ in _STAGE_LAYOUT], axis=1).T


def terminal_parameters(d: NumericOCP) -> np.ndarray:
    return np.concatenate([d.x_ref[d.N], d.Q[d.N]])


def stage_symbols(p) -> tuple[StageParams, StageTerms]:
    """StageParams and StageTerms read from a (STAGE_PARAMETERS, 1) symbol ``p``."""
    fields, offset = {}, 0
    for name, shape in _STAGE_LAYOUT:
        size = int(np.prod(shape))
        v = p[offset : offset + size]
        offset += size
        if shape == ():
            fields[name] = v
        elif len(shape) == 1:
            fields[name] = v if name not in ("flags", "mu", "fmin", "fmax") else [
                v[i] for i in range(shape[0])]
        elif shape == (3, 3):
            fields[name] = ca.reshape(v, 3, 3)
        elif shape == (4, 3):
            fields[name] = [v[3 * i : 3 * i + 3] for i in range(4)]
        else:  # (4, 3, 3)
            fields[name] = [ca.reshape(v[9 * i : 9 * i + 9], 3, 3) for i in range(4)]
    params = StageParams(
        mass=fields["mass"], inertia=fields["inertia"], gravity=fields["gravity"],
        feet=fields["feet"], flags=fields["flags"], dt=fields["dt"],
        inertia_inverse=fields["inertia_inverse"],
    )
    terms = StageTerms(**{name: fields[name] for name in StageTerms.__dataclass_fields__})
    return params, terms


@dataclass
class SymbolicNLP:
    X: ca.SX  # (12, N + 1)
    U: ca.SX  # (12, N)
    w: ca.SX  # vec(X), vec(U)
    P: ca.SX  # (STAGE_PARAMETERS, N) stage parameters
    terminal: ca.SX  # (TERMINAL_PARAMETERS,)
    x0: ca.SX  # (12,) measured initial state
    p: ca.SX  # vec(P), terminal, x0: every parameter
    objective: ca.SX
    dynamics: ca.SX  # (12 N,) stage-major residuals
    inequalities: ca.SX  # (24 N,) stage-major, >= 0


@functools.lru_cache(maxsize=16)
def build_nlp(N: int, integrator: str = "implicit_midpoint") -> SymbolicNLP:
    """The NLP of horizon N with all problem data as parameters (``parameters``)."""
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    X = ca.SX.sym("x", NX, N + 1)
    U = ca.SX.sym("u", NU, N)
    P = ca.SX.sym("p", STAGE_PARAMETERS, N)
    terminal = ca.SX.sym("p_N", TERMINAL_PARAMETERS)
    x0 = ca.SX.sym("x0", NX)
    J = 0
    dyn, ineq = [], []
    for k in range(N):
        params, terms = stage_symbols(P[:, k])
        x, u = X[:, k], U[:, k]
        J += stage_cost(x, u, terms)
        dyn.append(discrete_residual(x, u, X[:, k + 1], params, integrator))
        ineq.append(stage_constraints(u, terms))
    J += terminal_cost(X[:, N], terminal[:NX], terminal[NX:])
    w = ca.vertcat(ca.vec(X), ca.vec(U))
    p = ca.vertcat(ca.vec(P), terminal, x0)
    return SymbolicNLP(X, U, w, P, terminal, x0, p, J, ca.vertcat(*dyn), ca.vertcat(*ineq))


def parameters(ocp, x0=None) -> np.ndarray:
    """The parameter vector ``SymbolicNLP.p`` of an OCPData (x0 defaults to zeros)."""
    d = ocp if isinstance(ocp, NumericOCP) else numeric_ocp(ocp)
    x0 = np.zeros(NX) if x0 is None else np.asarray(x0, float).reshape(NX)
    return np.concatenate([stage_parameters(d).T.reshape(-1), terminal_parameters(d), x0])


def pack(xs, us) -> np.ndarray:
    """w = (vec(X), vec(U)) of trajectories xs (N+1, 12), us (N, 12)."""
    return np.concatenate([np.asarray(xs, float).reshape(-1), np.asarray(us, float).reshape(-1)])


def unpack(w, N: int) -> tuple[np.ndarray, np.ndarray]:
    w = np.asarray(w, float).reshape(-1)
    return w[: NX * (N + 1)].reshape(N + 1, NX), w[NX * (N + 1) :].reshape(N, NU)


# ----------------------------------------------------------------------------------------------
# Numeric evaluators
# ----------------------------------------------------------------------------------------------


def objective_casadi(ocp, xs, us) -> float:
    """The NLP objective (1a) at (xs (N+1, 12), us (N, 12))."""
    d = numeric_ocp(ocp)
    nlp = build_nlp(d.N)
    fun = ca.Function("J", [nlp.w, nlp.p], [nlp.objective])
    return float(fun(pack(xs, us), parameters(d)))


def dynamics_residual_casadi(ocp, xs, us, integrator: str = "implicit_midpoint") -> np.ndarray:
    """Residuals (N, 12) of the discrete dynamics (6) at (xs, us)."""
    d = numeric_ocp(ocp)
    nlp = build_nlp(d.N, integrator)
    fun = ca.Function("c", [nlp.w, nlp.p], [nlp.dynamics])
    return np.asarray(fun(pack(xs, us), parameters(d))).reshape(d.N, NX)


def constraint_values_casadi(ocp, us) -> np.ndarray:
    """h_k(u_k) (N, 24) of (7), rows ordered per foot as in the module docstring."""
    d = numeric_ocp(ocp)
    u = ca.SX.sym("u", NU)
    out = []
    for k in range(d.N):
        fun = ca.Function("h", [u], [stage_constraints(u, d.terms(k))])
        out.append(np.asarray(fun(np.asarray(us[k], float))).reshape(-1))
    return np.stack(out)


def continuous_dynamics_casadi(x, u, params: StageParams) -> np.ndarray:
    """g(x, u, a) (12,) of eq. (4) at numeric x, u."""
    return np.asarray(ca.evalf(srbd_rhs(ca.DM(np.asarray(x, float)), ca.DM(np.asarray(u, float)),
                                        params))).reshape(-1)


def rollout_casadi(ocp, x0, us, integrator: str = "implicit_midpoint") -> np.ndarray:
    """States (N+1, 12) under us, each implicit step solved with CasADi's Newton rootfinder."""
    d = numeric_ocp(ocp)
    xs = [np.asarray(x0, float)]
    x, u, z = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("z", NX)
    for k in range(d.N):
        p = d.stage(k)
        res = ca.Function("r", [z, ca.vertcat(x, u)], [discrete_residual(x, u, z, p, integrator)])
        solver = ca.rootfinder("f", "newton", res, {"abstol": 1e-14, "max_iter": 50})
        xs.append(np.asarray(solver(xs[-1], np.concatenate([xs[-1], us[k]]))).reshape(-1))
    return np.stack(xs)


# ----------------------------------------------------------------------------------------------
# IPOPT
# ----------------------------------------------------------------------------------------------


def default_guess(d: NumericOCP, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x_ref with the measured height and x0 at stage 0; u_ref."""
    xs = d.x_ref.copy()
    xs[:, 2] = x0[2]
    xs[0] = x0
    return xs, d.u_ref.copy()


class IpoptSolver:
    """IPOPT (exact Hessian) on ``build_nlp(N, integrator)``, built once and reused for every
    problem of that horizon: ``solve`` only packs the parameters and calls the solver."""

    def __init__(self, N: int, integrator: str = "implicit_midpoint", tol: float = 1e-12,
                 max_iter: int = 500):
        t0 = time.perf_counter()
        self.N = N
        nlp = build_nlp(N, integrator)
        g = ca.vertcat(nlp.X[:, 0] - nlp.x0, nlp.dynamics, nlp.inequalities)
        self._n_eq = NX * (N + 1)
        n_in = NC_PER_STAGE * N
        self._lbg = np.zeros(self._n_eq + n_in)
        self._ubg = np.concatenate([np.zeros(self._n_eq), np.full(n_in, np.inf)])
        opts = {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": tol,
            "ipopt.acceptable_iter": 0,
            "ipopt.mu_strategy": "adaptive",
            "ipopt.hessian_approximation": "exact",
            "ipopt.max_iter": max_iter,
            "ipopt.constr_viol_tol": 1e-10,
            "ipopt.compl_inf_tol": 1e-10,
            "ipopt.bound_relax_factor": 0.0,
        }
        self._solver = ca.nlpsol("nlp", "ipopt",
                                 {"x": nlp.w, "f": nlp.objective, "g": g, "p": nlp.p}, opts)
        self._dynamics = ca.Function("c", [nlp.w, nlp.p], [nlp.dynamics])
        self._inequalities = ca.Function("h", [nlp.w, nlp.p], [nlp.inequalities])
        self.build_time = time.perf_counter() - t0

    def solve(self, ocp, x0, guess_xs=None, guess_us=None):
        """Returns (xs (N+1, 12), us (N, 12), info); see ``solve_ocp_ipopt``."""
        t0 = time.perf_counter()
        d = ocp if isinstance(ocp, NumericOCP) else numeric_ocp(ocp)
        if d.N != self.N:
            raise ValueError(f"this solver was built for N = {self.N}, got N = {d.N}")
        x0 = np.asarray(x0, float).reshape(NX)
        if guess_xs is None or guess_us is None:
            gx, gu = default_guess(d, x0)
            guess_xs = gx if guess_xs is None else guess_xs
            guess_us = gu if guess_us is None else guess_us
        p = parameters(d, x0)
        t1 = time.perf_counter()
        sol = self._solver(x0=pack(guess_xs, guess_us), p=p, lbg=self._lbg, ubg=self._ubg)
        t2 = time.perf_counter()
        N, n_eq = self.N, self._n_eq
        w = np.asarray(sol["x"]).reshape(-1)
        xs, us = unpack(w, N)
        lam_g = np.asarray(sol["lam_g"]).reshape(-1)
        stats = self._solver.stats()
        dyn = np.asarray(self._dynamics(w, p)).reshape(-1)
        ineq = np.asarray(self._inequalities(w, p)).reshape(-1)
        info = {
            "success": bool(stats["success"]),
            "status": stats["return_status"],
            "iterations": int(stats["iter_count"]),
            "objective": float(sol["f"]),
            "pi": lam_g[NX:n_eq].reshape(N, NX),
            "lam": -lam_g[n_eq:].reshape(N, NC_PER_STAGE),
            "max_dynamics_residual": float(np.max(np.abs(dyn))),
            "min_constraint": float(np.min(ineq)),
            "build_time": self.build_time,
            "pack_time": t1 - t0,
            "solve_time": t2 - t1,
        }
        return xs, us, info


@functools.lru_cache(maxsize=8)
def ipopt_solver(N: int, integrator: str = "implicit_midpoint", tol: float = 1e-12,
                 max_iter: int = 500) -> IpoptSolver:
    """A cached ``IpoptSolver`` per (N, integrator, tol, max_iter)."""
    return IpoptSolver(N, integrator, tol, max_iter)


def solve_ocp_ipopt(
    ocp,
    x0,
    guess_xs=None,
    guess_us=None,
    integrator: str = "implicit_midpoint",
    tol: float = 1e-12,
    max_iter: int = 500,
):
    """Solve the NLP (1) with IPOPT (exact Hessian). Returns (xs (N+1, 12), us (N, 12), info).

    info: success, status (IPOPT's return_status), iterations, objective, pi (N, 12) multipliers of
    the dynamics rows (CasADi sign: grad f + J^T lam = 0), lam (N, 24) >= 0 multipliers of the
    inequalities h >= 0 (grad f - J_h^T lam + ... = 0), max_dynamics_residual, min_constraint,
    build_time (of the cached solver), pack_time, solve_time.
    """
    d = numeric_ocp(ocp)
    return ipopt_solver(d.N, integrator, tol, max_iter).solve(d, x0, guess_xs, guess_us)
