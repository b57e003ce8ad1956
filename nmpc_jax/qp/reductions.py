"""max / min / all over several arrays at once: a reduction over the arrays raveled and
concatenated for one robot, and no concatenation for a batch.

For one robot the concatenation is one reduction in XLA's CPU program (the compiled CPU solve
has 19 reduce operations against 41 with one per array).  XLA's GPU pipeline splits a reduction
over a concatenation back into one reduction per array (the tick's optimised HLO of session 20:
the data check alone was 17 kernels).  From three arrays on, the concatenation therefore goes
through ``lax.optimization_barrier``: it is made (one kernel, the arrays' producers fused into
it) and reduced once.

Under ``jax.vmap`` the concatenation would be one of every array of the batch, and XLA's GPU
fusion does not always fold it into the reduction (session 20: 3 % fewer steps per second at
16,384 robots, 0.2 GB more peak memory).  The batch rule (``jax.custom_batching.custom_vmap``)
therefore reduces each array over its own axes and combines the per-robot values elementwise.
Both give the same value exactly: max, min and all do not depend on the order of their
operands.

The functions are not differentiable (``custom_vmap`` has no reverse-mode rule).  They compute
tests and step lengths, not values a gradient flows through: the IPM's solution is
differentiated implicitly (``qp.implicit``), and callers outside it pass boolean arrays.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from nmpc_jax.types import Array


_BARRIER_FROM = 3  # arrays


def _over(reduce, combine, doc):
    @custom_vmap
    def over(*arrays: Array) -> Array:
        flat = [jnp.ravel(a) for a in arrays if a.size]
        if len(flat) < _BARRIER_FROM:
            return reduce(jnp.concatenate(flat))
        # Materialised, so that XLA cannot split the reduction back into one per array.
        return reduce(jax.lax.optimization_barrier(jnp.concatenate(flat)))

    @over.def_vmap
    def _batched(axis_size, in_batched, *arrays):
        parts = [reduce(a.reshape(axis_size, -1), axis=1) if batched
                 else jnp.broadcast_to(reduce(a), (axis_size,))
                 for a, batched in zip(arrays, in_batched) if a.size]
        return functools.reduce(combine, parts), True

    over.__doc__ = doc
    return over


_IGNORED = "(empty ones ignored; not all empty)"
max_over = _over(jnp.max, jnp.maximum, f"The largest element of the arrays {_IGNORED}.")
min_over = _over(jnp.min, jnp.minimum, f"The smallest element of the arrays {_IGNORED}.")
all_over = _over(jnp.all, jnp.logical_and,
                 f"Whether every element of the arrays is true {_IGNORED}.")
