"""Real-time iteration on the CasADi model of ``casadi_nlp``, its QP solved by HPIPM through
CasADi's ``hpipm`` conic plugin: the in-process peer of ``nmpc_jax.rti``.

One tick at the linearisation point (x^L, u^L) (the shifted previous plan), as in section VII:

  A_k, B_k, b_k  derivatives and value of the discrete map x_{k+1} = f(x_k, u_k, a_k) (6), the
                 implicit step solved by CasADi's Newton rootfinder (derivatives by the
                 implicit-function theorem); b_k = f(x^L_k, u^L_k) - x^L_{k+1}
  Q, S, R, q, r  Gauss-Newton Hessian 2 J^T W J and gradient 2 J^T W r of the least-squares cost
                 (``casadi_nlp.stage_residuals``); terminal block 2 Q_N
  D_k, d_k       the constraints (7), linear in u: D_k = dh/du, d_k = h(u^L_k)

and the QP in the deviations (dx, du), with dx_0 = x^_0 - x^L_0 imposed by equal bounds.  The
plugin wants the variables ordered [dx_0 du_0 dx_1 du_1 ... dx_N] and the rows
[gap_0 lincon_0 gap_1 lincon_1 ...] (gap: A dx_k + B du_k - dx_{k+1} = -b_k).  It gives every
variable a box and replaces infinite bounds by its ``inf`` option; with the default 1e8 HPIPM
stalls at its iteration cap on this QP, so ``inf`` = 1e4 is used (far beyond every bound of the
problem, |f| <= f_max = 500 N).

``prepare`` (linearise and assemble the QP: one call of a CasADi function mapped over the stages)
needs no state estimate; ``feedback`` sets the initial-state bounds and calls HPIPM.  HPIPM starts
cold every tick: the plugin passes no dual warm start.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from nmpc_jax.peers import casadi_nlp as cn
from nmpc_jax.peers.casadi_nlp import NC_PER_STAGE, NU, NX, ca

_NZ = NX + NU


class PreparedHpipmQP(NamedTuple):
    """The QP of one tick (CasADi DM, plugin layout) and its linearisation point."""

    h: ca.DM
    g: ca.DM
    a: ca.DM
    lba: np.ndarray
    uba: np.ndarray
    xs_lin: np.ndarray  # (N + 1, 12)
    us_lin: np.ndarray  # (N, 12)


class HpipmResult(NamedTuple):
    """xs (N + 1, 12), us (N, 12): the new plan; status: HPIPM's return flag (0 = solved);
    iterations: HPIPM iterations; hpipm_time: seconds inside HPIPM (the plugin's own timer)."""

    xs: np.ndarray
    us: np.ndarray
    status: int
    success: bool
    iterations: int
    hpipm_time: float


def _gauss_newton(r, w, x, u):
    """Blocks (Q, S, R, q, r) of the Gauss-Newton model of sum w r^2 in (x, u)."""
    jx, ju = ca.jacobian(r, x), ca.jacobian(r, u)
    wjx, wju = 2 * ca.diag(w) @ jx, 2 * ca.diag(w) @ ju
    return jx.T @ wjx, ju.T @ wjx, ju.T @ wju, wjx.T @ r, wju.T @ r


def stage_function(integrator: str = "implicit_midpoint",
                   newton_tolerance: float = 1e-13) -> ca.Function:
    """stage(x, u, x_next, p) -> (Q, S, R, q, r, A, B, b, D, d) of one stage of the QP (20),
    shapes as in ``nmpc_jax.qp.OCPQP`` (S: (12, 12) = d2/du dx)."""
    x, u, z = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("z", NX)
    p = ca.SX.sym("p", cn.STAGE_PARAMETERS)
    params, terms = cn.stage_symbols(p)
    res, wts = cn.stage_residuals(x, u, terms)
    h = cn.stage_constraints(u, terms)
    local = ca.Function("local", [x, u, p],
                        [*_gauss_newton(res, wts, x, u), ca.jacobian(h, u), h])
    residual = ca.Function("residual", [z, ca.vertcat(x, u, p)],
                           [cn.discrete_residual(x, u, z, params, integrator)])
    newton = ca.rootfinder("step", "newton", residual,
                           {"abstol": newton_tolerance, "max_iter": 30})
    X, U, Z = ca.MX.sym("x", NX), ca.MX.sym("u", NU), ca.MX.sym("x_next", NX)
    P = ca.MX.sym("p", cn.STAGE_PARAMETERS)
    x_plus = newton(Z, ca.vertcat(X, U, P))
    q_mat, s_mat, r_mat, q_vec, r_vec, d_mat, d_vec = local(X, U, P)
    return ca.Function(
        "stage", [X, U, Z, P],
        [q_mat, s_mat, r_mat, q_vec, r_vec, ca.jacobian(x_plus, X), ca.jacobian(x_plus, U),
         x_plus - Z, d_mat, d_vec],
        ["x", "u", "x_next", "p"], ["Q", "S", "R", "q", "r", "A", "B", "b", "D", "d"],
    )


class HpipmRTI:
    """CasADi + HPIPM real-time iteration for horizon N; CasADi functions and the solver are
    built once (``build_time``), every tick only evaluates them.

    hpipm: options for HPIPM (the plugin's ``hpipm`` dict, e.g. {"mode": "robust", "iter_max":
    30, "res_g_max": 1e-8}); None keeps the plugin's defaults.
    """

    def __init__(self, N: int, *, integrator: str = "implicit_midpoint", inf: float = 1e4,
                 hpipm: dict | None = None, newton_tolerance: float = 1e-13):
        t0 = time.perf_counter()
        self.N = N
        stage = stage_function(integrator, newton_tolerance).map(N, "serial")
        XL, UL = ca.MX.sym("xs", NX, N + 1), ca.MX.sym("us", NU, N)
        P, PT = ca.MX.sym("p", cn.STAGE_PARAMETERS, N), ca.MX.sym("p_N", cn.TERMINAL_PARAMETERS)
        q_all, s_all, r_all, qv, rv, a_all, b_all, bv, d_all, dv = stage(
            XL[:, :N], UL, XL[:, 1:], P)
        x_ref_n, weight_n = PT[:NX], PT[NX:]
        nv = (N + 1) * NX + N * NU
        hessian, gradient, rows, lower = [], [], [], []
        for k in range(N):
            blk = slice(NX * k, NX * (k + 1))
            q_k, s_k, r_k = q_all[:, blk], s_all[:, blk], r_all[:, blk]
            hessian.append(ca.blockcat([[q_k, s_k.T], [s_k, r_k]]))
            gradient += [qv[:, k], rv[:, k]]
            col = _NZ * k
            gap = ca.horzcat(ca.MX(NX, col), a_all[:, blk], b_all[:, blk], -ca.MX.eye(NX),
                             ca.MX(NX, nv - col - _NZ - NX))
            lincon = ca.horzcat(ca.MX(NC_PER_STAGE, col + NX), d_all[:, NU * k:NU * (k + 1)],
                                ca.MX(NC_PER_STAGE, nv - col - _NZ))
            rows += [gap, lincon]
            lower += [-bv[:, k], -dv[:, k]]
        hessian.append(ca.diag(2 * weight_n))
        gradient.append(2 * weight_n * (XL[:, N] - x_ref_n))
        h_mat, a_mat = ca.diagcat(*hessian), ca.vertcat(*rows)
        self._qp = ca.Function("qp", [XL, UL, P, PT],
                               [h_mat, ca.vertcat(*gradient), a_mat, ca.vertcat(*lower)])
        lincon_row = np.tile(np.r_[np.zeros(NX, bool), np.ones(NC_PER_STAGE, bool)], N)
        self._lincon_row = lincon_row
        opts = {
            "N": N, "nx": [NX] * (N + 1), "nu": [NU] * N + [0],
            "ng": [NC_PER_STAGE] * N + [0], "inf": inf, "error_on_fail": False,
            "print_time": False,
        }
        if hpipm is not None:
            opts["hpipm"] = dict(hpipm)
        self._solver = ca.conic("hpipm_rti", "hpipm",
                                {"h": h_mat.sparsity(), "a": a_mat.sparsity()}, opts)
        self._lbx = np.full(nv, -np.inf)
        self._ubx = np.full(nv, np.inf)
        self._stage = stage
        self.build_time = time.perf_counter() - t0

    def _numeric(self, ocp) -> cn.NumericOCP:
        d = ocp if isinstance(ocp, cn.NumericOCP) else cn.numeric_ocp(ocp)
        if d.N != self.N:
            raise ValueError(f"this RTI was built for N = {self.N}, got N = {d.N}")
        return d

    def qp_blocks(self, ocp, xs_lin, us_lin) -> dict[str, np.ndarray]:
        """The stage blocks of the QP at (xs_lin, us_lin) in ``nmpc_jax.qp.OCPQP`` layout
        (leading axis N; terminal blocks not included), for checks."""
        d = self._numeric(ocp)
        xs, us = np.asarray(xs_lin, float), np.asarray(us_lin, float)
        out = self._stage(xs[:-1].T, us.T, xs[1:].T, cn.stage_parameters(d))
        names = self._stage.name_out()
        blocks = {}
        for name, value in zip(names, out):
            v = np.asarray(value)
            if v.shape[1] == self.N:  # vectors: one column per stage
                blocks[name] = v.T
            else:  # matrices: horizontally concatenated blocks
                blocks[name] = v.reshape(v.shape[0], self.N, -1).transpose(1, 0, 2)
        return blocks

    def prepare(self, ocp, xs_lin, us_lin) -> PreparedHpipmQP:
        """Linearise at (xs_lin (N+1, 12), us_lin (N, 12)) and assemble the QP.  ``ocp``: an
        OCPData or ``casadi_nlp.NumericOCP`` (convert once with ``numeric_ocp`` to keep the
        device-to-host copy out of a timing)."""
        d = self._numeric(ocp)
        xs, us = np.asarray(xs_lin, float), np.asarray(us_lin, float)
        h, g, a, lba = self._qp(xs.T, us.T, cn.stage_parameters(d), cn.terminal_parameters(d))
        lba = np.asarray(lba).reshape(-1)
        uba = np.where(self._lincon_row, np.inf, lba)
        return PreparedHpipmQP(h=h, g=g, a=a, lba=lba, uba=uba, xs_lin=xs, us_lin=us)

    def feedback(self, prepared: PreparedHpipmQP, x0) -> HpipmResult:
        """Embed x^_0 and solve the QP with HPIPM; the plan is the linearisation point plus the
        QP step (also when HPIPM reports a failure: see ``status``)."""
        dx0 = np.asarray(x0, float).reshape(NX) - prepared.xs_lin[0]
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbx[:NX] = ubx[:NX] = dx0
        sol = self._solver(h=prepared.h, g=prepared.g, a=prepared.a, lba=prepared.lba,
                           uba=prepared.uba, lbx=lbx, ubx=ubx)
        stats = self._solver.stats()
        dz = np.asarray(sol["x"]).reshape(-1)
        N = self.N
        stages = dz[: N * _NZ].reshape(N, _NZ)
        dxs = np.concatenate([stages[:, :NX], dz[N * _NZ:][None]], axis=0)
        return HpipmResult(
            xs=prepared.xs_lin + dxs, us=prepared.us_lin + stages[:, NX:],
            status=int(stats["return_status"]), success=bool(stats["success"]),
            iterations=int(stats["iter_count"]), hpipm_time=float(stats["t_wall_solver"]),
        )

    def step(self, ocp, xs_lin, us_lin, x0) -> HpipmResult:
        """prepare + feedback."""
        return self.feedback(self.prepare(ocp, xs_lin, us_lin), x0)
