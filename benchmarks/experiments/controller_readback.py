"""Three ways to get a controller tick's output to the host, in lockstep in the latency loop
(untraced): the kept, donated device buffer read by ``np.array`` (``Controller.step`` today);
the same with ``copy_to_host_async`` issued right after the dispatch; and the output written
by the program itself into pinned host memory (``memory_kind="pinned_host"``):
python -m benchmarks.experiments.controller_readback RICCATI [TICKS] [JSON]."""
import json
import sys
import time
from functools import partial

import jax
import numpy as np
from jax.sharding import SingleDeviceSharding

jax.config.update("jax_enable_x64", True)
from benchmarks import common  # noqa: E402
from nmpc_jax import controller  # noqa: E402

ric = sys.argv[1]
ticks = int(sys.argv[2]) if len(sys.argv) > 2 else 60
loop = common.ClosedLoop(50, "float32", common.SolverConfig(riccati=ric).options())
ctrls = {"kept": loop.controller(), "async": loop.controller(), "pinned": loop.controller()}
dev = jax.devices()[0]
pinned = ctrls["pinned"]
pinned._tick = jax.jit(partial(controller._tick, config=pinned.config), donate_argnums=0,
                       out_shardings=(SingleDeviceSharding(dev),
                                      SingleDeviceSharding(dev, memory_kind="pinned_host")))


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


try:  # pinned host outputs need a backend that places them (CUDA: yes; CPU: no)
    step("pinned", pinned, loop.x_init)
    ctrls["pinned"] = loop.controller()  # a fresh carry for the loop, the same program
    ctrls["pinned"]._tick = pinned._tick
except Exception as e:  # noqa: BLE001 - reported, and the variant left out
    print("pinned variant left out:", type(e).__name__, str(e).splitlines()[0])
    del ctrls["pinned"]


def on_tick(tick, record):
    for name, c in ctrls.items():
        result, times = step(name, c, tick.x0_64)
        for k, v in zip(("dispatch", "wait", "readback", "total"), times):
            record[f"{name}_{k}"] = 1e6 * v
        record[f"{name}_ok"] = (int(result.status) == record["status"]
                                and int(result.qp_iterations) == record["qp_iterations"])


records = loop.run(ticks, warmup=10, on_tick=on_tick)
out = {}
for name in ctrls:
    out[name] = {k: float(np.median([r[f"{name}_{k}"] for r in records]))
                 for k in ("dispatch", "wait", "readback", "total")}
    out[name]["total_min"] = float(np.min([r[f"{name}_total"] for r in records]))
    out[name]["mismatches"] = int(sum(not r[f"{name}_ok"] for r in records))
    print(name, {k: round(v, 1) for k, v in out[name].items()})
out["qp_iterations_median"] = float(np.median([r["qp_iterations"] for r in records]))
out["machine"] = common.machine_info()
if len(sys.argv) > 3:
    with open(sys.argv[3], "w") as f:
        json.dump(out, f, indent=1)
