"""One robot's NMPC tick as one program on persistent device buffers: the real-time controller.

Each tick, ``Controller.step(x)`` runs the reference generator and one RTI step (the tick of
``closed_loop.simulate_srbd``, without the plant) as a single jitted call.  It returns, on the
host, the force to apply for this sampling period (the plan's first input), the RTI status and
the QP iteration count.

Every buffer the tick's program touches keeps its address from tick to tick:

- the problem data lie in one constant buffer;
- the carry (feet, gait phase, RTI state, command) lies in one buffer donated to the call, so
  the new carry is written where the old one was;
- the measured state is first copied into a kept input buffer (a one-copy program on a donated
  buffer, or written there by the host without a JAX call, ``nmpc_jax.inplace``: the default on
  an NVIDIA GPU, ``state_transfer``), and the tick reads it there;
- the tick writes its output (u0, status, iterations) into a kept, donated output buffer, which
  ``step`` reads back; on a GPU the output goes instead to page-locked host memory, written by
  the program itself, so reading it is a host copy (``host_output_memory``).

Why: on a GPU a call's cost depends on its buffers as much as on its kernels.  XLA updates a
program's CUDA graphs whenever the addresses of the buffers its kernels touch change
(benchmarks/README, sessions 17-18: about 0.5 ms of graph updates per controller tick on an
H100 when the state and the outputs were fresh buffers each tick).  On a CPU it is the same
computation.
"""

from __future__ import annotations

from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import SingleDeviceSharding

from nmpc_jax import closed_loop, inplace, packing, rti
from nmpc_jax.reference import generator
from nmpc_jax.reference.gait import GaitState
from nmpc_jax.terrain import Heightmap
from nmpc_jax.types import NU, NX, Array, ModelData, Weights
from nmpc_jax.validation import validate_state


class ControllerData(NamedTuple):
    """What stays fixed from tick to tick (one constant buffer)."""

    heightmap: Heightmap
    model: ModelData
    weights: Weights
    params: generator.GeneratorParams


class ControllerCarry(NamedTuple):
    """What one tick hands to the next (one donated buffer): the feet of the next tick, the gait
    phase, the (shifted) RTI state and the user command."""

    feet: Array
    gait: GaitState
    rti: rti.RTIState
    command: generator.Command


class TickOutput(NamedTuple):
    """u0: the forces to apply (the plan's first input, (12,) in the solver dtype); status: the
    RTI status; qp_iterations: the IPM iterations of the tick.  ``Controller.step`` returns
    them as numpy values."""

    u0: Array
    status: Array
    qp_iterations: Array


class _Config(NamedTuple):
    """The static part of a controller (hashable): programs are shared by equal configs."""

    carry: packing.Layout
    data: packing.Layout
    horizon: int
    dtype: jnp.dtype
    options: rti.RTIOptions


def _problem(data: ControllerData, x, feet, gait, command, horizon: int, dtype):
    """``closed_loop.tick_problem`` with the OCP cast to the RTI dtype."""
    ocp, feet_next, gait_next = closed_loop.tick_problem(
        x, feet, gait, command, data.heightmap, data.model, data.weights, data.params,
        horizon=horizon)
    return jax.tree.map(lambda a: a.astype(dtype), ocp), feet_next, gait_next


# The output buffer: u0 (NU,), then the status and the iteration count as exact small floats.
_OUT_SIZE = NU + 2


def _tick(carry_flat: Array, out_flat: Array, data_flat: Array, x: Array, config: _Config):
    del out_flat  # donated: the new output is written where the old one was
    carry = config.carry.unpack(carry_flat)
    data = config.data.unpack(data_flat)
    ocp, feet_next, gait_next = _problem(data, x, carry.feet, carry.gait, carry.command,
                                         config.horizon, config.dtype)
    new_state, result = rti.rti_step(ocp, carry.rti, x.astype(config.dtype), config.options)
    nxt = ControllerCarry(feet=feet_next, gait=gait_next, rti=rti.shift(new_state),
                          command=carry.command)
    counts = jnp.stack([result.status, result.stats.iterations]).astype(config.dtype)
    out = jnp.concatenate([result.trajectory.us[0], counts])
    return config.carry.pack(nxt), out


def host_output_memory(device) -> str | None:
    """The memory kind the tick writes its output into on ``device``: "pinned_host" (page-locked
    host memory the card writes into, so reading the output is a host copy) where the device
    is a GPU that offers it, None (the device's own memory, read back by a transfer)
    elsewhere: XLA's CPU backend does not place outputs in other memories."""
    if device.platform == "cpu":
        return None
    kinds = {m.kind for m in device.addressable_memories()}
    return "pinned_host" if "pinned_host" in kinds else None


@lru_cache(maxsize=None)
def _tick_program(config: _Config, device, output_memory: str | None):
    """The jitted tick of one config on one device, shared by the controllers of equal configs
    (built once per controller, so a tick does not hash its static config again).

    With an output in device memory the output buffer is donated (the new output lands where
    the old one was).  With a "pinned_host" output (a GPU) the program ends by copying the
    output into host memory (H100, session 19: reading the 14 floats back took 83 us against
    717 us for the transfer of a device buffer, and the tick 1.41 against 2.55 ms); the old
    output is then not an operand."""
    tick = partial(_tick, config=config)
    if output_memory is None:
        return jax.jit(tick, donate_argnums=(0, 1), keep_unused=True)
    shardings = (SingleDeviceSharding(device),
                 SingleDeviceSharding(device, memory_kind=output_memory))
    return jax.jit(tick, donate_argnums=0, out_shardings=shardings)


@partial(jax.jit, donate_argnums=0)
def _stage(kept: Array, x: Array) -> Array:
    """x copied into the kept input buffer (donated, so the copy lands where it was)."""
    return kept.at[:].set(x)


_TRANSFERS = ("auto", "program", "in_place")


def _check_transfer(state_transfer: str) -> None:
    if state_transfer not in _TRANSFERS:
        raise ValueError(f"state_transfer must be one of {_TRANSFERS}, got {state_transfer!r}.")


@jax.jit
def _fresh(x: Array) -> Array:
    return x + jnp.zeros_like(x)  # a new buffer the controller owns


def _kept_input(x0: Array, state_transfer: str):
    """The kept input buffer, its ``InPlaceWriter`` (None for the program transfer) and the
    transfer used.  "auto" writes in place on a GPU whose CUDA driver the writer finds (an H100,
    session 24: the tick 150-290 us faster, ``benchmarks.experiments.phased_latency``) and uses
    the program elsewhere (on a CPU the two measured alike, session 23)."""
    kept = jax.block_until_ready(_fresh(x0))
    gpu = next(iter(kept.devices())).platform == "gpu"
    if state_transfer == "program" or (state_transfer == "auto" and not gpu):
        return kept, None, "program"
    try:
        return kept, inplace.InPlaceWriter(kept), "in_place"
    except ValueError:  # no CUDA driver (another GPU vendor): "auto" takes the program
        if state_transfer == "in_place":
            raise
        return kept, None, "program"


class _ControllerBase:
    """What ``Controller`` and ``PhasedController`` share: the constructor's checks and first
    RTI state (each class builds its programs and buffers in ``_build``), the data, input and
    output buffers, and the measured state into the kept input buffer."""

    def __init__(self, x0: Array, feet0: Array, command: generator.Command,
                 gait_state: GaitState, heightmap: Heightmap, model: ModelData,
                 weights: Weights, params: generator.GeneratorParams, *, horizon: int,
                 dtype=None, options: rti.RTIOptions = rti.RTIOptions(),
                 state_transfer: str = "auto"):
        data = ControllerData(heightmap, model, weights, params)
        x0, rti_dtype, ocp, first = self._start(x0, data, feet0, gait_state, command, horizon,
                                                dtype, state_transfer)
        self._build(data, x0, feet0, gait_state, command, ocp, first, rti_dtype, horizon,
                    options, state_transfer)

    def _start(self, x0, data: ControllerData, feet0, gait_state, command, horizon: int, dtype,
               state_transfer: str):
        """Checks (ValueError), the RTI dtype, the first tick's problem and the first RTI state
        from it (as simulate_srbd makes it)."""
        x0 = jnp.asarray(x0)
        validate_state(x0, x0.dtype)
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}.")
        _check_transfer(state_transfer)
        self.state_dtype = x0.dtype
        rti_dtype = jnp.dtype(x0.dtype if dtype is None else dtype)
        ocp, _, _ = _problem(data, x0, feet0, gait_state, command, horizon, rti_dtype)
        return x0, rti_dtype, ocp, rti.init_state(ocp, x0.astype(rti_dtype))

    def _buffers(self, data_flat: Array, x0: Array, rti_dtype, state_transfer: str):
        """The constant data buffer, the kept input and the output buffers; returns the
        device."""
        self._data = jax.device_put(data_flat)
        device = next(iter(self._data.devices()))
        self.output_memory = host_output_memory(device)
        self._input, self._writer, self.state_transfer = _kept_input(x0, state_transfer)
        self._out = jnp.zeros((_OUT_SIZE,), rti_dtype)
        return device

    def _put(self, x) -> None:
        """The measured state ``x`` (checked: ValueError) into the kept input buffer."""
        if not isinstance(x, (np.ndarray, jax.Array)):
            x = np.asarray(x)
        if x.shape != (NX,) or x.dtype != self.state_dtype:  # the checks, off the fast path
            validate_state(x, self.state_dtype)
        if self._writer is None:
            self._input = _stage(self._input, x)  # a numpy state goes to the device here
        else:
            self._writer.write(np.asarray(x))  # written in place (nmpc_jax.inplace)

    def _output(self) -> TickOutput:
        """The output buffer on the host (numpy; waits for it)."""
        host = np.array(self._out, copy=True)  # a copy: the buffer is donated next tick
        return TickOutput(host[:NU], np.int32(host[NU]), np.int32(host[NU + 1]))


@partial(jax.jit, static_argnames="layout", donate_argnums=0)
def _with_command(carry_flat: Array, command: generator.Command, layout: packing.Layout):
    return layout.pack(layout.unpack(carry_flat)._replace(command=command))


class Controller(_ControllerBase):
    """The NMPC of one robot as a real-time controller (module docstring): generator and RTI step
    as one program per tick, after the state is measured (``PhasedController`` prepares ahead).

    x0, feet0, command, gait_state, heightmap, model, weights, params: as for
    ``closed_loop.simulate_srbd`` (the reference generator runs in their dtype); ``dtype``: the
    RTI's (default: that of ``x0``); ``options``: the RTI's.  The first RTI state is
    ``rti.init_state`` at x0.  ``step(x)`` is ``dispatch(x)`` then ``result()``; a caller with
    other work in the period dispatches, works, then collects.  ``state_transfer``: how the
    measured state reaches the kept input buffer, "program" (a one-copy program), "in_place"
    (written by the host in place, ``nmpc_jax.inplace``) or "auto" (the default: in place on an
    NVIDIA GPU, the program elsewhere; the attribute ``state_transfer`` tells which).
    ``dispatch`` validates its state (shape and dtype: ValueError) and the tick never raises
    inside: a failed QP is reported by ``status`` with the previous plan's input.
    """

    def _build(self, data: ControllerData, x0: Array, feet0, gait_state, command, ocp, first,
               rti_dtype, horizon: int, options: rti.RTIOptions, state_transfer: str) -> None:
        carry = ControllerCarry(jnp.asarray(feet0), gait_state, first, command)
        self.config = _Config(packing.layout(carry), packing.layout(data), horizon, rti_dtype,
                              options)
        self._carry = self.config.carry.pack(carry)
        device = self._buffers(self.config.data.pack(data), x0, rti_dtype, state_transfer)
        self._tick = _tick_program(self.config, device, self.output_memory)
        self._pending = False

    def step(self, x: Array) -> TickOutput:
        """One tick at the measured state ``x`` ((NX,), the dtype of the constructor's x0);
        waits for the tick and returns its output on the host (numpy): ``dispatch(x)`` then
        ``result()``."""
        self.dispatch(x)
        return self.result()

    def dispatch(self, x: Array) -> None:
        """Start the tick at ``x`` without waiting for it (on a GPU the card runs it while the
        caller goes on); ``result()`` collects it.  A second dispatch before ``result()`` is a
        ValueError (its output would overwrite the first's)."""
        if self._pending:
            raise ValueError("the last dispatched tick was not collected: call result() first.")
        self._put(x)
        self._carry, self._out = self._tick(self._carry, self._out, self._data, self._input)
        self._pending = True

    def ready(self) -> None:
        """Wait until the dispatched tick's output is on the device (not yet on the host)."""
        self._out.block_until_ready()

    def result(self) -> TickOutput:
        """The output of the dispatched tick, on the host (numpy; waits for it)."""
        if not self._pending:
            raise ValueError("no tick was dispatched since the last result().")
        self._pending = False
        return self._output()

    @property
    def carry(self) -> ControllerCarry:
        """The carry the next tick starts from (unpacked; a copy)."""
        return self.config.carry.unpack(self._carry)

    def set_command(self, command: generator.Command) -> None:
        """Change the user command from the next tick on (same shapes and dtypes)."""
        self._carry = _with_command(self._carry, command, layout=self.config.carry)


# ----------------------------------------------------------------------------------------------
# The two phases of the real-time iteration as two programs
# ----------------------------------------------------------------------------------------------


class GeneratorCarry(NamedTuple):
    """What the preparation hands to the next one: the feet and gait phase of the next tick, and
    the user command."""

    feet: Array
    gait: GaitState
    command: generator.Command


class _PhasedConfig(NamedTuple):
    """The static part of a phased controller (hashable)."""

    gen: packing.Layout
    rti: packing.Layout
    prepared: packing.Layout
    data: packing.Layout
    horizon: int
    state_dtype: jnp.dtype
    dtype: jnp.dtype
    options: rti.RTIOptions


def _prepare_program(gen_flat: Array, prepared_flat: Array, rti_flat: Array, data_flat: Array,
                     config: _PhasedConfig):
    """The preparation phase of the next tick, before its state is measured: the generator at the
    plan's prediction of that state (the shifted plan's first state) and ``rti.prepare``."""
    del prepared_flat  # donated: the new QP is written where the old one was
    gen = config.gen.unpack(gen_flat)
    state = config.rti.unpack(rti_flat)
    data = config.data.unpack(data_flat)
    predicted = state.trajectory.xs[0].astype(config.state_dtype)
    ocp, feet_next, gait_next = _problem(data, predicted, gen.feet, gen.gait, gen.command,
                                         config.horizon, config.dtype)
    prepared = rti.prepare(ocp, state, config.options)
    return (config.gen.pack(gen._replace(feet=feet_next, gait=gait_next)),
            config.prepared.pack(prepared))


def _feedback_program(rti_flat: Array, out_flat: Array, prepared_flat: Array, x: Array,
                      config: _PhasedConfig):
    """The feedback phase: the measured state into the prepared QP, the IPM, the new plan
    (shifted for the next preparation) and the output."""
    del rti_flat, out_flat  # donated
    prepared = config.prepared.unpack(prepared_flat)
    new_state, result = rti.feedback(prepared, x.astype(config.dtype), config.options)
    counts = jnp.stack([result.status, result.stats.iterations]).astype(config.dtype)
    out = jnp.concatenate([result.trajectory.us[0], counts])
    return config.rti.pack(rti.shift(new_state)), out


@lru_cache(maxsize=None)
def _phased_programs(config: _PhasedConfig, device, output_memory: str | None):
    """The jitted (prepare, feedback) of one config on one device (as ``_tick_program``)."""
    prepare = jax.jit(partial(_prepare_program, config=config), donate_argnums=(0, 1),
                      keep_unused=True)
    feedback = partial(_feedback_program, config=config)
    if output_memory is None:
        return prepare, jax.jit(feedback, donate_argnums=(0, 1), keep_unused=True)
    shardings = (SingleDeviceSharding(device),
                 SingleDeviceSharding(device, memory_kind=output_memory))
    # keep_unused: the feedback does not read the old plan it donates; a pruned operand would
    # not be aliased, and the new plan would land at a new address every tick.
    return prepare, jax.jit(feedback, donate_argnums=0, out_shardings=shardings,
                            keep_unused=True)


class PhasedController(_ControllerBase):
    """The NMPC of one robot with the real-time iteration's two phases as two programs (paper
    section VII: the QP "can be constructed and prepared beforehand ... Once x^_0 is available,
    one only has to finish solving the QP").

    ``prepare()`` runs the reference generator and the linearisation for the next tick before
    its state is measured, at the plan's prediction of that state (the shifted plan's first
    state: the previous plan's state one sampling time ahead); ``feedback(x)`` embeds the
    measured state, solves the QP and returns the force, the RTI status and the QP iterations on
    the host.  The time from the state to the force is ``feedback``'s alone; the preparation
    runs in the rest of the sampling period (``step(x)`` is ``feedback(x)`` then a dispatched
    ``prepare()``).  The constructor prepares the first tick.

    The same arguments as ``Controller`` (``state_transfer`` included).  The plan differs from
    ``Controller``'s, whose generator starts from the measured state: here the references
    (eq. 10) and footholds start from the predicted one
    (``closed_loop.simulate_srbd(..., prepare_ahead=True)`` is the same loop as a pure
    function).  Buffers keep their addresses as ``Controller``'s do.
    """

    def _build(self, data: ControllerData, x0: Array, feet0, gait_state, command, ocp, first,
               rti_dtype, horizon: int, options: rti.RTIOptions, state_transfer: str) -> None:
        gen = GeneratorCarry(jnp.asarray(feet0), gait_state, command)
        prepared = jax.eval_shape(partial(rti.prepare, options=options), ocp, first)
        self.config = _PhasedConfig(packing.layout(gen), packing.layout(first),
                                    packing.layout(prepared), packing.layout(data), horizon,
                                    jnp.dtype(self.state_dtype), rti_dtype, options)
        self._gen = self.config.gen.pack(gen)
        self._rti = self.config.rti.pack(first)
        self._prepared = jnp.zeros((self.config.prepared.size,), self.config.prepared.dtype)
        device = self._buffers(self.config.data.pack(data), x0, rti_dtype, state_transfer)
        self._programs(device)
        self._prepared_tick = False
        self.prepare()

    def _programs(self, device) -> None:
        """The jitted programs of ``prepare`` and ``feedback`` (shared by equal configs), which
        ``_run_prepare`` and ``_run_feedback`` call on the kept buffers."""
        self._prepare, self._feedback = _phased_programs(self.config, device,
                                                         self.output_memory)

    def prepare(self) -> None:
        """Dispatch the preparation of the next tick (no wait).  A second ``prepare`` before
        ``feedback`` is a ValueError (it would skip a tick of the gait)."""
        if self._prepared_tick:
            raise ValueError("the next tick is already prepared: call feedback(x) first.")
        self._run_prepare()
        self._prepared_tick = True

    def _run_prepare(self) -> None:
        self._gen, self._prepared = self._prepare(self._gen, self._prepared, self._rti,
                                                  self._data)

    def _run_feedback(self) -> None:
        self._rti, self._out = self._feedback(self._rti, self._out, self._prepared,
                                              self._input)

    def wait_prepared(self) -> None:
        """Wait until the dispatched preparation is done."""
        self._prepared.block_until_ready()

    def feedback(self, x: Array) -> TickOutput:
        """The prepared tick at the measured state ``x`` ((NX,), the constructor's x0 dtype):
        its output on the host (numpy; waits for it).  Without a preparation since the last
        feedback: ValueError."""
        if not self._prepared_tick:
            raise ValueError("no tick was prepared since the last feedback: call prepare().")
        self._put(x)
        self._run_feedback()
        self._prepared_tick = False
        return self._output()

    def step(self, x: Array) -> TickOutput:
        """``feedback(x)``, then the next tick's ``prepare()`` dispatched (it runs while the
        caller applies the force)."""
        out = self.feedback(x)
        self.prepare()
        return out

    @property
    def carry(self) -> ControllerCarry:
        """The feet and gait of the next preparation, the RTI state (shifted) and the command
        (unpacked copies)."""
        gen = self.config.gen.unpack(self._gen)
        return ControllerCarry(gen.feet, gen.gait, self.config.rti.unpack(self._rti),
                               gen.command)

    def set_command(self, command: generator.Command) -> None:
        """Change the user command from the next ``prepare()`` on (same shapes and dtypes)."""
        self._gen = _with_command(self._gen, command, layout=self.config.gen)
