"""``peers``: the same OCPs, in the same process, solved by nmpc_jax and by the CasADi peers.

At every tick of the closed loop (driven by nmpc_jax's RTI, float64) four solvers get the same
problem data and the same starting point, each timed with ``perf_counter`` around its own calls:

  nmpc_jax RTI      rti.prepare + rti.feedback, and the fused rti.rti_step (jit)
  CasADi+HPIPM RTI  ``casadi_rti.HpipmRTI``: prepare (parameter packing, linearisation and QP
                    assembly by CasADi functions built once) + feedback (CasADi's hpipm plugin)
                    at nmpc_jax's linearisation point (the shifted plan)
  nmpc_jax SQP      rti.solve_sqp (jit), from the shifted plan
  IPOPT             ``casadi_nlp.IpoptSolver`` (exact Hessian), from the shifted plan

Not timed: the copy of the tick's OCPData from JAX to numpy for CasADi (reported on its own as
``host_copy_us``).  Agreement is measured on the way: the HPIPM step against nmpc_jax's RTI step
(the same QP, so equal up to the two QP tolerances) and IPOPT against the SQP (the same NLP).
Ratios are peer / nmpc_jax medians of this run.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from benchmarks import common
from benchmarks.progress import Progress


@dataclasses.dataclass(frozen=True)
class PeersConfig:
    N: int = 50
    ticks: int = 100
    warmup: int = 10
    sqp_max_iterations: int = 50
    ipopt_tol: float = 1e-10
    ipopt_max_iter: int = 500
    hpipm_inf: float = 1e4
    hpipm_options: tuple[tuple[str, object], ...] = ()
    run_ipopt: bool = True
    solver: common.SolverConfig = common.SolverConfig()


def _rel(a, ref) -> float:
    a, ref = np.asarray(a, float), np.asarray(ref, float)
    return float(np.max(np.abs(a - ref)) / max(float(np.max(np.abs(ref))), 1.0))


def run(config: PeersConfig, progress: bool = True) -> dict:
    from nmpc_jax.peers import casadi_nlp, casadi_rti

    options = config.solver.options()
    loop = common.ClosedLoop(config.N, "float64", options)
    hpipm = casadi_rti.HpipmRTI(config.N, inf=config.hpipm_inf,
                                hpipm=dict(config.hpipm_options) or None)
    ipopt = (casadi_nlp.IpoptSolver(config.N, tol=config.ipopt_tol,
                                    max_iter=config.ipopt_max_iter)
             if config.run_ipopt else None)

    def on_tick(tick: common.Tick, record: dict) -> None:
        sqp, t_sqp = common.timed(loop.sqp, tick.ocp, tick.x0, tick.state.trajectory,
                                  options=options, max_iterations=config.sqp_max_iterations)
        t0 = time.perf_counter()
        d = casadi_nlp.numeric_ocp(tick.ocp64)
        xs_lin = np.asarray(tick.state.trajectory.xs)
        us_lin = np.asarray(tick.state.trajectory.us)
        x0 = np.asarray(tick.x0_64)
        t1 = time.perf_counter()
        prepared = hpipm.prepare(d, xs_lin, us_lin)
        t2 = time.perf_counter()
        step = hpipm.feedback(prepared, x0)
        t3 = time.perf_counter()
        ours = tick.result.trajectory
        record.update(
            sqp_s=t_sqp, sqp_iterations=int(sqp.iterations), sqp_status=int(sqp.status),
            host_copy_s=t1 - t0, hpipm_prepare_s=t2 - t1, hpipm_feedback_s=t3 - t2,
            hpipm_total_s=t3 - t1, hpipm_solver_s=step.hpipm_time,
            hpipm_iterations=step.iterations, hpipm_status=step.status,
            hpipm_vs_rti_xs=_rel(step.xs, ours.xs), hpipm_vs_rti_us=_rel(step.us, ours.us),
        )
        if ipopt is not None:
            guess_xs = xs_lin.copy()
            guess_xs[0] = x0
            xs, us, info = ipopt.solve(d, x0, guess_xs, us_lin)
            record.update(
                ipopt_s=info["pack_time"] + info["solve_time"],
                ipopt_iterations=info["iterations"], ipopt_success=info["success"],
                ipopt_vs_sqp_xs=_rel(xs, sqp.trajectory.xs),
                ipopt_vs_sqp_us=_rel(us, sqp.trajectory.us),
            )

    with Progress(config.warmup + config.ticks, f"peers N={config.N}",
                  enabled=progress) as bar:
        records = loop.run(config.ticks, warmup=config.warmup, on_tick=on_tick, progress=bar)
    col = lambda key: [r[key] for r in records]  # noqa: E731
    us = lambda key: common.summarize(col(key), 1e6)  # noqa: E731
    solvers = {
        "nmpc_jax_rti_step": {"time_us": us("rti_step_s"),
                              "qp_iterations": common.summarize(col("qp_iterations"))},
        "nmpc_jax_prepare_plus_feedback": {
            "time_us": common.summarize(np.add(col("prepare_s"), col("feedback_s")), 1e6),
            "prepare_us": us("prepare_s"), "feedback_us": us("feedback_s")},
        "casadi_hpipm_rti": {
            "time_us": us("hpipm_total_s"), "prepare_us": us("hpipm_prepare_s"),
            "feedback_us": us("hpipm_feedback_s"), "hpipm_internal_us": us("hpipm_solver_s"),
            "qp_iterations": common.summarize(col("hpipm_iterations")),
            "status": {str(k): int(v) for k, v in
                       zip(*np.unique(col("hpipm_status"), return_counts=True))},
            "build_s": hpipm.build_time},
        "nmpc_jax_sqp": {"time_us": us("sqp_s"),
                         "iterations": common.summarize(col("sqp_iterations")),
                         "status": common.status_counts(col("sqp_status"))},
    }
    agreement = {
        "hpipm_vs_rti_xs": common.summarize(col("hpipm_vs_rti_xs")),
        "hpipm_vs_rti_us": common.summarize(col("hpipm_vs_rti_us")),
    }
    ratios = {
        "casadi_hpipm_rti / nmpc_jax_rti_step":
            solvers["casadi_hpipm_rti"]["time_us"]["median"]
            / solvers["nmpc_jax_rti_step"]["time_us"]["median"],
        "casadi_hpipm_rti / nmpc_jax_prepare_plus_feedback":
            solvers["casadi_hpipm_rti"]["time_us"]["median"]
            / solvers["nmpc_jax_prepare_plus_feedback"]["time_us"]["median"],
    }
    if ipopt is not None:
        solvers["ipopt"] = {"time_us": us("ipopt_s"),
                            "iterations": common.summarize(col("ipopt_iterations")),
                            "success": int(np.sum(col("ipopt_success"))),
                            "build_s": ipopt.build_time}
        agreement["ipopt_vs_sqp_xs"] = common.summarize(col("ipopt_vs_sqp_xs"))
        agreement["ipopt_vs_sqp_us"] = common.summarize(col("ipopt_vs_sqp_us"))
        ratios["ipopt / nmpc_jax_sqp"] = (solvers["ipopt"]["time_us"]["median"]
                                          / solvers["nmpc_jax_sqp"]["time_us"]["median"])
    raw = ["prepare_s", "feedback_s", "rti_step_s", "qp_iterations", "sqp_s", "sqp_iterations",
           "hpipm_prepare_s", "hpipm_feedback_s", "hpipm_solver_s", "hpipm_iterations"]
    if ipopt is not None:
        raw += ["ipopt_s", "ipopt_iterations"]
    return common.report(
        "peers", config, options,
        [{"N": config.N, "ticks": len(records), "solvers": solvers, "agreement": agreement,
          "ratios": ratios, "host_copy_us": us("host_copy_s"),
          "load_1min": common.summarize(col("load_1min")),
          "per_tick": {key: col(key) for key in raw}}],
        dtype="float64",
    )


def print_report(report: dict) -> None:
    for res in report["results"]:
        s = res["solvers"]
        base = {"rti": s["nmpc_jax_rti_step"]["time_us"]["median"],
                "sqp": s["nmpc_jax_sqp"]["time_us"]["median"]}
        rows = []
        for name, kind in (("nmpc_jax_rti_step", "rti"), ("nmpc_jax_prepare_plus_feedback", "rti"),
                           ("casadi_hpipm_rti", "rti"), ("nmpc_jax_sqp", "sqp"),
                           ("ipopt", "sqp")):
            if name not in s:
                continue
            t = s[name]["time_us"]
            its = s[name].get("qp_iterations", s[name].get("iterations", {}))
            rows.append([name, t["median"], t["min"], t["max"], its.get("median"),
                         t["median"] / base[kind]])
        common.print_table(
            f"peers, N={res['N']}, float64, {res['ticks']} ticks (us; ratio = median / "
            "nmpc_jax's median of the same kind, this run)",
            ["solver", "median", "min", "max", "iterations", "ratio"], rows)
        a = res["agreement"]
        print("  agreement (max |diff| / max(|ref|, 1), max over ticks): "
              + ", ".join(f"{k} {v['max']:.1e}" for k, v in a.items()))
