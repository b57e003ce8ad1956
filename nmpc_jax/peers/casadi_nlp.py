"""Independent CasADi/IPOPT reference of the NLP (1) that nmpc_jax solves.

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
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

NX = 12
NU = 12
NUM_FEET = 4
ROWS_PER_FOOT = 6
NC_PER_STAGE = NUM_FEET * ROWS_PER_FOOT
INTEGRATORS = ("implicit_midpoint", "euler", "rk4")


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


def contact_frame_np(normal: np.ndarray) -> np.ndarray:
    """K (3, 3) with columns (t1, t2, n): n the unit normal, t1 world x projected on the tangent
    plane (world y if |n_x| > 0.9), t2 = n x t1."""
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    a = np.array([0.0, 1.0, 0.0]) if abs(n[0]) > 0.9 else np.array([1.0, 0.0, 0.0])
    t1 = a - np.dot(a, n) * n
    t1 = t1 / np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    return np.column_stack([t1, t2, n])


# ----------------------------------------------------------------------------------------------
# SRBD dynamics (3)-(4) and discretisations
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StageParams:
    """Numeric model parameters of one stage (float64)."""

    mass: float
    inertia: np.ndarray  # (3, 3) CoM frame
    gravity: np.ndarray  # (3,) world
    feet: np.ndarray  # (4, 3) world
    flags: np.ndarray  # (4,)
    dt: float


def srbd_rhs(x, u, p: StageParams):
    """x_dot = g(x, u, a) of eq. (4) as a CasADi expression (x, u: SX/MX/DM column vectors)."""
    pc, vc, euler, omega = x[0:3], x[3:6], x[6:9], x[9:12]
    rot = rotation(euler)
    inertia = ca.DM(p.inertia)
    force_sum = ca.DM.zeros(3, 1)
    torque = ca.DM.zeros(3, 1)
    for i in range(NUM_FEET):
        f_i = u[3 * i : 3 * i + 3]
        lever_body = ca.mtimes(rot.T, ca.DM(p.feet[i]) - pc)  # C p_cf,i
        force_body = ca.mtimes(rot.T, f_i)  # C f_i
        force_sum = force_sum + p.flags[i] * f_i
        torque = torque + p.flags[i] * ca.cross(lever_body, force_body)
    v_dot = force_sum / p.mass + ca.DM(p.gravity)  # (3a)
    euler_dot = ca.solve(conjugate_euler_rates(euler), omega)  # (27)
    gyro = ca.cross(omega, ca.mtimes(inertia, omega))
    omega_dot = ca.mtimes(ca.DM(np.linalg.inv(p.inertia)), torque - gyro)  # (3b)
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
# The OCP in numbers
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

    def frames(self, k: int) -> list[np.ndarray]:
        return [contact_frame_np(self.normals[k, i]) for i in range(NUM_FEET)]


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


def _wsq(weights, r):
    """sum_j w_j r_j^2 for a numeric weight vector and an expression vector."""
    return ca.sum1(ca.DM(weights) * r**2)


def stage_cost(x, u, d: NumericOCP, k: int):
    """l(x_k, u_k, a_k) = l_t + l_m + l_r of (2a)-(2d)."""
    tracking = _wsq(d.Q[k], x - d.x_ref[k]) + _wsq(d.R[k], u - d.u_ref[k])  # (2b)
    rot = rotation(x[6:9])
    mobility = 0
    robustness = 0
    for i, frame in enumerate(d.frames(k)):
        hip_to_foot = ca.mtimes(rot.T, ca.DM(d.feet[k, i]) - x[0:3]) - ca.DM(d.hip_offsets[k, i])
        mobility += d.flags[k, i] * _wsq(d.M[k, 3 * i : 3 * i + 3], hip_to_foot - d.hf_ref[k, i])
        f_contact = ca.mtimes(ca.DM(frame.T), u[3 * i : 3 * i + 3])
        robustness += _wsq(d.P[k, 3 * i : 3 * i + 3], f_contact)
    return tracking + mobility + d.rho[k] * robustness  # (2c), (2d)


def terminal_cost(x, d: NumericOCP):
    return _wsq(d.Q[d.N], x - d.x_ref[d.N])


def stage_constraints(u, d: NumericOCP, k: int):
    """The 24 rows h_k(u) >= 0 of (7) in the contact frames, order as in the module docstring."""
    rows = []
    for i, frame in enumerate(d.frames(k)):
        fx, fy, fz = ca.vertsplit(ca.mtimes(ca.DM(frame.T), u[3 * i : 3 * i + 3]))
        mu, fmin, fmax = d.mu[k, i], d.fmin[k, i], d.fmax[k, i]
        if d.flags[k, i] == 1:
            rows += [mu * fz - fx, mu * fz + fx, mu * fz - fy, mu * fz + fy, fz - fmin, fmax - fz]
        elif d.flags[k, i] == 0:
            rows += [fmax + fx, fmax - fx, fmax + fy, fmax - fy, fmax + fz, fmax - fz]
        else:
            raise ValueError(f"contact flag must be 0 or 1, got {d.flags[k, i]}")
    return ca.vertcat(*rows)


@dataclass
class SymbolicNLP:
    X: ca.SX  # (12, N + 1)
    U: ca.SX  # (12, N)
    w: ca.SX  # vec(X), vec(U)
    objective: ca.SX
    dynamics: ca.SX  # (12 N,) stage-major residuals
    inequalities: ca.SX  # (24 N,) stage-major, >= 0


def build_nlp(ocp, integrator: str = "implicit_midpoint") -> tuple[SymbolicNLP, NumericOCP]:
    d = numeric_ocp(ocp)
    N = d.N
    X = ca.SX.sym("x", NX, N + 1)
    U = ca.SX.sym("u", NU, N)
    J = 0
    dyn, ineq = [], []
    for k in range(N):
        x, u = X[:, k], U[:, k]
        J += stage_cost(x, u, d, k)
        dyn.append(discrete_residual(x, u, X[:, k + 1], d.stage(k), integrator))
        ineq.append(stage_constraints(u, d, k))
    J += terminal_cost(X[:, N], d)
    w = ca.vertcat(ca.vec(X), ca.vec(U))
    return SymbolicNLP(X, U, w, J, ca.vertcat(*dyn), ca.vertcat(*ineq)), d


def _pack(xs, us) -> np.ndarray:
    return np.concatenate([np.asarray(xs, float).reshape(-1), np.asarray(us, float).reshape(-1)])


# ----------------------------------------------------------------------------------------------
# Numeric evaluators
# ----------------------------------------------------------------------------------------------


def objective_casadi(ocp, xs, us) -> float:
    """The NLP objective (1a) at (xs (N+1, 12), us (N, 12))."""
    nlp, _ = build_nlp(ocp)
    fun = ca.Function("J", [nlp.w], [nlp.objective])
    return float(fun(_pack(xs, us)))


def dynamics_residual_casadi(ocp, xs, us, integrator: str = "implicit_midpoint") -> np.ndarray:
    """Residuals (N, 12) of the discrete dynamics (6) at (xs, us)."""
    nlp, d = build_nlp(ocp, integrator)
    fun = ca.Function("c", [nlp.w], [nlp.dynamics])
    return np.asarray(fun(_pack(xs, us))).reshape(d.N, NX)


def constraint_values_casadi(ocp, us) -> np.ndarray:
    """h_k(u_k) (N, 24) of (7), rows ordered per foot as in the module docstring."""
    d = numeric_ocp(ocp)
    u = ca.SX.sym("u", NU)
    out = []
    for k in range(d.N):
        fun = ca.Function("h", [u], [stage_constraints(u, d, k)])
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


def _default_guess(d: NumericOCP, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x_ref with the measured height and x0 at stage 0; u_ref."""
    xs = d.x_ref.copy()
    xs[:, 2] = x0[2]
    xs[0] = x0
    return xs, d.u_ref.copy()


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
    build_time, solve_time.
    """
    t0 = time.perf_counter()
    nlp, d = build_nlp(ocp, integrator)
    x0 = np.asarray(x0, float).reshape(NX)
    N = d.N
    g = ca.vertcat(nlp.X[:, 0] - ca.DM(x0), nlp.dynamics, nlp.inequalities)
    n_eq = NX * (N + 1)
    n_in = NC_PER_STAGE * N
    lbg = np.concatenate([np.zeros(n_eq), np.zeros(n_in)])
    ubg = np.concatenate([np.zeros(n_eq), np.full(n_in, np.inf)])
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
    solver = ca.nlpsol("nlp", "ipopt", {"x": nlp.w, "f": nlp.objective, "g": g}, opts)
    t1 = time.perf_counter()
    if guess_xs is None or guess_us is None:
        gx, gu = _default_guess(d, x0)
        guess_xs = gx if guess_xs is None else guess_xs
        guess_us = gu if guess_us is None else guess_us
    sol = solver(x0=_pack(guess_xs, guess_us), lbg=lbg, ubg=ubg)
    t2 = time.perf_counter()
    w = np.asarray(sol["x"]).reshape(-1)
    xs = w[: NX * (N + 1)].reshape(N + 1, NX)
    us = w[NX * (N + 1) :].reshape(N, NU)
    lam_g = np.asarray(sol["lam_g"]).reshape(-1)
    stats = solver.stats()
    dyn = np.asarray(ca.Function("c", [nlp.w], [nlp.dynamics])(w)).reshape(-1)
    ineq = np.asarray(ca.Function("h", [nlp.w], [nlp.inequalities])(w)).reshape(-1)
    info = {
        "success": bool(stats["success"]),
        "status": stats["return_status"],
        "iterations": int(stats["iter_count"]),
        "objective": float(sol["f"]),
        "pi": lam_g[NX : n_eq].reshape(N, NX),
        "lam": -lam_g[n_eq:].reshape(N, NC_PER_STAGE),
        "max_dynamics_residual": float(np.max(np.abs(dyn))),
        "min_constraint": float(np.min(ineq)),
        "build_time": t1 - t0,
        "solve_time": t2 - t1,
    }
    return xs, us, info

