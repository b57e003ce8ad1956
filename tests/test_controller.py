"""The real-time controller: one program per tick on persistent buffers, the same ticks as
``closed_loop.simulate_srbd``, clear errors, and failure reported by status."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax import controller, terrain
from nmpc_jax import ocp as ocp_lib
from nmpc_jax.closed_loop import simulate_srbd
from nmpc_jax.reference import gait as gait_lib
from nmpc_jax.reference import generator
from nmpc_jax.robot import HYQ_STANDING_HEIGHT, hyq_params
from nmpc_jax.types import Status

N = 20
TICKS = 4


def _setup(velocity=(0.1, 0.0)):
    robot = hyq_params()
    x0 = jnp.zeros(12).at[2].set(HYQ_STANDING_HEIGHT - 0.0275).at[3].set(0.05)
    return dict(
        x0=x0, feet0=robot.hip_offsets.at[:, 2].set(0.0),
        command=generator.make_command(velocity, 0.0),
        gait_state=gait_lib.initial_state(0.0),
        heightmap=terrain.flat(x_range=(-1.0, 3.0), y_range=(-1.0, 1.0)),
        model=ocp_lib.make_model_data(robot, N), weights=ocp_lib.default_weights(N),
        params=generator.generator_params(gait_lib.trot()),
    )


@pytest.fixture(scope="module")
def reference_log():
    """The SRBD closed loop's ticks (each tick's state, force, status, QP iterations)."""
    sim = jax.jit(simulate_srbd, static_argnames=("horizon", "ticks"))
    return sim(*_setup().values(), horizon=N, ticks=TICKS)


def test_ticks_are_those_of_the_srbd_closed_loop(reference_log):
    ctrl = controller.Controller(**_setup(), horizon=N)
    log = reference_log
    assert np.all(np.asarray(log.status) == Status.SUCCESS)

    def addresses():
        # A device-memory output is donated and stays in place; a pinned-host one (GPUs) is new.
        out = (ctrl._out,) if ctrl.output_memory is None else ()
        return [b.unsafe_buffer_pointer() for b in (ctrl._carry, ctrl._input, ctrl._data, *out)]

    first, outs = addresses(), []
    for t in range(TICKS):
        out = ctrl.step(log.states[t])
        outs.append(out)
        assert isinstance(out.u0, np.ndarray)
        assert int(out.status) == int(log.status[t])
        assert int(out.qp_iterations) == int(log.stats.iterations[t])
        np.testing.assert_allclose(out.u0, log.forces[t], rtol=1e-8, atol=1e-7)
        # Every buffer of the tick stays where it was: the next tick finds them in place.
        assert addresses() == first
    # Earlier outputs are the host's own copies, not views of the reused output buffer.
    for t, out in enumerate(outs):
        np.testing.assert_allclose(out.u0, log.forces[t], rtol=1e-8, atol=1e-7)
    np.testing.assert_array_equal(ctrl.carry.gait.phase >= 0.0, True)


def test_float32_controller_of_a_float64_generator(reference_log):
    ctrl = controller.Controller(**_setup(), horizon=N, dtype=jnp.float32)
    for t in range(2):
        out = ctrl.step(reference_log.states[t])
        assert out.u0.dtype == jnp.float32
        assert int(out.status) == Status.SUCCESS
        np.testing.assert_allclose(out.u0, reference_log.forces[t], rtol=2e-3, atol=0.5)


def test_bad_state_is_a_value_error_and_a_nan_state_a_status():
    setup = _setup()
    ctrl = controller.Controller(**setup, horizon=N)
    with pytest.raises(ValueError):
        ctrl.step(jnp.zeros(11))
    with pytest.raises(ValueError):
        ctrl.step(jnp.zeros(12, jnp.float32))
    with pytest.raises(ValueError):
        controller.Controller(**setup, horizon=0)
    good = ctrl.step(setup["x0"])
    assert int(good.status) == Status.SUCCESS
    bad = ctrl.step(setup["x0"].at[4].set(jnp.nan))
    assert int(bad.status) == Status.NONFINITE
    assert np.all(np.isfinite(np.asarray(bad.u0)))
    # The tick after keeps working from the kept plan.
    assert int(ctrl.step(setup["x0"]).status) == Status.SUCCESS


def test_dispatch_then_result_is_step_and_misuse_is_a_value_error(reference_log):
    log = reference_log
    a = controller.Controller(**_setup(), horizon=N)
    b = controller.Controller(**_setup(), horizon=N)
    for t in range(2):
        b.dispatch(log.states[t])
        b.ready()
        split = b.result()
        whole = a.step(log.states[t])
        np.testing.assert_array_equal(split.u0, whole.u0)
        assert (int(split.status), int(split.qp_iterations)) == (int(whole.status),
                                                                 int(whole.qp_iterations))
    with pytest.raises(ValueError, match="no tick was dispatched"):
        b.result()
    b.dispatch(log.states[2])
    with pytest.raises(ValueError, match="not collected"):
        b.dispatch(log.states[3])
    assert int(b.result().qp_iterations) == int(log.stats.iterations[2])


def test_set_command_reaches_the_next_tick():
    setup = _setup()
    ctrl = controller.Controller(**setup, horizon=N)
    ctrl.step(setup["x0"])
    faster = generator.make_command((0.3, 0.0), 0.0)
    ctrl.set_command(faster)
    np.testing.assert_array_equal(ctrl.carry.command.velocity, faster.velocity)
    # The same tick with the old command, from a controller that was never changed.
    same = controller.Controller(**setup, horizon=N)
    same.step(setup["x0"])
    a, b = ctrl.step(setup["x0"]), same.step(setup["x0"])
    assert int(a.status) == int(b.status) == Status.SUCCESS
    assert not np.allclose(a.u0, b.u0)
    with pytest.raises(ValueError):
        ctrl.set_command(generator.make_command((0.3, 0.0), 0.0, dtype=jnp.float32))


class _Memory:
    def __init__(self, kind):
        self.kind = kind


class _Device:
    def __init__(self, platform, kinds):
        self.platform, self._kinds = platform, kinds

    def addressable_memories(self):
        return [_Memory(k) for k in self._kinds]


def test_output_memory_is_pinned_host_only_where_a_gpu_offers_it():
    assert controller.host_output_memory(jax.devices("cpu")[0]) is None
    assert controller.host_output_memory(
        _Device("gpu", ("device", "pinned_host", "unpinned_host"))) == "pinned_host"
    assert controller.host_output_memory(_Device("gpu", ("device",))) is None
    assert controller.host_output_memory(_Device("cpu", ("device", "pinned_host"))) is None
    ctrl = controller.Controller(**_setup(), horizon=N)
    assert ctrl.output_memory == controller.host_output_memory(jax.devices()[0])


# ----------------------------------------------------------------------------------------------
# PhasedController: preparation ahead of the state, feedback at the state
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ahead_log():
    """The SRBD closed loop with the generator at the plan's predicted state."""
    sim = jax.jit(simulate_srbd, static_argnames=("horizon", "ticks", "prepare_ahead"))
    return sim(*_setup().values(), horizon=N, ticks=TICKS, prepare_ahead=True)


def test_phased_ticks_are_those_of_the_prepare_ahead_loop(ahead_log, reference_log):
    log = ahead_log
    assert np.all(np.asarray(log.status) == Status.SUCCESS)
    ctrl = controller.PhasedController(**_setup(), horizon=N)

    def addresses():
        out = (ctrl._out,) if ctrl.output_memory is None else ()
        return [b.unsafe_buffer_pointer()
                for b in (ctrl._gen, ctrl._rti, ctrl._prepared, ctrl._input, ctrl._data, *out)]

    ctrl.wait_prepared()
    first = addresses()
    for t in range(TICKS):
        out = ctrl.step(np.asarray(log.states[t]))  # a robot's state estimate is on the host
        assert int(out.status) == int(log.status[t])
        assert int(out.qp_iterations) == int(log.stats.iterations[t])
        np.testing.assert_allclose(out.u0, log.forces[t], rtol=1e-10, atol=1e-9)
        assert addresses() == first
    # The first tick's prediction is the measured x0, so its plan is the measured-state loop's;
    # later ticks' references start from the prediction instead (the plant here is the model,
    # so the two loops differ by the prediction's error only: micro-newtons, not zero).
    np.testing.assert_allclose(log.forces[0], reference_log.forces[0], rtol=1e-12, atol=1e-9)
    later = np.abs(np.asarray(log.forces[1:]) - np.asarray(reference_log.forces[1:])).max()
    assert 0.0 < later < 1e-3


def test_phased_misuse_is_a_value_error_and_a_nan_state_a_status():
    setup = _setup()
    ctrl = controller.PhasedController(**setup, horizon=N)
    with pytest.raises(ValueError, match="already prepared"):
        ctrl.prepare()
    with pytest.raises(ValueError):
        ctrl.feedback(np.zeros(11))
    bad = ctrl.feedback(np.asarray(setup["x0"].at[4].set(jnp.nan)))
    assert int(bad.status) == Status.NONFINITE
    assert np.all(np.isfinite(bad.u0))
    with pytest.raises(ValueError, match="no tick was prepared"):
        ctrl.feedback(np.asarray(setup["x0"]))
    ctrl.prepare()
    assert int(ctrl.feedback(np.asarray(setup["x0"])).status) == Status.SUCCESS
    with pytest.raises(ValueError):
        controller.PhasedController(**setup, horizon=0)


# ----------------------------------------------------------------------------------------------
# The state written into the kept input buffer in place (nmpc_jax.inplace)
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", [controller.Controller, controller.PhasedController])
def test_in_place_state_transfer_gives_the_same_ticks(cls, reference_log):
    a = cls(**_setup(), horizon=N, state_transfer="program")
    b = cls(**_setup(), horizon=N, state_transfer="in_place")
    assert (a.state_transfer, b.state_transfer) == ("program", "in_place")
    # the default, "auto", writes in place on an NVIDIA GPU only
    assert cls(**_setup(), horizon=N).state_transfer == (
        "in_place" if jax.default_backend() == "gpu" else "program")
    kept = b._input.unsafe_buffer_pointer()
    for t in range(3):
        x = np.asarray(reference_log.states[t])
        out_a, out_b = a.step(x), b.step(x)
        np.testing.assert_array_equal(out_a.u0, out_b.u0)
        assert (int(out_a.status), int(out_a.qp_iterations)) == (int(out_b.status),
                                                                 int(out_b.qp_iterations))
        assert b._input.unsafe_buffer_pointer() == kept
    with pytest.raises(ValueError, match="state_transfer"):
        cls(**_setup(), horizon=N, state_transfer="dma")


def test_in_place_writer_writes_what_a_program_then_reads():
    from nmpc_jax.inplace import InPlaceWriter

    buffer = controller._fresh(jnp.zeros((3, 4)))
    writer = InPlaceWriter(buffer)
    double = jax.jit(lambda a: 2.0 * a)
    rng = np.random.default_rng(0)
    for _ in range(3):
        x = rng.normal(size=(3, 4))
        writer.write(x)
        np.testing.assert_array_equal(np.asarray(double(buffer)), 2.0 * x)
    with pytest.raises(ValueError, match="shape"):
        writer.write(np.zeros(12))
    with pytest.raises(ValueError, match="dtype"):
        writer.write(np.zeros((3, 4), np.float32))


class _FakeBuffer:
    def __init__(self, devices):
        self.shape, self.dtype, self._devices = (12,), np.float64, devices

    def devices(self):
        return set(self._devices)

    def unsafe_buffer_pointer(self):
        return 0


def test_in_place_writer_refuses_other_platforms_and_sharded_buffers():
    from nmpc_jax.inplace import InPlaceWriter

    with pytest.raises(ValueError, match="'tpu'"):
        InPlaceWriter(_FakeBuffer([_Device("tpu", ())]))
    with pytest.raises(ValueError, match="one device"):
        InPlaceWriter(_FakeBuffer([_Device("cpu", ()), _Device("gpu", ())]))


@pytest.mark.parametrize("cls", [controller.Controller, controller.PhasedController])
def test_buffers_stay_in_place_with_an_output_memory(cls, monkeypatch, reference_log):
    """The GPU's code path (the output in another memory, so the output is not donated) on this
    CPU, with its "device" memory kind: every kept buffer keeps its address.  (Session 23: the
    phased feedback's donated plan, unread by the program, was pruned there and not aliased, so
    the new plan landed at a new address every tick and the card re-recorded its graphs.)"""
    monkeypatch.setattr(controller, "host_output_memory", lambda device: "device")
    ctrl = cls(**_setup(), horizon=N)
    assert ctrl.output_memory == "device"
    names = ("_carry",) if cls is controller.Controller else ("_gen", "_rti", "_prepared")

    def addresses():
        return [getattr(ctrl, n).unsafe_buffer_pointer() for n in (*names, "_input", "_data")]

    if cls is controller.PhasedController:
        ctrl.wait_prepared()
    first = addresses()
    for t in range(2):
        ctrl.step(np.asarray(reference_log.states[t]))
        assert addresses() == first
