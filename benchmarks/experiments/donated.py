"""Donated, fed-back packed step vs a fresh buffer per call, with the allocator perturbed:
python -m benchmarks.experiments.donated OUTDIR RICCATI TAG."""
import json, os, sys, time
import jax, jax.numpy as jnp
import numpy as np
jax.config.update("jax_enable_x64", True)
from benchmarks import common
from nmpc_jax import packing, rti

outdir, ric, tag = sys.argv[1], sys.argv[2], sys.argv[3]
loop = common.ClosedLoop(50, "float32", common.SolverConfig(riccati=ric).options())
tick = loop.warm_tick(10)
opts = loop.options
lay = packing.layout((tick.ocp, tick.state, tick.x0))


def body(flat):
    ocp, state, x0 = lay.unpack(flat)
    new_state, result = rti.rti_step(ocp, state, x0, opts)
    return lay.pack((ocp, rti.shift(new_state), x0)), result.stats.iterations


plain = jax.jit(body)
donated = jax.jit(body, donate_argnums=0)
junk = jax.jit(lambda k: jnp.arange(k.shape[0], dtype=jnp.float32) * 2.0)
flat0 = lay.pack((tick.ocp, tick.state, tick.x0))
R = 100


def run(fn, perturb, copy_first):
    f = jnp.copy(flat0)
    for _ in range(5):
        f, _ = jax.block_until_ready(fn(f))
    f = jnp.copy(flat0)
    ts, its, keep = [], [], []
    for i in range(R):
        if perturb:  # buffers of other sizes made and some kept alive, as a controller's other programs do
            keep.append(junk(jnp.zeros(1000 + 37 * (i % 7))))
            keep = keep[-3:]
        ptr = f.unsafe_buffer_pointer()
        t0 = time.perf_counter()
        f, k = jax.block_until_ready(fn(f))
        ts.append(time.perf_counter() - t0); its.append(int(k))
    return {"us": 1e6 * float(np.median(ts)), "min_us": 1e6 * float(np.min(ts)),
            "its_median": float(np.median(its)), "same_ptr": f.unsafe_buffer_pointer() == ptr}


out = {"tag": tag, "device": jax.devices()[0].device_kind}
for name, fn, perturb in [("plain", plain, False), ("plain_perturbed", plain, True),
                          ("donated", donated, False), ("donated_perturbed", donated, True)]:
    out[name] = run(fn, perturb, False)
    print(tag, name, out[name], flush=True)
json.dump(out, open(os.path.join(outdir, f"dn-{tag}.json"), "w"), indent=1)
