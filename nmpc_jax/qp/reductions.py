"""max / min / all over several arrays at once: one GPU kernel for one robot, and no copies for
a batch.

A single robot's IPM iteration on a GPU is bound by its kernel count, and each reduction is a
kernel of its own.  A test over several arrays (the two step lengths, the finiteness of an
iterate) is therefore one reduction over the arrays raveled, padded with the reduction's
identity to the longest and combined elementwise: XLA fuses the pads and the combination into
the reduction's kernel.  (A reduction over their concatenation is not one kernel: XLA's
simplifier splits it back into one reduction per array, as the tick's optimised HLO of session
20 shows.)  Under ``jax.vmap`` the batch rule (``jax.custom_batching.custom_vmap``) reduces
each array over its own axes and combines the per-robot values elementwise: a batch of robots
fills the card anyway, and a concatenation over the batch had cost a copy (session 20: 3 % fewer
steps per second at 16,384 robots).  All of them give the same value exactly, NaN included:
max, min and all do not depend on the order of their operands.

The functions are not differentiable (``custom_vmap`` has no reverse-mode rule).  They compute
tests and step lengths, not values a gradient flows through: the IPM's solution is
differentiated implicitly (``qp.implicit``), and callers outside it pass boolean arrays.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from nmpc_jax.types import Array


def maxima(*groups: Sequence[Array]) -> Array:
    """The largest element of each group of arrays (``-inf`` for a group with no elements;
    empty arrays are ignored), a vector in the arrays' promoted floating dtype.  A NaN in a
    group is that group's maximum.

    For one robot on a GPU it is one reduction kernel: each group raveled, padded with -inf to
    a common length and combined elementwise into one row, the rows stacked and reduced along
    their length.  On a CPU, where kernels are cheap and padding is work (the IPM's check of
    its data pads 17 arrays to the longest: 0.17 ms of a 0.3 ms solve), each group is one
    reduction over its concatenation (``lax.platform_dependent`` picks when the program is
    lowered)."""
    dtype = jnp.result_type(float, *[a for g in groups for a in g])
    sizes = tuple(len(g) for g in groups)
    arrays = [jnp.asarray(a).astype(dtype) for g in groups for a in g]

    def split(values):
        out, start = [], 0
        for n in sizes:
            out.append([v for v in values[start:start + n] if v is not None])
            start += n
        return out

    def padded(*arrays):  # one kernel: XLA fuses the pads and the maxima into the reduction
        rows = [[jnp.ravel(a) for a in arrays_g if a.size] for arrays_g in split(arrays)]
        n = max([a.size for row in rows for a in row], default=1)
        lowest = jnp.full((n,), -jnp.inf, dtype)
        return jnp.max(jnp.stack([functools.reduce(jnp.maximum, [
            jnp.pad(a, (0, n - a.size), constant_values=-jnp.inf) for a in row], lowest)
            for row in rows]), axis=1)

    def concatenated(*arrays):  # one reduction per array on a CPU: no work on padding
        return jnp.stack([jnp.max(jnp.concatenate(
            [jnp.ravel(a) for a in arrays_g if a.size] + [jnp.full((1,), -jnp.inf, dtype)]))
            for arrays_g in split(arrays)])

    @custom_vmap
    def one(*arrays):
        return jax.lax.platform_dependent(*arrays, cpu=concatenated, default=padded)

    @one.def_vmap
    def _batched(axis_size, in_batched, *arrays):
        per_robot = [(jnp.max(a.reshape(axis_size, -1), axis=1) if batched
                      else jnp.broadcast_to(jnp.max(a), (axis_size,))) if a.size else None
                     for a, batched in zip(arrays, in_batched)]
        lowest = jnp.full((axis_size,), -jnp.inf, dtype)
        return jnp.stack([functools.reduce(jnp.maximum, g, lowest) for g in split(per_robot)],
                         axis=1), True

    return one(*arrays)


def max_over(*arrays: Array) -> Array:
    """The largest element of the arrays (empty ones ignored; not all empty), in their
    promoted floating dtype."""
    return maxima(arrays)[0]


def min_over(*arrays: Array) -> Array:
    """The smallest element of the arrays (empty ones ignored; not all empty): -max(-x),
    exact."""
    return -maxima([-a for a in arrays])[0]


def all_over(*arrays: Array) -> Array:
    """Whether every element of the boolean arrays is true."""
    return maxima([~a for a in arrays])[0] <= 0


def any_over(*arrays: Array) -> Array:
    """Whether any element of the boolean arrays is true."""
    return maxima(arrays)[0] > 0
