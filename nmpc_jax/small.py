"""Products of small matrices (3 x 3 rotations and inertias) as element-wise products
summed along an axis.

Under ``vmap`` over stages and ``jacfwd`` tangents a ``jnp.dot`` of a few elements becomes a
batched dot: on a CPU a library call per use, on a GPU a kernel of its own, neither fused with
the element-wise code around it.  Written as a multiply and a sum, XLA fuses it with its
neighbours.  Full precision either way (no reduced-precision matrix unit is involved).
"""

from __future__ import annotations

import jax.numpy as jnp

from nmpc_jax.types import Array


def mv(m: Array, v: Array) -> Array:
    """m @ v (m (..., a, b), v (..., b))."""
    return jnp.sum(m * v[..., None, :], axis=-1)


def vm(v: Array, m: Array) -> Array:
    """v @ m (v (..., a), m (..., a, b))."""
    return jnp.sum(v[..., :, None] * m, axis=-2)
