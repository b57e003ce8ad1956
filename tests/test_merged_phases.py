"""The experiment ``benchmarks.experiments.merged_phases``: both phases of the RTI in one
executable give ``controller.PhasedController``'s ticks, on buffers that keep their addresses."""

import numpy as np
import pytest

from benchmarks.experiments.merged_phases import MergedPhasedController
from nmpc_jax import controller
from test_controller import N, TICKS, _setup


@pytest.mark.parametrize("output_memory", [None, "device"])
def test_merged_phases_give_the_phased_ticks_in_place(output_memory, monkeypatch):
    if output_memory is not None:  # the GPU's code path (the output not donated) on this CPU
        monkeypatch.setattr(controller, "host_output_memory", lambda device: output_memory)
    ref = controller.PhasedController(**_setup(), horizon=N)
    merged = MergedPhasedController(**_setup(), horizon=N)
    assert merged.output_memory == output_memory
    names = ("_phase", "_gen", "_prepared", "_rti", "_input", "_data")
    merged.wait_prepared()
    first = [getattr(merged, n).unsafe_buffer_pointer() for n in names]
    x = np.asarray(_setup()["x0"])
    for t in range(TICKS):
        a, b = ref.step(x), merged.step(x)
        np.testing.assert_allclose(b.u0, a.u0, rtol=1e-9, atol=1e-9)
        assert (int(b.status), int(b.qp_iterations)) == (int(a.status), int(a.qp_iterations))
        assert [getattr(merged, n).unsafe_buffer_pointer() for n in names] == first
        x = x + 1e-3 * np.arange(12) / 12  # a state off the plan's prediction
    np.testing.assert_allclose(merged.carry.rti.trajectory.xs, ref.carry.rti.trajectory.xs,
                               rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="already prepared"):
        merged.prepare()
    merged.feedback(x)
    with pytest.raises(ValueError, match="no tick was prepared"):
        merged.feedback(x)
