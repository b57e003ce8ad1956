"""The kernel counter of benchmarks/kernels.py on programs whose loop structure is known."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import kernels


def _scan(x, length):
    return jax.lax.scan(lambda c, _: (jnp.tanh(c @ c) + 1.0, None), x, None, length=length)[0]


def _counts(fn, *args):
    return kernels.program_counts(jax.jit(fn), *args)


def test_known_trip_counts_are_expanded():
    x = jnp.eye(6) * 0.1
    c7, c14 = _counts(lambda a: _scan(a, 7), x), _counts(lambda a: _scan(a, 14), x)
    assert not c7.loops and not c14.loops
    assert (c7.loop_steps, c14.loop_steps) == (7, 14)
    # Same body and condition, 7 more executions of each.
    per_step = (c14.kernels - c7.kernels) / 7
    assert per_step == int(per_step) and per_step >= 1
    assert c7.kernels == c14.kernels - 7 * per_step
    assert kernels.executed(c7, []) == {"kernels": c7.kernels, "loop_steps": 7}


def test_data_dependent_loops_form_a_tree():
    def nested(a, n):
        def inner(carry):
            v, k = carry
            return _scan(v, 5), k + 1

        def outer(carry):
            v, k = carry
            v, _ = jax.lax.while_loop(lambda c: c[1] < n, inner, (v, 0))
            return v * 0.5, k + 1

        return jax.lax.while_loop(lambda c: c[1] < n, outer, (a, 0))[0]

    c = _counts(nested, jnp.eye(6) * 0.1, 3)
    assert len(c.loops) == 1 and len(c.loops[0].loops) == 1
    outer, inner = c.loops[0], c.loops[0].loops[0]
    assert inner.loop_steps == 5 + 1          # its scan's steps and its own step
    assert outer.loop_steps == 1
    done = kernels.executed(c, [3, 9])
    expected = (c.kernels + 3 * outer.kernels + outer.exit_kernels
                + 9 * inner.kernels + inner.exit_kernels)
    assert done == {"kernels": expected, "loop_steps": c.loop_steps + 3 + 9 * 6}
    with pytest.raises(ValueError, match="no trip count"):
        kernels.executed(c, [3])


def test_launch_costs_and_floor():
    costs = kernels.measure_launch_costs(8, np.float64, repeats=5, chain=(1, 4, 8))
    assert costs["s_per_kernel"] > 0 and costs["s_per_loop_step"] >= 0
    assert sorted({p["chain"] for p in costs["points"]}) == [1, 4, 8]
    assert {p["loop_steps"] for p in costs["points"]} == {8, 16}
    assert set(costs["fits"]) == {"dependent", "independent"}
    floor = kernels.launch_floor({"kernels": 1000, "loop_steps": 10}, costs)
    assert floor == pytest.approx(1000 * costs["s_per_kernel"] + 10 * costs["s_per_loop_step"])


def test_launch_cost_fit_recovers_costs_and_flags_proportional_counts():
    rows = [{"kernels": k, "loop_steps": n, "s": 2e-6 * k + 15e-6 * n}
            for n in (50, 100) for k in (250, 550, 950)]
    fit = kernels.fit_launch_costs(rows)
    assert fit["determined"]
    assert fit["s_per_kernel"] == pytest.approx(2e-6)
    assert fit["s_per_loop_step"] == pytest.approx(15e-6)
    # Kernels that only follow the loop steps (the GPU fuses independent products into one
    # kernel): any split of the time between the two costs fits, so the fit is not determined.
    fused = [{"kernels": 5 * n + 4, "loop_steps": n, "s": 20e-6 * n + 1e-6 * k}
             for n in (50, 100) for k in (2, 8, 16)]
    assert not kernels.fit_launch_costs(fused)["determined"]
