"""``floor``: how fast a batched RTI step could be on this device, from its measured rates.

For a batch of B robots (the ``throughput`` inputs: one warm closed-loop tick, perturbed state
estimates) this measures, in one process:

* the device's rates (each from the fastest of the repeats, the best the device reaches):
  memory bandwidth of a large elementwise kernel (read + write of
  ``bandwidth_mib`` MiB) and the FLOP rate of the batched small matrix products that dominate
  the Riccati recursion ((24 x 12) @ (12 x 24), B N of them at once);
* the work of one robot-step: ``prepare``'s FLOPs from XLA's cost analysis of the compiled
  program (it has no loops, so the count is complete) and its least memory traffic (the QP it
  writes, the data it reads); one IPM iteration's FLOPs and least traffic by a hand count of the
  sweeps ``qp.ipm`` makes (``qp_iteration_work``: XLA counts a while-loop body once whatever its
  trip count, so its cost analysis cannot count the Riccati scans);
* the measured times of ``jit(vmap(prepare))`` and ``jit(vmap(feedback))`` and the QP
  iterations (batch maximum, which is what a batched while loop runs).

For one robot the sweeps are sequential: the time of a ``lax.scan`` step with almost no work
(``measure_sequential_step``) times the 5 N steps of an IPM iteration times the iterations is
the least a sequential-scan IPM can take on this device.

The batch floor is each phase's max(FLOPs / FLOP rate, bytes / bandwidth), the QP phase times the
measured iteration count: the time of this algorithm (same FLOPs, same iteration count) if every
kernel ran at the device's measured rates and nothing but the sweeps' inputs and outputs went
through memory.  XLA's own byte count of ``prepare`` (every unfused intermediate) is reported
beside it.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common, kernels
from benchmarks.throughput import _batch_inputs, _is_resource_exhausted
from nmpc_jax import rti
from nmpc_jax.types import NC, NU, NX, OCPData


SWEEPS_PER_ITERATION = 5
SINGLE_ROBOT_RATE_COUNT = 4096


@dataclasses.dataclass(frozen=True)
class FloorConfig:
    N: int = 50
    dtype: str = "float32"
    batch: int = 16384
    cost_batch: int = 64
    repeats: int = 10
    bandwidth_mib: int = 1024
    warm_ticks: int = 10
    noise: float = 1e-3
    seed: int = 0
    solver: common.SolverConfig = common.SolverConfig()
    single_robot: bool = True
    single_robot_sqp: bool = True


def _median_time(fn, *args, repeats: int, reduce=np.median) -> float:
    jax.block_until_ready(fn(*args))
    return float(reduce([common.timed(fn, *args)[1] for _ in range(repeats)]))


def _best_time(fn, *args, repeats: int) -> float:
    """The fastest of the repeats: a device rate for a floor is the best one it reaches."""
    return _median_time(fn, *args, repeats=repeats, reduce=np.min)


def measure_bandwidth(mib: int, dtype, repeats: int) -> dict:
    """Bytes per second of y = a x + b over ``mib`` MiB (one read and one write per element)."""
    n = mib * 2**20 // jnp.dtype(dtype).itemsize
    x = jnp.ones((n,), dtype)
    t = _best_time(jax.jit(lambda v: v * 1.0001 + 0.5), x, repeats=repeats)
    return {"bytes": 2 * x.nbytes, "best_s": t, "bytes_per_s": 2 * x.nbytes / t}


def measure_matmul_rate(count: int, dtype, repeats: int) -> dict:
    """FLOP/s of ``count`` independent (24 x 12) @ (12 x 24) products (the size of M^T (P M))."""
    key_a, key_b = jax.random.split(jax.random.PRNGKey(1))
    a = jax.random.normal(key_a, (count, NX + NU, NX), dtype)
    b = jax.random.normal(key_b, (count, NX, NX + NU), dtype)
    fn = jax.jit(lambda p, q: jnp.einsum("kij,kjl->kil", p, q,
                                         precision=jax.lax.Precision.HIGHEST))
    t = _best_time(fn, a, b, repeats=repeats)
    flops = 2.0 * count * (NX + NU) * NX * (NX + NU)
    return {"count": count, "flops": flops, "best_s": t, "flops_per_s": flops / t}


def measure_sequential_step(N: int, dtype, repeats: int) -> dict:
    """Seconds per step of a ``lax.scan`` over N stages whose body is one 12 x 12 matrix-vector
    product and a tanh: the least a step of a sequential Riccati sweep costs on this device (loop
    overhead and one kernel), whatever its arithmetic."""
    m = jax.random.normal(jax.random.PRNGKey(2), (N, NX, NX), dtype) / NX
    x = jnp.ones((NX,), dtype)

    def sweep(mats, v):
        return jax.lax.scan(lambda c, a: (jnp.tanh(a @ c),) * 2, v, mats)

    t = _best_time(jax.jit(sweep), m, x, repeats=max(repeats, 20))
    return {"N": N, "best_s": t, "s_per_step": t / N}


def _cost(compiled, robots: int) -> dict:
    analysis = compiled.cost_analysis()
    if isinstance(analysis, (list, tuple)):
        analysis = analysis[0] if analysis else {}
    analysis = analysis or {}
    flops = analysis.get("flops")
    nbytes = analysis.get("bytes accessed")
    return {"flops_per_robot": None if flops is None else float(flops) / robots,
            "bytes_per_robot": None if nbytes is None else float(nbytes) / robots}


def qp_iteration_work(N: int, itemsize: int, nx: int = NX, nu: int = NU, nc: int = NC,
                      state_constraints: bool = True) -> dict:
    """Hand count of one IPM iteration as ``qp.ipm`` computes it (leading terms; products
    2 m n k, Cholesky and triangular inverse n^3 / 3 each).

    FLOPs: the condensed Hessian H + G^T Sigma G (D^T Sigma D on the input block only with
    ``state_constraints=False``, ``IPMOptions``), the factorisation (P M, M^T P M, Cholesky of
    Z_uu, L^{-1}, Y, Y^T Y, gains), two backward vector passes, two forward passes and the
    residuals / costates of the new iterate.  Bytes: the least traffic of those sweeps when
    nothing stays on chip between them: H, G, M read to build and factor Z; the factor (P, L^{-1},
    K) written once and read by the three later sweeps; M read by each of them; about twelve
    stage vectors of the iterate and residuals read or written per sweep.
    """
    n = nx + nu
    barrier = 2 * nc * n * n if state_constraints else 2 * nc * nu * nu
    factor_flops = (barrier + 2 * nx * nx * n + 2 * n * nx * n + 2 * nu**3 / 3
                    + 3 * 2 * nu * nu * (nx + 1))
    vector_pass = 2 * nx * nx + 2 * n * nx + 2 * nu * nu * 2 + 2 * nx * nu
    forward_pass = 2 * nu * nx + 2 * nx * n + 2 * nc * n
    residuals = 2 * n * n + 2 * nc * n + 2 * nx * n + 2 * nx * nx
    flops = N * (factor_flops + 2 * vector_pass + 2 * forward_pass + residuals)
    factor_size = nx * nx + nu * nu + nu * nx
    stage_vectors = 12 * (n + nc)
    words = N * (n * n + nc * n + nx * n            # H, G, M for Z
                 + factor_size * 4                  # factor written, read 3 times
                 + nx * n * 3                       # M in the later sweeps
                 + 5 * stage_vectors)               # iterate / residual vectors, 5 sweeps
    return {"flops_per_robot": float(flops), "bytes_per_robot": float(words * itemsize),
            "factorization_flops_per_robot": float(N * factor_flops)}


def prepare_minimal_bytes(N: int, itemsize: int, nx: int = NX, nu: int = NU,
                          nc: int = NC) -> float:
    """Least traffic of ``prepare``: the QP it writes (Q, S, R, q, r, A, B, b, D, d) and the
    linearisation point and stage data it reads (about 100 numbers per stage)."""
    qp_words = nx * nx + nu * nx + nu * nu + nx + nu + nx * nx + nx * nu + nx + nc * nu + nc
    return float(N * (qp_words + nx + nu + 100) * itemsize)


def _floor_time(work: dict, flops_per_s: float, bytes_per_s: float) -> float | None:
    if work["flops_per_robot"] is None or work["bytes_per_robot"] is None:
        return None
    return max(work["flops_per_robot"] / flops_per_s, work["bytes_per_robot"] / bytes_per_s)


def run(config: FloorConfig, progress: bool = True) -> dict:
    dtype = common.DTYPES[config.dtype]
    options = config.solver.options()
    loop = common.ClosedLoop(config.N, config.dtype, options)
    tick = loop.warm_tick(config.warm_ticks)

    def note(msg):
        if progress:
            print(f"[floor] {msg}", flush=True)

    note("device rates")
    bandwidth = measure_bandwidth(config.bandwidth_mib, dtype, config.repeats)
    matmul = measure_matmul_rate(min(config.batch * config.N, 1 << 20), dtype, config.repeats)
    sequential = measure_sequential_step(config.N, dtype, config.repeats)

    note("work per robot-step (XLA cost analysis)")
    ocp_c, state_c, x0_c = _batch_inputs(tick, config.cost_batch, config.noise, config.seed)
    in_ocp = OCPData(None, None, 0)
    prep_fn = jax.jit(jax.vmap(functools.partial(rti.prepare, options=options),
                               in_axes=(in_ocp, 0)))
    prep_cost = _cost(prep_fn.lower(ocp_c, state_c).compile(), config.cost_batch)
    itemsize = jnp.dtype(dtype).itemsize
    prep_min = {"flops_per_robot": prep_cost["flops_per_robot"],
                "bytes_per_robot": prepare_minimal_bytes(config.N, itemsize)}
    iteration_work = qp_iteration_work(config.N, itemsize,
                                       state_constraints=options.qp.state_constraints)

    prep_b = jax.jit(jax.vmap(functools.partial(rti.prepare, options=options),
                              in_axes=(in_ocp, 0)))
    feed_b = jax.jit(jax.vmap(functools.partial(rti.feedback, options=options)))
    step_b = jax.jit(jax.vmap(functools.partial(rti.rti_step, options=options),
                              in_axes=(in_ocp, 0, 0)))
    batch = config.batch
    while True:  # halve the batch until the three programs fit in memory
        note(f"measured phases at B = {batch}")
        try:
            ocp_b, state_b, x0_b = _batch_inputs(tick, batch, config.noise, config.seed)
            prepared = prep_b(ocp_b, state_b)
            t_prep = _median_time(prep_b, ocp_b, state_b, repeats=config.repeats)
            t_feed = _median_time(feed_b, prepared, x0_b, repeats=config.repeats)
            t_step = _median_time(step_b, ocp_b, state_b, x0_b, repeats=config.repeats)
            _, result = feed_b(prepared, x0_b)
            break
        except Exception as err:  # noqa: BLE001 - only resource exhaustion is expected
            if not _is_resource_exhausted(err) or batch == 1:
                raise
            batch //= 2
    iterations = int(np.asarray(result.stats.iterations).max())

    rate_f, rate_b = matmul["flops_per_s"], bandwidth["bytes_per_s"]
    floor_prep = _floor_time(prep_min, rate_f, rate_b)
    floor_iter = _floor_time(iteration_work, rate_f, rate_b)
    floor_step = None if floor_prep is None or floor_iter is None else (
        floor_prep + iterations * floor_iter)
    measured_per_robot = t_step / batch
    result_row = {
        "N": config.N, "dtype": config.dtype, "batch": batch, "batch_requested": config.batch,
        "rates": {"bandwidth": bandwidth, "batched_matmul": matmul,
                  "sequential_step": sequential},
        "work": {"prepare_xla_cost_analysis": prep_cost, "prepare_floor": prep_min,
                 "qp_iteration_hand_count": iteration_work},
        "measured": {
            "prepare_s": t_prep, "feedback_s": t_feed, "rti_step_s": t_step,
            "qp_iterations_max": iterations,
            "qp_iterations_mean": float(np.asarray(result.stats.iterations).mean()),
            "steps_per_s": batch / t_step,
        },
        "floor": {
            "prepare_s_per_robot": floor_prep, "qp_iteration_s_per_robot": floor_iter,
            "rti_step_s_per_robot": floor_step,
            "steps_per_s": None if not floor_step else 1.0 / floor_step,
            "measured_over_floor": None if not floor_step else measured_per_robot / floor_step,
            # One robot: every IPM iteration makes 5 sequential sweeps over N stages (factorise,
            # forward, vector pass, forward, costates), each step at least one loop step.
            "single_robot_sweeps_s": SWEEPS_PER_ITERATION * config.N * sequential["s_per_step"]
            * iterations,
        },
    }
    if config.single_robot:
        note("single robot: kernels launched (compiled HLO) and their fixed costs")
        # The best product rate of the device (enough products per call that the call's own
        # overhead does not lower it): no kernel of one robot's program runs faster.
        best = measure_matmul_rate(SINGLE_ROBOT_RATE_COUNT, dtype, config.repeats)
        result_row["single_robot"] = single_robot_floor(
            loop, tick, best["flops_per_s"], prep_cost["flops_per_robot"],
            iteration_work["flops_per_robot"], config.repeats, sqp=config.single_robot_sqp,
            note=note)
        result_row["single_robot"]["product_rate"] = best
    return common.report("floor", config, options, [result_row])


def single_robot_floor(loop, tick, flops_per_s: float, prepare_flops: float | None,
                       iteration_flops: float, repeats: int, sqp: bool = True,
                       note=lambda msg: None) -> dict:
    """One robot's RTI step and converged SQP on ``tick``: kernels launched and loop steps
    (``kernels.count_kernels`` of the compiled programs at the measured iterations), their least
    fixed cost on this device (``kernels.measure_launch_costs``), the FLOP floor at the product
    rate ``flops_per_s`` (the device's best: ``SINGLE_ROBOT_RATE_COUNT`` products per call) and
    the measured time.  Kernels run one after another, so a program takes at
    least launch floor + FLOP floor."""
    options = loop.options
    note("  launch costs (scans of dependent and independent products)")
    costs = kernels.measure_launch_costs(loop.N, loop.dtype, repeats)
    # Each program is compiled once; the same executable is run, timed and counted.
    note("  rti_step")
    args = (tick.ocp, tick.state, tick.x0)
    step = loop.rti_step.lower(*args, options=options).compile()
    _, res = step(*args)
    t_rti = _median_time(step, *args, repeats=max(repeats, 20))
    qp_its = int(res.stats.iterations)
    programs = {
        "rti_step": (kernels.count_kernels(step.as_text()), [qp_its], 1, qp_its, t_rti),
    }
    if sqp:
        note("  sqp")
        args = (tick.ocp, tick.x0, tick.state.trajectory)
        solve = loop.sqp.lower(*args, options=options).compile()
        out_sqp = solve(*args)
        t_sqp = _median_time(solve, *args, repeats=max(repeats // 2, 5))
        sqp_its, sqp_qp_its = int(out_sqp.iterations), int(out_sqp.qp_iterations)
        programs["sqp"] = (kernels.count_kernels(solve.as_text()), [sqp_its, sqp_qp_its],
                           sqp_its, sqp_qp_its, t_sqp)
    out = {"launch_costs": costs}
    for name, (count, trips, prepares, qp_iterations, measured) in programs.items():
        done = kernels.executed(count, trips)
        launch = kernels.launch_floor(done, costs)
        flop = None if prepare_flops is None else (
            (prepares * prepare_flops + qp_iterations * iteration_flops) / flops_per_s)
        out[name] = {**done, "loop_trips": trips, "qp_iterations": qp_iterations,
                     "kernels_by_opcode": count.by_opcode, "launch_floor_s": launch,
                     "flop_floor_s": flop,
                     "floor_s": None if flop is None else launch + flop, "measured_s": measured}
    return out


def print_report(report: dict) -> None:
    for r in report["results"]:
        rates, work, meas, floor = r["rates"], r["work"], r["measured"], r["floor"]
        print(f"floor, N={r['N']} {r['dtype']}, B={r['batch']}")
        print(f"  bandwidth {rates['bandwidth']['bytes_per_s'] / 1e9:.1f} GB/s; batched "
              f"(24x12)@(12x24) {rates['batched_matmul']['flops_per_s'] / 1e9:.1f} GFLOP/s")
        for name, w in (("prepare, XLA cost analysis", work["prepare_xla_cost_analysis"]),
                        ("prepare, floor (XLA FLOPs, least bytes)", work["prepare_floor"]),
                        ("one QP iteration, hand count", work["qp_iteration_hand_count"])):
            if w["flops_per_robot"] is not None:
                print(f"  {name}: {w['flops_per_robot'] / 1e6:.2f} MFLOP, "
                      f"{w['bytes_per_robot'] / 1e6:.3f} MB per robot")
        print(f"  measured: prepare {meas['prepare_s'] * 1e3:.2f} ms, feedback "
              f"{meas['feedback_s'] * 1e3:.2f} ms ({meas['qp_iterations_max']} QP iterations), "
              f"RTI step {meas['rti_step_s'] * 1e3:.2f} ms -> {meas['steps_per_s']:,.0f} steps/s")
        seq = rates["sequential_step"]
        print(f"  sequential sweep step (scan, one 12x12 matvec): {seq['s_per_step'] * 1e6:.2f} us"
              f" -> one robot's {SWEEPS_PER_ITERATION} N-step sweeps x {meas['qp_iterations_max']}"
              f" iterations >= {floor['single_robot_sweeps_s'] * 1e3:.2f} ms")
        if floor["steps_per_s"]:
            print(f"  floor: {floor['steps_per_s']:,.0f} steps/s; measured / floor = "
                  f"{floor['measured_over_floor']:.1f}x")
        single = r.get("single_robot")
        if single:
            c = single["launch_costs"]
            rate = single.get("product_rate", {}).get("flops_per_s")
            rate_text = "" if rate is None else f", products at {rate / 1e9:.1f} GFLOP/s"
            print(f"  one robot: {c['s_per_kernel'] * 1e6:.3f} us per kernel, "
                  f"{c['s_per_loop_step'] * 1e6:.3f} us per loop step{rate_text}")
            for name in ("rti_step", "sqp"):
                if name not in single:
                    continue
                p = single[name]
                flop = "n/a" if p["flop_floor_s"] is None else f"{p['flop_floor_s'] * 1e3:.2f}"
                total = "n/a" if p["floor_s"] is None else f"{p['floor_s'] * 1e3:.2f}"
                print(f"    {name} ({p['qp_iterations']} QP it.): {p['kernels']:,} kernels, "
                      f"{p['loop_steps']:,} loop steps -> launch floor "
                      f"{p['launch_floor_s'] * 1e3:.2f} ms + FLOP floor {flop} ms = {total} ms;"
                      f" measured {p['measured_s'] * 1e3:.2f} ms")
