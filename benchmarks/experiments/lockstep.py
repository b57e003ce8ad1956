"""Controllers timed in lockstep in the latency loop (untraced), for the controller experiments:
each tick, every variant runs the tick's state (a numpy array, as a robot's state estimate on
the host, so that its transfer to the device is in the tick); its dispatch, wait, read-back and
total host times are recorded, and its output is checked against the loop's own tick (status, QP
iterations) and against the first variant's force."""
import json
import time

import numpy as np

from benchmarks import common

PHASES = ("dispatch", "wait", "readback", "total")


def from_argv(argv: list[str], default_ticks: int):
    """The controller experiments' arguments RICCATI [TICKS] [JSON] [SPECULATIVE]: the HyQ closed
    loop at N = 50 in float32 with that Riccati backend and ``speculative_iterations``, the
    number of ticks and the JSON path (or None)."""
    ticks = int(argv[2]) if len(argv) > 2 else default_ticks
    spec = int(argv[4]) if len(argv) > 4 else 0
    loop = common.ClosedLoop(50, "float32", common.SolverConfig(
        riccati=argv[1], speculative_iterations=spec).options())
    return loop, ticks, argv[3] if len(argv) > 3 else None


def timed(ctrl, dispatch):
    """``dispatch()`` (which starts ``ctrl``'s tick), then ``ctrl.ready()`` and
    ``ctrl.result()``: (the TickOutput, the four phase times in s)."""
    t0 = time.perf_counter()
    dispatch()
    t1 = time.perf_counter()
    ctrl.ready()
    t2 = time.perf_counter()
    out = ctrl.result()
    t3 = time.perf_counter()
    return out, (t1 - t0, t2 - t1, t3 - t2, t3 - t0)


def run(loop: common.ClosedLoop, variants: dict, ticks: int, path: str | None = None) -> dict:
    """``variants``: name -> step(x) returning (TickOutput, the four phase times in s); the
    first is the reference of ``max_u0_difference_to_<first>``.  Returns (and writes to
    ``path`` as JSON) the median of each phase in µs, the total's minimum, the mismatched ticks
    and the largest force difference per variant."""
    first = next(iter(variants))

    def on_tick(tick, record):
        for name, step in variants.items():
            result, times = step(np.asarray(tick.x0_64))  # on the host, as a robot's
            for k, v in zip(PHASES, times):
                record[f"{name}_{k}"] = 1e6 * v
            record[f"{name}_ok"] = (int(result.status) == record["status"]
                                    and int(result.qp_iterations) == record["qp_iterations"])
            record[f"{name}_u0"] = result.u0

    records = loop.run(ticks, warmup=10, on_tick=on_tick)
    out = {}
    for name in variants:
        out[name] = {k: float(np.median([r[f"{name}_{k}"] for r in records])) for k in PHASES}
        out[name]["total_min"] = float(np.min([r[f"{name}_total"] for r in records]))
        out[name]["mismatches"] = int(sum(not r[f"{name}_ok"] for r in records))
        out[name][f"max_u0_difference_to_{first}"] = float(max(
            np.max(np.abs(r[f"{name}_u0"] - r[f"{first}_u0"])) for r in records))
        print(name, {k: round(v, 1) for k, v in out[name].items()})
    out["qp_iterations_median"] = float(np.median([r["qp_iterations"] for r in records]))
    out["machine"] = common.machine_info()
    if path:
        with open(path, "w") as f:
            json.dump(out, f, indent=1)
    return out
