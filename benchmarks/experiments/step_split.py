"""One warm tick's RTI step split untraced (medians of repeated calls, one robot, float64):
``linearize``, ``prepare``, the QP solve alone at max_iterations 1, 2, 3, ... (its fixed cost and
its cost per IPM iteration), ``feedback`` and the fused ``rti_step``:
taskset -c 0 python -m benchmarks.experiments.step_split [WARMUP_TICKS] [REPEATS]."""
import dataclasses
import sys
from functools import partial

import jax

jax.config.update("jax_enable_x64", True)
from benchmarks import common, phases  # noqa: E402
from nmpc_jax import rti  # noqa: E402
from nmpc_jax.qp.ipm import solve_qp  # noqa: E402

warmup = int(sys.argv[1]) if len(sys.argv) > 1 else 20
repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 300
loop = common.ClosedLoop(50, "float64")
tick = loop.warm_tick(warmup)
options = loop.options
prepared = loop.prepare(tick.ocp, tick.state, options=options)
qp = prepared.qp._replace(x0=tick.x0 - prepared.linearization.xs[0])
solve = jax.jit(solve_qp, static_argnames="options")
linearize = jax.jit(rti.linearize, static_argnames="options")


def median_us(f, *args, **static):
    """Median of ``repeats`` ready calls after one (``phases._times``), in whole µs."""
    return round(phases._times(partial(f, **static), *args, repeats=repeats)["median_us"])


print("linearize", median_us(linearize, tick.ocp, tick.state.trajectory, options=options))
print("prepare", median_us(loop.prepare, tick.ocp, tick.state, options=options))
needed = int(solve(qp, prepared.warm_start, options=options.qp).stats.iterations)
for cap in range(1, needed + 1):
    capped = dataclasses.replace(options.qp, max_iterations=cap)
    print(f"solve_qp, max_iterations {cap}",
          median_us(solve, qp, prepared.warm_start, options=capped))
print("feedback", median_us(loop.feedback, prepared, tick.x0, options=options))
print("rti_step", median_us(loop.rti_step, tick.ocp, tick.state, tick.x0, options=options))
