"""Closed-loop timing of the generator calls (make_ocp, then to_solver) per tick, as the
latency loop makes them:
python -m benchmarks.experiments.generator_calls RICCATI."""
import sys, time
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
from benchmarks import common
from nmpc_jax import rti
loop = common.ClosedLoop(50, "float32", common.SolverConfig(riccati=sys.argv[1]).options())
tg, tc = [], []
x, feet, gait = loop.x_init, loop.feet_init, loop.gait_init
state = None
for t in range(60):
    t0 = time.perf_counter()
    ocp64, gait_next = jax.block_until_ready(loop.make_ocp(x, feet, gait))
    t1 = time.perf_counter()
    ocp = jax.block_until_ready(loop.to_solver(ocp64)); x0 = loop.to_solver(x)
    t2 = time.perf_counter()
    if state is None:
        state = rti.init_state(ocp, x0)
    new_state, result = jax.block_until_ready(loop.rti_step(ocp, state, x0, options=loop.options))
    if t >= 10:
        tg.append(t1 - t0); tc.append(t2 - t1)
    x = loop.plant(x, result.trajectory.us[0], ocp64)
    feet = ocp64.stage.foot_positions[1]; gait = gait_next; state = loop.shift(new_state)
print("generate_us median", 1e6 * np.median(tg), "min", 1e6 * np.min(tg), "to_solver_us", 1e6 * np.median(tc))
