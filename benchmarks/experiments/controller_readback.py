"""Three ways to get a controller tick's output to the host, in lockstep in the latency loop
(untraced): the kept, donated device buffer read by ``np.array`` ("kept": ``Controller`` until
session 18); the same with ``copy_to_host_async`` issued right after the dispatch ("async");
and the output written by the program itself into pinned host memory ("pinned":
``controller.host_output_memory``, ``Controller``'s choice on a GPU since session 19):
python -m benchmarks.experiments.controller_readback RICCATI [TICKS] [JSON] [SPECULATIVE]."""
import sys
from functools import partial

import jax

jax.config.update("jax_enable_x64", True)
from benchmarks.experiments import lockstep  # noqa: E402
from nmpc_jax import controller  # noqa: E402

loop, ticks, path = lockstep.from_argv(sys.argv, 60)
dev = jax.devices()[0]


def device_output(c):
    """c with its output in device memory (donated, read back by a transfer)."""
    c._tick = controller._tick_program(c.config, dev, None)
    c.output_memory = None
    return c


ctrls = {"kept": device_output(loop.controller()), "async": device_output(loop.controller())}
pinned = loop.controller()  # Controller's own choice: pinned host memory where offered
if pinned.output_memory == "pinned_host":
    ctrls["pinned"] = pinned
else:
    print("pinned variant left out: this device offers no pinned_host output memory")


def step(name, c, x):
    def dispatch():
        c.dispatch(x)
        if name == "async":
            c._out.copy_to_host_async()

    return lockstep.timed(c, dispatch)


lockstep.run(loop, {name: partial(step, name, c) for name, c in ctrls.items()}, ticks,
             path)
