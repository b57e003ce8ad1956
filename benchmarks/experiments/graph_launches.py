"""The host time of every CUDA-graph launch in a profiler trace, against the graph's node count:
python -m benchmarks.experiments.graph_launches TRACE.json.gz [MODULE]

For each graph (``cuda_graph_id`` of the device's kernel events; only graphs with a kernel of
an HLO module whose name contains MODULE, default ``_tick``, the controller's program): its
kernel nodes, how often it was launched, and the median, minimum and per-node host time of its
``cuGraphLaunch`` calls.  A graph starts on the card only when its launch returns, so this host
time is on the tick's critical path (benchmarks/README, session 22)."""
import collections
import gzip
import json
import re
import sys

import numpy as np


def graph_launches(trace: dict, module: str = "_tick") -> list[dict]:
    events = trace["traceEvents"]
    processes = {e["pid"]: e["args"]["name"] for e in events
                 if e.get("ph") == "M" and e.get("name") == "process_name"}
    nodes, modules = collections.defaultdict(set), collections.defaultdict(set)
    for e in events:
        if e.get("ph") != "X" or "GPU" not in processes.get(e["pid"], ""):
            continue
        graph = e.get("args", {}).get("cuda_graph_id")
        if graph is not None:
            nodes[int(graph)].add(e["args"].get("cuda_graph_node_id"))
            modules[int(graph)].add(str(e["args"].get("hlo_module")))
    launches = collections.defaultdict(list)
    for e in events:
        m = re.match(r"cuGraphLaunch \(CudaGraph:(\d+)\)", e.get("name", ""))
        if e.get("ph") == "X" and m:
            launches[int(m.group(1))].append(e["dur"])
    rows = []
    for graph, durations in sorted(launches.items()):
        if not any(module in name for name in modules.get(graph, ())):
            continue
        n = len(nodes[graph])
        rows.append({"graph": graph, "nodes": n, "launches": len(durations),
                     "median_us": float(np.median(durations)), "min_us": float(min(durations)),
                     "us_per_node": float(np.median(durations)) / n})
    return rows


if __name__ == "__main__":
    with gzip.open(sys.argv[1]) as f:
        found = graph_launches(json.load(f), *sys.argv[2:3])
    for row in found:
        print(f"graph {row['graph']}: {row['nodes']} nodes, {row['launches']} launches, "
              f"cuGraphLaunch median {row['median_us']:.0f} us (min {row['min_us']:.0f}), "
              f"{row['us_per_node']:.2f} us per node")
