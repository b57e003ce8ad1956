"""The native CPU kernels: ``qp.ipm``'s whole solve as one XLA FFI call (``ocp_ipm.cc``, below),
and the batched small dense solve behind ``nmpc_jax.linalg.solve`` (``dense_solve.cc``, one call
for all of a batch's systems), both in one library.

On a CPU, XLA runs the IPM of ``qp.ipm`` as thousands of sub-microsecond kernels per iteration
(a sequential scan over the stages), and their launch costs, not the arithmetic, set its time.
``ocp_ipm.cc`` is the same algorithm, the same order of operations and the same tests, written
as dense loops over each stage's blocks: one call per QP (per batch of QPs under ``jax.vmap``).
``IPMOptions.kernel`` chooses it ("auto": this kernel on CPUs, XLA's on GPUs).

The C++ source is compiled on first use with the system's C++ compiler (``$CXX``, else ``c++``)
against the XLA FFI headers that ship with jaxlib, for the host CPU (``-march=native``), once
with the SRBD's stage sizes (nx, nu, nc) = (12, 12, 24) as compile-time constants (the loops of
its small products unrolled and vectorised: 1.4x faster per iteration than the same code with
run-time sizes, which serves every other size), and
cached in ``$NMPC_JAX_CACHE_DIR`` (default ``~/.cache/nmpc_jax``) under a key of the source, the
compiler, the flags, jaxlib's version and the CPU's feature flags.  Where no compiler works,
``available()`` is False (the reason in ``unavailable_reason()``), ``kernel="auto"`` falls back to
XLA's IPM with one warning and ``kernel="native"`` raises.  ``NMPC_JAX_NATIVE=0`` turns the kernel
off.  Results agree with XLA's IPM to round-off, iteration counts included
(``tests/test_qp_native.py``); derivatives are those of ``qp.implicit`` either way (they depend
on the solution only).
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import functools
import hashlib
import importlib.metadata
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nmpc_jax.qp.types import OCPQP, QPIterate, QPSolution
from nmpc_jax.types import NC, NU, NX, SolverStats

_HERE = Path(__file__).parent
SOURCES = (_HERE / "ocp_ipm.cc", _HERE / "dense_solve.cc")
HEADERS = (_HERE / "parallel_for.h",)
# The kernel is also compiled for the SRBD's stage sizes as constants (NMPC_STAGE_SIZES: fully
# unrollable loops); other sizes run the same code with run-time sizes.
FLAGS = ("-O3", "-march=native", "-fopenmp-simd", "-std=c++17", "-shared", "-fPIC", "-w",
         f"-DNMPC_STAGE_SIZES={NX},{NU},{NC}")
_TARGETS = {np.dtype(np.float64): ("nmpc_ocp_ipm_f64", "NmpcOcpIpmF64"),
            np.dtype(np.float32): ("nmpc_ocp_ipm_f32", "NmpcOcpIpmF32")}
_DENSE_TARGETS = {np.dtype(np.float64): ("nmpc_dense_solve_f64", "NmpcDenseSolveF64"),
                  np.dtype(np.float32): ("nmpc_dense_solve_f32", "NmpcDenseSolveF32")}
_state: dict = {}


def _cache_dir() -> Path:
    root = os.environ.get("NMPC_JAX_CACHE_DIR")
    return Path(root) if root else Path.home() / ".cache" / "nmpc_jax"


def _cpu_flags() -> str:
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    return platform.processor()


def _build_key(compiler: str) -> str:
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True,
                             check=True).stdout
    sources = [f.read_bytes().decode() for f in (*SOURCES, *HEADERS)]
    parts = [*sources, version, " ".join(FLAGS), jax.__version__,
             importlib.metadata.version("jaxlib"), platform.machine(), _cpu_flags()]
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:20]


def _build() -> Path:
    """The compiled library, built (once per key, under a file lock) if it is not cached."""
    compiler = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if not compiler:
        raise RuntimeError("no C++ compiler found (set CXX)")
    cache = _cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    lib = cache / f"ocp_ipm-{_build_key(compiler)}.so"
    if lib.exists():
        return lib
    with open(cache / "build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if lib.exists():
            return lib
        with tempfile.TemporaryDirectory(dir=cache) as tmp:
            out = Path(tmp) / lib.name
            cmd = [compiler, *FLAGS, "-I", jax.ffi.include_dir(), *map(str, SOURCES), "-o",
                   str(out)]
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode:
                raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
            os.replace(out, lib)
    return lib


def _load() -> bool:
    if "ok" in _state:
        return _state["ok"]
    _state["ok"], _state["reason"] = False, None
    if os.environ.get("NMPC_JAX_NATIVE", "1") == "0":
        _state["reason"] = "turned off by NMPC_JAX_NATIVE=0"
        return False
    try:
        lib = ctypes.cdll.LoadLibrary(str(_build()))
        for name, symbol in (*_TARGETS.values(), *_DENSE_TARGETS.values()):
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)),
                                        platform="cpu")
    except (OSError, RuntimeError, subprocess.SubprocessError) as err:
        _state["reason"] = str(err)
        return False
    _state["ok"], _state["lib"] = True, lib
    return True


def available() -> bool:
    """Whether the kernel is compiled and registered (builds it on the first call)."""
    return _load()


def unavailable_reason() -> str | None:
    """Why ``available()`` is False (None when it is True)."""
    _load()
    return _state["reason"]


@functools.cache
def warn_unavailable() -> None:
    warnings.warn(f"nmpc_jax's native CPU QP kernel is unavailable ({unavailable_reason()}); "
                  "using XLA's interior-point method, which is several times slower on a CPU.",
                  RuntimeWarning, stacklevel=3)


def solve_qp(qp: OCPQP, warm_start: QPIterate | None, *, max_iterations: int, tolerance: float,
             fraction_to_boundary: float, warm_start_floor: float,
             infeasibility_threshold: float, state_constraints: bool) -> QPSolution:
    """``ipm._solve_qp`` by the native kernel (``tolerance``: the effective tolerance).
    Vmappable (the kernel loops over the batch); CPU only."""
    if not available():
        raise ValueError(f"the native QP kernel is unavailable: {unavailable_reason()}")
    dtype = qp.q.dtype
    if np.dtype(dtype) not in _TARGETS:
        raise ValueError(f"the native QP kernel supports float32 and float64, got {dtype}.")
    n, nx = qp.b.shape[-2:]
    nu, nc = qp.r.shape[-1], qp.d.shape[-1]
    warm = warm_start is not None
    if not warm:
        warm_start = QPIterate(x=jnp.zeros((n + 1, nx), dtype), u=jnp.zeros((n, nu), dtype),
                               pi=jnp.zeros((n, nx), dtype), lam=jnp.zeros((n, nc), dtype),
                               s=jnp.zeros((n, nc), dtype))
    sds = jax.ShapeDtypeStruct
    results = (sds((n + 1, nx), dtype), sds((n, nu), dtype), sds((n, nx), dtype),
               sds((n, nc), dtype), sds((n, nc), dtype), sds((), jnp.int32), sds((), jnp.int32),
               sds((3,), dtype))
    call = jax.ffi.ffi_call(_TARGETS[np.dtype(dtype)][0], results, vmap_method="broadcast_all")
    x, u, pi, lam, s, status, iterations, stats = call(
        *qp, *warm_start,
        max_iterations=np.int64(max_iterations), tol=np.float64(tolerance),
        tau=np.float64(fraction_to_boundary), warm_start_floor=np.float64(warm_start_floor),
        infeasibility_threshold=np.float64(infeasibility_threshold),
        state_constraints=np.int64(bool(state_constraints)), warm=np.int64(warm),
    )
    return QPSolution(
        iterate=QPIterate(x=x, u=u, pi=pi, lam=lam, s=s), status=status,
        stats=SolverStats(iterations=iterations, primal_residual=stats[..., 0],
                          dual_residual=stats[..., 1], complementarity=stats[..., 2]),
    )


def dense_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """x with a x = b for a (..., n, n), b (..., n, k) of equal leading shape, by the native
    kernel (``dense_solve.cc``: Gaussian elimination with partial pivoting per system).
    Vmappable; CPU only; not differentiable by itself (``nmpc_jax.linalg.solve`` wraps it)."""
    if not available():
        raise ValueError(f"the native kernels are unavailable: {unavailable_reason()}")
    dtype = np.dtype(a.dtype)
    if dtype not in _DENSE_TARGETS or np.dtype(b.dtype) != dtype:
        raise ValueError(f"dense_solve supports float32 and float64 (equal dtypes), got "
                         f"{a.dtype} and {b.dtype}.")
    call = jax.ffi.ffi_call(_DENSE_TARGETS[dtype][0], jax.ShapeDtypeStruct(b.shape, b.dtype),
                            vmap_method="broadcast_all")
    return call(a, b)
