"""Smoke tests of the benchmark CLI (benchmarks/) and a correctness check of its peers.

Small problems (N = 10, a few ticks, batch 2) so that the default run stays short; one set of
solver options everywhere so that the jit caches are shared between tests.  The peers check is
a real one: the CasADi + HPIPM RTI step, linearised by CasADi at nmpc_jax's linearisation point,
must give nmpc_jax's RTI step (same QP, both solved tightly) to 1e-6, and IPOPT nmpc_jax's
converged SQP.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import cli, common, compile_time, latency, peers, phases, report, throughput
from nmpc_jax.peers import casadi_nlp, casadi_rti
from nmpc_jax.qp import native
from nmpc_jax.types import Trajectory

N = 10
RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
SOLVER = common.SolverConfig(qp_max_iterations=50, qp_tolerance=1e-10)
TIGHT_HPIPM = (("res_g_max", 1e-10), ("res_b_max", 1e-10), ("res_d_max", 1e-10),
               ("res_m_max", 1e-10), ("iter_max", 50))
MACHINE_KEYS = {"date", "cpu_model", "cpu_count", "load_average", "python", "jax", "jaxlib",
                "backend", "device", "git"}


def _positive_finite_stats(stats: dict) -> None:
    assert stats["n"] > 0
    for key in ("median", "min", "max", "mean"):
        assert math.isfinite(stats[key]) and stats[key] > 0, (key, stats)
    assert stats["min"] <= stats["median"] <= stats["max"]


@pytest.fixture(scope="module")
def peers_report():
    config = peers.PeersConfig(N=N, ticks=3, warmup=1, hpipm_options=TIGHT_HPIPM,
                               solver=SOLVER)
    return peers.run(config, progress=False)


def test_peers_agree_with_nmpc_jax(peers_report):
    (res,) = peers_report["results"]
    assert res["ticks"] == 3
    a = res["agreement"]
    for key in ("hpipm_vs_rti_xs", "hpipm_vs_rti_us", "ipopt_vs_sqp_xs", "ipopt_vs_sqp_us"):
        assert a[key]["max"] <= 1e-6, (key, a[key])
    s = res["solvers"]
    assert s["casadi_hpipm_rti"]["status"] == {"0": 3}
    assert s["ipopt"]["success"] == 3
    assert s["nmpc_jax_sqp"]["status"] == {"SUCCESS": 3}
    for name in s:
        _positive_finite_stats(s[name]["time_us"])
    for ratio in res["ratios"].values():
        assert common.finite_positive(ratio)


def test_hpipm_qp_blocks_equal_nmpc_jax_linearisation():
    loop = common.ClosedLoop(N, "float64", SOLVER.options())
    tick = loop.initial_tick()
    guess = tick.state.trajectory
    rng = np.random.default_rng(0)
    # A dynamically inconsistent point, so that b != 0 and the Jacobians are off the reference.
    xs = np.asarray(guess.xs) + 0.01 * rng.normal(size=guess.xs.shape)
    us = np.asarray(guess.us) + 5.0 * rng.normal(size=guess.us.shape)
    state = tick.state._replace(trajectory=Trajectory(jnp.asarray(xs), jnp.asarray(us)))
    qp = loop.prepare(tick.ocp, state, options=SOLVER.options()).qp
    blocks = casadi_rti.HpipmRTI(N).qp_blocks(casadi_nlp.numeric_ocp(tick.ocp), xs, us)
    for key in ("Q", "S", "R", "q", "r", "A", "B", "b", "D", "d"):
        ours = np.asarray(getattr(qp, key))[:N]
        scale = max(float(np.max(np.abs(ours))), 1.0)
        assert np.max(np.abs(blocks[key] - ours)) <= 1e-10 * scale, key
    assert np.max(np.abs(blocks["b"])) > 1e-4


def test_latency_report_schema(tmp_path):
    out = tmp_path / "latency.json"
    assert cli.main(["latency", "--N", str(N), "--dtype", "float64", "--ticks", "3",
                     "--warmup", "1", "--qp-max-iterations", "50", "--qp-tolerance", "1e-10",
                     "--warm-repeats", "2", "--packed", "--controller", "--quiet",
                     "--state-transfer", "in_place", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["schema"] == common.SCHEMA and rep["benchmark"] == "latency"
    assert MACHINE_KEYS <= set(rep["machine"])
    assert rep["machine"]["cpu_model"]
    (row,) = rep["results"]
    assert (row["N"], row["dtype"], row["ticks"]) == (N, "float64", 3)
    for key in ("prepare_us", "feedback_us", "prepare_plus_feedback_us", "rti_step_us",
                "sqp_us", "qp_iterations", "sqp_iterations", "rti_step_warm_us",
                "rti_step_over_warm", "rti_step_packed_us", "pack_us", "controller_tick_us",
                "controller_ready_us", "phased_feedback_us", "phased_prepare_us"):
        _positive_finite_stats(row[key])
    assert len(row["per_tick"]["rti_step_warm_s"]) == 3
    assert len(row["per_tick"]["rti_step_packed_s"]) == 3
    # The packed step solved every tick as the tick's own step did.
    assert row["packed_mismatches"] == 0
    # So did the controller, fed the loop's states after the loop; its output was on the device
    # before it was on the host.
    assert row["controller_mismatches"] == 0
    ticks = row["per_tick"]
    assert all(0 < r <= t for r, t in zip(ticks["controller_ready_s"], ticks["controller_tick_s"]))
    assert sum(row["rti_status"].values()) == 3
    assert sum(row["phased_status"].values()) == 3 and len(ticks["phased_feedback_s"]) == 3
    assert rep["config"]["state_transfer"] == row["state_transfer"] == "in_place"
    with pytest.raises(ValueError, match="warm_repeats"):
        latency.LatencyConfig(warm_repeats=-1)
    table = report.markdown([rep])
    assert "| 10 | float64 |" in table
    assert "warm repeats" in table and "--warm-repeats 2" in table
    assert "packed" in table and "--packed" in table
    assert "controller tick" in table and "--controller" in table
    assert "ready on the device" in table
    assert "phased controller: feedback" in table and "--state-transfer in_place" in table


def test_phases_breakdown():
    rep = phases.run(N, "float64", repeats=2, warm_ticks=1, solver=SOLVER)
    assert rep["qp_iterations"] >= 1
    for group in ("phases", "ipm_pieces"):
        for name, t in rep[group].items():
            assert common.finite_positive(t["median_us"]), (name, t)
            assert 0 < t["min_us"] <= t["median_us"], (name, t)
    assert set(rep["ipm_pieces"]) == {"barrier_hessian", "factorize", "solve_vector", "forward",
                                      "measure", "dispatch"}
    assert math.isclose(rep["ipm_pieces"]["factorize"]["per_stage_median_us"] * N,
                        rep["ipm_pieces"]["factorize"]["median_us"])


@pytest.mark.slow
def test_latency_float32():
    rep = latency.run(latency.LatencyConfig(horizons=(N,), dtypes=("float32",), ticks=2,
                                            warmup=1, sqp=False, solver=SOLVER), progress=False)
    (row,) = rep["results"]
    assert row["dtype"] == "float32"
    _positive_finite_stats(row["rti_step_us"])
    assert "sqp_us" not in row


def test_throughput_report_schema():
    """B = 2 runs; B = 4 is predicted to exceed the (tiny) time budget and is skipped."""
    config = throughput.ThroughputConfig(N=N, dtypes=("float64",), batches=(2, 4), warm_ticks=1,
                                         min_repeats=2, min_time_s=0.0, max_call_s=1e-6,
                                         solver=SOLVER)
    rep = throughput.run(config, progress=False)
    (res,) = rep["results"]
    row, skipped = res["batches"]
    assert row["status"] == "ok" and row["batch"] == 2 and row["repeats"] == 2
    for key in ("steps_per_s", "us_per_robot_step", "median_s", "compile_s"):
        assert common.finite_positive(row[key]), key
    assert row["success_fraction"] == 1.0
    mem = row["memory"]
    assert common.finite_positive(mem["device_peak_bytes"] or mem["host_peak_rss_bytes"])
    assert skipped["status"] == "skipped_time" and skipped["batch"] == 4
    full = {**rep, "command": ["x"], "schema": common.SCHEMA, "machine": common.machine_info()}
    assert "| 10 | float64 | 2 | ok |" in report.markdown([full])


def test_throughput_stops_at_memory_limit(monkeypatch):
    monkeypatch.setattr(throughput, "_memory_limit", lambda: (1024, "test limit"))
    config = throughput.ThroughputConfig(N=N, dtypes=("float64",), batches=(2, 4), warm_ticks=1,
                                         min_repeats=1, min_time_s=0.0, solver=SOLVER)
    (res,) = throughput.run(config, progress=False)["results"]
    assert [b["status"] for b in res["batches"]] == ["skipped_memory"]
    assert "test limit" in res["batches"][0]["reason"]


@pytest.mark.slow
def test_compile_cold_and_cached():
    """Two fresh processes share a cache directory: the second reads the cache."""
    rep = compile_time.run(compile_time.CompileConfig(N=N, targets=("rti_step",), repeats=1,
                                                      solver=SOLVER), progress=False)
    (row,) = rep["results"]
    cold, cached = row["cold_runs"][0], row["cached_runs"][0]
    assert cold["cache_entries_after"] > cold["cache_entries_before"]
    assert cached["cache_entries_after"] == cached["cache_entries_before"]
    assert cached["compile_s"] < cold["compile_s"]
    for run in (cold, cached):
        for key in ("lower_s", "compile_s", "first_run_s"):
            assert common.finite_positive(run[key])


def test_single_robot_floor_is_below_the_measured_time():
    from benchmarks import floor

    loop = common.ClosedLoop(N, "float64", SOLVER.options())
    last = {}
    loop.run(1, warmup=2, on_tick=lambda tick, record: last.update(tick=tick))
    tick = last["tick"]
    work = floor.qp_iteration_work(N, 8, state_constraints=SOLVER.options().qp.state_constraints)
    # The device's best product rate (at 4,096 products per call, so that the call overhead does
    # not lower it: no kernel of one robot runs faster), and prepare's FLOPs from XLA.
    rate = floor.measure_matmul_rate(floor.SINGLE_ROBOT_RATE_COUNT, np.float64,
                                     repeats=20)["flops_per_s"]
    prepare = loop.prepare.lower(tick.ocp, tick.state, options=loop.options).compile()
    prepare_flops = floor._cost(prepare, 1)["flops_per_robot"]
    out = floor.single_robot_floor(loop, tick, rate, prepare_flops, work["flops_per_robot"],
                                   repeats=3)
    # On a CPU the RTI step has no XLA loop left (the IPM and the implicit midpoint's solves are
    # native calls); XLA's IPM scans the N stages.  The SQP's while loop steps once per iteration.
    native_ipm = native.available()
    rti = out["rti_step"]
    assert (rti["loop_steps"] == 0) if native_ipm else (rti["loop_steps"] >= N), rti
    assert out["sqp"]["loop_steps"] >= out["sqp"]["loop_trips"][0] >= 1, out["sqp"]
    for name in ("rti_step", "sqp"):
        p = out[name]
        assert p["kernels"] > 100, (name, p)
        # A floor, so not above the measured time.  Both sides are timed on a machine shared
        # with the other test worker (the floor's fixed costs as the fastest of 50 runs, the
        # measured time as a median), hence the 20 % allowance; a wrong count or rate is off
        # by far more.
        assert 0 < p["launch_floor_s"] < p["floor_s"] <= 1.2 * p["measured_s"], (name, p)
    assert out["sqp"]["kernels"] > out["rti_step"]["kernels"]


def test_phases_kernel_profile(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "phases.json"
    subprocess.run([sys.executable, "-m", "benchmarks.phases", "--N", str(N), "--repeats", "2",
                    "--profile", "2", "--kernel", "xla", "--json", str(out)], check=True,
                   capture_output=True)
    prof = json.loads(out.read_text())["kernel_profile"]
    kinds = {k["kind"]: k for k in prof["kinds"]}
    # XLA's IPM: the Riccati factorisation's Cholesky runs once per stage and IPM iteration.
    assert "cholesky" in kinds and kinds["cholesky"]["calls_per_step"] >= N
    assert prof["kernel_calls_per_step"] > 10 * N
    assert abs(sum(k["share"] for k in prof["kinds"]) - 1.0) < 0.5


def test_trace_summary_of_a_gpu_run():
    """``phases.summarize_trace`` on a committed H100 trace of 10 single-robot RTI steps with
    ``riccati="pallas_parallel"`` (6 IPM iterations each): the device's events are the kernels,
    and the parallel sweeps' kernel counts follow from N = 50: per factorisation one elements
    kernel, ceil(log2 51) = 6 combination levels and one gains kernel; 6 levels for each affine
    scan (two forward passes, one vector pass and one costate recursion per iteration, and the
    costates of the initial point)."""
    import gzip

    path = RESULTS / "gpu-h100-2026-12-22-s16-trace-pallas-parallel.json.gz"
    with gzip.open(path) as f:
        prof = phases.summarize_trace(json.load(f)["traceEvents"], steps=10, top=200)
    calls = {k["kind"]: k["calls_per_step"] for k in prof["kinds"]}
    assert prof["device"] == "gpu"
    iterations = calls["_gains_kernel"]
    assert iterations == calls["_elements_kernel"] == 6
    assert calls["_combine_kernel"] == 6 * iterations
    affine = sum(c for k, c in calls.items() if k.startswith("_affine_level_kernel"))
    assert affine == 6 * (4 * iterations + 1)
    assert 0 < prof["launch_gaps_us_per_step"] < 10 * prof["kernel_us_per_step_traced"]
    assert sum(k["calls_per_step"] for k in prof["kinds"]) == prof["kernel_calls_per_step"]
    # Repeated calls on the same buffers: XLA launched its CUDA graphs and never re-recorded one.
    assert prof["graph_launch_us_per_step"] > 0 and prof["graph_update_us_per_step"] == 0


def test_trace_summary_of_closed_loop_ticks():
    """The committed H100 trace of 3 closed-loop ticks (generator, prepare, feedback, RTI step
    and plant each called on the buffers the tick made): XLA re-records its CUDA graphs
    (``command_buffer::update``), host time the repeated calls above never spend."""
    import gzip

    path = RESULTS / "gpu-h100-2026-12-22-s17-closed-loop-trace-pp.json.gz"
    with gzip.open(path) as f:
        prof = phases.summarize_trace(json.load(f)["traceEvents"], steps=3)
    assert prof["device"] == "gpu"
    assert prof["graph_update_us_per_step"] > 0.1 * prof["kernel_us_per_step_traced"]
    assert prof["graph_launch_us_per_step"] > 0
