"""What a controller tick's structure costs on this device without its arithmetic, and the tick
it predicts against the measured one (untraced, host clock, medians):

- ``chain``: programs of K kernels that do little but depend on each other (a (50, 24) array
  updated by its own sum, so each step is a reduction XLA cannot fuse with the next, as most of
  the tick's kernels are), on a donated buffer as the controller's are: the call's fixed cost and
  the cost per kernel (K counted in the optimised HLO);
- ``alternating``: two such programs of 128 kernels called in turn (as a tick's graphs follow
  one another, so that none is launched twice in a row), against each called again and again;
- ``while``: a ``lax.while_loop`` whose trip count is a device value (so, as the IPM's, the host
  learns when to stop only after each trip), its body 1 or 64 such kernels: the cost of a trip
  against its kernels (interpolated between the two bodies), and of entering the loop;
- ``host``: staging a numpy state into the kept input buffer (``controller._stage``, split into
  the transfer and the program) and reading a 14-float device array back;
- ``tick``: the controller tick of the latency benchmark (HyQ, N = 50, float32), its kernels
  counted in its optimised HLO (outside the IPM's while loop, and per trip), timed over TICKS
  ticks in the closed loop and fitted against its IPM iterations.

``prediction``: the tick's structure without its arithmetic: staging + a call of the tick's
kernels outside the loop + entering the loop + per IPM iteration a trip of the body's kernels
+ the read-back.  What the measured tick takes beyond it is the work of its kernels:
python -m benchmarks.experiments.launch_floor RICCATI [TICKS] [JSON]; with ``--from JSON``
it prints the prediction of a saved run."""
import json
import os
import re
import sys
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
from benchmarks import common, phases  # noqa: E402
from benchmarks.experiments import lockstep  # noqa: E402
from nmpc_jax import controller  # noqa: E402

REPEATS = int(os.environ.get("LAUNCH_FLOOR_REPEATS", 300))
CHAIN = (1, 16, 64, 128, 256)
ALTERNATING = 128
TRIPS = (1, 2, 4, 8)
BODIES = (1, 64)
# HLO instructions that are no kernel of their own
_NOT_KERNELS = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast", "while",
                "opt-barrier", "after-all", "partition-id", "replica-id"}


def _computations(hlo: str) -> tuple[dict[str, list[str]], str]:
    comps, cur, entry = {}, None, None
    for line in hlo.split("\n"):
        head = re.match(r"^(ENTRY )?%?([\w.\-]+) .*\{$", line)
        if head:
            cur = head.group(2)
            comps[cur] = []
            if head.group(1):
                entry = cur
        elif cur and line.startswith("  "):
            comps[cur].append(line)
    return comps, entry


def _kernels(lines: list[str]) -> int:
    # the result's type is one shape or a tuple of shapes (a multi-output fusion or kernel)
    ops = (re.search(r"= (?:\([^()]*\)|\S+) ([\w\-]+)\(", re.sub(r"/\*.*?\*/", "", line))
           for line in lines)
    return sum(1 for op in ops if op and op.group(1) not in _NOT_KERNELS)


def kernel_counts(hlo: str) -> dict:
    """Kernels of an optimised HLO module's entry (not counting its while loops), and of each
    while loop's trip (body plus condition), outermost loops only."""
    comps, entry = _computations(hlo)
    trips = []
    for line in comps[entry]:
        if " while(" in line:
            body = re.search(r"body=%?([\w.\-]+)", line).group(1)
            cond = re.search(r"condition=%?([\w.\-]+)", line).group(1)
            trips.append(_kernels(comps[body]) + _kernels(comps[cond]))
    return {"outside_loops": _kernels(comps[entry]), "per_trip": trips}


def _median_us(fn, *args) -> float:
    return phases._times(fn, *args, repeats=REPEATS)["median_us"]


def _chain(x, k: int, a: float = 0.999):
    for _ in range(k):
        x = x * a + 1e-6 * jnp.sum(x)
    return x


def _looped(x, trips, k: int):
    def body(c):
        return _chain(c[0], k), c[1] + 1
    return jax.lax.while_loop(lambda c: c[1] < trips, body, (x, jnp.int32(0)))


class _Donating:
    """``fn`` on a buffer it donates to itself each call (its address is kept, as the
    controller's carry)."""

    def __init__(self, fn, x, *rest):
        self.fn, self.x, self.rest = fn, x, rest
        self.kernels = kernel_counts(fn.lower(x, *rest).compile().as_text())

    def __call__(self):
        out = self.fn(self.x, *self.rest)
        self.x = out[0] if isinstance(out, tuple) else out
        return self.x


def _fit(x, y) -> tuple[float, float]:
    a = np.c_[np.ones(len(x)), np.asarray(x, float)]
    return tuple(float(v) for v in np.linalg.lstsq(a, np.asarray(y, float), rcond=None)[0])


def synthetic() -> dict:
    x = jnp.linspace(0.0, 1.0, 50 * 24, dtype=jnp.float32).reshape(50, 24)
    chain = {}
    for k in CHAIN:
        prog = _Donating(jax.jit(partial(_chain, k=k), donate_argnums=0), x + 0)
        chain[k] = {"kernels": prog.kernels["outside_loops"], "us": _median_us(prog)}
    fixed, per_kernel = _fit([c["kernels"] for c in chain.values()],
                             [c["us"] for c in chain.values()])
    # Two programs of ALTERNATING kernels called in turn, as a tick's graphs follow each other
    # (a graph is then never launched twice in a row), against each called again and again.
    pair = [_Donating(jax.jit(partial(_chain, k=ALTERNATING, a=a), donate_argnums=0), x + 0)
            for a in (0.999, 0.998)]
    times = [[], []]
    for _ in range(REPEATS):
        for prog, out in zip(pair, times):
            t0 = time.perf_counter()
            jax.block_until_ready(prog())
            out.append(time.perf_counter() - t0)
    alternating = {"kernels": pair[0].kernels["outside_loops"],
                   "us": [1e6 * float(np.median(t)) for t in times],
                   "repeated_us": [_median_us(prog) for prog in pair]}
    loops = {}
    for k in BODIES:
        rows = []
        for trips in (0,) + TRIPS:
            prog = _Donating(jax.jit(partial(_looped, k=k), donate_argnums=0), x + 0,
                             jnp.int32(trips))
            rows.append({"trips": trips, "kernels": prog.kernels, "us": _median_us(prog)})
        trip_fixed, per_trip = _fit([r["trips"] for r in rows], [r["us"] for r in rows])
        loops[k] = {"rows": rows, "fixed_us": trip_fixed, "per_trip_us": per_trip}
    return {"chain": {"rows": chain, "fixed_us": fixed, "per_kernel_us": per_kernel},
            "alternating": alternating, "while": loops}


def host_pieces(ctrl: controller.Controller, x: np.ndarray) -> dict:
    """Host times (each call waited for) of staging the numpy state into the kept input buffer
    (``controller._stage``, as ``Controller.dispatch`` does), split into its transfer
    (``jax.device_put`` alone) and its program (staging a state already on the device), and of
    reading a 14-float device array back."""
    def stage(state):
        ctrl._input = controller._stage(ctrl._input, state)
        return ctrl._input
    on_device = jax.device_put(x)
    small = jnp.arange(14, dtype=jnp.float32)
    return {"stage_us": _median_us(stage, x),
            "device_put_us": _median_us(jax.device_put, x),
            "stage_from_device_us": _median_us(stage, on_device),
            "readback_us": _median_us(lambda: np.array(small, copy=True))}


def prediction(out: dict) -> dict:
    """The tick's structure without its arithmetic (module docstring), from a run's figures:
    a call of K kernels from the chain's fit, a trip of K kernels on the line through the two
    loops' trips, entering a loop from the 64-kernel loop at 0 trips less a call of its kernels
    outside the loop; at the tick's mean iterations, against its measured mean."""
    chain, host, tick = out["synthetic"]["chain"], out["host"], out["tick"]
    loops = {int(k): w for k, w in out["synthetic"]["while"].items()}  # str keys from JSON

    def call(k):
        return chain["fixed_us"] + chain["per_kernel_us"] * k
    (k1, t1), (k2, t2) = ((w["rows"][1]["kernels"]["per_trip"][0], w["per_trip_us"])
                          for w in (loops[k] for k in BODIES))
    per_trip_kernel = (t2 - t1) / (k2 - k1)
    big = loops[BODIES[-1]]
    entry = big["rows"][0]["us"] - call(big["rows"][0]["kernels"]["outside_loops"])
    fixed = (host["stage_us"] + call(tick["kernels"]["outside_loops"]) + entry
             + host["readback_us"])
    per_iteration = t1 + per_trip_kernel * (tick["kernels"]["per_trip"][0] - k1)
    at_mean = fixed + tick["iterations_mean"] * per_iteration
    measured = tick.get("mean_us", tick.get("measured_mean_us"))
    return {"fixed_us": fixed, "loop_entry_us": entry, "per_iteration_us": per_iteration,
            "per_trip_kernel_us": per_trip_kernel, "at_mean_iterations_us": at_mean,
            "measured_mean_us": measured,
            "work_fixed_us": tick["fit_fixed_us"] - fixed,
            "work_per_iteration_us": tick["fit_per_iteration_us"] - per_iteration}


def main(argv: list[str]) -> dict:
    loop, ticks, path = lockstep.from_argv(argv, 100)
    out = {"synthetic": synthetic()}
    ctrl = loop.controller()
    out["host"] = host_pieces(ctrl, np.asarray(loop.x_init))
    counts = kernel_counts(ctrl._tick.lower(ctrl._carry, ctrl._out, ctrl._data,
                                            ctrl._input).compile().as_text())
    if len(counts["per_trip"]) != 1:
        raise RuntimeError(f"expected the IPM's one while loop in the tick, got {counts}")

    def on_tick(tick, record):
        x_host = np.asarray(tick.x0_64)  # on the host, as a robot's state estimate
        result, phases = lockstep.timed(ctrl, partial(ctrl.dispatch, x_host))
        record["tick_us"], record["tick_iterations"] = 1e6 * phases[3], int(result.qp_iterations)
    records = loop.run(ticks, warmup=10, on_tick=on_tick)
    times = [r["tick_us"] for r in records]
    iters = [r["tick_iterations"] for r in records]
    fixed, per_iter = _fit(iters, times)
    out["tick"] = {
        "kernels": counts, "ticks": len(times), "median_us": float(np.median(times)),
        "mean_us": float(np.mean(times)), "iterations_mean": float(np.mean(iters)),
        "iterations_median": float(np.median(iters)),
        "fit_fixed_us": fixed, "fit_per_iteration_us": per_iter,
    }
    out["prediction"] = prediction(out)
    out["machine"] = common.machine_info()
    print(json.dumps({k: out[k] for k in ("host", "tick", "prediction")}, indent=1))
    syn = out["synthetic"]
    print("chain: fixed", round(syn["chain"]["fixed_us"], 1), "us, per kernel",
          round(syn["chain"]["per_kernel_us"], 2), "us;",
          {k: (c["kernels"], round(c["us"])) for k, c in syn["chain"]["rows"].items()})
    alt = syn["alternating"]
    print(f"two {alt['kernels']}-kernel programs in turn:", [round(v) for v in alt["us"]],
          "us; each again and again:", [round(v) for v in alt["repeated_us"]], "us")
    for k, w in syn["while"].items():
        print(f"while, body {k}: per trip {w['per_trip_us']:.1f} us;",
              [(r["trips"], round(r["us"])) for r in w["rows"]])
    if path:
        with open(path, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--from":
        with open(sys.argv[2]) as f:
            print(json.dumps(prediction(json.load(f)), indent=1))
    else:
        main(sys.argv)
