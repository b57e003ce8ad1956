"""Matrix-product precision of the library's kernels.

On GPUs JAX's default float32 matrix product may run in reduced precision (TF32 passes on
NVIDIA tensor cores), about 1e-3 relative: enough to stall an interior-point method near its
tolerance and to bias the dynamics.  The solver's kernels are traced with full float32 (or
float64) products instead; on CPUs this changes nothing.
"""

from __future__ import annotations

import functools

import jax


def full_precision(fn):
    """Trace ``fn`` under ``jax.default_matmul_precision("highest")``."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return wrapper
