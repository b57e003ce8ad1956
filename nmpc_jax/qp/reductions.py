"""max / min / all over several arrays at once, as one reduction for one robot and without a
concatenation for a batch.

A single robot's IPM iteration on a GPU is bound by its kernel count, and each reduction is a
kernel of its own, so a test over several arrays (the two step lengths, the finiteness of an
iterate) reduces them raveled into one vector: one kernel.  Under ``jax.vmap`` the same
concatenation becomes a copy of every array of the batch, which XLA's GPU fusion does not always
fold into the reduction (session 20: 3 % fewer steps per second at 16,384 robots).  The batch rule
(``jax.custom_batching.custom_vmap``) therefore reduces each array over its own axes and combines
the per-robot values elementwise.  Both give the same value exactly: max, min and all do not
depend on the order of their operands.

The functions are not differentiable (``custom_vmap`` has no reverse-mode rule).  They compute
tests and step lengths, not values a gradient flows through: the IPM's solution is
differentiated implicitly (``qp.implicit``), and callers outside it pass boolean arrays.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from nmpc_jax.types import Array


def _over(reduce, combine, doc):
    @custom_vmap
    def over(*arrays: Array) -> Array:
        return reduce(jnp.concatenate([jnp.ravel(a) for a in arrays if a.size]))

    @over.def_vmap
    def _batched(axis_size, in_batched, *arrays):
        parts = [reduce(a.reshape(axis_size, -1), axis=1) if batched
                 else jnp.broadcast_to(reduce(a), (axis_size,))
                 for a, batched in zip(arrays, in_batched) if a.size]
        return functools.reduce(combine, parts), True

    over.__doc__ = doc
    return over


max_over = _over(jnp.max, jnp.maximum, "The largest element of the arrays (empty ones ignored; not all empty).")
min_over = _over(jnp.min, jnp.minimum, "The smallest element of the arrays (empty ones ignored; not all empty).")
all_over = _over(jnp.all, jnp.logical_and, "Whether every element of the arrays is true (empty ones ignored; not all empty).")
