"""Trace the controller's ticks in the latency loop and sum XLA's CUDA-graph updates inside
them: python -m benchmarks.experiments.controller_trace OUTDIR RICCATI [TICKS [TAG
[SPECULATIVE [phased|merged]]]] (SPECULATIVE: ``IPMOptions.speculative_iterations``, default
0; ``phased``: trace a ``PhasedController``, its feedback and its preparation, instead;
``merged``: ``merged_phases.MergedPhasedController``, both phases in one executable).

Prints, per traced ``Controller.step`` call, its host time, the host time of the
``command_buffer::update`` events inside it (graphs re-recorded because buffer addresses moved)
and its device-to-host copies (the while loops' predicates), and keeps the trace in OUTDIR."""
import glob
import gzip
import json
import os
import shutil
import sys
import tempfile

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from benchmarks import common  # noqa: E402
from benchmarks.experiments import merged_phases  # noqa: E402

outdir, ric = sys.argv[1], sys.argv[2]
os.makedirs(outdir, exist_ok=True)
ticks = int(sys.argv[3]) if len(sys.argv) > 3 else 5
tag = f"-{sys.argv[4]}" if len(sys.argv) > 4 else ""
spec = int(sys.argv[5]) if len(sys.argv) > 5 else 0
loop = common.ClosedLoop(50, "float32", common.SolverConfig(
    riccati=ric, speculative_iterations=spec).options())
mode = sys.argv[6] if len(sys.argv) > 6 else "tick"
phased = mode in ("phased", "merged")
ctrl = loop.controller(phased=phased, cls=merged_phases.MergedPhasedController
                       if mode == "merged" else None)
PROGRAMS = {"phased": ("_feedback_program", "_prepare_program"),
            "merged": ("_merged_program",)}.get(mode, ("_tick",))


def on_tick(tick, record):
    record["out"] = ctrl.step(np.asarray(tick.x0_64))  # on the host, as a robot's state
    if phased:
        ctrl.wait_prepared()  # the preparation runs apart from the next feedback


loop.run(5, warmup=10, on_tick=on_tick)
with tempfile.TemporaryDirectory() as tmp:
    with jax.profiler.trace(tmp):
        records = loop.run(ticks, on_tick=on_tick)
    path = glob.glob(os.path.join(tmp, "**", "*.trace.json.gz"), recursive=True)[0]
    shutil.copy(path, os.path.join(outdir, f"controller-trace-{ric}{tag}.json.gz"))
    with gzip.open(path) as f:
        events = [e for e in json.load(f)["traceEvents"] if e.get("ph") == "X"]
calls = []  # the outermost PjitFunction(program) events (the name is nested in itself)
for e in sorted((e for e in events if e["name"].startswith("PjitFunction(")
                 and any(p in e["name"] for p in PROGRAMS)),
                key=lambda e: e["ts"]):
    if not calls or e["ts"] > calls[-1]["ts"] + calls[-1]["dur"]:
        calls.append(e)
updates = [e for e in events if e["name"].startswith("command_buffer::update")]
copies = [e for e in events if e["name"] == "MemcpyD2H"]  # the while loops' predicates
for c in calls:
    inside = sum(u["dur"] for u in updates if c["ts"] <= u["ts"] <= c["ts"] + c["dur"])
    n_copies = sum(c["ts"] <= u["ts"] <= c["ts"] + c["dur"] for u in copies)
    print(f"{c['name'][13:40]:28s} {c['dur']:8.1f} us host, graph updates inside {inside:8.1f} us, "
          f"{n_copies} device-to-host copies")
print("ticks", [(int(r["out"].qp_iterations), int(r["out"].status)) for r in records])
