"""Untraced split of ``Controller.step`` in the latency loop, per tick: the state's check, the
host time of the staging call, the host time of the tick's dispatch (it returns once the host
has launched the last graph, after the IPM loop's predicate copies), the wait until the output
is ready, and the read-back:
python -m benchmarks.experiments.controller_phases RICCATI [TICKS] [JSON] [SPECULATIVE]."""
import json
import sys
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from benchmarks import common  # noqa: E402
from benchmarks.experiments import lockstep  # noqa: E402
from nmpc_jax import controller  # noqa: E402

loop, ticks, path = lockstep.from_argv(sys.argv, 100)
ctrl = loop.controller()
keys = ("check", "stage", "dispatch", "wait", "readback", "total")


def on_tick(tick, record):
    """Controller.step's body, timed piece by piece."""
    t0 = time.perf_counter()
    x = tick.x0_64
    if x.shape != (12,) or x.dtype != ctrl.state_dtype:
        raise ValueError("the loop's state does not fit the controller")
    t1 = time.perf_counter()
    ctrl._input = controller._stage(ctrl._input, x)
    t2 = time.perf_counter()
    ctrl._carry, ctrl._out = ctrl._tick(ctrl._carry, ctrl._out, ctrl._data, ctrl._input)
    t3 = time.perf_counter()
    ctrl._out.block_until_ready()
    t4 = time.perf_counter()
    host = np.array(ctrl._out, copy=True)
    t5 = time.perf_counter()
    for k, v in zip(keys, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t5 - t0)):
        record[k] = 1e6 * v
    record["ok"] = int(host[12]) == record["status"] and int(host[13]) == record["qp_iterations"]


records = loop.run(ticks, warmup=10, on_tick=on_tick)
out = {k: {"median": float(np.median([r[k] for r in records])),
           "min": float(np.min([r[k] for r in records]))} for k in keys}
out["mismatches"] = int(sum(not r["ok"] for r in records))
out["qp_iterations_median"] = float(np.median([r["qp_iterations"] for r in records]))
out["machine"] = common.machine_info()
for k in keys:
    print(f"{k:9s} median {out[k]['median']:8.1f} us   min {out[k]['min']:8.1f} us")
print("mismatches", out["mismatches"], "qp iterations median", out["qp_iterations_median"])
if path:
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
