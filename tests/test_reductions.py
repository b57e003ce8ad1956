"""qp.reductions (max / min / all over several arrays) against numpy, alone and under vmap."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax.qp.reductions import all_over, max_over, min_over

CASES = [(max_over, np.max), (min_over, np.min), (all_over, np.all)]


def _arrays(rng, fn, batch=()):
    shapes = [(3, 4), (0, 5), (7,), (2, 2, 3)]
    arrays = [rng.standard_normal(batch + s) for s in shapes]
    if fn is all_over:  # mostly true, so that all is not trivially false
        arrays = [a > -2.5 for a in arrays]
    return arrays


@pytest.mark.parametrize("fn,np_reduce", CASES)
def test_one_robot_equals_numpy(fn, np_reduce):
    rng = np.random.default_rng(0)
    arrays = _arrays(rng, fn)
    expected = np_reduce(np.concatenate([a.ravel() for a in arrays]))
    assert np.asarray(jax.jit(fn)(*arrays)) == expected


@pytest.mark.parametrize("fn,np_reduce", CASES)
def test_batch_equals_each_robot_and_makes_no_concatenation(fn, np_reduce):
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
    jaxpr = str(jax.make_jaxpr(jax.vmap(fn, in_axes=in_axes))(*args))
    assert "concatenate" not in jaxpr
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
