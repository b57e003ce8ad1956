"""The RTI's feedback latency (``controller.PhasedController``) against the one-program tick
(``controller.Controller``) on the same recorded states, each with the state handed over by a
one-copy program or written in place (``state_transfer``), in blocks A B C D A B C D, so a
machine whose speed drifts shows it as a difference between a variant's blocks.

    python -m benchmarks.experiments.phased_latency RICCATI TICKS JSON [PERIOD_MS [TRANSFERS
        [ORDER [KINDS [WAIT [PREPARE]]]]]]

The states are those of the benchmark's closed loop (HyQ trot, N = 50, float32), recorded first
(its 5 warm-up ticks and then TICKS; each block's figures drop its first 5 ticks), each handed
over as numpy (a robot's state estimate is on the host).  ``Controller``: ``step(x)``,
state on the host to force on the host.  ``PhasedController``: ``feedback(x)`` timed alone, then
the next tick's ``prepare()`` dispatched and waited for (timed apart: it runs in the rest of the
sampling period).  PERIOD_MS > 0 starts the ticks on that period (the paper's is 40 ms), as a
robot's loop does, so whatever the runtime does between calls (freeing buffers, the host thread
going idle) happens between ticks as it would on the robot; 0 (default) runs them back to
back; a comma-separated list (e.g. "0,40") runs every variant at each period, in the same
interleaved order.  TRANSFERS: the ``state_transfer`` values to run, comma-separated (default
"program,in_place").  ORDER: "interleaved" (default, A B C D A B C D) or "grouped" (A A B B C C
D D: a drift that one variant sets off shows from its first block on).  KINDS: the controllers,
comma-separated, of "one_program" (``Controller``), "phased" (``PhasedController``) and
"phased_merged" (``merged_phases.MergedPhasedController``, both phases in one executable);
default "one_program,phased".  WAIT: how the host waits for the next tick of the period,
"sleep" (default: ``time.sleep`` to 1 ms before it, then a spin) or "spin" (a spin over the whole
period, as a real-time loop on a core of its own does).  PREPARE: when the phased controllers
prepare the next tick on a period, "after" (default: right after the feedback, as ``step``
does) or "before" (5 ms before the next tick's state, so the QP is fresh in the caches when
the state comes).

On an NVIDIA GPU with ``nvidia-smi`` on the PATH the card's clocks, performance state, power and
utilisation are sampled every 100 ms by ``nvidia-smi`` (a separate process, reading only) and
each block records their medians over its span (``gpu``): session 24's 40 ms run got slower
from its third block on, for every variant, and a card lowering its clocks while idle between
ticks would show there."""
import json
import shutil
import subprocess
import sys
import threading
import time

import jax
import numpy as np

from benchmarks import common
from benchmarks.experiments import merged_phases
from nmpc_jax import controller


def _wait_until(deadline: float, sleep: bool = True) -> None:
    """Sleep to 1 ms before ``deadline`` (``sleep``), then spin (time.sleep alone overshoots)."""
    rest = deadline - time.perf_counter()
    if sleep and rest > 1e-3:
        time.sleep(rest - 1e-3)
    while time.perf_counter() < deadline:
        pass


_GPU_QUERY = ("clocks.sm", "clocks.mem", "pstate", "power.draw", "utilization.gpu",
              "temperature.gpu")


class _GpuSampler:
    """``nvidia-smi`` sampling the card every 100 ms in the background; ``summary(t0, t1)``: the
    medians (the performance state's most frequent value) over a span of ``time.perf_counter``.
    Nothing where there is no ``nvidia-smi`` or the backend is not a GPU."""

    def __init__(self):
        self.samples = []  # (perf_counter, [values])
        self._proc = None
        if jax.default_backend() != "gpu" or shutil.which("nvidia-smi") is None:
            return
        self._proc = subprocess.Popen(
            ["nvidia-smi", f"--query-gpu={','.join(_GPU_QUERY)}",
             "--format=csv,noheader,nounits", "-lms", "100"],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self._proc.stdout:
            self.samples.append((time.perf_counter(), [v.strip() for v in line.split(",")]))

    def summary(self, t0: float, t1: float) -> dict | None:
        rows = [v for t, v in list(self.samples) if t0 <= t <= t1 and len(v) == len(_GPU_QUERY)]
        if not rows:
            return None
        out = {"samples": len(rows)}
        for i, key in enumerate(_GPU_QUERY):
            values = [r[i] for r in rows]
            try:
                out[key] = float(np.median([float(v) for v in values]))
            except ValueError:  # the performance state ("P0") and "[N/A]" values
                out[key] = max(set(values), key=values.count)
        return out

    def close(self):
        if self._proc is not None:
            self._proc.terminate()


_LEAD_S = 5e-3  # PREPARE "before": how long before the next tick's state the preparation starts
_KINDS = {"one_program": controller.Controller, "phased": controller.PhasedController,
          "phased_merged": merged_phases.MergedPhasedController}


def _order(variants: list, order: str) -> list:
    if order == "interleaved":
        return variants * 2
    if order == "grouped":
        return [v for v in variants for _ in range(2)]
    raise ValueError(f"ORDER must be interleaved or grouped, got {order!r}.")


def main(argv: list[str]) -> dict:
    riccati = argv[1] if len(argv) > 1 else "auto"
    ticks = int(argv[2]) if len(argv) > 2 else 100
    path = argv[3] if len(argv) > 3 else None
    periods = [float(p) * 1e-3 for p in argv[4].split(",")] if len(argv) > 4 else [0.0]
    transfers = argv[5].split(",") if len(argv) > 5 else ["program", "in_place"]
    order = argv[6] if len(argv) > 6 else "interleaved"
    kinds = argv[7].split(",") if len(argv) > 7 else ["one_program", "phased"]
    wait = argv[8] if len(argv) > 8 else "sleep"
    prepare = argv[9] if len(argv) > 9 else "after"
    if prepare not in ("after", "before"):
        raise ValueError(f"PREPARE must be after or before, got {prepare!r}.")
    if wait not in ("sleep", "spin"):
        raise ValueError(f"WAIT must be sleep or spin, got {wait!r}.")
    if not set(kinds) <= set(_KINDS):
        raise ValueError(f"KINDS must be among {sorted(_KINDS)}, got {kinds}.")
    variants = _order([(kind, transfer, period) for period in periods for transfer in transfers
                       for kind in kinds], order)
    loop = common.ClosedLoop(50, "float32", common.SolverConfig(riccati=riccati).options())
    states = []
    loop.run(ticks, warmup=5, on_tick=lambda tick, rec: states.append(np.asarray(tick.x0_64)))
    out = {"machine": common.machine_info(), "riccati": riccati, "ticks": ticks,
           "periods_s": periods, "order": order, "wait": wait,
           "prepare": prepare, "blocks": []}
    sampler = _GpuSampler()
    for block, (kind, transfer, period) in enumerate(variants):
        phased = kind != "one_program"
        late = phased and prepare == "before" and period > 0  # prepared just before each state
        ctrl = loop.controller(state_transfer=transfer, cls=_KINDS[kind])
        rec = {"variant": kind, "state_transfer": ctrl.state_transfer, "period_s": period,
               "tick_us": [], "prepare_us": [], "iterations": [], "status": []}
        start = time.perf_counter()
        for i, x in enumerate(states):
            if late and i > 0:  # the constructor prepared tick 0
                _wait_until(start + i * period - _LEAD_S, sleep=wait == "sleep")
                t0 = time.perf_counter()
                ctrl.prepare()
                ctrl.wait_prepared()
                rec["prepare_us"].append((time.perf_counter() - t0) * 1e6)
            elif late:
                rec["prepare_us"].append(0.0)  # dropped with the block's first ticks
            if period:
                _wait_until(start + i * period, sleep=wait == "sleep")
            if late:
                t0 = time.perf_counter()
                res = ctrl.feedback(x)
                t_tick = time.perf_counter() - t0
            elif phased:
                res, t_tick, t_prepare = common.timed_phased(ctrl, x)
                rec["prepare_us"].append(t_prepare * 1e6)
            else:
                t0 = time.perf_counter()
                res = ctrl.step(x)
                t_tick = time.perf_counter() - t0
            rec["tick_us"].append(t_tick * 1e6)
            rec["iterations"].append(int(res.qp_iterations))
            rec["status"].append(int(res.status))
        rec["gpu"] = sampler.summary(start, time.perf_counter())
        skip = 5  # the first ticks of a block (its programs' first calls)
        t = np.asarray(rec["tick_us"][skip:])
        rec["median_us"], rec["min_us"], rec["p90_us"] = (float(np.median(t)), float(t.min()),
                                                          float(np.percentile(t, 90)))
        rec["iterations_mean"] = float(np.mean(rec["iterations"][skip:]))
        if phased:
            rec["prepare_median_us"] = float(np.median(rec["prepare_us"][skip:]))
        print(f"block {block} {rec['variant']:13s} {transfer:9s} {period * 1e3:4.0f} ms median {rec['median_us']:7.0f} min "
              f"{rec['min_us']:7.0f} p90 {rec['p90_us']:7.0f} us, iterations "
              f"{rec['iterations_mean']:.2f}"
              + (f", prepare {rec['prepare_median_us']:.0f} us" if phased else "")
              + (f", SM clock {rec['gpu']['clocks.sm']:.0f} MHz {rec['gpu']['pstate']}"
                 if rec["gpu"] else ""), flush=True)
        out["blocks"].append(rec)
    sampler.close()
    if path:
        with open(path, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main(sys.argv)
