"""``latency``: one robot, per-tick RTI (prepare, feedback, fused step) and converged SQP over a
closed-loop run, after a warm-up (which also compiles).

``warm_repeats`` K > 0 also repeats each tick's RTI step K times on the same inputs right after
its closed-loop call (``rti_step_warm_us``: the median of the repeats, per tick). The closed-loop
call is the one a controller makes, after the plant, the generator and the SQP have run; the
repeats find the tick's data and the solver's work arrays in cache. Their ratio, measured in one
run, is the cost of the cold start.

``packed`` also runs each tick's RTI step as ``rti.PackedRTIStep`` (one input buffer, one output
buffer; ``rti_step_packed_us``), on a buffer packed from the tick's inputs by a jitted
``pack`` call right before (``pack_us``, timed apart: a controller fuses it with the program
that makes the inputs).  Its status and QP iterations are checked against the tick's own step
(``packed_mismatches``: ticks where they differ).

``controller`` also feeds the loop's states (warm-up included), after the loop, to a
``controller.Controller``: the reference generator and the RTI step as one program on persistent
(donated) buffers, the call a deployed controller makes (``controller_tick_us``: from the state
on the host, generator and the read-back of its output to the host included;
``controller_ready_us``: until the output is on the device, before the read-back).  Its status
and QP iterations are checked against the loop's (``controller_mismatches``).  Then the same
states to a ``controller.PhasedController``: the RTI's feedback phase alone, from the state on
the host to the force on the host (``phased_feedback_us``: the RTI latency of paper section VII,
the QP prepared beforehand), and the preparation of the next tick, dispatched after it and
waited for (``phased_prepare_us``).  Each controller runs alone, as on a robot, where no other
program runs between its ticks.  Run in lockstep with the loop (before session 24), each tick
followed the loop's own programs: an H100's tick then took 2.5 ms, against 0.93-0.96 ms for the
same controller fed recorded states alone (``benchmarks.experiments.phased_latency``, the same
machine; benchmarks/README, session 24).  ``state_transfer`` is the controllers' (the one used is
recorded per row).  The phased controller's references start from the plan's predicted state,
so its QP iterations are its own (``phased_qp_iterations``), not checked against the loop's."""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from benchmarks import common
from benchmarks.progress import Progress
from nmpc_jax import rti


@dataclasses.dataclass(frozen=True)
class LatencyConfig:
    horizons: tuple[int, ...] = (25, 50, 100)
    dtypes: tuple[str, ...] = ("float64", "float32")
    ticks: int = 100
    warmup: int = 10
    sqp: bool = True
    sqp_max_iterations: int = 50
    warm_repeats: int = 0
    packed: bool = False
    controller: bool = False
    state_transfer: str = "auto"
    solver: common.SolverConfig = common.SolverConfig()

    def __post_init__(self):
        if self.ticks < 1 or self.warmup < 0 or self.warm_repeats < 0:
            raise ValueError(f"need ticks >= 1, warmup >= 0 and warm_repeats >= 0, got "
                             f"{self.ticks}, {self.warmup}, {self.warm_repeats}")


def run_one(N: int, dtype: str, config: LatencyConfig, progress: bool = True) -> dict:
    options = config.solver.options()
    loop = common.ClosedLoop(N, dtype, options)
    packed = {}
    states = []  # each tick's state on the host (a robot's state estimate), warm-up included

    def on_tick(tick: common.Tick, record: dict) -> None:
        if config.controller:
            states.append(np.asarray(tick.x0_64))
        if config.packed:
            if not packed:
                packed["step"] = rti.PackedRTIStep(tick.ocp, tick.state, tick.x0, options)
                packed["pack"] = jax.jit(packed["step"].pack)
            flat, record["pack_s"] = common.timed(packed["pack"], tick.ocp, tick.state, tick.x0)
            out, record["rti_step_packed_s"] = common.timed(packed["step"].step, flat)
            result = packed["step"].unpack(out)[1]
            record["packed_mismatch"] = int(
                int(result.status) != record["status"]
                or int(result.stats.iterations) != record["qp_iterations"])
        if config.warm_repeats:
            record["rti_step_warm_s"] = float(np.median([
                common.timed(loop.rti_step, tick.ocp, tick.state, tick.x0, options=options)[1]
                for _ in range(config.warm_repeats)]))
        if not config.sqp:
            return
        res, t_sqp = common.timed(loop.sqp, tick.ocp, tick.x0, tick.state.trajectory,
                                  options=options, max_iterations=config.sqp_max_iterations)
        record.update(sqp_s=t_sqp, sqp_iterations=int(res.iterations),
                      sqp_qp_iterations=int(res.qp_iterations), sqp_status=int(res.status))

    passes = 3 if config.controller else 1  # the loop, then the two controllers
    with Progress(passes * (config.warmup + config.ticks), f"latency N={N} {dtype}",
                  enabled=progress) as bar:
        records = loop.run(config.ticks, warmup=config.warmup, on_tick=on_tick, progress=bar)
        if config.controller:
            transfer = _replay_controllers(loop, states, records, config.state_transfer, bar)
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
    if config.warm_repeats:
        out["rti_step_warm_us"] = common.summarize(col("rti_step_warm_s"), 1e6)
        out["rti_step_over_warm"] = common.summarize(
            np.divide(col("rti_step_s"), col("rti_step_warm_s")))
        raw.append("rti_step_warm_s")
    if config.packed:
        out["rti_step_packed_us"] = common.summarize(col("rti_step_packed_s"), 1e6)
        out["pack_us"] = common.summarize(col("pack_s"), 1e6)
        out["packed_mismatches"] = int(np.sum(col("packed_mismatch")))
        raw += ["rti_step_packed_s", "pack_s"]
    if config.controller:
        out["state_transfer"] = transfer
        out["controller_tick_us"] = common.summarize(col("controller_tick_s"), 1e6)
        out["controller_ready_us"] = common.summarize(col("controller_ready_s"), 1e6)
        out["controller_mismatches"] = int(np.sum(col("controller_mismatch")))
        out["phased_feedback_us"] = common.summarize(col("phased_feedback_s"), 1e6)
        out["phased_prepare_us"] = common.summarize(col("phased_prepare_s"), 1e6)
        out["phased_qp_iterations"] = common.summarize(col("phased_qp_iterations"))
        out["phased_status"] = common.status_counts(col("phased_status"))
        raw += ["controller_tick_s", "controller_ready_s", "phased_feedback_s",
                "phased_prepare_s", "phased_qp_iterations", "phased_status"]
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


def _replay_controllers(loop: common.ClosedLoop, states: list, records: list[dict],
                        state_transfer: str, bar) -> str:
    """The loop's states fed to a ``Controller``, then to a ``PhasedController``, each alone
    (module docstring); their figures go into the records of the ticks after the warm-up.
    Returns the state transfer the controllers used."""
    warmup = len(states) - len(records)
    ctrl = loop.controller(state_transfer=state_transfer)
    for t, x in enumerate(states):
        t0 = time.perf_counter()
        ctrl.dispatch(x)
        ctrl.ready()
        t1 = time.perf_counter()
        out = ctrl.result()
        t2 = time.perf_counter()
        if t >= warmup:
            record = records[t - warmup]
            record.update(controller_tick_s=t2 - t0, controller_ready_s=t1 - t0,
                          controller_mismatch=int(
                              int(out.status) != record["status"]
                              or int(out.qp_iterations) != record["qp_iterations"]))
        bar.update()
    phased = loop.controller(phased=True, state_transfer=state_transfer)
    for t, x in enumerate(states):
        out, t_feedback, t_prepare = common.timed_phased(phased, x)
        if t >= warmup:
            records[t - warmup].update(phased_feedback_s=t_feedback, phased_prepare_s=t_prepare,
                                       phased_qp_iterations=int(out.qp_iterations),
                                       phased_status=int(out.status))
        bar.update()
    return ctrl.state_transfer


def run(config: LatencyConfig, progress: bool = True) -> dict:
    results = [run_one(N, dtype, config, progress)
               for dtype in config.dtypes for N in config.horizons]
    return common.report("latency", config, config.solver.options(), results)


def print_report(report: dict) -> None:
    rows, warm, packed, phased = [], [], [], []
    for r in report["results"]:
        sqp = r.get("sqp_us", {})
        rows.append([
            r["N"], r["dtype"], r["prepare_us"]["median"], r["feedback_us"]["median"],
            r["rti_step_us"]["median"], r["rti_step_us"]["min"], r["rti_step_us"]["max"],
            r["qp_iterations"]["median"], r["qp_iterations"]["max"],
            sqp.get("median"), r.get("sqp_iterations", {}).get("median"),
            ",".join(f"{k}:{v}" for k, v in r["rti_status"].items()),
        ])
        if "rti_step_packed_us" in r or "controller_tick_us" in r:
            p, c = r.get("rti_step_packed_us", {}), r.get("controller_tick_us", {})
            packed.append([r["N"], r["dtype"], r["rti_step_us"]["median"], p.get("median"),
                           r.get("pack_us", {}).get("median"), r.get("packed_mismatches"),
                           c.get("median"), c.get("min"),
                           r.get("controller_ready_us", {}).get("median"),
                           r.get("controller_mismatches")])
        if "phased_feedback_us" in r:
            f = r["phased_feedback_us"]
            phased.append([r["N"], r["dtype"], f["median"], f["min"], f["p90"],
                           r["phased_prepare_us"]["median"],
                           r["phased_qp_iterations"]["mean"],
                           ",".join(f"{k}:{v}" for k, v in r["phased_status"].items())])
        if "rti_step_warm_us" in r:
            warm.append([r["N"], r["dtype"], r["rti_step_us"]["median"],
                         r["rti_step_warm_us"]["median"], r["rti_step_over_warm"]["median"]])
    common.print_table(
        "latency, one robot (us; median over the ticks unless noted)",
        ["N", "dtype", "prepare", "feedback", "rti_step", "step min", "step max", "QP it",
         "QP it max", "SQP", "SQP it", "RTI status"],
        rows,
    )
    if packed:
        common.print_table(
            "RTI step with packed buffers, and the controller's tick (generator + RTI step, "
            "one program on persistent buffers; us, medians over the ticks)",
            ["N", "dtype", "rti_step", "packed step", "pack (apart)", "mismatches",
             "controller tick", "tick min", "ready on device", "mismatches"], packed)
    if phased:
        common.print_table(
            "the RTI's two phases as two programs (controller.PhasedController; us, medians "
            "over the ticks): feedback = state on the host to force on the host",
            ["N", "dtype", "feedback", "min", "p90", "prepare (ahead)", "QP it (mean)",
             "status"], phased)
    if warm:
        common.print_table(
            "closed-loop RTI step against its warm repeats (us; medians over the ticks)",
            ["N", "dtype", "rti_step", "warm repeats", "ratio (median per tick)"], warm)
