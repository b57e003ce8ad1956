"""Discretisations x_{k+1} = f(x_k, u_k, a_k) of eq. (6) (paper section VIII-A1).

``g(x, u, *args)`` is a continuous-time right-hand side; ``args`` is a pytree of arrays (foot
positions, contact flags, robot parameters) that may carry tangents.  The implicit midpoint rule
differentiates by the implicit-function theorem at the Newton solution (custom JVP, so both
forward and reverse mode work and A_k, B_k are exact derivatives of the discrete map that was
actually solved, independent of how many Newton steps reached it).
"""

from __future__ import annotations

import enum
from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp

from nmpc_jax.types import Array

RHS = Callable[..., Array]


class Integrator(enum.Enum):
    EULER = "euler"
    RK4 = "rk4"
    IMPLICIT_MIDPOINT = "implicit_midpoint"


def explicit_euler(g: RHS, x: Array, u: Array, args, dt: Array) -> Array:
    """Order 1: x + dt g(x, u)."""
    return x + dt * g(x, u, *args)


def rk4(g: RHS, x: Array, u: Array, args, dt: Array) -> Array:
    """Classical 4-stage Runge-Kutta, order 4, input held constant over the interval."""
    k1 = g(x, u, *args)
    k2 = g(x + 0.5 * dt * k1, u, *args)
    k3 = g(x + 0.5 * dt * k2, u, *args)
    k4 = g(x + dt * k3, u, *args)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _midpoint_residual(g: RHS, z: Array, x: Array, u: Array, args, dt: Array) -> Array:
    # Implicit midpoint rule: z = x + dt g((x + z) / 2, u).
    return z - x - dt * g(0.5 * (x + z), u, *args)


@partial(jax.custom_jvp, nondiff_argnums=(0, 5))
def implicit_midpoint(
    g: RHS, x: Array, u: Array, args, dt: Array, newton_iterations: int = 3
) -> Array:
    """Order 2: solves z = x + dt g((x + z)/2, u) by Newton's method from the explicit-Euler guess.

    ``newton_iterations`` is static; 3 reach float64 round-off for the SRBD at T_s = 0.04 s
    (Newton converges quadratically from an O(dt^2) initial error).
    """
    z = x + dt * g(x, u, *args)
    residual = lambda z_: _midpoint_residual(g, z_, x, u, args, dt)  # noqa: E731
    for _ in range(newton_iterations):
        z = z - jnp.linalg.solve(jax.jacfwd(residual)(z), residual(z))
    return z


@implicit_midpoint.defjvp
def _implicit_midpoint_jvp(g, newton_iterations, primals, tangents):
    x, u, args, dt = primals
    z = implicit_midpoint(g, x, u, args, dt, newton_iterations)
    # Implicit-function theorem on F(z; x, u, args, dt) = 0: dz = -F_z^{-1} (F_p dp).
    _, d_residual = jax.jvp(
        lambda x_, u_, a_, dt_: _midpoint_residual(g, z, x_, u_, a_, dt_), primals, tangents
    )
    f_z = jax.jacfwd(lambda z_: _midpoint_residual(g, z_, x, u, args, dt))(z)
    return z, -jnp.linalg.solve(f_z, d_residual)


def discretize(
    g: RHS,
    x: Array,
    u: Array,
    args,
    dt: Array,
    integrator: Integrator = Integrator.IMPLICIT_MIDPOINT,
    newton_iterations: int = 3,
) -> Array:
    """One step of the chosen integrator (``integrator`` and ``newton_iterations`` are static)."""
    integrator = Integrator(integrator)
    if integrator is Integrator.EULER:
        return explicit_euler(g, x, u, args, dt)
    if integrator is Integrator.RK4:
        return rk4(g, x, u, args, dt)
    return implicit_midpoint(g, x, u, args, dt, newton_iterations)
