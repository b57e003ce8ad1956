"""RTI: batching, failure isolation, no recompilation, float32, and input validation."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import problems
from nmpc_jax import ocp as ocp_lib
from nmpc_jax import rti
from nmpc_jax.robot import hyq_params
from nmpc_jax.types import Status, Trajectory

N = 20
BATCH = 4
OPTIONS = rti.RTIOptions()
_step = jax.jit(rti.rti_step, static_argnames="options")
_batched_step = jax.jit(jax.vmap(rti.rti_step, in_axes=(0, 0, 0, None)), static_argnames="options")


@pytest.fixture(scope="module")
def base():
    return problems.flat_trot(N)


def _stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def _variants(base, count, rng):
    """``count`` different robots: perturbed states, scaled weights, shifted feet."""
    ocps, states, x0s = [], [], []
    for i in range(count):
        w = base.ocp.weights
        weights = w._replace(state=w.state * (1.0 + 0.3 * i), force=w.force * (1.0 + 0.1 * i))
        stage = base.ocp.stage._replace(
            foot_positions=base.ocp.stage.foot_positions + 0.01 * i,
            friction_coefficient=base.ocp.stage.friction_coefficient * (1.0 - 0.05 * i),
        )
        ocp = base.ocp._replace(weights=weights, stage=stage)
        x0 = base.x0 + jnp.asarray(rng.standard_normal(12) * 0.02)
        ocps.append(ocp)
        x0s.append(x0)
        states.append(rti.init_state(ocp, x0, base.guess))
    return ocps, states, x0s


def test_vmap_equals_python_loop(base):
    ocps, states, x0s = _variants(base, BATCH, np.random.default_rng(0))
    _, batched = _batched_step(_stack(ocps), _stack(states), _stack(x0s), OPTIONS)
    for i in range(BATCH):
        _, single = _step(ocps[i], states[i], x0s[i], OPTIONS)
        assert int(single.status) == Status.SUCCESS
        np.testing.assert_allclose(batched.trajectory.us[i], single.trajectory.us, rtol=1e-10,
                                   atol=1e-9)
        np.testing.assert_allclose(batched.trajectory.xs[i], single.trajectory.xs, rtol=1e-10,
                                   atol=1e-11)
        assert int(batched.status[i]) == int(single.status)


def test_failing_robots_are_isolated_and_get_a_safe_plan(base):
    ocps, states, x0s = _variants(base, BATCH, np.random.default_rng(1))
    _, reference = _batched_step(_stack(ocps), _stack(states), _stack(x0s), OPTIONS)
    # Robot 1: NaN state estimate.  Robot 2: empty force set (f_min > f_max), traced so that the
    # boundary check cannot see it: its QP is infeasible.
    x0s[1] = x0s[1].at[4].set(jnp.nan)
    stage2 = ocps[2].stage
    ocps[2] = ocps[2]._replace(stage=stage2._replace(force_min=stage2.force_max + 100.0))
    _, result = _batched_step(_stack(ocps), _stack(states), _stack(x0s), OPTIONS)
    assert int(result.status[1]) == Status.NONFINITE
    assert int(result.status[2]) == Status.INFEASIBLE
    for i in (1, 2):
        np.testing.assert_array_equal(result.trajectory.xs[i], states[i].trajectory.xs)
        np.testing.assert_array_equal(result.trajectory.us[i], states[i].trajectory.us)
    for i in (0, 3):
        assert int(result.status[i]) == Status.SUCCESS
        np.testing.assert_allclose(result.trajectory.us[i], reference.trajectory.us[i], rtol=1e-12,
                                   atol=1e-10)
        np.testing.assert_allclose(result.trajectory.xs[i], reference.trajectory.xs[i], rtol=1e-12,
                                   atol=1e-12)


def test_second_call_with_new_data_does_not_recompile(base):
    traces = []

    def counted(ocp, state, x0):
        traces.append(1)
        return rti.rti_step(ocp, state, x0, OPTIONS)

    step = jax.jit(counted)
    state = rti.init_state(base.ocp, base.x0, base.guess)
    step(base.ocp, state, base.x0)
    w = base.ocp.weights
    ocp2 = base.ocp._replace(
        weights=w._replace(mobility=w.mobility * 3.0, rho=w.rho * 2.0),
        model=base.ocp.model._replace(mass=base.ocp.model.mass * 1.1, dt=base.ocp.model.dt * 0.9),
    )
    new_state, result = step(ocp2, state, base.x0 + 0.01)
    step(ocp2, new_state, base.x0)
    assert len(traces) == 1
    assert int(result.status) == Status.SUCCESS


def test_shift_moves_the_plan_by_one_stage(base):
    state = rti.init_state(base.ocp, base.x0, base.guess)
    new_state, _ = _step(base.ocp, state, base.x0, OPTIONS)
    shifted = rti.shift(new_state)
    np.testing.assert_array_equal(shifted.trajectory.xs[:-1], new_state.trajectory.xs[1:])
    np.testing.assert_array_equal(shifted.trajectory.xs[-1], new_state.trajectory.xs[-1])
    np.testing.assert_array_equal(shifted.trajectory.us[:-1], new_state.trajectory.us[1:])
    np.testing.assert_array_equal(shifted.qp_iterate.lam[:-1], new_state.qp_iterate.lam[1:])


@pytest.mark.parametrize("riccati", ["sequential", "parallel", "pallas", "pallas_parallel"])
def test_float32_rti_stays_close_to_float64(base, riccati):
    """float32 RTI on each Riccati backend (qp.riccati / riccati_parallel / riccati_pallas) vs
    float64."""
    options32 = dataclasses.replace(OPTIONS, qp=dataclasses.replace(OPTIONS.qp, riccati=riccati))

    def cast(tree):
        return jax.tree.map(lambda a: a.astype(jnp.float32), tree)

    state64 = rti.init_state(base.ocp, base.x0, base.guess)
    ocp32, x032 = cast(base.ocp), cast(base.x0)
    state32 = rti.init_state(ocp32, x032, cast(base.guess))
    for _ in range(3):
        state64, r64 = _step(base.ocp, state64, base.x0, OPTIONS)
        state32, r32 = _step(ocp32, state32, x032, options32)
    assert r32.trajectory.us.dtype == jnp.float32
    assert int(r32.status) in (Status.SUCCESS, Status.MAX_ITERATIONS)
    force_scale = float(jnp.max(jnp.abs(r64.trajectory.us)))
    assert float(jnp.max(jnp.abs(r32.trajectory.us - r64.trajectory.us))) < 1e-3 * force_scale
    assert float(jnp.max(jnp.abs(r32.trajectory.xs - r64.trajectory.xs))) < 1e-4


def _with(stage=None, model=None, weights=None, base_ocp=None):
    return base_ocp._replace(
        stage=stage if stage is not None else base_ocp.stage,
        model=model if model is not None else base_ocp.model,
        weights=weights if weights is not None else base_ocp.weights,
    )


@pytest.mark.parametrize(
    "mutate,message",
    [
        (lambda o: _with(model=o.model._replace(mass=-o.model.mass), base_ocp=o), "mass"),
        (lambda o: _with(model=o.model._replace(dt=0.0 * o.model.dt), base_ocp=o), "dt"),
        (lambda o: _with(model=o.model._replace(inertia=-o.model.inertia), base_ocp=o), "inertia"),
        (lambda o: _with(stage=o.stage._replace(
            friction_coefficient=0.0 * o.stage.friction_coefficient), base_ocp=o), "friction"),
        (lambda o: _with(stage=o.stage._replace(force_max=o.stage.force_min), base_ocp=o),
         "force_max"),
        (lambda o: _with(stage=o.stage._replace(foot_positions=o.stage.foot_positions[:, :3]),
                         base_ocp=o), "foot_positions"),
        (lambda o: _with(stage=o.stage._replace(x_ref=o.stage.x_ref.astype(jnp.float32)),
                         base_ocp=o), "dtype"),
        (lambda o: _with(stage=o.stage._replace(u_ref=o.stage.u_ref.at[0, 2].set(jnp.nan)),
                         base_ocp=o), "u_ref"),
        (lambda o: _with(weights=o.weights._replace(force=0.0 * o.weights.force), base_ocp=o),
         "weights.force"),
    ],
)
def test_bad_problem_data_raises_value_error(base, mutate, message):
    bad = mutate(base.ocp)
    state = rti.init_state(base.ocp, base.x0, base.guess)
    with pytest.raises(ValueError, match=message):
        rti.rti_step(bad, state, base.x0, OPTIONS)


def test_bad_state_and_horizon_raise_value_error(base):
    state = rti.init_state(base.ocp, base.x0, base.guess)
    with pytest.raises(ValueError, match="x0"):
        rti.rti_step(base.ocp, state, base.x0[:6], OPTIONS)
    with pytest.raises(ValueError, match="x0"):
        rti.rti_step(base.ocp, state, jnp.zeros(12, jnp.int32), OPTIONS)
    with pytest.raises(ValueError, match="trajectory"):
        rti.prepare(base.ocp, state._replace(trajectory=Trajectory(state.trajectory.xs[:5],
                                                                   state.trajectory.us)))
    model = ocp_lib.make_model_data(hyq_params(), horizon=0)
    stage = ocp_lib.make_stage_data(jnp.zeros((1, 12)), jnp.zeros((0, 4, 3)), jnp.zeros((0, 4)),
                                    model=model)
    with pytest.raises(ValueError, match="at least 1"):
        ocp_lib.make_ocp(stage, model=model)
    with pytest.raises(ValueError, match="max_iterations"):
        rti.solve_sqp(base.ocp, base.x0, base.guess, max_iterations=0)
    with pytest.raises(ValueError, match="max_iterations"):
        dataclasses.replace(OPTIONS.qp, max_iterations=0)


def test_warm_started_qp_with_swing_feet_converges():
    """Regression: the second tick of a perturbed trot (a warm start whose multipliers came from
    other contact phases) made Mehrotra's method cycle on the decoupled swing-foot forces (box
    +-f_max, curvature ~1e-3) until the iteration cap.  ``ocp.SWING_FORCE_WEIGHT`` fixes it."""
    p = problems.flat_trot(50)
    noise = jax.random.normal(jax.random.PRNGKey(0), (256, 12), jnp.float32)[0]
    x0 = p.x0 + 0.01 * noise.astype(p.x0.dtype)
    options = rti.RTIOptions()
    state, first = _step(p.ocp, rti.init_state(p.ocp, p.x0, p.guess), x0, options)
    _, second = _step(p.ocp, rti.shift(state), x0, options)
    assert int(first.status) == Status.SUCCESS
    assert int(second.status) == Status.SUCCESS
    assert int(second.stats.iterations) <= 15


@pytest.mark.parametrize("riccati", ["pallas", "pallas_parallel"])
def test_gpu_rti_step_is_triton_kernels_and_fusions(base, riccati, monkeypatch):
    """The float32 RTI step lowered for a CUDA GPU (on this CPU) calls no vendor library: its
    custom calls are Triton kernels only (the Riccati sweeps and ``linalg.solve``'s Pallas
    kernel), so no cuSOLVER / cuBLAS call with its host-side set-up sits between the kernels of
    a single robot's step."""
    import re

    from nmpc_jax import linalg
    from nmpc_jax.qp import riccati_pallas

    monkeypatch.setattr(linalg, "_use_pallas", lambda: True)
    monkeypatch.setattr(riccati_pallas, "_on_gpu", lambda: True)
    options = dataclasses.replace(
        OPTIONS, qp=dataclasses.replace(OPTIONS.qp, riccati=riccati, kernel="xla"))

    def cast(tree):
        return jax.tree.map(lambda a: a.astype(jnp.float32), tree)

    ocp32, x032 = cast(base.ocp), cast(base.x0)
    state = rti.init_state(ocp32, x032, cast(base.guess))
    text = jax.jit(lambda o, s, x: rti.rti_step(o, s, x, options)).trace(
        ocp32, state, x032).lower(lowering_platforms=("cuda",)).as_text()
    calls = set(re.findall(r"custom_call @([\w$.]+)", text))
    assert calls == {"__gpu$xla.gpu.triton"}
    assert "triangular_solve" not in text
