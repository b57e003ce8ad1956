"""Shared pieces: machine description, statistics, timing, and the closed-loop scenario every
benchmark runs (HyQ trotting at 0.1 m/s on flat ground, the set-up of
tests/test_closed_loop_srbd.py).

One closed-loop tick, in Python so that each phase can be timed on its own:

  reference generator (jit)  ->  OCPData (float64; cast to the solver dtype)
  rti.prepare (jit), rti.feedback (jit)       timed separately
  rti.rti_step (jit, the fused step)           timed on the same inputs
  extra measurements (SQP, peers)              ``on_tick`` callback, same inputs
  SRBD plant: ocp.step (implicit midpoint, 8 Newton iterations, float64), rti.shift (jit)

Every timed call ends with ``jax.block_until_ready``; times are wall-clock ``perf_counter``.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from nmpc_jax import controller as controller_lib
from nmpc_jax import ocp as ocp_lib
from nmpc_jax import rti, terrain
from nmpc_jax.qp import IPMOptions
from nmpc_jax.reference import gait as gait_lib
from nmpc_jax.reference import generator
from nmpc_jax.robot import HYQ_STANDING_HEIGHT, hyq_params
from nmpc_jax.types import OCPData, Status

SCHEMA = "nmpc-bench/1"
DTYPES = {"float32": jnp.float32, "float64": jnp.float64}
REPO_ROOT = Path(__file__).resolve().parent.parent
SCENARIO = "HyQ trot, v_x = 0.1 m/s, flat ground, SRBD plant (tests/test_closed_loop_srbd.py)"


# ----------------------------------------------------------------------------------------------
# Machine and run description
# ----------------------------------------------------------------------------------------------


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _meminfo(key: str) -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def available_host_memory() -> int | None:
    """MemAvailable in bytes (Linux), else None."""
    return _meminfo("MemAvailable")


def _git() -> dict:
    def run(*args):
        out = subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True, text=True,
                             timeout=10)
        return out.stdout if out.returncode == 0 else None

    try:
        commit = run("rev-parse", "HEAD")
        status = run("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "modified": None}
    modified = [line[3:] for line in status.splitlines() if line.strip()] if status else []
    info = {"commit": commit.strip() if commit else None, "modified": modified}
    # A copied working tree (a remote GPU machine) can carry stale .git metadata: the sender
    # names the commit it sent.
    sent = os.environ.get("NMPC_SOURCE_COMMIT")
    if sent:
        info = {"commit": sent, "modified": None, "reported_by_git": info["commit"]}
    return info


def machine_info() -> dict:
    """CPU, device, versions, load: everything a reader needs to compare two result files."""
    import jaxlib

    try:
        import casadi

        casadi_version = casadi.__version__
    except ImportError:
        casadi_version = None
    devices = jax.devices()
    dev = devices[0]
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "cpus": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "host_memory_bytes": _meminfo("MemTotal"),
        "load_average": list(os.getloadavg()),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": np.__version__,
        "casadi": casadi_version,
        "backend": jax.default_backend(),
        "device": {"platform": dev.platform, "kind": dev.device_kind, "count": len(devices)},
        "env": {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "XLA_FLAGS",
                                                 "JAX_PLATFORMS", "OMP_NUM_THREADS")},
        "git": _git(),
    }


# ----------------------------------------------------------------------------------------------
# Statistics and timing
# ----------------------------------------------------------------------------------------------


def summarize(values, scale: float = 1.0) -> dict:
    """median / min / max / mean / p90 / n of ``values`` times ``scale`` (e.g. 1e6 for s -> us)."""
    v = np.asarray(values, float) * scale
    if v.size == 0:
        return {"n": 0}
    return {
        "median": float(np.median(v)), "min": float(v.min()), "max": float(v.max()),
        "mean": float(v.mean()), "p90": float(np.percentile(v, 90)), "n": int(v.size),
    }


def timed(fn: Callable, *args, **kwargs):
    """(fn(*args, **kwargs) ready, wall seconds)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    return out, time.perf_counter() - t0


def timed_phased(ctrl, x):
    """A ``controller.PhasedController`` tick at ``x``: (its output, the feedback's seconds
    (state on the host to force on the host), the next preparation's seconds, dispatched and
    waited for)."""
    t0 = time.perf_counter()
    out = ctrl.feedback(x)
    t1 = time.perf_counter()
    ctrl.prepare()
    ctrl.wait_prepared()
    return out, t1 - t0, time.perf_counter() - t1


def peak_memory() -> dict:
    """Device peak bytes where the backend reports them (GPU), and the host RSS (peak and now)."""
    out = {"device_peak_bytes": None, "device_bytes_limit": None}
    stats = jax.devices()[0].memory_stats()
    if stats:
        out["device_peak_bytes"] = stats.get("peak_bytes_in_use")
        out["device_bytes_limit"] = stats.get("bytes_limit")
    out["host_peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    out["host_rss_bytes"] = _status_rss()
    return out


def _status_rss() -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def finite_positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


# ----------------------------------------------------------------------------------------------
# Solver options
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """The RTIOptions of a run (defaults: nmpc_jax's)."""

    newton_iterations: int = rti.RTIOptions().newton_iterations
    qp_max_iterations: int = rti.RTIOptions().qp.max_iterations
    qp_tolerance: float | None = rti.RTIOptions().qp.tolerance
    unroll: int = rti.RTIOptions().qp.unroll
    riccati: str = rti.RTIOptions().qp.riccati
    kernel: str = rti.RTIOptions().qp.kernel
    speculative_iterations: int = rti.RTIOptions().qp.speculative_iterations

    def options(self) -> rti.RTIOptions:
        base = rti.RTIOptions()
        return dataclasses.replace(
            base, newton_iterations=self.newton_iterations,
            qp=dataclasses.replace(base.qp, max_iterations=self.qp_max_iterations,
                                   tolerance=self.qp_tolerance, unroll=self.unroll,
                                   riccati=self.riccati, kernel=self.kernel,
                                   speculative_iterations=self.speculative_iterations),
        )


def ipm_options_dict(options: rti.RTIOptions) -> dict:
    qp: IPMOptions = options.qp
    return {"integrator": options.integrator.name.lower(),
            "newton_iterations": options.newton_iterations, "qp": dataclasses.asdict(qp)}


# ----------------------------------------------------------------------------------------------
# The scenario and the closed loop
# ----------------------------------------------------------------------------------------------


def cast(tree, dtype):
    return jax.tree.map(lambda a: jnp.asarray(a).astype(dtype), tree)


@dataclasses.dataclass
class Tick:
    """One closed-loop tick: the problem in float64 and in the solver dtype, the RTI state it
    starts from (already shifted), the state estimate, and nmpc_jax's RTI result of the tick."""

    index: int
    ocp64: OCPData
    ocp: OCPData
    state: rti.RTIState
    x0: jax.Array
    x0_64: jax.Array
    result: rti.RTIResult | None = None


class ClosedLoop:
    """The benchmark scenario at horizon N: reference generator, RTI in ``dtype``, SRBD plant."""

    def __init__(self, N: int, dtype: str = "float64", options: rti.RTIOptions | None = None,
                 velocity: float = 0.1):
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
        self.N = N
        self.dtype_name = dtype
        self.dtype = DTYPES[dtype]
        self.options = rti.RTIOptions() if options is None else options
        robot = hyq_params()
        self.model = ocp_lib.make_model_data(robot, N)
        self.weights = ocp_lib.default_weights(N)
        self.params = generator.generator_params(gait_lib.trot())
        self.ground = terrain.flat(x_range=(-1.0, 6.0), y_range=(-1.0, 1.0))
        self.command = generator.make_command((velocity, 0.0), 0.0)
        self.x_init = jnp.zeros(12).at[2].set(HYQ_STANDING_HEIGHT - 0.0275)
        self.feet_init = robot.hip_offsets.at[:, 2].set(0.0)
        self.gait_init = gait_lib.initial_state(0.0)

        self.generate = jax.jit(generator.generate, static_argnames=("horizon",))
        dt = self.dtype
        self.to_solver = jax.jit(lambda tree: cast(tree, dt))
        self.prepare = jax.jit(rti.prepare, static_argnames="options")
        self.feedback = jax.jit(rti.feedback, static_argnames="options")
        self.rti_step = jax.jit(rti.rti_step, static_argnames="options")
        self.shift = jax.jit(rti.shift)
        self.sqp = jax.jit(rti.solve_sqp,
                           static_argnames=("options", "max_iterations", "tolerance"))

        def plant(x, u, ocp):
            model0 = jax.tree.map(lambda a: a[0], ocp.model)
            stage0 = jax.tree.map(lambda a: a[0], ocp_lib.stage_slices(ocp)[2])
            return ocp_lib.step(x, u.astype(x.dtype), model0, stage0, newton_iterations=8)

        self.plant = jax.jit(plant)

    def make_ocp(self, x, feet, gait_state):
        stage, gait_next = self.generate(x, feet, self.command, gait_state, self.ground,
                                         self.model, self.params, horizon=self.N)
        return OCPData(model=self.model, weights=self.weights, stage=stage), gait_next

    def initial_tick(self) -> Tick:
        """Tick 0 without running it (the state of ``rti.init_state``)."""
        ocp64, _ = self.make_ocp(self.x_init, self.feet_init, self.gait_init)
        ocp = self.to_solver(ocp64)
        x0 = self.to_solver(self.x_init)
        return Tick(0, ocp64, ocp, rti.init_state(ocp, x0), x0, self.x_init)

    def controller(self, phased: bool = False, state_transfer: str = "auto", cls=None):
        """A ``controller.Controller`` (``PhasedController`` if ``phased``; ``cls`` if given, a
        class with their arguments) of this scenario, at its first state (the loop's RTI dtype
        and options), to be fed the loop's states."""
        if cls is None:
            cls = controller_lib.PhasedController if phased else controller_lib.Controller
        return cls(
            self.x_init, self.feet_init, self.command, self.gait_init, self.ground, self.model,
            self.weights, self.params, horizon=self.N, dtype=self.dtype, options=self.options,
            state_transfer=state_transfer)

    def warm_tick(self, warmup: int) -> Tick:
        """The tick after ``warmup`` closed-loop ticks (with its RTI result)."""
        last = {}
        self.run(1, warmup=warmup, on_tick=lambda tick, record: last.update(tick=tick))
        return last["tick"]

    def run(self, ticks: int, *, warmup: int = 0,
            on_tick: Callable[[Tick, dict], None] | None = None, progress=None) -> list[dict]:
        """Run warmup + ticks ticks; return one record per tick after the warm-up:
        prepare_s, feedback_s, rti_step_s, qp_iterations, status, and what ``on_tick`` adds."""
        x, feet, gait_state = self.x_init, self.feet_init, self.gait_init
        state = None
        records = []
        for t in range(warmup + ticks):
            ocp64, gait_next = self.make_ocp(x, feet, gait_state)
            ocp = self.to_solver(ocp64)
            x0 = self.to_solver(x)
            if state is None:
                state = rti.init_state(ocp, x0)
            jax.block_until_ready((ocp, x0, state))
            prepared, t_prepare = timed(self.prepare, ocp, state, options=self.options)
            (new_state, result), t_feedback = timed(self.feedback, prepared, x0,
                                                    options=self.options)
            _, t_step = timed(self.rti_step, ocp, state, x0, options=self.options)
            record = {
                "tick": t, "prepare_s": t_prepare, "feedback_s": t_feedback,
                "rti_step_s": t_step, "qp_iterations": int(result.stats.iterations),
                "status": int(result.status), "vx": float(x[3]),
                "load_1min": os.getloadavg()[0],
            }
            if on_tick is not None:
                on_tick(Tick(t, ocp64, ocp, state, x0, x, result), record)
            if t >= warmup:
                records.append(record)
            x = self.plant(x, result.trajectory.us[0], ocp64)
            feet = ocp64.stage.foot_positions[min(1, self.N - 1)]
            gait_state = gait_next
            state = self.shift(new_state)
            if progress is not None:
                progress.update()
        return records


def status_counts(codes) -> dict:
    out = {}
    for c in codes:
        name = Status(int(c)).name if int(c) in {s.value for s in Status} else str(int(c))
        out[name] = out.get(name, 0) + 1
    return out


def print_table(title: str, headers: list[str], rows: list[list], stream=None) -> None:
    """A plain fixed-width table."""
    stream = sys.stdout if stream is None else stream
    cells = [[_fmt(c) for c in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h)
              for i, h in enumerate(headers)]
    print(f"\n{title}", file=stream)
    print("  ".join(h.rjust(w) for h, w in zip(headers, widths)), file=stream)
    print("  ".join("-" * w for w in widths), file=stream)
    for r in cells:
        print("  ".join(c.rjust(w) for c, w in zip(r, widths)), file=stream)


def _fmt(c) -> str:
    if c is None:
        return "-"
    if isinstance(c, float):
        if not math.isfinite(c):
            return str(c)
        a = abs(c)
        if a >= 1000:
            return f"{c:,.0f}"
        if a >= 100:
            return f"{c:.0f}"
        if a >= 10:
            return f"{c:.1f}"
        if a >= 0.01 or a == 0:
            return f"{c:.2f}"
        return f"{c:.1e}"
    return str(c)


def report(benchmark: str, config, options, results: list, **extra_config) -> dict:
    """The JSON envelope every subcommand writes: its name, its configuration (with the scenario
    and the solver options) and its result rows."""
    return {
        "benchmark": benchmark,
        "config": {**dataclasses.asdict(config), "scenario": SCENARIO,
                   "options": ipm_options_dict(options), **extra_config},
        "results": results,
    }
