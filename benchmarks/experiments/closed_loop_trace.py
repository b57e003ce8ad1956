"""Trace 3 closed-loop ticks: python -m benchmarks.experiments.closed_loop_trace OUTDIR RICCATI."""
import glob, os, shutil, sys, tempfile
import jax
jax.config.update("jax_enable_x64", True)
from benchmarks import common

outdir, ric = sys.argv[1], sys.argv[2]
loop = common.ClosedLoop(50, "float32", common.SolverConfig(riccati=ric).options())
loop.run(5, warmup=10)
with tempfile.TemporaryDirectory() as tmp:
    with jax.profiler.trace(tmp):
        recs = loop.run(3, warmup=0)
    f = glob.glob(os.path.join(tmp, "**", "*.trace.json.gz"), recursive=True)[0]
    shutil.copy(f, os.path.join(outdir, f"cltrace-{ric}.json.gz"))
print([(r["qp_iterations"], round(1e6 * r["rti_step_s"])) for r in recs])
