"""Per-input-buffer cost: python -m benchmarks.experiments.buffers OUTDIR RICCATI TAG."""
import json, os, sys, time
import jax, jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
jax.config.update("jax_enable_x64", True)
from benchmarks import common
from nmpc_jax import rti

outdir, ric, tag = sys.argv[1], sys.argv[2], sys.argv[3]
loop = common.ClosedLoop(50, "float32", common.SolverConfig(riccati=ric).options())
tick = loop.warm_tick(10)
opts = loop.options
args = (tick.ocp, tick.state, tick.x0)
print("leaves", [len(jax.tree.leaves(a)) for a in args], {str(a.dtype) for a in jax.tree.leaves(args)})
flat, unravel = ravel_pytree(args)
fresh = jax.jit(lambda t: jax.tree.map(lambda a: a + jnp.zeros((), a.dtype), t))
step = lambda a: loop.rti_step(*a, options=opts)
step_packed = jax.jit(lambda f: rti.rti_step(*unravel(f), options=opts))
step_packed_out = jax.jit(lambda f: ravel_pytree(rti.rti_step(*unravel(f), options=opts))[0])
R = 100


def t(fn, make, sleep=0.0):
    for _ in range(5):
        jax.block_until_ready(fn(make()))
    out = []
    for _ in range(R):
        a = jax.block_until_ready(make())
        if sleep:
            time.sleep(sleep)
        t0 = time.perf_counter(); jax.block_until_ready(fn(a)); out.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(out))


res = {"tag": tag, "device": jax.devices()[0].device_kind, "xla_flags": os.environ.get("XLA_FLAGS"),
       "leaves": [len(jax.tree.leaves(a)) for a in args]}
rows = {
    "same": (step, lambda: args),
    "fresh": (step, lambda: fresh(args)),
    "fresh_sleep1ms": (step, lambda: fresh(args), 1e-3),
    "pipeline": (step, lambda: (loop.plant(tick.x0_64, tick.result.trajectory.us[0], tick.ocp64),
                                (loop.to_solver(tick.ocp64), fresh(tick.state), fresh(tick.x0)))[1]),
    "packed_same": (step_packed, lambda: flat),
    "packed_fresh": (step_packed, lambda: fresh(flat)),
    "packed_out_fresh": (step_packed_out, lambda: fresh(flat)),
    "tiny_same": (jax.jit(lambda a: a[2] + 1.0), lambda: args),
    "tiny_fresh27": (jax.jit(lambda a: a[2] + 1.0), lambda: fresh(args)),
}
for name, (fn, make, *sl) in rows.items():
    res[name] = t(fn, make, *sl)
    print(tag, name, round(res[name]), flush=True)
json.dump(res, open(os.path.join(outdir, f"pk-{tag}.json"), "w"), indent=1)
