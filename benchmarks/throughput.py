"""``throughput``: ``jax.jit(jax.vmap(rti.rti_step))`` over B robots, B growing until memory
(or the time budget) ends.

Every robot starts from the same warm closed-loop tick (``warm_ticks`` into the scenario: a
shifted plan and QP iterate), its state estimate perturbed by a little noise so that the robots'
QPs differ; the model and weights are shared (``in_axes=None``), stage data, RTI state and x0 are
per robot.  A batched while loop runs until its slowest robot has converged, so the QP
iteration count that matters is the batch maximum (reported).

Before running a batch its compiled program's memory analysis (arguments + outputs + temporaries)
is compared with the memory available (host MemAvailable on CPU, the device's limit on GPU); a
batch that would not fit is recorded as ``skipped_memory`` instead of being run (on CPU, XLA
would not raise but the kernel would kill the process).  An XLA RESOURCE_EXHAUSTED error is
caught and recorded as ``resource_exhausted``.  Either ends the sweep.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from benchmarks.progress import Progress
from nmpc_jax import rti
from nmpc_jax.types import OCPData, Status

BATCHES = (1, 16, 256, 4096, 16384, 65536)


@dataclasses.dataclass(frozen=True)
class ThroughputConfig:
    N: int = 50
    dtypes: tuple[str, ...] = ("float32",)
    batches: tuple[int, ...] = BATCHES
    warm_ticks: int = 10
    min_repeats: int = 3
    max_repeats: int = 20
    min_time_s: float = 1.0
    max_call_s: float = 60.0
    memory_fraction: float = 0.8
    noise: float = 1e-3
    seed: int = 0
    solver: common.SolverConfig = common.SolverConfig()


def _is_resource_exhausted(err: BaseException) -> bool:
    return isinstance(err, MemoryError) or "RESOURCE_EXHAUSTED" in str(err) or (
        "Out of memory" in str(err))


def _memory_limit() -> tuple[int | None, str]:
    stats = jax.devices()[0].memory_stats()
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"]), "device bytes_limit"
    return common.available_host_memory(), "host MemAvailable"


def _batch_inputs(tick: common.Tick, B: int, noise: float, seed: int):
    stage = jax.tree.map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), tick.ocp.stage)
    state = jax.tree.map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), tick.state)
    key = jax.random.PRNGKey(seed)
    scale = jnp.asarray([noise] * 6 + [noise] * 6, tick.x0.dtype)
    x0 = tick.x0 + scale * jax.random.normal(key, (B, 12), tick.x0.dtype)
    ocp = OCPData(model=tick.ocp.model, weights=tick.ocp.weights, stage=stage)
    return ocp, state, x0


@functools.lru_cache(maxsize=None)
def batched_step(options: rti.RTIOptions):
    """jit(vmap(rti_step)): model and weights shared, stage data, RTI state and x0 batched.
    One jitted function per options, so that repeated sweeps reuse its compilations."""
    return jax.jit(jax.vmap(functools.partial(rti.rti_step, options=options),
                            in_axes=(OCPData(None, None, 0), 0, 0)))


def run_dtype(dtype: str, config: ThroughputConfig, progress: bool = True) -> dict:
    options = config.solver.options()
    loop = common.ClosedLoop(config.N, dtype, options)
    last = {}

    def keep(tick, record):
        last["tick"] = tick

    loop.run(1, warmup=config.warm_ticks, on_tick=keep)
    tick = last["tick"]
    batched = batched_step(options)
    limit, limit_source = _memory_limit()
    rows = []
    previous = None
    bar = Progress(len(config.batches), f"throughput N={config.N} {dtype}", enabled=progress)
    for B in config.batches:
        row = {"batch": B}
        rows.append(row)
        # The time guard extrapolates linearly from the last batch, which holds on a CPU; a GPU's
        # call time grows far slower than B until the device is full (its memory check guards).
        linear = jax.default_backend() == "cpu"
        if linear and previous is not None and (
                previous["median_s"] * B / previous["batch"] > config.max_call_s):
            row.update(status="skipped_time",
                       reason=f"predicted {previous['median_s'] * B / previous['batch']:.0f} s "
                              f"per call > max_call_s = {config.max_call_s:g}")
            break
        try:
            args = _batch_inputs(tick, B, config.noise, config.seed)
            t0 = time.perf_counter()
            compiled = batched.lower(*args).compile()
            row["compile_s"] = time.perf_counter() - t0
            analysis = compiled.memory_analysis()
            estimate = None
            if analysis is not None:
                estimate = int(analysis.argument_size_in_bytes + analysis.output_size_in_bytes
                               + analysis.temp_size_in_bytes)
            row["memory_estimate_bytes"] = estimate
            if estimate is not None and limit is not None and (
                    estimate > config.memory_fraction * limit):
                row.update(status="skipped_memory",
                           reason=f"compiled program needs {estimate / 2**30:.1f} GiB > "
                                  f"{config.memory_fraction:g} x {limit_source} "
                                  f"{limit / 2**30:.1f} GiB")
                break
            (_, result), t_first = common.timed(compiled, *args)
            times = []
            while len(times) < config.max_repeats and (
                    len(times) < config.min_repeats or sum(times) < config.min_time_s):
                (_, result), t = common.timed(compiled, *args)
                times.append(t)
        except Exception as err:  # noqa: BLE001 - only resource exhaustion is expected
            if not _is_resource_exhausted(err):
                raise
            row.update(status="resource_exhausted", reason=str(err).splitlines()[0][:300])
            break
        median = float(np.median(times))
        iterations = np.asarray(result.stats.iterations)
        status = np.asarray(result.status)
        row.update(
            status="ok", first_call_s=t_first, repeats=len(times),
            call_s=common.summarize(times), median_s=median,
            steps_per_s=B / median, us_per_robot_step=median / B * 1e6,
            qp_iterations_max=int(iterations.max()), qp_iterations_mean=float(iterations.mean()),
            success_fraction=float(np.mean(status == Status.SUCCESS)),
            memory=common.peak_memory(),
        )
        previous = row
        bar.update(note=f"B={B} {row['steps_per_s']:.0f} steps/s")
    bar.close()
    return {"N": config.N, "dtype": dtype, "memory_limit_bytes": limit,
            "memory_limit_source": limit_source, "batches": rows}


def run(config: ThroughputConfig, progress: bool = True) -> dict:
    return common.report("throughput", config, config.solver.options(),
                         [run_dtype(dtype, config, progress) for dtype in config.dtypes])


def print_report(report: dict) -> None:
    rows = []
    for res in report["results"]:
        for b in res["batches"]:
            mem = b.get("memory", {})
            peak = mem.get("device_peak_bytes") or mem.get("host_peak_rss_bytes")
            rows.append([
                res["N"], res["dtype"], b["batch"], b.get("status"), b.get("steps_per_s"),
                b.get("us_per_robot_step"), b.get("median_s"), b.get("qp_iterations_max"),
                b.get("compile_s"),
                None if peak is None else peak / 2**20,
                None if b.get("memory_estimate_bytes") is None
                else b["memory_estimate_bytes"] / 2**20,
            ])
    common.print_table(
        "throughput, vmapped RTI step",
        ["N", "dtype", "batch", "status", "steps/s", "us/robot-step", "call s", "QP it max",
         "compile s", "peak MiB", "program MiB"],
        rows,
    )
    for res in report["results"]:
        for b in res["batches"]:
            if b.get("reason"):
                print(f"  {res['dtype']} B={b['batch']}: {b['status']}: {b['reason']}")
