"""Three ways to get a controller tick's output to the host, in lockstep in the latency loop
(untraced): the kept, donated device buffer read by ``np.array`` ("kept": ``Controller`` until
session 18); the same with ``copy_to_host_async`` issued right after the dispatch ("async");
and the output written by the program itself into pinned host memory ("pinned":
``controller.host_output_memory``, ``Controller``'s choice on a GPU since session 19):
python -m benchmarks.experiments.controller_readback RICCATI [TICKS] [JSON] [SPECULATIVE]."""
import sys
import time
from functools import partial

import jax

jax.config.update("jax_enable_x64", True)
from benchmarks import common  # noqa: E402
from benchmarks.experiments import lockstep  # noqa: E402
from nmpc_jax import controller  # noqa: E402

ric = sys.argv[1]
ticks = int(sys.argv[2]) if len(sys.argv) > 2 else 60
spec = int(sys.argv[4]) if len(sys.argv) > 4 else 0
loop = common.ClosedLoop(50, "float32", common.SolverConfig(
    riccati=ric, speculative_iterations=spec).options())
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
    t0 = time.perf_counter()
    c.dispatch(x)
    if name == "async":
        c._out.copy_to_host_async()
    t1 = time.perf_counter()
    c.ready()
    t2 = time.perf_counter()
    out = c.result()
    t3 = time.perf_counter()
    return out, (t1 - t0, t2 - t1, t3 - t2, t3 - t0)


lockstep.run(loop, {name: partial(step, name, c) for name, c in ctrls.items()}, ticks,
             sys.argv[3] if len(sys.argv) > 3 else None)
