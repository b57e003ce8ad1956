"""``latency``: one robot, per-tick RTI (prepare, feedback, fused step) and converged SQP over a
closed-loop run, after a warm-up (which also compiles)."""

from __future__ import annotations

import dataclasses

import numpy as np

from benchmarks import common
from benchmarks.progress import Progress


@dataclasses.dataclass(frozen=True)
class LatencyConfig:
    horizons: tuple[int, ...] = (25, 50, 100)
    dtypes: tuple[str, ...] = ("float64", "float32")
    ticks: int = 100
    warmup: int = 10
    sqp: bool = True
    sqp_max_iterations: int = 50
    solver: common.SolverConfig = common.SolverConfig()


def run_one(N: int, dtype: str, config: LatencyConfig, progress: bool = True) -> dict:
    options = config.solver.options()
    loop = common.ClosedLoop(N, dtype, options)

    def on_tick(tick: common.Tick, record: dict) -> None:
        if not config.sqp:
            return
        res, t_sqp = common.timed(loop.sqp, tick.ocp, tick.x0, tick.state.trajectory,
                                  options=options, max_iterations=config.sqp_max_iterations)
        record.update(sqp_s=t_sqp, sqp_iterations=int(res.iterations),
                      sqp_qp_iterations=int(res.qp_iterations), sqp_status=int(res.status))

    with Progress(config.warmup + config.ticks, f"latency N={N} {dtype}",
                  enabled=progress) as bar:
        records = loop.run(config.ticks, warmup=config.warmup, on_tick=on_tick, progress=bar)
    col = lambda key: [r[key] for r in records]  # noqa: E731
    out = {
        "N": N, "dtype": dtype, "ticks": len(records), "warmup": config.warmup,
        "prepare_us": common.summarize(col("prepare_s"), 1e6),
        "feedback_us": common.summarize(col("feedback_s"), 1e6),
        "prepare_plus_feedback_us": common.summarize(
            np.add(col("prepare_s"), col("feedback_s")), 1e6),
        "rti_step_us": common.summarize(col("rti_step_s"), 1e6),
        "qp_iterations": common.summarize(col("qp_iterations")),
        "rti_status": common.status_counts(col("status")),
        "mean_vx": float(np.mean(col("vx"))),
        "load_1min": common.summarize(col("load_1min")),
    }
    raw = ["prepare_s", "feedback_s", "rti_step_s", "qp_iterations", "status"]
    if config.sqp:
        raw += ["sqp_s", "sqp_iterations", "sqp_qp_iterations"]
    out["per_tick"] = {key: col(key) for key in raw}
    if config.sqp:
        out.update(
            sqp_us=common.summarize(col("sqp_s"), 1e6),
            sqp_iterations=common.summarize(col("sqp_iterations")),
            sqp_qp_iterations=common.summarize(col("sqp_qp_iterations")),
            sqp_status=common.status_counts(col("sqp_status")),
        )
    return out


def run(config: LatencyConfig, progress: bool = True) -> dict:
    results = [run_one(N, dtype, config, progress)
               for dtype in config.dtypes for N in config.horizons]
    return common.report("latency", config, config.solver.options(), results)


def print_report(report: dict) -> None:
    rows = []
    for r in report["results"]:
        sqp = r.get("sqp_us", {})
        rows.append([
            r["N"], r["dtype"], r["prepare_us"]["median"], r["feedback_us"]["median"],
            r["rti_step_us"]["median"], r["rti_step_us"]["min"], r["rti_step_us"]["max"],
            r["qp_iterations"]["median"], r["qp_iterations"]["max"],
            sqp.get("median"), r.get("sqp_iterations", {}).get("median"),
            ",".join(f"{k}:{v}" for k, v in r["rti_status"].items()),
        ])
    common.print_table(
        "latency, one robot (us; median over the ticks unless noted)",
        ["N", "dtype", "prepare", "feedback", "rti_step", "step min", "step max", "QP it",
         "QP it max", "SQP", "SQP it", "RTI status"],
        rows,
    )
