"""Markdown tables from result files (``nmpc-bench report FILE...``): the tables of
benchmarks/README.md are pasted from this output, so every figure there comes from a JSON."""

from __future__ import annotations


def _f(x, digits: int = 0) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return f"{x:,.{digits}f}"
    return str(x)


def _solver_flags(config: dict) -> str:
    """CLI flags for solver options that differ from the defaults of the run's code."""
    from benchmarks.common import SolverConfig

    base, used = SolverConfig(), config.get("solver", {})
    flags = []
    for field, flag in (("newton_iterations", "--newton-iterations"),
                        ("qp_max_iterations", "--qp-max-iterations"),
                        ("qp_tolerance", "--qp-tolerance"), ("unroll", "--unroll"),
                        ("riccati", "--riccati"), ("kernel", "--kernel")):
        if field in used and used[field] != getattr(base, field):
            flags.append(f"{flag} {used[field]}")
    return "".join(" " + f for f in flags)


def _device_flag(r: dict) -> str:
    """--device gpu, and --cpus where the run was pinned to some of the machine's cores."""
    m = r["machine"]
    flag = " --device gpu" if m["backend"] == "gpu" else ""
    cpus = m.get("cpus")
    if cpus and m.get("cpu_count") and len(cpus) < m["cpu_count"]:
        flag += " --cpus " + " ".join(str(c) for c in cpus)
    return flag


def _machine(m: dict) -> str:
    load = m.get("load_average", [None])[0]
    end = m.get("load_average_end", [None])[0]
    return (f"{m['cpu_model']} ({m['cpu_affinity']} cores), {m['device']['kind']} "
            f"[{m['backend']}], jax {m['jax']}, Python {m['python']}, {m['date']}, "
            f"1-min load {_f(load, 2)} → {_f(end, 2)}, commit {(m['git']['commit'] or '?')[:8]}")


def _transfer_flag(c: dict) -> str:
    """The controllers' --state-transfer (runs before session 24 used the program, then the
    default; the default is now auto)."""
    transfer = c.get("state_transfer", "program") if c.get("controller") else "auto"
    return "" if transfer == "auto" else f" --state-transfer {transfer}"


def _latency(r: dict) -> list[str]:
    c = r["config"]
    lines = ["| N | dtype | prepare µs | feedback µs | RTI step µs (min–max) | QP it. (max) | "
             "SQP µs (min–max) | SQP it. | RTI status | row's command |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for x in r["results"]:
        cmd = (f"nmpc-bench latency{_device_flag(r)} --N {x['N']} --dtype {x['dtype']} "
               f"--ticks {c['ticks']} --warmup {c['warmup']}"
               f"{'' if c['sqp'] else ' --no-sqp'}"
               f"{' --warm-repeats %d' % c['warm_repeats'] if c.get('warm_repeats') else ''}"
               f"{' --packed' if c.get('packed') else ''}"
               f"{' --controller' if c.get('controller') else ''}"
               f"{_transfer_flag(c)}"
               f"{_solver_flags(c)}")
        s = x["rti_step_us"]
        warm = x.get("rti_step_warm_us")
        warm_cell = "" if not warm else (
            f"; warm repeats {_f(warm['median'])}, closed loop / warm "
            f"{x['rti_step_over_warm']['median']:.2f}")
        packed = x.get("rti_step_packed_us")
        if packed:
            warm_cell += (f"; packed {_f(packed['median'])} ({_f(packed['min'])}–"
                          f"{_f(packed['max'])}), pack apart {_f(x['pack_us']['median'])}")
        tick = x.get("controller_tick_us")
        if tick:
            warm_cell += (f"; controller tick (generator + RTI + read-back) {_f(tick['median'])} "
                          f"({_f(tick['min'])}–{_f(tick['max'])})")
            ready = x.get("controller_ready_us")  # absent in files before session 18
            if ready:
                warm_cell += f", ready on the device {_f(ready['median'])}"
        phased = x.get("phased_feedback_us")  # absent in files before session 23
        if phased:
            warm_cell += (f"; phased controller: feedback (state to force) "
                          f"{_f(phased['median'])} ({_f(phased['min'])}–{_f(phased['max'])}), "
                          f"preparation ahead {_f(x['phased_prepare_us']['median'])}")
        sqp = x.get("sqp_us")
        sqp_cell = "–" if not sqp else (f"{_f(sqp['median'])} ({_f(sqp['min'])}–"
                                        f"{_f(sqp['max'])})")
        sqp_it = x.get("sqp_iterations", {}).get("median")
        lines.append(
            f"| {x['N']} | {x['dtype']} | {_f(x['prepare_us']['median'])} | "
            f"{_f(x['feedback_us']['median'])} | {_f(s['median'])} ({_f(s['min'])}–"
            f"{_f(s['max'])}){warm_cell} | {_f(x['qp_iterations']['median'])} "
            f"({x['qp_iterations']['max']:.0f}) | {sqp_cell} | {_f(sqp_it)} | "
            f"{', '.join(f'{k} {v}' for k, v in x['rti_status'].items())} | `{cmd}` |")
    return lines


def _throughput(r: dict) -> list[str]:
    c = r["config"]
    lines = ["| N | dtype | batch | status | RTI steps/s | µs per robot-step | QP it. max | "
             "peak MiB (GPU: device; CPU: process RSS so far) | program MiB | row's command |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for res in r["results"]:
        previous = None
        for b in res["batches"]:
            # A time-budget skip is predicted from the batch before it: both go in its command.
            batches = (f"{previous} {b['batch']}" if b.get("status") == "skipped_time" and previous
                       else str(b["batch"]))
            cmd = (f"nmpc-bench throughput{_device_flag(r)} --N {res['N']} --dtype "
                   f"{res['dtype']} --batch {batches}{_solver_flags(c)}")
            previous = b["batch"]
            if c["max_call_s"] != 60.0:
                cmd += f" --max-call-seconds {c['max_call_s']:g}"
            mem = b.get("memory", {})
            peak = mem.get("device_peak_bytes") or mem.get("host_peak_rss_bytes")
            est = b.get("memory_estimate_bytes")
            lines.append(
                f"| {res['N']} | {res['dtype']} | {b['batch']} | {b.get('status')} | "
                f"{_f(b.get('steps_per_s'))} | {_f(b.get('us_per_robot_step'), 1)} | "
                f"{_f(b.get('qp_iterations_max'))} | "
                f"{'–' if peak is None else _f(peak / 2**20)} | "
                f"{'–' if est is None else _f(est / 2**20)} | `{cmd}` |")
    return lines


def _compile(r: dict) -> list[str]:
    c = r["config"]
    lines = ["| target | N | dtype | cold lower s | cold compile s | cold total s | "
             "cached lower s | cached compile s | cached total s | repeats | "
             "static MFLOP / MB accessed* | row's command |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for x in r["results"]:
        g = lambda k: _f(x[k]["median"], 2)  # noqa: E731
        cmd = (f"nmpc-bench compile{_device_flag(r)} --N {x['N']} --dtype {x['dtype']} "
               f"--target {x['target']} --repeats {c['repeats']}{_solver_flags(c)}")
        if x["target"] == "closed_loop":
            cmd += f" --closed-loop-ticks {c['closed_loop_ticks']}"
        lines.append(
            f"| {x['target']} | {x['N']} | {x['dtype']} | {g('cold_lower_s')} | "
            f"{g('cold_compile_s')} | {g('cold_lower_plus_compile_s')} | {g('cached_lower_s')} | "
            f"{g('cached_compile_s')} | {g('cached_lower_plus_compile_s')} | "
            f"{x['cold_lower_s']['n']} | {_cost(x.get('cost_analysis'))} | `{cmd}` |")
    lines += ["", "\\* XLA's static cost analysis of the compiled program; it counts a loop body "
              "once whatever its trip count, so only `prepare` (no loops) is a total."]
    return lines


def _cost(cost: dict | None) -> str:
    if not cost or "flops" not in cost:
        return "–"
    return f"{cost['flops'] / 1e6:.2f} / {cost.get('bytes accessed', float('nan')) / 1e6:.1f}"


def _peers(r: dict) -> list[str]:
    lines = ["| solver | median µs | min µs | max µs | iterations (median) | ratio to nmpc_jax |",
             "|---|---|---|---|---|---|"]
    for res in r["results"]:
        s = res["solvers"]
        base = {"rti": s["nmpc_jax_rti_step"]["time_us"]["median"],
                "sqp": s["nmpc_jax_sqp"]["time_us"]["median"]}
        names = {"nmpc_jax_rti_step": ("nmpc_jax RTI step (fused jit)", "rti", "qp_iterations"),
                 "nmpc_jax_prepare_plus_feedback": ("nmpc_jax prepare + feedback", "rti", None),
                 "casadi_hpipm_rti": ("CasADi + HPIPM RTI", "rti", "qp_iterations"),
                 "nmpc_jax_sqp": ("nmpc_jax SQP (converged)", "sqp", "iterations"),
                 "ipopt": ("IPOPT (converged)", "sqp", "iterations")}
        for key, (label, kind, it_key) in names.items():
            if key not in s:
                continue
            t = s[key]["time_us"]
            its = s[key][it_key]["median"] if it_key else None
            lines.append(f"| {label} | {_f(t['median'])} | {_f(t['min'])} | {_f(t['max'])} | "
                         f"{_f(its)} | {t['median'] / base[kind]:.2f} |")
        h = s["casadi_hpipm_rti"]
        lines.append("")
        lines.append(
            f"N = {res['N']}, {res['ticks']} ticks. CasADi + HPIPM split: prepare "
            f"{_f(h['prepare_us']['median'])} µs, feedback {_f(h['feedback_us']['median'])} µs "
            f"(of which inside HPIPM {_f(h['hpipm_internal_us']['median'])} µs); nmpc_jax "
            f"prepare {_f(s['nmpc_jax_prepare_plus_feedback']['prepare_us']['median'])} µs, "
            f"feedback {_f(s['nmpc_jax_prepare_plus_feedback']['feedback_us']['median'])} µs. "
            "Agreement (max over ticks of max |Δ| / max(|ref|, 1)): "
            + ", ".join(f"{k} {v['max']:.1e}" for k, v in res["agreement"].items()) + ".")
    return lines


_TABLES = {"latency": _latency, "throughput": _throughput, "compile": _compile, "peers": _peers}


def spread(reports: list[dict]) -> list[str]:
    """Repeat runs side by side: RTI-step and SQP medians per row (latency), ratios (peers)."""
    lines = []
    lat = [r for r in reports if r["benchmark"] == "latency"]
    if len(lat) > 1:
        lines += ["| N | dtype | " + " | ".join(
                      f"run {i + 1}: RTI step / SQP µs" for i in range(len(lat))) + " |",
                  "|---|---|" + "---|" * len(lat)]
        keys = [(x["N"], x["dtype"]) for x in lat[0]["results"]]
        for key in keys:
            cells = []
            for r in lat:
                x = next((y for y in r["results"] if (y["N"], y["dtype"]) == key), None)
                cells.append("–" if x is None else
                             f"{_f(x['rti_step_us']['median'])} / "
                             f"{_f(x.get('sqp_us', {}).get('median'))}")
            lines.append(f"| {key[0]} | {key[1]} | " + " | ".join(cells) + " |")
        lines.append("")
    peers = [r for r in reports if r["benchmark"] == "peers"]
    if len(peers) > 1:
        names = list(peers[0]["results"][0]["ratios"])
        lines += ["| ratio | " + " | ".join(f"run {i + 1}" for i in range(len(peers))) + " |",
                  "|---|" + "---|" * len(peers)]
        for name in names:
            lines.append(f"| {name} | " + " | ".join(
                f"{r['results'][0]['ratios'].get(name, float('nan')):.2f}" for r in peers) + " |")
        lines.append("")
    for r in lat + peers:
        m = r["machine"]
        lines.append(f"- run of {m['date']} (`{r['benchmark']}`, commit "
                     f"{(m['git']['commit'] or '?')[:8]}): 1-min load {m['load_average'][0]:.2f}"
                     f" at the start, {m['load_average_end'][0]:.2f} at the end")
    return lines


def markdown(reports: list[dict], compare: bool = False) -> str:
    if compare:
        return "\n".join(spread(reports))
    out = []
    for r in reports:
        out.append(f"### {r['benchmark']}: `{' '.join(r['command'])}`")
        out.append("")
        out.append(_machine(r["machine"]))
        out.append("")
        out.extend(_TABLES[r["benchmark"]](r))
        out.append("")
    return "\n".join(out)
