"""A pytree of arrays as one flat device buffer, bit for bit.

A jitted call pays a cost per input buffer on a GPU: the runtime takes each buffer's hold and
waits on its definition event before the program starts.  With the RTI step's 27 input arrays
freshly made by other programs (the generator, the previous tick), one robot's step on an H100
took 0.8 ms longer than with the same inputs already in place; with the inputs in one buffer,
0.1-0.2 ms longer (session 17, benchmarks/README).  ``Layout`` packs a tree into one 1-D array
and unpacks it, inside or outside jit.

Leaves of the buffer's dtype are copied as they are; other leaves are bit-cast (int32 in a
float32 buffer; int32 pairs as one float64 item, the last one zero padded; booleans as bytes),
so nothing is rounded: a packed tree unpacks to identical bits, NaN payloads included.  Complex
leaves are a ValueError.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nmpc_jax.types import Array


class Layout(NamedTuple):
    """Where each leaf of a tree lies in its flat buffer.

    treedef: the tree's structure; paths: each leaf's key path (for messages); shapes, dtypes:
    each leaf's; dtype: the buffer's; sizes: each leaf's length in buffer items; size: the
    buffer's length."""

    treedef: Any
    paths: tuple[str, ...]
    shapes: tuple[tuple[int, ...], ...]
    dtypes: tuple[np.dtype, ...]
    dtype: np.dtype

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(-(-math.prod(s) * _bits_dtype(d).itemsize // self.dtype.itemsize)
                     for s, d in zip(self.shapes, self.dtypes))

    @property
    def size(self) -> int:
        return sum(self.sizes)

    def pack(self, tree) -> Array:
        """The tree's leaves, flattened and bit-cast to ``dtype``, end to end (1-D)."""
        leaves, treedef = jax.tree.flatten(tree)
        if treedef != self.treedef:
            raise ValueError(f"tree structure {treedef} differs from the layout's "
                             f"{self.treedef}.")
        parts = []
        for path, leaf, shape, dtype, size in zip(self.paths, leaves, self.shapes, self.dtypes,
                                                   self.sizes):
            if tuple(jnp.shape(leaf)) != shape or jnp.result_type(leaf) != dtype:
                raise ValueError(f"leaf {path or '(root)'} is {jnp.result_type(leaf)}"
                                 f"{list(jnp.shape(leaf))}, the layout's {dtype}{list(shape)}.")
            parts.append(_to_items(jnp.reshape(leaf, (-1,)), self.dtype, size))
        if not parts:
            return jnp.zeros((0,), self.dtype)
        return jnp.concatenate(parts)

    def unpack(self, flat: Array):
        """The tree ``pack`` made ``flat`` from."""
        if tuple(jnp.shape(flat)) != (self.size,) or jnp.result_type(flat) != self.dtype:
            raise ValueError(f"expected a {self.dtype}[{self.size}] buffer, got "
                             f"{jnp.result_type(flat)}{list(jnp.shape(flat))}.")
        leaves, start = [], 0
        for shape, dtype, size in zip(self.shapes, self.dtypes, self.sizes):
            part = jax.lax.slice_in_dim(flat, start, start + size)
            leaves.append(jnp.reshape(_from_items(part, dtype, math.prod(shape)), shape))
            start += size
        return jax.tree.unflatten(self.treedef, leaves)


def _bits_dtype(dtype) -> np.dtype:
    """The dtype a leaf's bits travel as (booleans as bytes)."""
    return np.dtype(np.uint8) if np.dtype(dtype) == np.bool_ else np.dtype(dtype)


def _to_items(v: Array, dtype: np.dtype, size: int) -> Array:
    """A 1-D leaf as ``size`` items of ``dtype``, same bits (zero padded)."""
    if v.dtype == np.bool_:
        v = v.astype(jnp.uint8)
    if v.dtype == dtype:
        return v
    a, b = v.dtype.itemsize, dtype.itemsize
    if a >= b:  # each leaf item is a / b buffer items
        return jax.lax.bitcast_convert_type(v, dtype).reshape(-1)
    ratio = b // a
    v = jnp.pad(v, (0, size * ratio - v.shape[0]))
    return jax.lax.bitcast_convert_type(v.reshape(size, ratio), dtype)


def _from_items(part: Array, dtype: np.dtype, count: int) -> Array:
    """The ``count`` leaf items of ``dtype`` that ``_to_items`` stored in ``part``."""
    bits = _bits_dtype(dtype)
    if bits != part.dtype:
        a, b = bits.itemsize, part.dtype.itemsize
        if a > b:
            part = jax.lax.bitcast_convert_type(part.reshape(-1, a // b), bits)
        elif a == b:
            part = jax.lax.bitcast_convert_type(part, bits)
        else:
            part = jax.lax.bitcast_convert_type(part, bits).reshape(-1)[:count]
    return part != 0 if dtype == np.bool_ else part


def layout(tree, dtype=None) -> Layout:
    """The layout of ``tree`` (arrays or ``jax.ShapeDtypeStruct``s, e.g. from
    ``jax.eval_shape``) in a buffer of ``dtype`` (default: the widest floating dtype among the
    leaves, else the first leaf's).  Complex and other leaves are a ValueError."""
    with_paths, treedef = jax.tree_util.tree_flatten_with_path(tree)
    paths = tuple(jax.tree_util.keystr(p) for p, _ in with_paths)
    leaves = [a for _, a in with_paths]
    shapes = tuple(tuple(int(d) for d in jnp.shape(a)) for a in leaves)
    dtypes = tuple(np.dtype(a.dtype if hasattr(a, "dtype") else jnp.result_type(a))
                   for a in leaves)
    if dtype is None:
        floats = [d for d in dtypes if jnp.issubdtype(d, jnp.floating)]
        if floats:
            dtype = max(floats, key=lambda d: d.itemsize)
        elif dtypes:
            dtype = _bits_dtype(dtypes[0])
        else:
            dtype = np.dtype(np.float32)
    dtype = np.dtype(dtype)
    if dtype.kind not in "iuf":
        raise ValueError(f"the buffer's dtype must be integer or real floating, got {dtype}.")
    for path, d in zip(paths, dtypes):
        if d.kind not in "biuf":
            raise ValueError(f"leaf {path or '(root)'} is {d}: only boolean, integer and real "
                             "floating leaves (and buffers) can be packed.")
    return Layout(treedef, paths, shapes, dtypes, dtype)
