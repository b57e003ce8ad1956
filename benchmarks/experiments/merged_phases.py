"""``controller.PhasedController`` with both phases in one executable (an experiment).

Session 24's trace: on an H100 both of ``PhasedController``'s programs re-record their CUDA
graphs at every call, while the one-program ``Controller`` never does, though every kept buffer
keeps its address.  XLA re-records a graph when an allocation its commands touch has moved; the
allocations the runtime makes per call (above all an executable's temporaries) are the ones
left.  Two executables called in turn may each find their last temporaries' address taken by
the other's.  ``MergedPhasedController`` tests that: the preparation and the feedback are the two
branches of one ``lax.cond`` in one executable, so there is one temporary allocation, as for
``Controller``.  A kept phase counter (a donated int32 buffer, flipped by every call) picks the
branch, so no buffer changes between the calls either.  The ticks are ``PhasedController``'s
(``tests/test_phased_latency.py`` checks them against it).

Used by ``phased_latency`` (``--kinds ... phased_merged``) and ``controller_trace`` (``merged``).
"""
from __future__ import annotations

from functools import lru_cache, partial

import jax
import jax.numpy as jnp
from jax.sharding import SingleDeviceSharding

from nmpc_jax import controller


def _merged_program(phase, gen_flat, prepared_flat, rti_flat, out_flat, data_flat, x, config):
    """Phase 0: the preparation (``controller._prepare_program``); phase 1: the feedback
    (``controller._feedback_program``).  Returns the flipped phase and every buffer, those of the
    other phase unchanged (the new output is zeros after a preparation: it is not read)."""

    def prepare(_):
        gen, prepared = controller._prepare_program(gen_flat, prepared_flat, rti_flat, data_flat,
                                                    config)
        return gen, prepared, rti_flat, jnp.zeros(out_flat.shape, out_flat.dtype)

    def feedback(_):
        rti, out = controller._feedback_program(rti_flat, out_flat, prepared_flat, x, config)
        return gen_flat, prepared_flat, rti, out

    return (1 - phase, *jax.lax.cond(phase == 1, feedback, prepare, None))


@lru_cache(maxsize=None)
def _program(config, device, output_memory: str | None):
    """One jitted program per config and device; every operand but the data and the state is
    donated (on a GPU the output goes to ``output_memory``, not donated, as in ``controller``)."""
    merged = partial(_merged_program, config=config)
    if output_memory is None:
        return jax.jit(merged, donate_argnums=(0, 1, 2, 3, 4), keep_unused=True)
    dev = SingleDeviceSharding(device)
    shardings = (dev, dev, dev, dev, SingleDeviceSharding(device, memory_kind=output_memory))
    return jax.jit(merged, donate_argnums=(0, 1, 2, 3), out_shardings=shardings,
                   keep_unused=True)


class MergedPhasedController(controller.PhasedController):
    """``PhasedController`` (same arguments, same ticks) with its two programs as one."""

    def _programs(self, device) -> None:
        # a buffer of its own (0: the next call prepares)
        self._phase = controller._fresh(jnp.zeros((), jnp.int32))
        self._merged = _program(self.config, device, self.output_memory)

    def _run_prepare(self) -> None:
        (self._phase, self._gen, self._prepared, self._rti, self._out) = self._merged(
            self._phase, self._gen, self._prepared, self._rti, self._out, self._data,
            self._input)

    _run_feedback = _run_prepare  # the phase counter picks the branch
