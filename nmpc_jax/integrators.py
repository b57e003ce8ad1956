"""Discretisations x_{k+1} = f(x_k, u_k, a_k) of eq. (6) (paper section VIII-A1).

``g(x, u, *args)`` is a continuous-time right-hand side; ``args`` is a pytree of arrays (foot
positions, contact flags, robot parameters) that may carry tangents.  The implicit midpoint rule
differentiates by the implicit-function theorem at the computed solution (custom JVP, so both
forward and reverse mode work): A_k, B_k are the exact derivatives of the implicit-midpoint map
once its equation is solved to round-off, independent of how the iteration reached it.
"""

from __future__ import annotations

import enum
from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp

from nmpc_jax import linalg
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
    g: RHS, x: Array, u: Array, args, dt: Array, newton_iterations: int = 4
) -> Array:
    """Order 2: solves z = x + dt g((x + z)/2, u) from the explicit-Euler guess.

    Simplified (chord) Newton: the Jacobian I - dt/2 g_x is formed and inverted once
    (``linalg.inv``), at the explicit-Euler guess, and reused by every step; each step is one
    evaluation of g and one matrix-vector product.  The contraction factor is
    ||F_z(z0)^{-1} (F_z(z*) - F_z(z0))|| = O(dt^3 |g_xx| |g|): measured on random SRBD states
    at T_s = 0.04 s the residual after 2, 3, 4, 5 steps is 3e-8, 4e-10, 3e-14, 3e-16, so
    ``newton_iterations`` = 4 (static) reaches float64 round-off.
    """
    z = x + dt * g(x, u, *args)
    residual = lambda z_: _midpoint_residual(g, z_, x, u, args, dt)  # noqa: E731
    f_z_inv = linalg.inv(jax.jacfwd(residual)(z))
    for _ in range(newton_iterations):
        z = z - f_z_inv @ residual(z)
    return z


@implicit_midpoint.defjvp
def _implicit_midpoint_jvp(g, newton_iterations, primals, tangents):
    x, u, args, dt = primals
    dx, du, dargs, ddt = tangents
    z = implicit_midpoint(g, x, u, args, dt, newton_iterations)
    # Implicit-function theorem on F(z; x, u, args, dt) = z - x - dt g((x + z)/2, u) = 0:
    # F_z dz = -F_p dp.  g is linearised once at the midpoint; F_z and the tangent part are
    # evaluations of that linear map (no re-linearisation per tangent).
    mid = 0.5 * (x + z)
    g_mid, g_lin = jax.linearize(lambda m, u_, a_: g(m, u_, *a_), mid, u, args)
    zero_u = jax.tree.map(jnp.zeros_like, u)
    zero_args = jax.tree.map(jnp.zeros_like, args)
    eye = jnp.eye(x.shape[0], dtype=x.dtype)
    g_x = jax.vmap(lambda e: g_lin(e, zero_u, zero_args), out_axes=1)(eye)
    f_z = eye - 0.5 * dt * g_x
    d_residual = -dx - dt * g_lin(0.5 * dx, du, dargs) - ddt * g_mid
    return z, -linalg.solve(f_z, d_residual)


def discretize(
    g: RHS,
    x: Array,
    u: Array,
    args,
    dt: Array,
    integrator: Integrator = Integrator.IMPLICIT_MIDPOINT,
    newton_iterations: int = 4,
) -> Array:
    """One step of the chosen integrator (``integrator`` and ``newton_iterations`` are static)."""
    integrator = Integrator(integrator)
    if integrator is Integrator.EULER:
        return explicit_euler(g, x, u, args, dt)
    if integrator is Integrator.RK4:
        return rk4(g, x, u, args, dt)
    return implicit_midpoint(g, x, u, args, dt, newton_iterations)


def implicit_midpoint_jacobians(
    g: RHS, x: Array, u: Array, args, dt: Array, newton_iterations: int = 4
) -> tuple[Array, Array, Array]:
    """(z, A, B) of the implicit midpoint map: z as ``implicit_midpoint``, and its derivatives
    by the implicit-function theorem written out (the same values as ``jax.jacfwd`` through the
    custom JVP, with fewer operations: one Jacobian of g at the midpoint and one LU solve with
    nx + nu right-hand sides):

        F_z = I - dt/2 g_x,   A = F_z^{-1} (I + dt/2 g_x),   B = F_z^{-1} dt g_u.
    """
    z = implicit_midpoint(g, x, u, args, dt, newton_iterations)
    mid = 0.5 * (x + z)
    # One Jacobian per argument: each pushes forward tangents of its own argument only, so the
    # other's paths through g drop out (symbolic zeros).
    g_x = jax.jacfwd(lambda m: g(m, u, *args))(mid)
    g_u = jax.jacfwd(lambda u_: g(mid, u_, *args))(u)
    eye = jnp.eye(x.shape[0], dtype=x.dtype)
    half = 0.5 * dt * g_x
    rhs = jnp.concatenate([eye + half, dt * g_u], axis=1)
    ab = linalg.solve(eye - half, rhs)
    return z, ab[:, : x.shape[0]], ab[:, x.shape[0]:]


def discretize_with_jacobians(g: RHS, x: Array, u: Array, args, dt: Array,
                              integrator: Integrator = Integrator.IMPLICIT_MIDPOINT,
                              newton_iterations: int = 4) -> tuple[Array, Array, Array]:
    """(x_next, A, B) = the step of ``discretize`` and its derivatives wrt x and u."""
    integrator = Integrator(integrator)
    if integrator is Integrator.IMPLICIT_MIDPOINT:
        return implicit_midpoint_jacobians(g, x, u, args, dt, newton_iterations)

    def f(x_, u_):
        z = discretize(g, x_, u_, args, dt, integrator, newton_iterations)
        return z, z

    (a_mat, b_mat), z = jax.jacfwd(f, argnums=(0, 1), has_aux=True)(x, u)
    return z, a_mat, b_mat
