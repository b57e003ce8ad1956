"""Primal-dual interior-point method (Mehrotra predictor-corrector) for the OCP QP (20).

With slacks s = C x + D u + d >= 0 and multipliers lambda >= 0 (Lagrangian
L = cost + sum pi_k^T (A x_k + B u_k + b_k - x_{k+1}) - sum lambda_k^T (C x_k + D u_k + d_k)),
eliminating (ds, dlambda) from the Newton system leaves an equality-constrained LQ problem in
(dx, du) with the condensed Hessian

  H~_k = H_k + G_k^T Sigma_k G_k,   Sigma = lambda / s,   G = [C D],

and gradient  H z + g + G^T (Sigma r_c + (c_corr - sigma mu) / s),  r_c = G z + d - s,

whose costates are the *new* dynamics multipliers.  One Riccati factorisation of H~ per iteration
serves both the predictor (sigma = 0) and the corrector (Mehrotra's sigma = (mu_aff / mu)^3 and
second-order term c_corr = ds_aff * dlambda_aff); the corrector only repeats the vector sweeps.
No dense N (nx + nu) KKT matrix is ever formed.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from nmpc_jax.precision import full_precision
from nmpc_jax.qp import implicit, native, riccati
from nmpc_jax.qp.reductions import all_over, max_over, min_over
from nmpc_jax.qp.types import OCPQP, QPIterate, QPSolution
from nmpc_jax.types import Array, SolverStats, Status

_RUNNING = -1
# The LQ sweeps of each Newton system: same signatures (factorize, solve_vector, forward,
# affine_backward).
RICCATI_BACKENDS = implicit.LQ_BACKENDS
RICCATIS = ("auto", *RICCATI_BACKENDS)
KERNELS = ("auto", "xla", "native")


@dataclasses.dataclass(frozen=True)
class IPMOptions:
    """Static options of the interior-point method (hashable, so usable as a static jit argument).

    max_iterations:         iteration cap (MAX_ITERATIONS status when reached).
    tolerance:              relative tolerance on the primal, dual and complementarity residuals;
                            None picks 1e-10 for float64 and 1e-5 for float32.  A tolerance below
                            what the dtype can reach (1e-14 for float64, 1e-6 for float32) is
                            raised to that floor.
    fraction_to_boundary:   tau of the step length rule s + alpha ds >= (1 - tau) s.
    warm_start_floor:       slacks and multipliers of a warm start are raised to at least this
                            (relative to the problem scale) so the iterate is strictly interior.
    infeasibility_threshold: multipliers (or slacks) beyond this times the problem scale are
                            taken as the certificate of primal (dual) infeasibility.
    unroll:                 unroll factor of the Riccati scans (speed vs compile time).
    riccati:                the LQ sweeps of each Newton system.  "auto" (default): "pallas"
                            where JAX's default backend is a GPU, "sequential" elsewhere.
                            "sequential" (``qp.riccati``: scans of depth N, least work; CPUs),
                            "parallel" (``qp.riccati_parallel``: associative scans of depth
                            ~2 log2 N at several times the work, in XLA operations), "pallas"
                            (``qp.riccati_pallas``: each sweep one fused GPU kernel, sequential
                            over the stages in registers, the fastest on a GPU for batches;
                            interpreted, slowly, off a GPU; its padded blocks take ~1.35x the
                            sequential backend's memory) or "pallas_parallel"
                            (``qp.riccati_pallas_parallel``: the sweeps as parallel-in-time
                            scans of GPU kernels, each level's stages in programs side by side;
                            the fastest for one robot on a GPU, 0.78-0.87x "pallas"'s RTI step,
                            and N log2 N work, so not for batches).  Same result to round-off.
    state_constraints:      False when the rows do not involve the states (C = 0, as in the RTI's
                            QP (21), whose constraints act on the forces only): the barrier term
                            G^T Sigma G of the Newton matrix is then formed on the input block
                            only (D^T Sigma D, a quarter of the products).  Residuals and the
                            convergence test always use the full C, so a nonzero C under False
                            only makes the Newton steps inexact (slower convergence, never a
                            wrong SUCCESS).
    speculative_iterations: iterations of the XLA implementation run before its loop's first
                            convergence test, each masked once the solve has stopped, so the
                            iterates, status and iteration count are those of 0 (the
                            default).  On a GPU every test of the ``while`` loop copies its
                            predicate to the host and waits for it, and the host launches the
                            next iteration only then; these iterations run as a loop of
                            static trip count, which XLA runs without those copies, so the
                            host launches iteration k + 1 while the card runs k (session 19;
                            session 17's unrolled form made one robot's RTI step 1.20x slower
                            on an H100).  No effect on the native kernel.
    kernel:                 "auto" (default): where JAX's default backend is the CPU, with
                            ``riccati="sequential"``, the whole solve runs as one native call
                            (``qp.native``: this algorithm in C++, several times faster than
                            XLA's thousands of small kernels per iteration; a program lowered
                            for another platform still gets XLA's); elsewhere, and where the
                            native kernel cannot be built (one warning), the XLA implementation
                            below.  "xla": always XLA's.
                            "native": the native kernel (CPU only; ValueError if unavailable).
                            All give the same iterates to round-off.
    """

    max_iterations: int = 30
    tolerance: float | None = None
    fraction_to_boundary: float = 0.995
    warm_start_floor: float = 1e-4
    infeasibility_threshold: float = 1e10
    unroll: int = 1
    state_constraints: bool = True
    riccati: str = "auto"
    kernel: str = "auto"
    speculative_iterations: int = 0

    def __post_init__(self):
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}.")
        if self.tolerance is not None and not self.tolerance > 0:
            raise ValueError(f"tolerance must be positive, got {self.tolerance}.")
        if not 0.0 < self.fraction_to_boundary < 1.0:
            raise ValueError("fraction_to_boundary must lie in (0, 1).")
        if self.unroll < 1:
            raise ValueError(f"unroll must be >= 1, got {self.unroll}.")
        if self.speculative_iterations < 0:
            raise ValueError("speculative_iterations must be >= 0, got "
                             f"{self.speculative_iterations}.")
        if self.riccati not in RICCATIS:
            raise ValueError(f"riccati must be one of {RICCATIS}, got {self.riccati!r}.")
        if self.kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {KERNELS}, got {self.kernel!r}.")
        if self.kernel == "native" and self.riccati not in ("sequential", "auto"):
            raise ValueError("kernel='native' runs the sequential Riccati recursion; it cannot be "
                             f"combined with riccati={self.riccati!r}.")


def default_tolerance(dtype) -> float:
    return 1e-10 if jnp.finfo(dtype).bits == 64 else 1e-5


def effective_tolerance(tolerance: float | None, dtype) -> float:
    """The tolerance the IPM uses for ``dtype``: the default for None, else at least the floor."""
    if tolerance is None:
        return default_tolerance(dtype)
    return max(tolerance, 1e-14 if jnp.finfo(dtype).bits == 64 else 1e-6)


def _mv(m: Array, v: Array) -> Array:
    return jnp.einsum("kij,kj->ki", m, v)


def _mtv(m: Array, v: Array) -> Array:
    return jnp.einsum("kji,kj->ki", m, v)


class _Stacked(NamedTuple):
    """The QP with stage blocks stacked over z_k = (x_k, u_k), built once per solve.

    H (N, n, n), g (N, n), M = [A B] (N, nx, n), G = [C D] (N, nc, n), n = nx + nu."""

    H: Array
    g: Array
    M: Array
    G: Array


def _stack(qp: OCPQP) -> _Stacked:
    return _Stacked(
        H=riccati.stage_hessians(qp.Q, qp.S, qp.R),
        g=jnp.concatenate([qp.q[:-1], qp.r], axis=-1),
        M=riccati.stage_dynamics(qp.A, qp.B),
        G=jnp.concatenate([qp.C, qp.D], axis=-1),
    )


def _stage_z(it: QPIterate) -> Array:
    return jnp.concatenate([it.x[:-1], it.u], axis=-1)


# The iterations' matrix-vector products go by the QP's own blocks (Q, S, R and C, D), not by the
# stacked H and G: the same sums, but a block that is zero in the program (the RTI's S and C,
# which ``rti.linearize`` builds as zeros) drops out of the compiled products instead of being
# read from memory in every iteration (a GPU batch's IPM is bound by those reads).


def _rows(qp: OCPQP, x: Array, u: Array) -> Array:
    """C_k x_k + D_k u_k  (N, nc)."""
    return _mv(qp.C, x) + _mv(qp.D, u)


def _rows_t(qp: OCPQP, w: Array) -> Array:
    """[C_k D_k]^T w_k  (N, n)."""
    return jnp.concatenate([_mtv(qp.C, w), _mtv(qp.D, w)], axis=-1)


def _hessian_z(qp: OCPQP, x: Array, u: Array) -> Array:
    """H_k z_k = (Q_k x_k + S_k^T u_k, S_k x_k + R_k u_k)  (N, n)."""
    return jnp.concatenate([_mv(qp.Q[:-1], x) + _mtv(qp.S, u), _mv(qp.S, x) + _mv(qp.R, u)],
                           axis=-1)


def _costates(qp: OCPQP, grad_x: Array, lam: Array, x_n: Array, unroll: int,
              lq=riccati, Phi=None) -> Array:
    """Dynamics multipliers (N, nx) that satisfy the state rows of stationarity exactly:
    pi_{N-1} = Q_N x_N + q_N,  pi_{k-1} = (H z + g)_x,k - C_k^T lam_k + A_k^T pi_k.

    Recovering pi from the primal-dual iterate this way (instead of the Riccati costates
    P x + p, whose terms grow like lambda / s near an active state constraint) keeps the dual
    residual measurable to round-off at the end of the solve.
    """
    g_x = grad_x - _mtv(qp.C, lam)
    pi_last = qp.Q[-1] @ x_n + qp.q[-1]
    # pi_{k-1} = A_k^T pi_k + g_k, by the backend's affine recursion (a scan, an associative
    # scan or one kernel); Phi = A_{1:}^T, as the backend's ``operands`` made it, or here.
    if Phi is None:
        Phi = jnp.swapaxes(qp.A[1:], -1, -2)
    pis = lq.affine_backward(Phi, g_x[1:], pi_last, unroll)
    return jnp.concatenate([pis, pi_last[None]], axis=0)


class _Measure(NamedTuple):
    """Residuals of an iterate: r_dyn (N, nx), r_c = G z + d - s (N, nc), the cost gradient
    H z + g (N, n) and Q_N x_N + q_N (nx,)."""

    r_dyn: Array
    r_c: Array
    grad: Array
    grad_n: Array


def _measure(qp: OCPQP, st: _Stacked, it: QPIterate, unroll: int, lq=riccati, Phi=None):
    z = _stage_z(it)
    nx = qp.x0.shape[0]
    r_dyn = _mv(st.M, z) + qp.b - it.x[1:]
    r_c = _rows(qp, it.x[:-1], it.u) + qp.d - it.s
    grad = _hessian_z(qp, it.x[:-1], it.u) + st.g
    grad_n = qp.Q[-1] @ it.x[-1] + qp.q[-1]
    pi = _costates(qp, grad[:, :nx], it.lam, it.x[-1], unroll, lq, Phi)
    stat_u = grad[:, nx:] + _mtv(qp.B, pi) - _mtv(qp.D, it.lam)
    return it._replace(pi=pi), _Measure(r_dyn, r_c, grad, grad_n), jnp.max(jnp.abs(stat_u))


def max_step_to_boundary(v: Array, dv: Array) -> Array:
    """Largest alpha in (0, 1] with v + alpha dv >= 0 (v > 0)."""
    if v.size == 0:
        return jnp.ones((), v.dtype)
    return jnp.minimum(1.0, jnp.min(_boundary_ratio(v, dv)))


def _boundary_ratio(v: Array, dv: Array) -> Array:
    """-v / dv where dv < 0, else inf: the step at which each v + alpha dv reaches 0."""
    return jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)


def _step_to_boundary(s: Array, ds: Array, lam: Array, dlam: Array) -> Array:
    """Largest alpha in (0, 1] that keeps both s and lam >= 0: the smaller of the two
    ``max_step_to_boundary``, as one ``min_over``."""
    if s.size == 0:
        return jnp.ones((), s.dtype)
    return jnp.minimum(1.0, min_over(_boundary_ratio(s, ds), _boundary_ratio(lam, dlam)))


def _scales(qp: OCPQP):
    """max(1, |b, d, x0|_inf) and max(1, |q, r|_inf), one ``max_over`` each."""
    one = jnp.ones((), qp.q.dtype)
    primal = jnp.maximum(one, max_over(jnp.abs(qp.b), jnp.abs(qp.d), jnp.abs(qp.x0)))
    dual = jnp.maximum(one, max_over(jnp.abs(qp.q), jnp.abs(qp.r)))
    return primal, dual


def failure_status(factorization_ok: Array, iterate_ok: Array, diverged: Array) -> Array:
    """The failure an iteration ends in (the iterate is then kept), or RUNNING (int32)."""
    return jnp.where(
        ~factorization_ok,
        jnp.int32(Status.NOT_POSITIVE_DEFINITE),
        jnp.where(~iterate_ok, jnp.int32(Status.NONFINITE),
                  jnp.where(diverged, jnp.int32(Status.INFEASIBLE), jnp.int32(_RUNNING))),
    )


def next_status(failure: Array, converged: Array, iterations: Array, max_iterations: int) -> Array:
    """Status after an iteration: its failure, else SUCCESS, MAX_ITERATIONS or RUNNING."""
    return jnp.where(
        failure != _RUNNING,
        failure,
        jnp.where(
            converged,
            jnp.int32(Status.SUCCESS),
            jnp.where(iterations >= max_iterations, jnp.int32(Status.MAX_ITERATIONS),
                      jnp.int32(_RUNNING)),
        ),
    )


def _all_finite(tree) -> Array:
    leaves = [a for a in jax.tree.leaves(tree) if a.size]
    if not leaves:
        return jnp.asarray(True)
    return all_over(*[jnp.isfinite(a) for a in leaves])


def initial_iterate(qp: OCPQP, warm_start: QPIterate | None, floor: float) -> QPIterate:
    """A strictly interior starting point: the warm start (slacks and multipliers floored), or
    the zero primal with s = max(G z + d, 1), lambda = 1."""
    n, nx = qp.b.shape
    nu = qp.r.shape[1]
    nc = qp.d.shape[1]
    dtype = qp.q.dtype
    primal_scale, dual_scale = _scales(qp)
    if warm_start is None:
        x = jnp.zeros((n + 1, nx), dtype).at[0].set(qp.x0)
        u = jnp.zeros((n, nu), dtype)
        c = _mv(qp.C, x[:-1]) + _mv(qp.D, u) + qp.d
        s = jnp.maximum(c, 1.0)
        lam = jnp.ones((n, nc), dtype)
        return QPIterate(x=x, u=u, pi=jnp.zeros((n, nx), dtype), lam=lam, s=s)
    x = warm_start.x.at[0].set(qp.x0)
    c = _mv(qp.C, x[:-1]) + _mv(qp.D, warm_start.u) + qp.d
    s = jnp.maximum(jnp.maximum(c, warm_start.s), floor * primal_scale)
    lam = jnp.maximum(warm_start.lam, floor * dual_scale)
    return QPIterate(x=x, u=warm_start.u, pi=warm_start.pi, lam=lam, s=s)


def _solve_qp(qp: OCPQP, warm_start: QPIterate | None, options: IPMOptions) -> QPSolution:
    """The IPM of ``solve_qp`` by the kernel ``options.kernel`` selects (differentiated
    implicitly there, never unrolled)."""
    _validate_qp(qp, warm_start)
    kernel = options.kernel
    options = dataclasses.replace(options, riccati=implicit.resolve_backend(options.riccati))
    if kernel == "auto":
        # The native kernel only where programs run on CPUs by default: a GPU process neither
        # builds it nor traces it.
        cpu = jax.default_backend() == "cpu"
        kernel = "native" if options.riccati == "sequential" and cpu else "xla"
        if kernel == "native" and not native.available():
            native.warn_unavailable()
            kernel = "xla"
    if kernel == "xla":
        return _solve_qp_xla(qp, warm_start, options)
    native_solve = partial(
        native.solve_qp, max_iterations=options.max_iterations,
        tolerance=effective_tolerance(options.tolerance, qp.q.dtype),
        fraction_to_boundary=options.fraction_to_boundary,
        warm_start_floor=options.warm_start_floor,
        infeasibility_threshold=options.infeasibility_threshold,
        state_constraints=options.state_constraints,
    )
    if options.kernel == "native":
        return native_solve(qp, warm_start)
    # "auto": the native kernel where the program runs on a CPU, XLA's IPM elsewhere.
    return jax.lax.platform_dependent(
        qp, warm_start, cpu=native_solve,
        default=lambda qp_, ws_: _solve_qp_xla(qp_, ws_, options),
    )


def _solve_qp_xla(qp: OCPQP, warm_start: QPIterate | None, options: IPMOptions) -> QPSolution:
    """The IPM iterations as XLA operations (any backend)."""
    dtype = qp.q.dtype
    tol = effective_tolerance(options.tolerance, dtype)
    tau = options.fraction_to_boundary
    unroll = options.unroll
    lq = RICCATI_BACKENDS[options.riccati]
    primal_scale, dual_scale = _scales(qp)
    nc_total = qp.d.size
    mu_scale = jnp.maximum(primal_scale, dual_scale)
    st = _stack(qp)
    # The blocks fixed over the iterations, in the backend's form, made here once (outside the
    # while loop; the fused GPU kernels take them padded).
    ops = lq.operands(st.H, st.M, st.G if options.state_constraints else qp.D,
                      jnp.swapaxes(qp.A[1:], -1, -2), qp.Q[-1], jnp.zeros_like(qp.x0))

    data_ok = _all_finite((qp, warm_start))  # (None, the cold start, has no leaves)
    init = initial_iterate(qp, warm_start, options.warm_start_floor)
    init = jax.tree.map(lambda a: jnp.where(data_ok, a, jnp.zeros_like(a)), init)

    def measure(it: QPIterate):
        it, res, stationarity = _measure(qp, st, it, unroll, lq, ops.Phi)
        primal = max_over(jnp.abs(res.r_dyn), jnp.abs(res.r_c))  # (r_c empty without constraints)
        # Largest single s * lambda (not the mean), so every constraint meets the tolerance.
        comp = jnp.max(it.s * it.lam) if nc_total else jnp.zeros((), dtype)
        return it, res, SolverStats(
            iterations=jnp.zeros((), jnp.int32),
            primal_residual=primal.astype(dtype),
            dual_residual=stationarity.astype(dtype),
            complementarity=comp.astype(dtype),
        )

    def converged(stats: SolverStats) -> Array:
        return (
            (stats.primal_residual <= tol * primal_scale)
            & (stats.dual_residual <= tol * dual_scale)
            & (stats.complementarity <= tol * mu_scale)
        )

    def step_gradient(it, res: _Measure, target):
        """Gradient of the condensed LQ step for the complementarity target s lam = target."""
        w = (it.lam * res.r_c - target) / it.s
        return res.grad + _rows_t(qp, w)

    def slack_step(it, dx, du, res: _Measure, target):
        ds = _rows(qp, dx, du) + res.r_c
        # lam ds + s dlam = target - s lam
        dlam = (target - it.s * it.lam - it.lam * ds) / it.s
        return ds, dlam

    def direction(factor, it, res, target, first_vector=None):
        vec = first_vector
        if vec is None:
            vec = lq.solve_vector(
                factor, step_gradient(it, res, target), res.grad_n, ops.M, res.r_dyn, unroll
            )
        dx, du = lq.forward(factor, vec, ops.M, res.r_dyn, ops.x0, unroll)
        ds, dlam = slack_step(it, dx[:-1], du, res, target)
        return dx, du, ds, dlam

    def body(carry):
        it, k, status, stats, res = carry
        # H~ = H + G^T Sigma G (on the inputs' block D^T Sigma D without state constraints),
        # formed by the backend's factorisation.
        barrier = riccati.Barrier(ops.G, it.lam / it.s)
        mu = jnp.sum(it.s * it.lam) / max(nc_total, 1)

        # Predictor (affine scaling, target s lam = 0); the factorisation is fused with its
        # vector pass.
        zero = jnp.zeros_like(it.s)
        factor, vec = lq.factorize(
            ops.H, step_gradient(it, res, zero), ops.Q_N, res.grad_n, ops.M, res.r_dyn, unroll,
            barrier=barrier,
        )
        _, _, ds_aff, dlam_aff = direction(factor, it, res, zero, vec)
        alpha_aff = _step_to_boundary(it.s, ds_aff, it.lam, dlam_aff)
        mu_aff = jnp.sum((it.s + alpha_aff * ds_aff) * (it.lam + alpha_aff * dlam_aff)) / max(
            nc_total, 1
        )
        sigma = jnp.clip((mu_aff / jnp.maximum(mu, jnp.finfo(dtype).tiny)) ** 3, 0.0, 1.0)

        # Corrector: centring sigma mu and Mehrotra's second-order term, same factorisation.
        # The centring target never goes below a tenth of the complementarity tolerance: driving
        # mu to round-off only inflates lambda / s (and the condition of H~) without improving
        # the solution, and the dual residual then stalls at that conditioning.
        mu_target = jnp.maximum(sigma * mu, 0.1 * tol * mu_scale)
        target = mu_target - ds_aff * dlam_aff
        dx, du, ds, dlam = direction(factor, it, res, target)
        alpha = jnp.minimum(1.0, tau * _step_to_boundary(it.s, ds, it.lam, dlam))

        new = QPIterate(
            x=it.x + alpha * dx,
            u=it.u + alpha * du,
            pi=it.pi,
            lam=it.lam + alpha * dlam,
            s=it.s + alpha * ds,
        )
        factor_ok = jnp.all(jnp.isfinite(factor.L_inv))
        new_ok = _all_finite(new)
        diverged = jnp.asarray(False)
        if nc_total:
            # lam > c_d or s > c_p, as one max_over (x - c > 0 exactly when x > c).
            thr = options.infeasibility_threshold
            diverged = max_over(new.lam - thr * dual_scale, new.s - thr * primal_scale) > 0
        fail = failure_status(factor_ok, new_ok, diverged)
        keep_old = fail != _RUNNING
        it_next = jax.tree.map(lambda a, b: jnp.where(keep_old, a, b), it, new)
        it_next, res_next, new_stats = measure(it_next)
        k_next = k + 1
        status_next = next_status(fail, converged(new_stats), k_next, options.max_iterations)
        return it_next, k_next, status_next, new_stats._replace(iterations=k_next), res_next

    init, res0, stats0 = measure(init)
    # Non-finite data: the costates measured from it are not finite either; the returned
    # iterate is the (zero) starting point.
    init = init._replace(pi=jnp.where(data_ok, init.pi, jnp.zeros_like(init.pi)))
    status0 = jnp.where(
        ~data_ok,
        jnp.int32(Status.NONFINITE),
        jnp.where(converged(stats0), jnp.int32(Status.SUCCESS), jnp.int32(_RUNNING)),
    )
    carry = (init, jnp.zeros((), jnp.int32), status0, stats0, res0)
    # Iterations before the loop's first test, as a loop of static trip count: XLA knows its
    # count, so on a GPU no predicate is copied to the host and the host launches the next
    # iteration while the card runs this one.  Each is kept only while the solve runs, so the
    # result is the while loop's.
    def masked(_, c):
        running = c[2] == _RUNNING
        return jax.tree.map(lambda new, old: jnp.where(running, new, old), body(c), c)

    speculative = min(options.speculative_iterations, options.max_iterations)
    if speculative:
        carry = jax.lax.fori_loop(0, speculative, masked, carry)
    it, _, status, stats, _ = jax.lax.while_loop(lambda c: c[2] == _RUNNING, body, carry)
    return QPSolution(iterate=it, status=status, stats=stats)


_solve_qp_implicit = implicit.implicit_ocp_solver(_solve_qp)


@full_precision
def solve_qp(
    qp: OCPQP, warm_start: QPIterate | None = None, options: IPMOptions = IPMOptions()
) -> QPSolution:
    """Solve the OCP QP (20) by Mehrotra's predictor-corrector interior-point method.

    Pure and vmappable; nothing raises inside: the outcome is ``QPSolution.status`` (a
    ``Status``) and on NONFINITE / NOT_POSITIVE_DEFINITE / INFEASIBLE the returned iterate is the
    last finite one (the starting point at worst).  Differentiable in forward and reverse mode
    with respect to every field of ``qp`` by the implicit-function theorem at the returned point
    (``qp.implicit``: one Riccati solve per tangent / cotangent, the iterations are not
    differentiated); the warm start has zero derivative.
    """
    _validate_qp(qp, warm_start)
    return _solve_qp_implicit(qp, warm_start, options)


def _validate_qp(qp: OCPQP, warm_start: QPIterate | None) -> None:
    if not isinstance(qp, OCPQP):
        raise ValueError(f"expected an OCPQP, got {type(qp).__name__}.")
    if qp.b.ndim != 2:
        raise ValueError(
            f"qp.b must have shape (N, nx) (vmap for batches), got {tuple(qp.b.shape)}."
        )
    n, nx = qp.b.shape
    nu, nc = qp.r.shape[-1], qp.d.shape[-1]
    if n < 1:
        raise ValueError("the QP horizon N must be at least 1.")
    shapes = {
        "Q": (n + 1, nx, nx), "S": (n, nu, nx), "R": (n, nu, nu), "q": (n + 1, nx),
        "r": (n, nu), "A": (n, nx, nx), "B": (n, nx, nu), "b": (n, nx), "C": (n, nc, nx),
        "D": (n, nc, nu), "d": (n, nc), "x0": (nx,),
    }
    dtype = qp.q.dtype
    for name, shape in shapes.items():
        value = getattr(qp, name)
        if tuple(value.shape) != shape:
            raise ValueError(f"qp.{name} must have shape {shape}, got {tuple(value.shape)}.")
        if value.dtype != dtype:
            raise ValueError(f"qp.{name} has dtype {value.dtype}; all QP data must be {dtype}.")
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"QP data must be floating point, got {dtype}.")
    if warm_start is not None:
        ws_shapes = {"x": (n + 1, nx), "u": (n, nu), "pi": (n, nx), "lam": (n, nc), "s": (n, nc)}
        for name, shape in ws_shapes.items():
            value = getattr(warm_start, name)
            if tuple(value.shape) != shape:
                raise ValueError(
                    f"warm_start.{name} must have shape {shape}, got {tuple(value.shape)}."
                )
