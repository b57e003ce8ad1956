"""Command line: ``nmpc-bench SUBCOMMAND [options]`` or ``python -m benchmarks SUBCOMMAND``.

The device is chosen before JAX starts (``--device cpu|gpu`` sets ``jax_platforms``); float64
is enabled for every run (float32 runs cast the problem data).  Each subcommand prints a table
and, with ``--json FILE``, writes every figure with the machine description.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

_PLATFORMS = {"cpu": "cpu", "gpu": "cuda"}


def _solver_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("solver options (defaults: nmpc_jax's RTIOptions)")
    g.add_argument("--newton-iterations", type=int, default=None)
    g.add_argument("--qp-max-iterations", type=int, default=None)
    g.add_argument("--qp-tolerance", type=float, default=None)
    g.add_argument("--unroll", type=int, default=None)
    g.add_argument("--riccati", default=None,
                   choices=("auto", "sequential", "parallel", "pallas", "pallas_parallel"),
                   help="LQ sweeps of the IPM: auto (pallas on a GPU, sequential elsewhere), "
                        "sequential scans, associative (parallel-in-time) scans, one fused "
                        "GPU kernel per sweep (pallas), or pallas with the factorisation as a "
                        "parallel-in-time scan of GPU kernels (pallas_parallel: one robot)")
    g.add_argument("--speculative-iterations", type=int, default=None,
                   help="IPM iterations before the first convergence test (XLA's IPM: no "
                        "predicate copied to the host for them; same results)")
    g.add_argument("--kernel", choices=("auto", "xla", "native"), default=None,
                   help="IPM implementation: auto (native C++ kernel on a CPU, XLA on a GPU), "
                        "xla (XLA operations everywhere) or native (CPU only)")


def _common_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", choices=sorted(_PLATFORMS), default=None,
                   help="JAX platform (default: JAX's default backend)")
    p.add_argument("--json", type=Path, default=None, help="write all figures to this file")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--cpus", type=int, nargs="+", default=None,
                   help="run on these CPU cores only (set before JAX starts; e.g. --cpus 0: "
                        "XLA's CPU runtime then runs the small kernels of one robot inline)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nmpc-bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("latency", help="one robot: RTI prepare/feedback/step and SQP per tick")
    _common_args(p)
    p.add_argument("--N", type=int, nargs="+", default=[25, 50, 100])
    p.add_argument("--dtype", nargs="+", choices=["float32", "float64"],
                   default=["float64", "float32"])
    p.add_argument("--ticks", type=int, default=100, help="measured ticks (after warm-up)")
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--no-sqp", action="store_true")
    p.add_argument("--sqp-max-iterations", type=int, default=50)
    p.add_argument("--warm-repeats", type=int, default=0, metavar="K",
                   help="also repeat each tick's RTI step K times on the same inputs (warm "
                        "caches) and report the closed-loop step against their median")
    p.add_argument("--packed", action="store_true",
                   help="also time each tick's RTI step with its inputs and outputs in one "
                        "buffer each (rti.PackedRTIStep; fewer per-buffer costs on a GPU)")
    p.add_argument("--controller", action="store_true",
                   help="also time controller.Controller's tick (generator + RTI step as one "
                        "program on persistent buffers) and controller.PhasedController's "
                        "feedback (the QP prepared ahead), each fed the loop's states after "
                        "the loop, alone")
    p.add_argument("--state-transfer", choices=["auto", "program", "in_place"], default="auto",
                   help="how the controllers get the measured state into their kept input "
                        "buffer: a one-copy program, written in place by the host "
                        "(nmpc_jax.inplace), or auto (default: in place on an NVIDIA GPU)")
    _solver_args(p)

    p = sub.add_parser("floor", help="device rates, work per robot-step and the batched floor")
    _common_args(p)
    p.add_argument("--N", type=int, default=50)
    p.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    p.add_argument("--batch", type=int, default=16384)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--bandwidth-mib", type=int, default=1024)
    p.add_argument("--no-single-robot", action="store_true",
                   help="skip the single-robot launch floor (kernel counts of rti_step and SQP)")
    p.add_argument("--single-robot-no-sqp", action="store_true",
                   help="single-robot launch floor of the RTI step only")
    _solver_args(p)

    p = sub.add_parser("throughput", help="vmapped RTI steps over growing batches")
    _common_args(p)
    p.add_argument("--N", type=int, default=50)
    p.add_argument("--dtype", nargs="+", choices=["float32", "float64"], default=["float32"])
    p.add_argument("--batch", type=int, nargs="+",
                   default=[1, 16, 256, 4096, 16384, 65536])
    p.add_argument("--min-time", type=float, default=1.0,
                   help="repeat each batch for at least this many seconds")
    p.add_argument("--min-repeats", type=int, default=3)
    p.add_argument("--max-call-seconds", type=float, default=60.0,
                   help="stop before a batch whose predicted call time exceeds this")
    p.add_argument("--warm-ticks", type=int, default=10)
    _solver_args(p)

    p = sub.add_parser("compile", help="jit lower+compile, cold and from the persistent cache")
    _common_args(p)
    p.add_argument("--N", type=int, default=50)
    p.add_argument("--dtype", choices=["float32", "float64"], default="float64")
    p.add_argument("--target", nargs="+", default=["rti_step", "closed_loop"],
                   choices=["rti_step", "prepare", "feedback", "sqp", "closed_loop"])
    p.add_argument("--repeats", type=int, default=2, help="cold/cached process pairs")
    p.add_argument("--closed-loop-ticks", type=int, default=10)
    _solver_args(p)

    p = sub.add_parser("peers", help="CasADi+HPIPM RTI and IPOPT on the same OCPs")
    _common_args(p)
    p.add_argument("--N", type=int, default=50)
    p.add_argument("--ticks", type=int, default=100)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--ipopt-tol", type=float, default=1e-10)
    p.add_argument("--no-ipopt", action="store_true")
    p.add_argument("--hpipm-inf", type=float, default=1e4,
                   help="the plugin's replacement for infinite bounds (its default 1e8 stalls)")
    p.add_argument("--hpipm-mode", choices=["speed_abs", "speed", "balance", "robust"],
                   default=None, help="HPIPM mode (default: the plugin's, robust)")
    _solver_args(p)

    p = sub.add_parser("report", help="markdown tables from result JSON files")
    p.add_argument("files", type=Path, nargs="+")
    p.add_argument("--compare", action="store_true",
                   help="repeat runs of the same benchmark side by side")

    p = sub.add_parser("compile-worker", help=argparse.SUPPRESS)
    p.add_argument("--device", choices=sorted(_PLATFORMS), default=None)
    p.add_argument("--target", required=True)
    p.add_argument("--N", type=int, required=True)
    p.add_argument("--dtype", required=True)
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--closed-loop-ticks", type=int, default=10)
    _solver_args(p)
    return parser


def _configure_jax(device: str | None) -> None:
    import jax

    if device is not None:
        jax.config.update("jax_platforms", _PLATFORMS[device])
    jax.config.update("jax_enable_x64", True)


def _pin(cpus: list[int]) -> None:
    if not hasattr(os, "sched_setaffinity"):
        raise SystemExit("--cpus needs os.sched_setaffinity (Linux)")
    available = os.sched_getaffinity(0)
    if not set(cpus) <= available:
        raise SystemExit(f"--cpus {cpus}: this process may run on {sorted(available)} only")
    os.sched_setaffinity(0, set(cpus))


def _solver_config(args):
    from benchmarks.common import SolverConfig

    base = SolverConfig()
    return SolverConfig(
        newton_iterations=base.newton_iterations if args.newton_iterations is None
        else args.newton_iterations,
        qp_max_iterations=base.qp_max_iterations if args.qp_max_iterations is None
        else args.qp_max_iterations,
        qp_tolerance=base.qp_tolerance if args.qp_tolerance is None else args.qp_tolerance,
        unroll=base.unroll if args.unroll is None else args.unroll,
        riccati=base.riccati if args.riccati is None else args.riccati,
        kernel=base.kernel if args.kernel is None else args.kernel,
        speculative_iterations=base.speculative_iterations
        if args.speculative_iterations is None else args.speculative_iterations,
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "report":
        from benchmarks import report

        print(report.markdown([json.loads(f.read_text()) for f in args.files], args.compare))
        return 0
    if getattr(args, "cpus", None):
        _pin(args.cpus)
    _configure_jax(args.device)
    solver = _solver_config(args)
    if args.command == "compile-worker":
        from benchmarks import compile_time

        print(json.dumps(compile_time.worker(args.target, args.N, args.dtype, args.cache_dir,
                                             args.closed_loop_ticks, solver)))
        return 0

    from benchmarks import common

    progress = not args.quiet
    machine = common.machine_info()
    if args.command == "latency":
        from benchmarks import latency as mod

        report = mod.run(mod.LatencyConfig(
            horizons=tuple(args.N), dtypes=tuple(args.dtype), ticks=args.ticks,
            warmup=args.warmup, sqp=not args.no_sqp, sqp_max_iterations=args.sqp_max_iterations,
            warm_repeats=args.warm_repeats, packed=args.packed, controller=args.controller,
            state_transfer=args.state_transfer, solver=solver), progress)
    elif args.command == "throughput":
        from benchmarks import throughput as mod

        report = mod.run(mod.ThroughputConfig(
            N=args.N, dtypes=tuple(args.dtype), batches=tuple(args.batch),
            warm_ticks=args.warm_ticks, min_repeats=args.min_repeats, min_time_s=args.min_time,
            max_call_s=args.max_call_seconds, solver=solver), progress)
    elif args.command == "floor":
        from benchmarks import floor as mod

        report = mod.run(mod.FloorConfig(
            N=args.N, dtype=args.dtype, batch=args.batch, repeats=args.repeats,
            bandwidth_mib=args.bandwidth_mib, single_robot=not args.no_single_robot,
            single_robot_sqp=not args.single_robot_no_sqp,
            solver=solver), progress)
    elif args.command == "compile":
        from benchmarks import compile_time as mod

        report = mod.run(mod.CompileConfig(
            N=args.N, dtype=args.dtype, targets=tuple(args.target), repeats=args.repeats,
            closed_loop_ticks=args.closed_loop_ticks, solver=solver), progress, args.device)
    else:
        from benchmarks import peers as mod

        hpipm_options = (("mode", args.hpipm_mode),) if args.hpipm_mode else ()
        report = mod.run(mod.PeersConfig(
            N=args.N, ticks=args.ticks, warmup=args.warmup, ipopt_tol=args.ipopt_tol,
            hpipm_inf=args.hpipm_inf, hpipm_options=hpipm_options, run_ipopt=not args.no_ipopt,
            solver=solver), progress)
    machine["load_average_end"] = list(os.getloadavg())
    report = {"schema": common.SCHEMA, "command": ["nmpc-bench", *(argv or sys.argv[1:])],
              "machine": machine, **report}
    mod.print_report(report)
    print(f"\nmachine: {machine['cpu_model']}; device {machine['device']['kind']} "
          f"({machine['backend']}); jax {machine['jax']}; load average "
          f"{machine['load_average'][0]:.2f} -> {machine['load_average_end'][0]:.2f}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0
