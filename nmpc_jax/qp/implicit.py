"""Derivatives of QP solutions by the implicit-function theorem on the KKT conditions.

The interior-point solvers return a primal-dual point w = (z, nu, lambda, s) of the OCP QP (20)
(``qp.ipm``; z_k = (x_k, u_k), nu = (multiplier of x_0 = x0, pi_0 .. pi_{N-1})) or of a dense QP
(``qp.dense``) that satisfies

  stationarity     H z + g + E^T nu - G^T lambda = 0     E z + e = 0:  -x_0 + x0 = 0,
  equalities       E z + e = 0                           A_k x_k + B_k u_k + b_k - x_{k+1} = 0
  inequalities     G z + d - s = 0
  complementarity  s_i lambda_i = mu_i,   s, lambda > 0

to the solver's tolerance, with mu_i the complementarity products of the returned point (at most
the tolerance times the problem scale).  Differentiating these equations in the data theta with
mu held fixed (the perturbed-complementarity choice) and ds = G dz + a_3 substituted gives the
linear system K dy = -(a_1, a_2, lambda a_3) in dy = (dz, dnu, dlambda):

  H dz + E^T dnu - G^T dlambda = -a_1,     a_1 = dH z + dg + dE^T nu - dG^T lambda
  E dz                         = -a_2,     a_2 = dE z + de   (dx0; dA x + dB u + db)
  Lambda G dz + S dlambda      = -Lambda a_3,   a_3 = dG z + dd,

then ds = G dz + a_3.  Eliminating dlambda = -Sigma (G dz + a_3), Sigma = diag(lambda / s),
leaves one equality-constrained LQ problem with the condensed Hessian H~ = H + G^T Sigma G of
the IPM's own Newton steps: one Riccati factorisation (``riccati.factorize``), and per
right-hand side one vector and one forward sweep (``riccati.solve_vector``, ``riccati.forward``)
that also yield dnu_k = P_k dx_k + p_k.  No dense KKT matrix is formed and the IPM's iterations
are never differentiated (dense QPs: one Cholesky factorisation of H~).

Round-off.  On active rows Sigma ~ lambda^2 / mu reaches 1e12-1e18 at float64 tolerances, and the
condensed solve alone is then accurate only to about eps * max Sigma (5e-5 relative measured at
tolerance 1e-12).  Each solve is therefore refined against the unreduced K, whose entries stay of
order one (y <- y + K~^-1 (b - K y), ``refinement_steps`` = 4 extra sweeps with the same
factorisation).  Measured on random QPs (tests/test_implicit.py), relative error against
central differences: 5e-5 unrefined at max Sigma 2e12; at max Sigma 4e18, 5e-5, 7e-9, 1.5e-10
after 1, 3, 4 steps, the last being the finite-difference noise floor.

Why mu fixed and not the active-set limit.  As mu -> 0 with strict complementarity, Sigma_i -> inf
on active rows (ds_i -> 0: the row stays active) and -> 0 on inactive ones (dlambda_i -> 0), so
this is the active-set derivative up to O(s_i / lambda_i) = O(mu / lambda_i^2) on active and
O(lambda_i / s_i) on inactive rows.  Unlike the active-set derivative it needs no threshold that
decides which rows are active (a discontinuous choice under noise), it is the derivative of the
smooth map the solver evaluates (an RTI at tolerance 1e-6 has mu of 1e-7 times the problem
scale, not 0), it exists at weakly active rows (s_i, lambda_i both ~ sqrt(mu): Sigma_i of order
one; for a single such row the derivative is a convex combination of the two one-sided ones),
and it reuses the IPM's condensed LQ structure, where imposing active rows as equalities would
need an LQ solver with stage-wise equality constraints.

Both modes.  The wrapped solvers are ``jax.custom_jvp`` functions whose tangent is the linear
solve above, written as ``jax.lax.custom_linear_solve`` with an explicit transpose solve: reverse
mode (``jax.grad`` / ``jax.vjp``) solves the adjoint system K^T zeta = (z_bar, nu_bar,
lambda_bar) with the same condensed factorisation,

  H~ zeta_z + E^T zeta_nu = z_bar - G^T Sigma lambda_bar,   E zeta_z = nu_bar,
  zeta_comp = (lambda_bar + G zeta_z) / s,

and forward mode (``jax.jvp`` / ``jax.jacfwd``, e.g. through MJX's while loops) solves K.  The
warm start gets a zero derivative (the solution does not depend on it), status and iteration
counts are integers (float0 tangents), the residual statistics get zero tangents.  A failed solve
(NONFINITE, NOT_POSITIVE_DEFINITE, INFEASIBLE) has no KKT point: its tangents and cotangents are
zero (the callers keep their fallback) and no NaN enters either mode.  MAX_ITERATIONS gives the
derivative of the KKT system at the returned, not fully converged, point.
"""

from __future__ import annotations

from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nmpc_jax.qp import riccati, riccati_pallas, riccati_pallas_parallel, riccati_parallel
from nmpc_jax.qp.types import OCPQP, QPIterate, QPSolution
from nmpc_jax.types import Array, Status


def _usable(status: Array) -> Array:
    return (status == Status.SUCCESS) | (status == Status.MAX_ITERATIONS)


def _zero_tangent(a: Array):
    if jnp.issubdtype(a.dtype, jnp.integer) or a.dtype == jnp.bool_:
        return np.zeros(a.shape, dtype=jax.dtypes.float0)
    return jnp.zeros_like(a)


def _where(ok: Array, a: Array, fallback) -> Array:
    return jnp.where(ok, a, jnp.broadcast_to(jnp.asarray(fallback, a.dtype), a.shape))


class _KKTPoint(NamedTuple):
    """The primal-dual point the OCP QP is differentiated at (stage-stacked blocks).

    H (N, n, n) = [[Q, S^T], [S, R]], Q_n (nx, nx), M = [A B] (N, nx, n), G = [C D] (N, nc, n),
    lam, s (N, nc)."""

    H: Array
    Q_n: Array
    M: Array
    G: Array
    lam: Array
    s: Array


def _mv(m: Array, v: Array) -> Array:
    return jnp.einsum("kij,kj->ki", m, v)


def _mtv(m: Array, v: Array) -> Array:
    return jnp.einsum("kji,kj->ki", m, v)


def _kkt_matvec(p: _KKTPoint, y):
    """K y for y = (dx (N + 1, nx), du (N, nu), dnu (N + 1, nx), dlam (N, nc)), nu = (multiplier
    of x_0 = x0, pi_0 .. pi_{N-1}): the Jacobian of the KKT conditions with ds = G dz + a_3
    substituted into the complementarity rows.  Rows (same shapes as y): stationarity in x and
    in u, equalities (-x_0, A x_k + B u_k - x_{k+1}), lam G dz + s dlam."""
    x, u, nu, lam = y
    nx = p.Q_n.shape[-1]
    z = jnp.concatenate([x[:-1], u], axis=-1)
    stat = _mv(p.H, z) + _mtv(p.M, nu[1:]) - _mtv(p.G, lam)
    stat_x = jnp.concatenate([stat[:, :nx] - nu[:-1], (p.Q_n @ x[-1] - nu[-1])[None]], axis=0)
    eq = jnp.concatenate([-x[:1], _mv(p.M, z) - x[1:]], axis=0)
    return stat_x, stat[:, nx:], eq, p.lam * _mv(p.G, z) + p.s * lam


# The LQ sweeps by IPMOptions.riccati: same signatures (factorize, solve_vector, forward,
# affine_backward).
LQ_BACKENDS = {"sequential": riccati, "parallel": riccati_parallel, "pallas": riccati_pallas,
               "pallas_parallel": riccati_pallas_parallel}


def resolve_backend(name: str) -> str:
    """IPMOptions.riccati with "auto" resolved where the program is traced: the fused kernels
    where JAX's default backend is a GPU, the sequential sweeps elsewhere."""
    if name == "auto":
        return "pallas" if jax.default_backend() == "gpu" else "sequential"
    return name


def _condensed_solver(p: _KKTPoint, unroll: int, backend: str = "sequential"):
    """Solver of the condensed system [[H~, E^T], [E, 0]] (z, nu) = (r_x, r_u, r_e) with
    H~ = H + G^T Sigma G: one Riccati factorisation, then one vector and one forward sweep per
    call (``riccati.factorize / solve_vector / forward``)."""
    nx = p.Q_n.shape[-1]
    sigma = p.lam / p.s
    h_tilde = p.H + jnp.einsum("kci,kc,kcj->kij", p.G, sigma, p.G)
    zeros = jnp.zeros(h_tilde.shape[:2], h_tilde.dtype)
    lq = LQ_BACKENDS[resolve_backend(backend)]
    factor, _ = lq.factorize(h_tilde, zeros, p.Q_n, zeros[0, :nx], p.M, zeros[:, :nx],
                                  unroll)

    def solve(r_x, r_u, r_e):
        h = -jnp.concatenate([r_x[:-1], r_u], axis=-1)
        b = -r_e[1:]
        vector = lq.solve_vector(factor, h, -r_x[-1], p.M, b, unroll)
        x, u = lq.forward(factor, vector, p.M, b, -r_e[0], unroll)
        # The multipliers are the cost-to-go gradients P_k x_k + p_k (nu_0 included).
        return x, u, _mv(factor.P, x) + vector.p

    return solve, sigma


def _refined_solve(matvec, rhs, approx, approx_transpose, steps: int):
    """y = K^-1 rhs for the linear map ``matvec`` = K, as a ``custom_linear_solve`` whose
    transpose (reverse mode) solves K^T by ``approx_transpose``.  ``approx`` / ``approx_transpose``
    are the condensed solves; each is refined ``steps`` times against the unreduced K (K^T),
    y <- y + approx(b - K y): the solves are called, never differentiated, so the loop is a
    ``fori_loop`` traced once."""

    def refined(approx_fn):
        def solve(operator, b):
            def step(_, y):
                r = jax.tree.map(jnp.subtract, b, operator(y))
                return jax.tree.map(jnp.add, y, approx_fn(r))

            return jax.lax.fori_loop(0, steps, step, approx_fn(b))

        return solve

    return jax.lax.custom_linear_solve(
        matvec, rhs, solve=refined(approx), transpose_solve=refined(approx_transpose))


def _kkt_solve(p: _KKTPoint, rhs, unroll: int, refinement_steps: int,
               backend: str = "sequential"):
    """y = K^-1 rhs as a ``custom_linear_solve``: reverse mode solves K^T y = rhs with the same
    Riccati factorisation (the adjoint LQ problem) instead of transposing the sweeps.

    Eliminating (ds, dlam) gives the condensed system; alone it loses accuracy in proportion to
    max Sigma (5e-5 relative at an IPM tolerance of 1e-12, where Sigma reaches 1e12 on active
    rows), so each solve is refined against the unreduced K, whose entries stay of order one."""
    solve_c, sigma = _condensed_solver(p, unroll, backend)
    nx = p.Q_n.shape[-1]

    def to_stages(v):
        # A stage-wise (N, n) right-hand side as (x rows (N + 1, nx), u rows (N, nu)).
        return jnp.concatenate([v[:, :nx], jnp.zeros_like(v[:1, :nx])], axis=0), v[:, nx:]

    def g_z(x, u):
        return _mv(p.G, jnp.concatenate([x[:-1], u], axis=-1))

    def approx(r):
        # dlam = (r_comp - lam G dz) / s.
        r_x, r_u, r_e, r_comp = r
        cx, cu = to_stages(_mtv(p.G, r_comp / p.s))
        x, u, nu = solve_c(r_x + cx, r_u + cu, r_e)
        return x, u, nu, (r_comp - p.lam * g_z(x, u)) / p.s

    def approx_transpose(w):
        # K^T zeta = w; zeta = (z, nu, complementarity rows), ordered like y.
        w_x, w_u, w_nu, w_lam = w
        cx, cu = to_stages(_mtv(p.G, sigma * w_lam))
        x, u, nu = solve_c(w_x - cx, w_u - cu, w_nu)
        return x, u, nu, (w_lam + g_z(x, u)) / p.s

    return _refined_solve(lambda y: _kkt_matvec(p, y), rhs, approx, approx_transpose,
                          refinement_steps)


def ocp_qp_tangent(
    qp: OCPQP, sol: QPSolution, dqp: OCPQP, unroll: int = 1, refinement_steps: int = 4,
    backend: str = "sequential",
) -> QPIterate:
    """Tangent (dx, du, dpi, dlambda, ds) of the solution ``sol`` of ``qp`` along the data tangent
    ``dqp`` (same layout as ``qp``); zero where ``sol.status`` is a failure.  Linear in ``dqp``."""
    it = sol.iterate
    ok = _usable(sol.status) & jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves((qp, it))]))
    nx = qp.x0.shape[0]
    # A failed solve leaves no KKT point: a well-posed stand-in keeps the (discarded) tangent
    # and, in reverse mode, the cotangents finite.
    H = riccati.stage_hessians(qp.Q, qp.S, qp.R)
    point = _KKTPoint(
        H=_where(ok, H, jnp.eye(H.shape[-1], dtype=H.dtype)),
        Q_n=_where(ok, qp.Q[-1], jnp.eye(nx, dtype=H.dtype)),
        M=_where(ok, riccati.stage_dynamics(qp.A, qp.B), 0.0),
        G=_where(ok, jnp.concatenate([qp.C, qp.D], axis=-1), 0.0),
        lam=_where(ok, it.lam, 1.0),
        s=_where(ok, it.s, 1.0),
    )
    x = _where(ok, it.x, 0.0)
    z = jnp.concatenate([x[:-1], _where(ok, it.u, 0.0)], axis=-1)
    pi = _where(ok, it.pi, 0.0)

    # K dy = -(a_1, a_2, lam a_3): the partial derivatives of the KKT conditions in the data.
    dH = riccati.stage_hessians(dqp.Q, dqp.S, dqp.R)
    dM = riccati.stage_dynamics(dqp.A, dqp.B)
    dG = jnp.concatenate([dqp.C, dqp.D], axis=-1)
    a1 = (_mv(dH, z) + jnp.concatenate([dqp.q[:-1], dqp.r], axis=-1) + _mtv(dM, pi)
          - _mtv(dG, point.lam))
    a1_n = dqp.Q[-1] @ x[-1] + dqp.q[-1]
    a2 = jnp.concatenate([dqp.x0[None], _mv(dM, z) + dqp.b], axis=0)
    a3 = _mv(dG, z) + dqp.d
    rhs = (-jnp.concatenate([a1[:, :nx], a1_n[None]], axis=0), -a1[:, nx:], -a2,
           -point.lam * a3)
    dx, du, dnu, dlam = _kkt_solve(point, rhs, unroll, refinement_steps, backend)
    ds = _mv(point.G, jnp.concatenate([dx[:-1], du], axis=-1)) + a3
    tangent = QPIterate(x=dx, u=du, pi=dnu[1:], lam=dlam, s=ds)
    return jax.tree.map(lambda a: _where(ok, a, 0.0), tangent)


def implicit_ocp_solver(
    solve: Callable[[OCPQP, QPIterate | None, object], QPSolution],
) -> Callable[[OCPQP, QPIterate | None, object], QPSolution]:
    """``solve(qp, warm_start, options)`` (an OCP QP solver; ``options`` static and hashable,
    with an ``unroll`` field) made differentiable by ``ocp_qp_tangent``; the solver's iterations
    are never differentiated."""

    @partial(jax.custom_jvp, nondiff_argnums=(2,))
    def solve_implicit(qp, warm_start, options):
        return solve(qp, warm_start, options)

    @solve_implicit.defjvp
    def _jvp(options, primals, tangents):
        qp, warm_start = primals
        dqp, _ = tangents
        sol = solve(qp, warm_start, options)
        tangent = ocp_qp_tangent(qp, sol, dqp, options.unroll,
                                 backend=getattr(options, "riccati", "sequential"))
        return sol, QPSolution(
            iterate=tangent,
            status=_zero_tangent(sol.status),
            stats=jax.tree.map(_zero_tangent, sol.stats),
        )

    return solve_implicit


def dense_qp_tangent(qp, x: Array, lam: Array, s: Array, ok: Array, dqp,
                     refinement_steps: int = 4):
    """Tangents (dx, dlambda, ds) of the solution (x, lambda, s) of the dense QP
    min 1/2 x^T H x + g^T x s.t. G x + h >= 0 (fields H, g, G, h) along ``dqp``; zero where
    ``ok`` is False.  One Cholesky factorisation of H + G^T Sigma G, refined against the
    unreduced system (H dx - G^T dlam = -a_1, lam G dx + s dlam = -lam a_3) as for OCP QPs."""
    ok = ok & jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in (*qp, x, lam, s)]))
    n = x.shape[0]
    H = _where(ok, qp.H, jnp.eye(n, dtype=x.dtype))
    G = _where(ok, qp.G, 0.0)
    x = _where(ok, x, 0.0)
    lam = _where(ok, lam, 1.0)
    s = _where(ok, s, 1.0)
    chol = jnp.linalg.cholesky(H + G.T @ ((lam / s)[:, None] * G))

    def approx(r):
        r_stat, r_comp = r
        dx = jax.scipy.linalg.cho_solve((chol, True), r_stat + G.T @ (r_comp / s))
        return dx, (r_comp - lam * (G @ dx)) / s

    def approx_transpose(w):
        w_x, w_lam = w
        dx = jax.scipy.linalg.cho_solve((chol, True), w_x - G.T @ (lam / s * w_lam))
        return dx, (w_lam + G @ dx) / s

    def matvec(y):
        dx, dlam = y
        return H @ dx - G.T @ dlam, lam * (G @ dx) + s * dlam

    a3 = dqp.G @ x + dqp.h
    rhs = (-(dqp.H @ x + dqp.g - dqp.G.T @ lam), -lam * a3)
    dx, dlam = _refined_solve(matvec, rhs, approx, approx_transpose, refinement_steps)
    return tuple(_where(ok, a, 0.0) for a in (dx, dlam, G @ dx + a3))


def implicit_dense_solver(solve):
    """``solve(qp, options) -> DenseQPSolution`` made differentiable by ``dense_qp_tangent``."""

    @partial(jax.custom_jvp, nondiff_argnums=(1,))
    def solve_implicit(qp, options):
        return solve(qp, options)

    @solve_implicit.defjvp
    def _jvp(options, primals, tangents):
        (qp,), (dqp,) = primals, tangents
        sol = solve(qp, options)
        dx, dlam, ds = dense_qp_tangent(qp, sol.x, sol.lam, sol.s, _usable(sol.status), dqp)
        return sol, sol._replace(
            x=dx, lam=dlam, s=ds, status=_zero_tangent(sol.status),
            stats=jax.tree.map(_zero_tangent, sol.stats),
        )

    return solve_implicit


__all__ = ["dense_qp_tangent", "implicit_dense_solver", "implicit_ocp_solver", "ocp_qp_tangent"]
