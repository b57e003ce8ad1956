"""nmpc_jax.rti.solve_sqp (converged SQP) against IPOPT on the independent CasADi NLP.

Both start from the problem's guess (x_ref with x0 at stage 0, u_ref).  Error measure per
trajectory: ||delta||_inf / max(||ref||_inf, 1).
  float64 SQP vs IPOPT (tol 1e-12):  <= 1e-6 for xs and us; objective to 1e-9 relative.
  float32 SQP vs float64 SQP:        <= 1e-3 for xs and us (forces ~200 N: ~0.2 N; positions and
                                     angles ~1e-3 m / rad), status SUCCESS or MAX_ITERATIONS.
All four problems use N = 24 so that one compilation per dtype serves them; one N = 50 case.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import problems
from nmpc_jax.ocp import objective
from nmpc_jax.rti import RTIOptions, solve_sqp
from nmpc_jax.types import Status, Trajectory
from nmpc_jax.peers.casadi_nlp import solve_ocp_ipopt

N_TEST = 24
MAX_ITERATIONS = 50
TOLERANCE = 1e-10
TOLERANCE_F32 = 1e-4

_sqp = jax.jit(solve_sqp, static_argnames=("options", "max_iterations", "tolerance"))


def _rel(a, ref) -> float:
    a, ref = np.asarray(a, np.float64), np.asarray(ref, np.float64)
    return float(np.max(np.abs(a - ref)) / max(float(np.max(np.abs(ref))), 1.0))


@functools.lru_cache(maxsize=None)
def _problem(name, N):
    return problems.BUILDERS[name](N=N)


@functools.lru_cache(maxsize=None)
def _ipopt(name, N):
    prob = _problem(name, N)
    xs, us, info = solve_ocp_ipopt(prob.ocp, prob.x0, prob.guess.xs, prob.guess.us)
    assert info["success"], info["status"]
    assert info["solve_time"] < 5.0
    return xs, us, info


@functools.lru_cache(maxsize=None)
def _sqp64(name, N):
    prob = _problem(name, N)
    return _sqp(prob.ocp, prob.x0, prob.guess, RTIOptions(), max_iterations=MAX_ITERATIONS,
                tolerance=TOLERANCE)


CASES = [(name, N_TEST) for name in problems.BUILDERS] + [("flat_trot", 50)]
CASE_IDS = [f"{name}-N{N}" for name, N in CASES]


@pytest.mark.parametrize("name, N", CASES, ids=CASE_IDS)
def test_sqp_matches_ipopt(name, N):
    xs_ref, us_ref, info = _ipopt(name, N)
    res = _sqp64(name, N)
    assert int(res.status) == Status.SUCCESS, Status(int(res.status)).message
    assert int(res.iterations) < MAX_ITERATIONS
    xs, us = res.trajectory.xs, res.trajectory.us
    assert xs.shape == (N + 1, 12) and us.shape == (N, 12)
    assert _rel(xs, xs_ref) <= 1e-6
    assert _rel(us, us_ref) <= 1e-6
    prob = _problem(name, N)
    cost = float(objective(prob.ocp, Trajectory(xs, us)))
    assert abs(cost - info["objective"]) <= 1e-9 * abs(info["objective"])


@pytest.mark.parametrize("name", list(problems.BUILDERS))
def test_sqp_float32_close_to_float64(name):
    prob = _problem(name, N_TEST)
    ref = _sqp64(name, N_TEST)
    assert int(ref.status) == Status.SUCCESS
    to32 = lambda tree: jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), tree)  # noqa: E731
    res = _sqp(to32(prob.ocp), to32(prob.x0), to32(prob.guess), RTIOptions(),
               max_iterations=MAX_ITERATIONS, tolerance=TOLERANCE_F32)
    assert res.trajectory.us.dtype == jnp.float32
    assert int(res.status) in (Status.SUCCESS, Status.MAX_ITERATIONS), Status(
        int(res.status)).message
    assert np.all(np.isfinite(np.asarray(res.trajectory.xs)))
    assert _rel(res.trajectory.xs, ref.trajectory.xs) <= 1e-3
    assert _rel(res.trajectory.us, ref.trajectory.us) <= 1e-3


def test_ipopt_solutions_differ_between_problems():
    """Guard against a degenerate comparison: the problems' optima are genuinely different and
    the constraints matter in some (active rows in the flat trot and on the inclines)."""
    sols = {name: _ipopt(name, N_TEST) for name in problems.BUILDERS}
    names = list(sols)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert _rel(sols[a][1], sols[b][1]) > 1e-2
    assert int((sols["inclined"][2]["lam"] > 1e-8).sum()) > 0
    # On the inclines the mobility cost pitches the base nose-up (negative pitch) toward the slope.
    assert sols["inclined"][0][-1, 7] < -0.05
