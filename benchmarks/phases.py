"""Where one RTI step's time goes: each phase and each IPM piece timed on its own, one robot.

On one warm tick of the benchmark scenario (``warm_ticks`` into the closed loop, as ``floor``
and ``throughput`` use) this times, each jitted on its own and each call ended by
``block_until_ready``: ``rti.rti_step``, ``rti.prepare`` and ``rti.feedback`` on the same
inputs, and the pieces of one IPM iteration (``qp.ipm``) on that tick's QP at its solution's
multipliers and slacks: the Riccati factorisation as the IPM calls it (forming the barrier
Hessian H~ = H + D^T Sigma D, with its first vector pass), a second vector pass, a forward pass
(the sweeps of the ``--riccati`` backend), and the residual measurement (with its costate scan);
and, inside the factorisation's time, the barrier Hessian formed on its own in XLA.  A near-empty
jitted call gives the dispatch cost.

    python -m benchmarks.phases --N 50 --dtype float64 --repeats 300      # JSON on stdout
    python -m benchmarks.phases --profile 20 --kernel xla   # also: the RTI step's kernels by kind
    python -m benchmarks.phases --profile 10 --summarize TRACE.json.gz   # a saved trace's kernels

``--profile K`` traces K RTI steps with JAX's profiler (XLA's CPU runtime then emits one trace
event per kernel) and sums the kernels' durations by kind (the instruction name without its
numeric suffix: ``dot_general``, ``cholesky``, ``dynamic-slice_bitcast_fusion``, ...): calls
and microseconds per step, and each kind's share of the kernel total.  Tracing slows every
kernel, so the shares, not the absolute times, are the figures to read.  On a GPU the kernels
are the device's events, and the idle time between them (``launch_gaps_us_per_step``) is the
part of a step that no kernel fills; ``--trace FILE`` keeps the trace.

Medians and minima over ``repeats`` calls, in microseconds; "per_stage" divides a sweep by N.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _times(fn, *args, repeats: int) -> dict:
    import jax
    import numpy as np

    from benchmarks import common

    jax.block_until_ready(fn(*args))
    out = [common.timed(fn, *args)[1] for _ in range(repeats)]
    return {"median_us": 1e6 * float(np.median(out)), "min_us": 1e6 * float(np.min(out))}


def run(N: int, dtype: str, repeats: int, warm_ticks: int = 10, solver=None,
        profile_steps: int = 0, trace_file: str | None = None) -> dict:
    """The figures of the module docstring; ``solver``: a ``common.SolverConfig`` (default:
    nmpc_jax's options); ``profile_steps`` > 0 adds ``kernel_profile`` of the RTI step."""
    import jax

    from benchmarks import common
    from nmpc_jax.qp import implicit, ipm, riccati

    solver = common.SolverConfig() if solver is None else solver
    loop = common.ClosedLoop(N, dtype, solver.options())
    options = loop.options
    tick = loop.warm_tick(warm_ticks)
    prepared = loop.prepare(tick.ocp, tick.state, options=options)
    _, result = loop.feedback(prepared, tick.x0, options=options)
    qp = prepared.qp._replace(x0=tick.x0 - prepared.linearization.xs[0])
    st = ipm._stack(qp)
    it = result.qp_iterate
    # The LQ sweeps of the solver's backend (``--riccati``): sequential or associative scans, or
    # fused kernels.  The barrier term is an argument, as in the IPM (a constant closed over
    # would let XLA fold its formation away).
    lq = ipm.RICCATI_BACKENDS[implicit.resolve_backend(solver.riccati)]
    barrier = riccati.Barrier(qp.D, it.lam / it.s)
    factorize = jax.jit(lambda H, h, Q_N, q_N, M, b, barrier: lq.factorize(
        H, h, Q_N, q_N, M, b, barrier=barrier))
    factor, vector = factorize(st.H, st.g, qp.Q[-1], qp.q[-1], st.M, qp.b, barrier)
    pieces = {
        "barrier_hessian": (jax.jit(riccati.with_barrier), st.H, barrier),
        "factorize": (factorize, st.H, st.g, qp.Q[-1], qp.q[-1], st.M, qp.b, barrier),
        "solve_vector": (jax.jit(lq.solve_vector), factor, st.g, qp.q[-1], st.M, qp.b),
        "forward": (jax.jit(lq.forward), factor, vector, st.M, qp.b, qp.x0),
        "measure": (jax.jit(lambda qp, st, it: ipm._measure(qp, st, it, 1, lq)), qp, st, it),
        "dispatch": (jax.jit(lambda a: a + 1.0), tick.x0),
    }
    phases = {
        "rti_step": (lambda: loop.rti_step(tick.ocp, tick.state, tick.x0, options=options),),
        "prepare": (lambda: loop.prepare(tick.ocp, tick.state, options=options),),
        "feedback": (lambda: loop.feedback(prepared, tick.x0, options=options),),
    }
    out = {"N": N, "dtype": dtype, "repeats": repeats, "riccati": solver.riccati,
           "qp_iterations": int(result.stats.iterations),
           "machine": common.machine_info(), "phases": {}, "ipm_pieces": {}}
    for name, (fn, *args) in phases.items():
        out["phases"][name] = _times(fn, *args, repeats=repeats)
    for name, (fn, *args) in pieces.items():
        t = _times(fn, *args, repeats=repeats)
        if name in ("factorize", "solve_vector", "forward"):
            t["per_stage_median_us"] = t["median_us"] / N
        out["ipm_pieces"][name] = t
    if profile_steps:
        out["kernel_profile"] = kernel_profile(phases["rti_step"][0], profile_steps,
                                               trace_file=trace_file)
    p = out["ipm_pieces"]
    # One IPM iteration makes one factorisation (which forms the barrier Hessian), one more
    # vector pass, two forward passes and one measurement (qp.ipm._solve_qp's loop body).
    out["ipm_iteration_from_pieces_us"] = (
        p["factorize"]["median_us"] + p["solve_vector"]["median_us"]
        + 2 * p["forward"]["median_us"] + p["measure"]["median_us"])
    return out


def kernel_profile(fn, steps: int, top: int = 25, trace_file: str | None = None) -> dict:
    """Kernel time of ``fn()`` by kind over ``steps`` traced calls (module docstring);
    ``trace_file``: also keep the profiler's trace (``.trace.json.gz``) there."""
    import glob
    import gzip
    import shutil
    import tempfile

    import jax

    for _ in range(3):
        jax.block_until_ready(fn())
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            for _ in range(steps):
                jax.block_until_ready(fn())
        files = glob.glob(os.path.join(tmp, "**", "*.trace.json.gz"), recursive=True)
        if not files:
            raise RuntimeError("the profiler wrote no trace")
        if trace_file:
            shutil.copy(files[0], trace_file)
        with gzip.open(files[0]) as f:
            events = json.load(f)["traceEvents"]
    return summarize_trace(events, steps, top)


def summarize_trace(events: list, steps: int, top: int = 25) -> dict:
    """Kernels by kind (the name without its numeric suffix) in a profiler trace of ``steps``
    calls.  Where the trace has a GPU (a process named ``/device:GPU:...``), its events are the
    kernels, and ``launch_gaps_us_per_step`` sums the idle time between consecutive kernels
    (gaps under 1 ms: within a call, not between calls), and the host's time in XLA's CUDA-graph
    calls: ``graph_update_us_per_step`` (``command_buffer::update``: a graph re-recorded because
    the addresses of its buffers changed) and ``graph_launch_us_per_step`` (``cuGraphLaunch``);
    on a CPU, the host's events that are instructions of the compiled program."""
    import collections
    import re

    names = {e["pid"]: e["args"]["name"] for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    gpus = {pid for pid, name in names.items() if name.startswith("/device:GPU")}
    # Host-side events (Python frames, the executor, while loops that contain kernels) are
    # not kernels; a kernel is an instruction of the compiled program.
    skip = re.compile(r"^(\$|ThunkExecutor|PjitFunction|CommonPjRt|ParseArguments|end: |while$)")
    kernels = []
    for e in events:
        if e.get("ph") != "X" or (gpus and e["pid"] not in gpus):
            continue
        kind = re.sub(r"[._]\d+$", "", e["name"])
        if not gpus and skip.match(kind):
            continue
        kernels.append((e["ts"], e["dur"], kind))
    time_us, calls = collections.Counter(), collections.Counter()
    for _, dur, kind in kernels:
        time_us[kind] += dur
        calls[kind] += 1
    total = sum(time_us.values())
    kinds = [{"kind": k, "calls_per_step": calls[k] / steps, "us_per_step": t / steps,
              "us_per_call": t / calls[k], "share": t / total if total else 0.0}
             for k, t in time_us.most_common(top)]
    out = {"steps": steps, "device": "gpu" if gpus else "cpu",
           "kernel_us_per_step_traced": total / steps,
           "kernel_calls_per_step": sum(calls.values()) / steps, "kinds": kinds}
    if gpus:
        kernels.sort()
        gaps = [b[0] - (a[0] + a[1]) for a, b in zip(kernels, kernels[1:])]
        out["launch_gaps_us_per_step"] = sum(g for g in gaps if 0 < g < 1000) / steps
        host = [e for e in events if e.get("ph") == "X" and e["pid"] not in gpus]
        for key, prefix in (("graph_update_us_per_step", "command_buffer::update"),
                            ("graph_launch_us_per_step", "cuGraphLaunch")):
            out[key] = sum(e["dur"] for e in host if e["name"].startswith(prefix)) / steps
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--N", type=int, default=50)
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float64")
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--device", choices=("cpu", "gpu"), default=None)
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    parser.add_argument("--profile", type=int, default=0, metavar="STEPS",
                        help="also trace this many RTI steps and sum kernel time by kind")
    parser.add_argument("--trace", default=None, metavar="FILE",
                        help="with --profile: keep the profiler's trace (.trace.json.gz) here")
    parser.add_argument("--summarize", default=None, metavar="TRACE",
                        help="only summarize this saved trace of --profile STEPS calls (JSON)")
    parser.add_argument("--kernel", choices=("auto", "xla", "native"), default="auto",
                        help="IPMOptions.kernel (xla: XLA's IPM, whose kernels the profile lists; "
                             "auto / native on a CPU: the native IPM, one ffi_call per step)")
    parser.add_argument("--riccati", choices=("auto", "sequential", "parallel", "pallas",
                                                      "pallas_parallel"),
                        default="auto",
                        help="IPMOptions.riccati: sequential scans, associative scans or fused "
                             "kernels")
    parser.add_argument("--speculative-iterations", type=int, default=0, metavar="K",
                        help="IPMOptions.speculative_iterations (XLA's IPM: iterations run "
                             "before the loop's first test)")
    args = parser.parse_args(argv)
    if args.N < 2 or args.repeats < 1 or args.speculative_iterations < 0:
        parser.error("--N must be >= 2, --repeats >= 1 and --speculative-iterations >= 0")
    if args.summarize:
        import gzip

        if args.profile < 1:
            parser.error("--summarize needs --profile STEPS, the number of calls traced")
        with gzip.open(args.summarize) as f:
            return _emit(summarize_trace(json.load(f)["traceEvents"], args.profile), args.json)
    if args.device:
        os.environ["JAX_PLATFORMS"] = "cuda" if args.device == "gpu" else "cpu"
    if args.profile:
        # Before JAX starts: XLA's CPU runtime emits a trace event per kernel only when asked.
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                                   + " --xla_cpu_enable_xprof_traceme=true").strip()
    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks import common

    solver = common.SolverConfig(kernel=args.kernel, riccati=args.riccati,
                                 speculative_iterations=args.speculative_iterations)
    return _emit(run(args.N, args.dtype, args.repeats, solver=solver,
                     profile_steps=args.profile, trace_file=args.trace), args.json)


def _emit(out: dict, path: str | None) -> dict:
    """Print ``out`` as JSON (and write it to ``path``)."""
    text = json.dumps(out, indent=2)
    if path:
        with open(path, "w") as f:
            f.write(text)
    print(text)
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
