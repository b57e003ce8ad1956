"""qp.reductions (max / min / all over several arrays) against numpy, alone and under vmap."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax.qp.reductions import all_over, max_over, maxima, min_over

CASES = [(max_over, np.max, np.maximum), (min_over, np.min, np.minimum),
         (all_over, np.all, np.logical_and)]


def _lowered(fn, platform, *args):
    return jax.export.export(jax.jit(fn), platforms=[platform])(*args).mlir_module()


def _arrays(rng, fn, batch=()):
    shapes = [(3, 4), (0, 5), (7,), (2, 2, 3)]
    arrays = [rng.standard_normal(batch + s) for s in shapes]
    if fn is all_over:  # mostly true, so that all is not trivially false
        arrays = [a > -2.5 for a in arrays]
    return arrays


@pytest.mark.parametrize("fn,np_reduce,np_combine", CASES)
def test_one_robot_equals_numpy(fn, np_reduce, np_combine):
    rng = np.random.default_rng(0)
    arrays = _arrays(rng, fn)
    expected = np_reduce(np.concatenate([a.ravel() for a in arrays]))
    assert np.asarray(jax.jit(fn)(*arrays)) == expected
    # Lowered for a GPU: one reduction (the arrays padded and combined elementwise first);
    # for a CPU: one reduction over the concatenation.
    assert _lowered(fn, "cuda", *arrays).count("stablehlo.reduce") == 1
    cpu = _lowered(fn, "cpu", *arrays)
    assert cpu.count("stablehlo.reduce") == 1 and "stablehlo.pad" not in cpu
    if fn is not all_over:  # a NaN anywhere is the result, as in numpy
        arrays[2][4] = np.nan
        assert np.isnan(np.asarray(jax.jit(fn)(*arrays)))


@pytest.mark.parametrize("fn,np_reduce,np_combine", CASES)
def test_batch_equals_each_robot_and_makes_no_concatenation(fn, np_reduce, np_combine):
    rng = np.random.default_rng(1)
    B = 6
    batched = _arrays(rng, fn, (B,))
    shared = _arrays(rng, fn)
    in_axes = (0, None, 0, None)  # two arrays per robot, two shared

    def pick(b):
        return [a[b] if ax == 0 else s for a, s, ax in zip(batched, shared, in_axes)]

    args = pick(slice(None))
    out = np.asarray(jax.jit(jax.vmap(fn, in_axes=in_axes))(*args))
    expected = np.array([np_reduce(np.concatenate([a.ravel() for a in pick(b)])) for b in range(B)])
    np.testing.assert_array_equal(out, expected)
    if fn is all_over:
        assert 0 < expected.sum() < B, "the draw should give both outcomes"
    # One reduction per array over its own axes, no concatenation of the arrays: the one
    # concatenation stacks the per-robot values, (B, 1).
    jaxpr = jax.make_jaxpr(jax.vmap(fn, in_axes=in_axes))(*args).jaxpr
    eqns = [e.primitive.name for e in jaxpr.eqns]
    assert eqns.count(jax.lax.reduce_max_p.name) == 3  # the empty array has none
    for e in jaxpr.eqns:
        if e.primitive is jax.lax.concatenate_p:
            assert all(v.aval.shape == (B, 1) for v in e.invars)
    # vmap of vmap: the inner rule's reductions are batched once more.
    nested = jax.vmap(jax.vmap(fn, in_axes=in_axes), in_axes=in_axes)(
        *[a[None].repeat(2, 0) if ax == 0 else a for a, ax in zip(args, in_axes)])
    np.testing.assert_array_equal(np.asarray(nested), np.stack([expected, expected]))


def test_gradient_flows_around_a_test_of_booleans():
    x = jnp.asarray(np.random.default_rng(2).standard_normal((4, 3)))

    def f(x):
        return jnp.where(all_over(jnp.isfinite(x), jnp.isfinite(x[0])), jnp.sum(x ** 2), 0.0)

    np.testing.assert_allclose(jax.grad(f)(x), 2 * x)
    np.testing.assert_allclose(jax.grad(lambda x: jnp.sum(jax.vmap(f)(x[None])))(x), 2 * x)


def test_groups_are_reduced_apart_in_one_kernel():
    rng = np.random.default_rng(3)
    a, b, c = rng.standard_normal((5, 3)), rng.standard_normal(40), rng.standard_normal((2, 2))
    groups = ((a, b), (c,), (np.zeros((0, 4)),))
    expected = [max(a.max(), b.max()), c.max(), -np.inf]
    np.testing.assert_array_equal(np.asarray(jax.jit(maxima)(*groups)), expected)
    assert _lowered(maxima, "cuda", *groups).count("stablehlo.reduce") == 1
    batched = jax.vmap(maxima, in_axes=((0, None), (0,), (None,)))(
        (np.stack([a, -a]), b), (np.stack([c, 2 * c]),), (np.zeros((0, 4)),))
    np.testing.assert_array_equal(np.asarray(batched), [
        expected, [max(-a.min(), b.max()), 2 * c.max(), -np.inf]])
