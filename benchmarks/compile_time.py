"""``compile``: jit lower + compile time of the RTI step and of a closed-loop program, cold and
from the persistent compilation cache.

Each measurement runs in a fresh Python process (``python -m benchmarks compile-worker``) so
that no in-memory cache helps.  A repeat is a pair of processes sharing a new empty
``jax_compilation_cache_dir``: the first compiles cold and writes the cache, the second finds
it (``jax_persistent_cache_min_compile_time_secs`` = 0, so every program is cached).  Timed
inside the worker, after its inputs are built:

  lower_s:    jax.jit(f).lower(*args)   (tracing and lowering to StableHLO)
  compile_s:  lowered.compile()         (XLA, or the cache read)
  first_run_s: the first call of the compiled program
  cost_analysis: XLA's static count of flops and bytes accessed.  XLA counts a loop body once
               whatever its trip count, so for programs with loops (the IPM, the Riccati scans,
               the closed loop) these are per-iteration floors, not totals; ``prepare``
               (vectorised over the stages) has none.

Targets: ``rti_step`` (jit(rti.rti_step)), ``prepare``, ``feedback``, ``sqp`` (jit(solve_sqp)),
``closed_loop`` (jit(closed_loop.simulate_srbd) with ``closed_loop_ticks`` ticks).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time

from benchmarks import common
from benchmarks.progress import Progress

TARGETS = ("rti_step", "prepare", "feedback", "sqp", "closed_loop")


@dataclasses.dataclass(frozen=True)
class CompileConfig:
    N: int = 50
    dtype: str = "float64"
    targets: tuple[str, ...] = ("rti_step", "closed_loop")
    repeats: int = 2
    closed_loop_ticks: int = 10
    solver: common.SolverConfig = common.SolverConfig()
    timeout_s: float = 1200.0


def _jitted(target: str, loop, config_ticks: int, options):
    """(jitted function, example args) of a target; built inside the worker."""
    import jax

    from nmpc_jax import closed_loop, rti

    tick = loop.initial_tick()
    if target == "rti_step":
        return jax.jit(rti.rti_step, static_argnames="options"), (
            tick.ocp, tick.state, tick.x0), {"options": options}
    if target == "prepare":
        return jax.jit(rti.prepare, static_argnames="options"), (tick.ocp, tick.state), {
            "options": options}
    if target == "feedback":
        prepared = jax.jit(rti.prepare, static_argnames="options")(tick.ocp, tick.state,
                                                                  options=options)
        return jax.jit(rti.feedback, static_argnames="options"), (prepared, tick.x0), {
            "options": options}
    if target == "sqp":
        return jax.jit(rti.solve_sqp, static_argnames=("options", "max_iterations")), (
            tick.ocp, tick.x0, tick.state.trajectory), {"options": options,
                                                        "max_iterations": 50}
    if target == "closed_loop":
        fn = jax.jit(closed_loop.simulate_srbd,
                     static_argnames=("horizon", "ticks", "options", "keep_plans",
                                      "plant_newton_iterations"))
        args = (loop.to_solver(loop.x_init), loop.to_solver(loop.feet_init),
                loop.to_solver(loop.command), loop.to_solver(loop.gait_init),
                loop.to_solver(loop.ground), loop.to_solver(loop.model),
                loop.to_solver(loop.weights), loop.to_solver(loop.params))
        return fn, args, {"horizon": loop.N, "ticks": config_ticks, "options": options}
    raise ValueError(f"target must be one of {TARGETS}, got {target!r}")


def worker(target: str, N: int, dtype: str, cache_dir: str | None, closed_loop_ticks: int,
           solver: common.SolverConfig) -> dict:
    """One measurement in this (fresh) process; jax must not have compiled anything yet."""
    import jax

    if cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    options = solver.options()
    loop = common.ClosedLoop(N, dtype, options)
    fn, args, kwargs = _jitted(target, loop, closed_loop_ticks, options)
    jax.block_until_ready(args)
    entries_before = len(os.listdir(cache_dir)) if cache_dir else None
    t0 = time.perf_counter()
    lowered = fn.lower(*args, **kwargs)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    t3 = time.perf_counter()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else (cost or {})
    return {
        "target": target, "N": N, "dtype": dtype, "lower_s": t1 - t0, "compile_s": t2 - t1,
        "lower_plus_compile_s": t2 - t0, "first_run_s": t3 - t2,
        "cache_entries_before": entries_before,
        "cache_entries_after": len(os.listdir(cache_dir)) if cache_dir else None,
        "cost_analysis": {k: float(cost[k]) for k in ("flops", "bytes accessed", "transcendentals")
                          if k in cost},
    }


def _spawn(target: str, config: CompileConfig, cache_dir: str, device: str | None) -> dict:
    cmd = [sys.executable, "-m", "benchmarks", "compile-worker", "--target", target,
           "--N", str(config.N), "--dtype", config.dtype, "--cache-dir", cache_dir,
           "--closed-loop-ticks", str(config.closed_loop_ticks),
           "--newton-iterations", str(config.solver.newton_iterations),
           "--qp-max-iterations", str(config.solver.qp_max_iterations),
           "--unroll", str(config.solver.unroll), "--riccati", config.solver.riccati,
           "--kernel", config.solver.kernel,
           "--speculative-iterations", str(config.solver.speculative_iterations)]
    if config.solver.qp_tolerance is not None:
        cmd += ["--qp-tolerance", repr(config.solver.qp_tolerance)]
    if device:
        cmd += ["--device", device]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(common.REPO_ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env,
                         timeout=config.timeout_s)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"compile worker failed ({out.returncode}):\n{out.stderr[-3000:]}")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["process_wall_s"] = wall
    return result


def run(config: CompileConfig, progress: bool = True, device: str | None = None) -> dict:
    results = []
    bar = Progress(2 * config.repeats * len(config.targets), "compile", enabled=progress)
    for target in config.targets:
        cold, warm = [], []
        for _ in range(config.repeats):
            with tempfile.TemporaryDirectory(prefix="nmpc-bench-cache-") as cache:
                cold.append(_spawn(target, config, cache, device))
                bar.update(note=f"{target} cold {cold[-1]['lower_plus_compile_s']:.1f}s")
                warm.append(_spawn(target, config, cache, device))
                bar.update(note=f"{target} cached {warm[-1]['lower_plus_compile_s']:.1f}s")
        row = {"target": target, "N": config.N, "dtype": config.dtype,
               "cost_analysis": cold[0]["cost_analysis"], "cold_runs": cold, "cached_runs": warm}
        for name, runs in (("cold", cold), ("cached", warm)):
            for key in ("lower_s", "compile_s", "lower_plus_compile_s", "first_run_s"):
                row[f"{name}_{key}"] = common.summarize([r[key] for r in runs])
        results.append(row)
    bar.close()
    return common.report("compile", config, config.solver.options(), results)


def print_report(report: dict) -> None:
    rows = []
    for r in report["results"]:
        rows.append([
            r["target"], r["N"], r["dtype"], r["cold_lower_s"]["median"],
            r["cold_compile_s"]["median"], r["cold_lower_plus_compile_s"]["median"],
            r["cached_lower_s"]["median"], r["cached_compile_s"]["median"],
            r["cached_lower_plus_compile_s"]["median"], r["cold_lower_plus_compile_s"]["n"],
        ])
    common.print_table(
        "compile time (s, median over fresh processes)",
        ["target", "N", "dtype", "cold lower", "cold compile", "cold total", "cached lower",
         "cached compile", "cached total", "repeats"],
        rows,
    )
