"""``nmpc_jax.linalg.solve`` (the native batched dense solve on CPUs, the Pallas kernel on GPUs,
XLA's elsewhere) against NumPy's LAPACK solve, in float64 on random systems, and its derivatives
against finite differences.  The tests marked with the ``path`` fixture run twice: on this
machine's path, and on the GPU's Pallas kernel (interpreted here)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax import linalg
from nmpc_jax.qp import native, riccati_pallas

needs_native = pytest.mark.skipif(
    not native.available(), reason=f"native kernels unavailable: {native.unavailable_reason()}")


@pytest.fixture(params=["default", "pallas"])
def path(request, monkeypatch):
    if request.param == "pallas":
        monkeypatch.setattr(linalg, "_use_pallas", lambda: True)
    return request.param


def _system(rng, n, k, batch=()):
    a = rng.normal(size=(*batch, n, n)) + 0.5 * n ** 0.5 * np.eye(n)
    b = rng.normal(size=(*batch, n, k))
    return a, b


# (n, k): the SRBD's compiled sizes (12 with 1, 12 and 24 right-hand sides) and others.
SIZES = [(12, 1), (12, 12), (12, 24), (1, 1), (3, 2), (7, 5), (12, 7), (16, 3)]


@pytest.mark.parametrize("n, k", SIZES)
def test_solve_matches_lapack(n, k, path):
    rng = np.random.default_rng(n * 100 + k)
    a, b = _system(rng, n, k, batch=(2, 5))
    x = jax.jit(jax.vmap(jax.vmap(linalg.solve)))(a, b)
    want = np.linalg.solve(a, b)
    np.testing.assert_allclose(np.asarray(x), want, rtol=1e-10, atol=1e-12)
    # One system, vector right-hand side.
    np.testing.assert_allclose(np.asarray(linalg.solve(a[0, 0], b[0, 0, :, 0])), want[0, 0, :, 0],
                               rtol=1e-10, atol=1e-12)


@needs_native
def test_cpu_programs_call_the_native_kernel():
    a, b = _system(np.random.default_rng(0), 12, 24, batch=(50,))
    text = jax.jit(jax.vmap(linalg.solve)).lower(a, b).as_text()
    assert "nmpc_dense_solve_f64" in text
    assert "lapack" not in text


def test_pivoting(path):
    """Zero and tiny leading pivots need row exchanges: a permuted well-conditioned matrix."""
    rng = np.random.default_rng(3)
    solve = jax.jit(lambda a_, b_: linalg.solve(a_, b_))  # a new function: its own jit cache
    for trial in range(20):
        n = 12
        perm = np.eye(n)[rng.permutation(n)]
        a = perm @ (np.eye(n) + 0.3 * rng.normal(size=(n, n)))
        a[0, 0] = 0.0 if trial % 2 else 1e-14
        b = rng.normal(size=(n, 24))
        np.testing.assert_allclose(np.asarray(solve(a, b)), np.linalg.solve(a, b),
                                   rtol=1e-9, atol=1e-10)


def test_float32(path):
    rng = np.random.default_rng(4)
    a, b = _system(rng, 12, 24, batch=(50,))
    x = jax.vmap(linalg.solve)(a.astype(np.float32), b.astype(np.float32))
    assert x.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(a, b), rtol=1e-4, atol=1e-4)


def test_singular_is_not_finite_and_does_not_touch_other_systems(path):
    rng = np.random.default_rng(5)
    a, b = _system(rng, 12, 12, batch=(4,))
    a[2] = 0.0
    x = np.asarray(jax.vmap(linalg.solve)(a, b))
    assert not np.all(np.isfinite(x[2]))
    keep = [0, 1, 3]
    np.testing.assert_allclose(x[keep], np.linalg.solve(a[keep], b[keep]), rtol=1e-10,
                               atol=1e-12)


def test_inv():
    a, _ = _system(np.random.default_rng(6), 12, 1)
    np.testing.assert_allclose(np.asarray(linalg.inv(a)), np.linalg.inv(a), rtol=1e-10,
                               atol=1e-12)


def test_derivatives_match_finite_differences(path):
    """Forward and reverse mode in both arguments, under vmap."""
    rng = np.random.default_rng(7)
    a, b = _system(rng, 12, 3, batch=(3,))
    w = rng.normal(size=b.shape)

    def loss(a_, b_):
        return jnp.sum(w * jnp.sin(jax.vmap(linalg.solve)(a_, b_)))

    da, db = rng.normal(size=a.shape), rng.normal(size=b.shape)
    h = 1e-6
    fd = (loss(a + h * da, b + h * db) - loss(a - h * da, b - h * db)) / (2 * h)
    _, jvp = jax.jvp(loss, (a, b), (da, db))
    ga, gb = jax.grad(loss, argnums=(0, 1))(a, b)
    assert abs(float(fd)) > 1e-3  # a derivative that is not zero was compared
    np.testing.assert_allclose(float(jvp), float(fd), rtol=1e-6)
    np.testing.assert_allclose(float(jnp.sum(ga * da) + jnp.sum(gb * db)), float(fd), rtol=1e-6)


def test_gpu_programs_call_one_pallas_kernel(monkeypatch):
    """Lowered for a CUDA GPU (on this CPU: JAX's Triton lowering needs no GPU), a vmapped solve
    is one Triton kernel, with neither cuSOLVER's nor cuBLAS' calls."""
    monkeypatch.setattr(linalg, "_use_pallas", lambda: True)
    monkeypatch.setattr(riccati_pallas, "_on_gpu", lambda: True)
    a, b = _system(np.random.default_rng(9), 12, 24, batch=(50,))
    a, b = a.astype(np.float32), b.astype(np.float32)
    text = jax.jit(jax.vmap(linalg.solve)).trace(a, b).lower(
        lowering_platforms=("cuda",)).as_text()
    assert text.count("__gpu$xla.gpu.triton") == 1
    assert "cusolver" not in text.lower() and "cublas" not in text.lower()


def test_native_and_xla_paths_agree():
    a, b = _system(np.random.default_rng(8), 12, 24, batch=(50,))
    np.testing.assert_allclose(np.asarray(jax.vmap(linalg._xla_solve)(a, b)),
                               np.asarray(jax.vmap(linalg.solve)(a, b)), rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("a_shape, b_shape", [((3, 4), (3,)), ((3,), (3,)), ((3, 3), (4,)),
                                              ((3, 3), (3, 2, 1)), ((2, 3, 3), (2, 3))])
def test_bad_shapes_raise(a_shape, b_shape):
    with pytest.raises(ValueError, match="solve"):
        linalg.solve(np.ones(a_shape), np.ones(b_shape))


@needs_native
def test_dense_solve_rejects_other_dtypes():
    with pytest.raises(ValueError, match="float32 and float64"):
        native.dense_solve(jnp.ones((2, 2), jnp.int32), jnp.ones((2, 1), jnp.int32))
