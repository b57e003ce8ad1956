"""Dense references for the OCP-structured QP of ``nmpc_jax.qp.types.OCPQP``, and random test QPs.

  min  sum_k 1/2 [x_k; u_k]^T [[Q_k, S_k^T], [S_k, R_k]] [x_k; u_k] + q_k^T x_k + r_k^T u_k
       + 1/2 x_N^T Q_N x_N + q_N^T x_N
  s.t. x_0 = x0,  x_{k+1} = A_k x_k + B_k u_k + b_k,  C_k x_k + D_k u_k + d_k >= 0   (k < N)

Multipliers are returned in the convention of nmpc_jax's solver,

  L = cost + sum_k pi_k^T (A_k x_k + B_k u_k + b_k - x_{k+1}) - sum_k lam_k^T (C_k x_k + D_k u_k + d_k),

lam >= 0, pi_k the multiplier of the dynamics row that produces x_{k+1}.

``solve_qp_dense`` stacks w = (x_0..x_N, u_0..u_{N-1}) into one dense QP, solves it with qpOASES
(an exact active-set method) through ``casadi.conic`` and then polishes: with the active set that
qpOASES found, the equality-constrained KKT system is solved directly (numpy LU plus one step of
iterative refinement), so the result is exact to round-off whenever that active set is right.  It
is checked (lam >= 0 on active rows, slack >= 0 on the others, and close to qpOASES' point); a
point that passes is a KKT point of a strictly convex QP, hence its unique solution.  ``solve_eq_qp_dense`` is that
direct KKT solve alone (for equality-only problems, or a given active set).
"""

from __future__ import annotations

from typing import NamedTuple

import casadi as ca
import jax.numpy as jnp
import numpy as np

from nmpc_jax.qp.types import OCPQP


class DenseQP(NamedTuple):
    """min 1/2 w^T H w + g^T w  s.t.  E w = e,  G w + h >= 0;  w = (x_0..x_N, u_0..u_{N-1}).

    E's rows: x_0 (nx), then the dynamics of stage k (nx each); G's rows: stage-major (nc each).
    """

    H: np.ndarray
    g: np.ndarray
    E: np.ndarray
    e: np.ndarray
    G: np.ndarray
    h: np.ndarray
    N: int
    nx: int
    nu: int
    nc: int


def _numpy(qp: OCPQP) -> OCPQP:
    return OCPQP(*[np.asarray(a, dtype=np.float64) for a in qp])


def dense(qp: OCPQP) -> DenseQP:
    p = _numpy(qp)
    N, nu, nx = p.S.shape
    nc = p.C.shape[1]
    n = (N + 1) * nx + N * nu
    ix = lambda k: slice(k * nx, (k + 1) * nx)  # noqa: E731
    iu = lambda k: slice((N + 1) * nx + k * nu, (N + 1) * nx + (k + 1) * nu)  # noqa: E731
    H = np.zeros((n, n))
    g = np.zeros(n)
    E = np.zeros(((N + 1) * nx, n))
    e = np.zeros((N + 1) * nx)
    G = np.zeros((N * nc, n))
    h = np.zeros(N * nc)
    E[0:nx, ix(0)] = np.eye(nx)
    e[0:nx] = p.x0
    for k in range(N):
        H[ix(k), ix(k)] = p.Q[k]
        H[iu(k), ix(k)] = p.S[k]
        H[ix(k), iu(k)] = p.S[k].T
        H[iu(k), iu(k)] = p.R[k]
        g[ix(k)] = p.q[k]
        g[iu(k)] = p.r[k]
        rows = slice((k + 1) * nx, (k + 2) * nx)
        E[rows, ix(k)] = p.A[k]
        E[rows, iu(k)] = p.B[k]
        E[rows, ix(k + 1)] = -np.eye(nx)
        e[rows] = -p.b[k]
        crow = slice(k * nc, (k + 1) * nc)
        G[crow, ix(k)] = p.C[k]
        G[crow, iu(k)] = p.D[k]
        h[crow] = p.d[k]
    H[ix(N), ix(N)] = p.Q[N]
    g[ix(N)] = p.q[N]
    return DenseQP(H, g, E, e, G, h, N, nx, nu, nc)


def _split(dq: DenseQP, w: np.ndarray):
    N, nx, nu = dq.N, dq.nx, dq.nu
    return w[: (N + 1) * nx].reshape(N + 1, nx), w[(N + 1) * nx :].reshape(N, nu)


def _kkt_solve(dq: DenseQP, active: np.ndarray):
    """Solve the KKT system with the inequality rows ``active`` (bool (N nc,)) as equalities.

    Returns w, mu_eq (multipliers of E w = e in L = f + mu^T (E w - e)), lam (N nc,) >= 0 on the
    active rows in L = f - lam^T (G w + h), zero elsewhere.
    """
    Ga = dq.G[active]
    A = np.vstack([dq.E, Ga])
    b = np.concatenate([dq.e, -dq.h[active]])
    n, m = dq.H.shape[0], A.shape[0]
    K = np.block([[dq.H, A.T], [A, np.zeros((m, m))]])
    rhs = np.concatenate([-dq.g, b])
    sol = np.linalg.solve(K, rhs)
    sol = sol + np.linalg.solve(K, rhs - K @ sol)  # one step of iterative refinement
    w, mu = sol[:n], sol[n:]
    lam = np.zeros(dq.G.shape[0])
    lam[active] = -mu[dq.E.shape[0] :]
    return w, mu[: dq.E.shape[0]], lam


def _result(dq: DenseQP, w, mu_eq, lam):
    xs, us = _split(dq, w)
    pi = mu_eq[dq.nx :].reshape(dq.N, dq.nx)
    return xs, us, pi, lam.reshape(dq.N, dq.nc)


def solve_eq_qp_dense(qp: OCPQP, active: np.ndarray | None = None):
    """Direct dense KKT solve ignoring the inequalities (or imposing the rows ``active`` (N, nc)
    bool as equalities). Returns (xs (N+1, nx), us (N, nu), pi (N, nx), lam (N, nc))."""
    dq = dense(qp)
    act = np.zeros(dq.G.shape[0], bool) if active is None else np.asarray(active, bool).reshape(-1)
    return _result(dq, *_kkt_solve(dq, act))


def solve_qp_dense(qp: OCPQP, plugin: str = "qpoases", polish: bool = True, return_info=False):
    """Solve the QP with CasADi's ``conic`` (qpOASES by default), then polish on its active set.

    Returns (xs, us, pi, lam) in nmpc_jax's multiplier convention (and an info dict if asked).
    """
    dq = dense(qp)
    n = dq.H.shape[0]
    n_eq, n_in = dq.E.shape[0], dq.G.shape[0]
    a = np.vstack([dq.E, dq.G])
    opts = {"error_on_fail": True}
    if plugin == "qpoases":
        # qpOASES' own tolerances are left at their defaults: tightening terminationTolerance to
        # 1e-14 made it cycle on a 20-stage problem, and the polish below is what gives round-off
        # accuracy.
        opts.update({"printLevel": "none", "enableEqualities": True, "nWSR": 100000})
    elif plugin == "qrqp":
        opts.update({"print_iter": False, "print_header": False, "max_iter": 10000})
    solver = ca.conic(
        "qp", plugin, {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity.dense(n_eq + n_in, n)}, opts
    )
    sol = solver(h=dq.H, g=dq.g, a=a, lba=np.concatenate([dq.e, -dq.h]),
                 uba=np.concatenate([dq.e, np.full(n_in, np.inf)]))
    w = np.asarray(sol["x"]).reshape(-1)
    lam_a = np.asarray(sol["lam_a"]).reshape(-1)
    # CasADi: grad f + a^T lam_a = 0, lam_a < 0 where a lower bound is active.
    mu_eq, lam = lam_a[:n_eq], -lam_a[n_eq:]
    info = {"plugin": plugin, "polished": False}
    if polish and n_in > 0:
        slack = dq.G @ w + dq.h
        scale = max(1.0, float(np.max(np.abs(dq.h))))
        active = lam > 1e-9 * max(1.0, float(np.max(np.abs(lam))))
        wp, mp, lp = _kkt_solve(dq, active)
        sp = dq.G @ wp + dq.h
        ok = np.all(lp[active] >= -1e-12) and np.all(sp[~active] >= -1e-12 * scale)
        close = np.max(np.abs(wp - w)) <= 1e-6 * max(1.0, float(np.max(np.abs(w))))
        info.update({"polish_consistent": bool(ok and close), "qpoases_step": float(
            np.max(np.abs(wp - w))), "n_active": int(active.sum()), "min_slack": float(slack.min())})
        if ok and close:
            w, mu_eq, lam = wp, mp, lp
            info["polished"] = True
    elif polish:
        w, mu_eq, lam = _kkt_solve(dq, np.zeros(0, bool))
        info["polished"] = True
    out = _result(dq, w, mu_eq, lam)
    return (*out, info) if return_info else out


def kkt_residuals(qp: OCPQP, xs, us, pi, lam) -> dict[str, float]:
    """Max-abs KKT residuals of a candidate, stage by stage in the convention of this module.

    stationarity  x_k: Q_k x_k + S_k^T u_k + q_k + A_k^T pi_k - pi_{k-1} - C_k^T lam_k  (0 < k < N)
                  x_N: Q_N x_N + q_N - pi_{N-1}
                  u_k: S_k x_k + R_k u_k + r_k + B_k^T pi_k - D_k^T lam_k
    primal        x_0 - x0, A_k x_k + B_k u_k + b_k - x_{k+1}, min(0, s_k)
    dual          min(0, lam_k);  complementarity  max |s_k lam_k|
    """
    p = _numpy(qp)
    xs, us, pi, lam = (np.asarray(a, np.float64) for a in (xs, us, pi, lam))
    N = p.A.shape[0]
    stat, prim = [], [xs[0] - p.x0]
    slacks = []
    for k in range(N):
        gu = p.S[k] @ xs[k] + p.R[k] @ us[k] + p.r[k] + p.B[k].T @ pi[k] - p.D[k].T @ lam[k]
        stat.append(gu)
        if k > 0:
            gx = (p.Q[k] @ xs[k] + p.S[k].T @ us[k] + p.q[k] + p.A[k].T @ pi[k] - pi[k - 1]
                  - p.C[k].T @ lam[k])
            stat.append(gx)
        prim.append(p.A[k] @ xs[k] + p.B[k] @ us[k] + p.b[k] - xs[k + 1])
        slacks.append(p.C[k] @ xs[k] + p.D[k] @ us[k] + p.d[k])
    stat.append(p.Q[N] @ xs[N] + p.q[N] - pi[N - 1])
    s = np.stack(slacks)
    return {
        "stationarity": float(np.max(np.abs(np.concatenate(stat)))),
        "equality": float(np.max(np.abs(np.concatenate(prim)))),
        "inequality": float(max(0.0, -s.min())) if s.size else 0.0,
        "dual": float(max(0.0, -lam.min())) if lam.size else 0.0,
        "complementarity": float(np.max(np.abs(s * lam))) if s.size else 0.0,
    }


def random_qp(rng: np.random.Generator, N: int, nx: int, nu: int, nc: int, active: bool,
              dtype=jnp.float64, masks: tuple | None = None) -> OCPQP:
    """A random feasible, strictly convex OCP QP (OCPQP of jnp arrays of ``dtype``).

    A_k = U diag(sigma) V^T with sigma in [0.5, 1] (non-expansive), B_k Gaussian; stage Hessians
    [[Q, S^T], [S, R]] = L L^T + 0.5 I (so SPD, with S coupling), Q_N likewise.
    Constraints are two-sided bands on p = nc // 2 combinations z = Gx x + Gu u, rows
    (z - l >= 0, h - z >= 0) per band (plus one loose one-sided row if nc is odd); Gu (p, nu) has
    full row rank (p <= nu), so for any x some u satisfies every band: the QP is always feasible.
    The bands are placed around z* of the unconstrained optimum: with margins of 1-2 when
    ``active`` is False (no constraint active), and with about 30% of the bands (at least one)
    shifted so that they exclude z* by 0.2-0.5 when True (then some constraints are active).
    ``masks`` = (mask_x (N, p, nx), mask_u (N, p, nu)) multiplies Gx and Gu (sparse rows); the
    QP stays feasible where the masked Gu keeps full row rank.
    """
    pairs, odd = divmod(nc, 2)
    if pairs > nu:
        raise ValueError(f"need nc // 2 <= nu for guaranteed feasibility, got nc={nc}, nu={nu}")

    def orth(n):
        q, _ = np.linalg.qr(rng.normal(size=(n, n)))
        return q

    A = np.stack([orth(nx) @ np.diag(rng.uniform(0.5, 1.0, nx)) @ orth(nx) for _ in range(N)])
    B = rng.normal(size=(N, nx, nu)) / np.sqrt(nu)
    b = 0.1 * rng.normal(size=(N, nx))
    Q = np.zeros((N + 1, nx, nx))
    S = np.zeros((N, nu, nx))
    R = np.zeros((N, nu, nu))
    for k in range(N + 1):
        m = nx + nu if k < N else nx
        L = rng.normal(size=(m, m)) / np.sqrt(m)
        Hk = L @ L.T + 0.5 * np.eye(m)
        Q[k] = Hk[:nx, :nx]
        if k < N:
            S[k] = Hk[nx:, :nx]
            R[k] = Hk[nx:, nx:]
    q = rng.normal(size=(N + 1, nx))
    r = rng.normal(size=(N, nu))
    x0 = rng.normal(size=nx)
    n_band = pairs + odd
    Gx = 0.5 * rng.normal(size=(N, n_band, nx))
    Gu = rng.normal(size=(N, n_band, nu))
    if masks is not None:
        Gx, Gu = Gx * masks[0], Gu * masks[1]
    C = np.zeros((N, nc, nx))
    D = np.zeros((N, nc, nu))
    d = np.zeros((N, nc))
    unconstrained = OCPQP(Q, S, R, q, r, A, B, b, C, D, d, x0)
    xs, us, _, _ = solve_eq_qp_dense(unconstrained)
    z = np.einsum("kpx,kx->kp", Gx, xs[:N]) + np.einsum("kpu,ku->kp", Gu, us)
    lo = z - rng.uniform(1.0, 2.0, z.shape)
    hi = z + rng.uniform(1.0, 2.0, z.shape)
    if active and pairs > 0:
        tight = rng.uniform(size=(N, pairs)) < 0.3
        tight.flat[rng.integers(N * pairs)] = True
        upper = rng.uniform(size=(N, pairs)) < 0.5
        shift = rng.uniform(0.2, 0.5, (N, pairs))
        width = rng.uniform(1.0, 2.0, (N, pairs))
        zp = z[:, :pairs]
        hi_t = np.where(upper, zp - shift, zp + shift + width)
        lo_t = hi_t - width
        lo[:, :pairs] = np.where(tight, lo_t, lo[:, :pairs])
        hi[:, :pairs] = np.where(tight, hi_t, hi[:, :pairs])
    for j in range(pairs):
        C[:, 2 * j], D[:, 2 * j], d[:, 2 * j] = Gx[:, j], Gu[:, j], -lo[:, j]
        C[:, 2 * j + 1], D[:, 2 * j + 1], d[:, 2 * j + 1] = -Gx[:, j], -Gu[:, j], hi[:, j]
    if odd:
        C[:, -1], D[:, -1], d[:, -1] = Gx[:, -1], Gu[:, -1], -lo[:, -1]
    return OCPQP(*[jnp.asarray(a, dtype) for a in (Q, S, R, q, r, A, B, b, C, D, d, x0)])
