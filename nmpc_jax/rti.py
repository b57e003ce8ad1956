"""Real-time iteration (paper section VII): prepare / feedback / shift, and a converged SQP.

"First discretise, then linearise": A_k, B_k are derivatives of the discrete map (6) (implicit
midpoint by default) by automatic differentiation; the Gauss-Newton Hessian of the least-squares
cost (2) is H_k = 2 J_k^T W_k J_k with gradient 2 J_k^T W_k r_k (the objective is sum w r^2;
``ocp.stage_gauss_newton`` forms them from the residual's structure); the
constraints (7) are linear in the forces, so the QP keeps them exactly.  The QP (20) is written in
the deviations dx = x - x^L, du = u - u^L from the linearisation point (x^L, u^L).

``prepare`` needs no state estimate; ``feedback`` embeds dx_0 = x^_0 - x^L_0 and solves the QP with
the Riccati interior-point method.  A robot whose QP fails (NaN data or state, indefinite blocks,
infeasible constraints) keeps its linearisation point (the shifted previous plan) as its output.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from nmpc_jax import ocp as ocp_lib
from nmpc_jax import packing
from nmpc_jax.integrators import Integrator
from nmpc_jax.precision import full_precision
from nmpc_jax.qp import IPMOptions, OCPQP, QPIterate, solve_qp
from nmpc_jax.qp.ipm import default_tolerance
from nmpc_jax.qp.reductions import all_over
from nmpc_jax.types import NC, NU, NX, Array, OCPData, SolverStats, Status, Trajectory
from nmpc_jax.validation import validate_ocp, validate_state, validate_trajectory


@dataclasses.dataclass(frozen=True)
class RTIOptions:
    """Static options (hashable).

    integrator:        discretisation of (5) in the prediction model.
    newton_iterations: Newton steps of the implicit midpoint rule.
    qp:                options of the interior-point QP solver.  The RTI default tolerance 1e-6
                       (raised to the float32 floor, see IPMOptions) is what a single QP per tick
                       needs: in the SRBD closed loop it gives the same plans to 1e-5 as 1e-10
                       with 2.5-3 instead of 4.5 IPM iterations.  ``solve_sqp`` solves its QPs to
                       the dtype's default tolerance (or this one, if tighter).  The QP (21)
                       constrains the forces only, hence ``state_constraints=False``.
    """

    integrator: Integrator = Integrator.IMPLICIT_MIDPOINT
    newton_iterations: int = 4
    qp: IPMOptions = IPMOptions(max_iterations=25, tolerance=1e-6, state_constraints=False)

    def __post_init__(self):
        object.__setattr__(self, "integrator", Integrator(self.integrator))
        if self.newton_iterations < 0:
            raise ValueError(f"newton_iterations must be >= 0, got {self.newton_iterations}.")


class RTIState(NamedTuple):
    """What one tick hands to the next.

    trajectory: the current plan, also the next linearisation point after ``shift``
    qp_iterate: the QP's primal-dual iterate (in deviations), the QP warm start
    """

    trajectory: Trajectory
    qp_iterate: QPIterate


class PreparedQP(NamedTuple):
    """The QP built by ``prepare``; ``qp.x0`` is a placeholder until ``feedback``."""

    qp: OCPQP
    linearization: Trajectory
    warm_start: QPIterate


class RTIResult(NamedTuple):
    """status: a ``Status`` code; stats: the QP's SolverStats; qp_iterate: its final iterate."""

    trajectory: Trajectory
    status: Array
    stats: SolverStats
    qp_iterate: QPIterate


class SQPResult(NamedTuple):
    """trajectory: the converged plan; status: a ``Status`` code; iterations: SQP iterations;
    qp_iterations: IPM iterations summed over them; step_norm: the last max |dz|."""

    trajectory: Trajectory
    status: Array
    iterations: Array
    qp_iterations: Array
    step_norm: Array


def _zero_iterate(n: int, dtype) -> QPIterate:
    return QPIterate(
        x=jnp.zeros((n + 1, NX), dtype),
        u=jnp.zeros((n, NU), dtype),
        pi=jnp.zeros((n, NX), dtype),
        lam=jnp.ones((n, NC), dtype),
        s=jnp.ones((n, NC), dtype),
    )


def init_state(ocp: OCPData, x0: Array, trajectory: Trajectory | None = None) -> RTIState:
    """A first RTI state: the given trajectory, or x0 held over the horizon with u = u_ref
    (section V: "for the very first run ... this reference trajectory also serves as an initial
    guess"; the measured x0 replaces the unreliable reference z, roll, pitch)."""
    validate_ocp(ocp)
    dtype = ocp.stage.x_ref.dtype
    validate_state(x0, dtype)
    n = ocp.horizon
    if trajectory is None:
        xs = jnp.broadcast_to(x0, (n + 1, NX))
        trajectory = Trajectory(xs=xs, us=ocp.stage.u_ref)
    validate_trajectory(trajectory, n, dtype)
    return RTIState(trajectory=trajectory, qp_iterate=_zero_iterate(n, dtype))


@full_precision
def linearize(ocp: OCPData, guess: Trajectory, options: RTIOptions = RTIOptions()) -> OCPQP:
    """The QP (20)-(21) at the linearisation point ``guess`` (``x0`` left at zero)."""
    model, weights, stage = ocp_lib.stage_slices(ocp)

    def one_stage(x, u, x_next, m, w, s):
        x_plus, a_mat, b_mat = ocp_lib.step_jacobians(x, u, m, s, options.integrator,
                                                      options.newton_iterations)
        q_mat, r_mat, q_vec, r_vec = ocp_lib.stage_gauss_newton(x, u, m, w, s)
        g_mat, h = ocp_lib.constraint_matrices(s)
        return (
            q_mat, jnp.zeros((NU, NX), x.dtype), r_mat, q_vec, r_vec,
            a_mat, b_mat, x_plus - x_next, g_mat, g_mat @ u + h,
        )

    with jax.named_scope("rti_linearize"):
        xs, us = guess.xs, guess.us
        q, s_mat, r_mat, qv, rv, a, b, bv, d_mat, dv = jax.vmap(one_stage)(
            xs[:-1], us, xs[1:], model, weights, stage
        )
        q_n = 2.0 * ocp.weights.state[-1]
        dtype = xs.dtype
        q_all = jnp.concatenate([q, jnp.diag(q_n)[None]], axis=0)
        qv_all = jnp.concatenate([qv, (q_n * (xs[-1] - ocp.stage.x_ref[-1]))[None]], axis=0)
        n = us.shape[0]
        return OCPQP(
            Q=q_all, S=s_mat, R=r_mat, q=qv_all, r=rv, A=a, B=b, b=bv,
            C=jnp.zeros((n, NC, NX), dtype), D=d_mat, d=dv, x0=jnp.zeros((NX,), dtype),
        )


def prepare(ocp: OCPData, state: RTIState, options: RTIOptions = RTIOptions()) -> PreparedQP:
    """Preparation phase: linearise along ``state.trajectory`` (already shifted) and build the
    QP and its warm start; nothing here depends on the state estimate."""
    validate_ocp(ocp)
    validate_trajectory(state.trajectory, ocp.horizon, ocp.stage.x_ref.dtype)
    qp = linearize(ocp, state.trajectory, options)
    warm = state.qp_iterate._replace(
        x=jnp.zeros_like(state.qp_iterate.x), u=jnp.zeros_like(state.qp_iterate.u)
    )
    return PreparedQP(qp=qp, linearization=state.trajectory, warm_start=warm)


def _usable(status: Array) -> Array:
    return (status == Status.SUCCESS) | (status == Status.MAX_ITERATIONS)


def feedback(
    prepared: PreparedQP, x0: Array, options: RTIOptions = RTIOptions()
) -> tuple[RTIState, RTIResult]:
    """Feedback phase: embed x^_0, solve the QP, update the plan (or keep the linearisation
    point if the QP failed)."""
    lin = prepared.linearization
    validate_state(x0, lin.xs.dtype)
    with jax.named_scope("rti_feedback"):
        qp = prepared.qp._replace(x0=x0 - lin.xs[0])
        sol = solve_qp(qp, prepared.warm_start, options.qp)
        candidate = Trajectory(xs=lin.xs + sol.iterate.x, us=lin.us + sol.iterate.u)
        ok = _usable(sol.status) & all_over(jnp.isfinite(candidate.xs), jnp.isfinite(candidate.us))
        status = jnp.where(
            ok | ~_usable(sol.status), sol.status, jnp.int32(Status.NONFINITE)
        ).astype(jnp.int32)
        plan = jax.tree.map(lambda new, old: jnp.where(ok, new, old), candidate, lin)
        iterate = jax.tree.map(
            lambda new, old: jnp.where(ok, new, old), sol.iterate, prepared.warm_start
        )
    result = RTIResult(trajectory=plan, status=status, stats=sol.stats, qp_iterate=iterate)
    return RTIState(trajectory=plan, qp_iterate=iterate), result


def _shift_rows(a: Array) -> Array:
    return jnp.concatenate([a[1:], a[-1:]], axis=0)


def shift(state: RTIState) -> RTIState:
    """Shift the plan and the QP iterate by one stage (the last stage is repeated), the warm start
    of the next tick."""
    traj = Trajectory(xs=_shift_rows(state.trajectory.xs), us=_shift_rows(state.trajectory.us))
    it = state.qp_iterate
    shifted = QPIterate(
        x=jnp.zeros_like(it.x), u=jnp.zeros_like(it.u), pi=_shift_rows(it.pi),
        lam=_shift_rows(it.lam), s=_shift_rows(it.s),
    )
    return RTIState(trajectory=traj, qp_iterate=shifted)


def rti_step(
    ocp: OCPData, state: RTIState, x0: Array, options: RTIOptions = RTIOptions()
) -> tuple[RTIState, RTIResult]:
    """prepare + feedback on an (already shifted) state."""
    validate_state(x0, ocp.stage.x_ref.dtype)
    return feedback(prepare(ocp, state, options), x0, options)


class PackedRTIStep:
    """``rti_step`` with its inputs (ocp, state, x0) in one flat buffer and its outputs
    (new state, result) in another (``nmpc_jax.packing``, bit for bit).

    For one robot on a GPU, where each input buffer of a call costs time before the program
    starts: ``step(pack(ocp, state, x0))`` is ``rti_step``'s computation with one input buffer
    and one output buffer instead of 27 and 19.  ``pack`` and ``unpack`` are pure and also work
    inside the caller's own jitted code (fusing ``pack`` with the program that makes the
    inputs, such as the reference generator, moves the per-buffer cost there out of the tick).
    The layouts are those of the example arguments; other shapes or dtypes are a ValueError.
    ``jax.vmap(packed.step)`` runs a batch of packed robots.
    """

    def __init__(self, ocp: OCPData, state: RTIState, x0: Array,
                 options: RTIOptions = RTIOptions()):
        validate_ocp(ocp)
        dtype = ocp.stage.x_ref.dtype
        validate_trajectory(state.trajectory, ocp.horizon, dtype)
        validate_state(x0, dtype)
        self.options = options
        self.inputs = packing.layout((ocp, state, x0))
        self.outputs = packing.layout(
            jax.eval_shape(lambda *a: rti_step(*a, options=options), ocp, state, x0))

    def step(self, flat: Array) -> Array:
        """The packed outputs of ``rti_step`` on the packed inputs ``flat`` (jitted; the
        program is shared by steps of equal layouts and options)."""
        return _packed_step(flat, self.inputs, self.outputs, self.options)

    def pack(self, ocp: OCPData, state: RTIState, x0: Array) -> Array:
        return self.inputs.pack((ocp, state, x0))

    def unpack(self, flat: Array) -> tuple[RTIState, RTIResult]:
        return self.outputs.unpack(flat)


@partial(jax.jit, static_argnums=(1, 2, 3))
def _packed_step(flat: Array, inputs: packing.Layout, outputs: packing.Layout,
                 options: RTIOptions) -> Array:
    ocp, state, x0 = inputs.unpack(flat)
    return outputs.pack(rti_step(ocp, state, x0, options))


def solve_sqp(
    ocp: OCPData,
    x0: Array,
    guess: Trajectory,
    options: RTIOptions = RTIOptions(),
    *,
    max_iterations: int = 50,
    tolerance: float | None = None,
) -> SQPResult:
    """Gauss-Newton SQP with full steps, iterated until max |dz| <= tolerance * max(1, |z|)
    (offline use and verification).  The QPs are solved to the IPM's tolerance, warm-started
    from the previous SQP iteration's multipliers."""
    validate_ocp(ocp)
    dtype = ocp.stage.x_ref.dtype
    validate_state(x0, dtype)
    validate_trajectory(guess, ocp.horizon, dtype)
    if max_iterations < 1:
        raise ValueError(f"max_iterations must be >= 1, got {max_iterations}.")
    tol = tolerance
    if tol is None:
        tol = 1e-10 if jnp.finfo(dtype).bits == 64 else 1e-4
    qp_tol = default_tolerance(dtype)
    if options.qp.tolerance is not None:
        qp_tol = min(qp_tol, options.qp.tolerance)
    qp_options = dataclasses.replace(
        options.qp, max_iterations=max(options.qp.max_iterations, 50), tolerance=qp_tol
    )
    inner = dataclasses.replace(options, qp=qp_options)
    guess = guess._replace(xs=guess.xs.at[0].set(x0))
    state = RTIState(trajectory=guess, qp_iterate=_zero_iterate(ocp.horizon, dtype))

    def body(carry):
        st, k, status, qp_its, _ = carry
        new_state, res = rti_step(ocp, st, x0, inner)
        step = jnp.maximum(
            jnp.max(jnp.abs(new_state.trajectory.xs - st.trajectory.xs)),
            jnp.max(jnp.abs(new_state.trajectory.us - st.trajectory.us)),
        )
        scale = jnp.maximum(
            1.0,
            jnp.maximum(jnp.max(jnp.abs(new_state.trajectory.xs)),
                        jnp.max(jnp.abs(new_state.trajectory.us))),
        )
        k_next = k + 1
        qp_failed = ~_usable(res.status)
        status_next = jnp.where(
            qp_failed,
            res.status,
            jnp.where(
                step <= tol * scale,
                jnp.int32(Status.SUCCESS),
                jnp.where(k_next >= max_iterations, jnp.int32(Status.MAX_ITERATIONS),
                          jnp.int32(-1)),
            ),
        ).astype(jnp.int32)
        return new_state, k_next, status_next, qp_its + res.stats.iterations, step

    zero = jnp.zeros((), jnp.int32)
    final, k, status, qp_its, step = jax.lax.while_loop(
        lambda c: c[2] == -1,
        body,
        (state, zero, jnp.int32(-1), zero, jnp.asarray(jnp.inf, dtype)),
    )
    return SQPResult(
        trajectory=final.trajectory, status=status, iterations=k, qp_iterations=qp_its,
        step_norm=step,
    )
