"""One flat buffer for a pytree: bit-exact round trips, clear errors, and the packed RTI step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import problems
from nmpc_jax import packing, rti
from nmpc_jax.types import Status

N = 20
OPTIONS = rti.RTIOptions()


def _tree(rng, dtype):
    ints = {np.float32: np.int32, np.float64: np.int64}[dtype]
    narrow = {np.float32: np.int16, np.float64: np.int32}[dtype]
    weird = np.array([np.nan, -np.inf, np.inf, -0.0, np.finfo(dtype).tiny / 4], dtype)
    # A NaN with a payload of its own: its bits must survive too.
    payload = np.array([0x7FC00123 if dtype == np.float32 else 0x7FF8000000000123], ints)
    return {
        "a": rng.standard_normal((3, 4)).astype(dtype),
        "b": (rng.integers(-2**30, 2**30, (5,)).astype(ints), np.asarray(7, ints)),
        "c": [weird, payload.view(dtype), np.zeros((0, 3), dtype)],
        "d": np.asarray(rng.standard_normal(), dtype),
        # Narrower items, an odd count (padding), booleans and a wider integer.
        "e": (rng.integers(-2**14, 2**14, (3,)).astype(narrow), np.array([True, False, True]),
              np.asarray(rng.integers(0, 2**62), np.int64)),
    }


def _bits(tree):
    return [np.asarray(a).tobytes() for a in jax.tree.leaves(tree)]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_round_trip_is_bit_exact_in_and_out_of_jit(dtype):
    tree = jax.tree.map(jnp.asarray, _tree(np.random.default_rng(3), dtype))
    lay = packing.layout(tree)
    assert lay.dtype == dtype
    assert lay.size * lay.dtype.itemsize >= sum(a.nbytes for a in jax.tree.leaves(tree))
    flat = lay.pack(tree)
    assert flat.shape == (lay.size,) and flat.dtype == dtype
    for back in (lay.unpack(flat), jax.jit(lay.unpack)(jax.jit(lay.pack)(tree))):
        assert jax.tree.structure(back) == jax.tree.structure(tree)
        for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(tree)):
            assert a.dtype == b.dtype and a.shape == b.shape
        assert _bits(back) == _bits(tree)


def test_layout_from_abstract_values_matches_the_arrays():
    tree = jax.tree.map(jnp.asarray, _tree(np.random.default_rng(4), np.float32))
    assert packing.layout(jax.eval_shape(lambda t: t, tree)) == packing.layout(tree)


def test_bad_leaves_and_buffers_are_value_errors():
    f32 = jnp.ones(3, jnp.float32)
    with pytest.raises(ValueError, match=r"leaf \['y'\] is complex64"):
        packing.layout({"x": f32, "y": jnp.ones((1, 2), jnp.complex64)})
    with pytest.raises(ValueError, match="buffer's dtype"):
        packing.layout({"flag": jnp.array([True])}, dtype=np.bool_)
    lay = packing.layout({"x": f32, "n": jnp.arange(2, dtype=jnp.int32)})
    with pytest.raises(ValueError, match="structure"):
        lay.pack({"x": f32})
    with pytest.raises(ValueError, match=r"leaf \['n'\] is int32\[3\]"):
        lay.pack({"x": f32, "n": jnp.arange(3, dtype=jnp.int32)})
    with pytest.raises(ValueError, match=r"leaf \['x'\] is float64"):
        lay.pack({"x": f32.astype(jnp.float64), "n": jnp.arange(2, dtype=jnp.int32)})
    with pytest.raises(ValueError, match=r"float32\[5\]"):
        lay.unpack(jnp.ones(4, jnp.float32))


@pytest.fixture(scope="module")
def packed_case():
    base = problems.flat_trot(N)
    rng = np.random.default_rng(11)
    x0 = base.x0 + jnp.asarray(rng.standard_normal(12) * 0.02)
    state = rti.init_state(base.ocp, x0, base.guess)
    return base.ocp, state, x0, rti.PackedRTIStep(base.ocp, state, x0, OPTIONS)


def test_packed_step_is_the_rti_step(packed_case):
    ocp, state, x0, packed = packed_case
    flat = packed.pack(ocp, state, x0)
    assert flat.shape == (packed.inputs.size,)
    new_state, result = packed.unpack(packed.step(flat))
    ref_state, ref = jax.jit(rti.rti_step, static_argnames="options")(ocp, state, x0, OPTIONS)
    assert int(ref.status) == Status.SUCCESS
    assert int(result.status) == int(ref.status)
    assert int(result.stats.iterations) == int(ref.stats.iterations) > 0
    for a, b in zip(jax.tree.leaves((new_state, result)), jax.tree.leaves((ref_state, ref))):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


def test_packed_batch_keeps_a_failing_robot_to_itself(packed_case):
    ocp, state, x0, packed = packed_case
    bad_x0 = x0.at[3].set(jnp.nan)
    flats = jnp.stack([packed.pack(ocp, state, x0), packed.pack(ocp, state, bad_x0)])
    out = jax.vmap(packed.step)(flats)
    good = packed.unpack(out[0])[1]
    bad = packed.unpack(out[1])[1]
    single = packed.unpack(packed.step(flats[0]))[1]
    assert int(good.status) == Status.SUCCESS
    assert int(bad.status) == Status.NONFINITE
    np.testing.assert_allclose(good.trajectory.us, single.trajectory.us, rtol=1e-10, atol=1e-12)
    # The failing robot keeps its linearisation point (the plan it was given), finite.
    np.testing.assert_array_equal(bad.trajectory.us, state.trajectory.us)


def test_packed_step_refuses_other_shapes(packed_case):
    ocp, state, x0, packed = packed_case
    with pytest.raises(ValueError):
        packed.pack(ocp, state, x0[:6])
    with pytest.raises(ValueError):
        packed.step(jnp.zeros(packed.inputs.size + 1, x0.dtype))
    with pytest.raises(ValueError):
        rti.PackedRTIStep(ocp, state, x0.astype(jnp.float32), OPTIONS)
