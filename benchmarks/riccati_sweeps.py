"""Per-sweep times of the Riccati backends (``qp.riccati``, ``qp.riccati_parallel``,
``qp.riccati_pallas``) and of the batched 12 x 12 kernels they use, for B robots x N = 50 stages
(random SPD stages, float32):

    python -m benchmarks.riccati_sweeps 1 65536       # B values; one JSON line per B

Medians of 20 jitted calls each, in seconds (at B = 1 a figure includes one dispatch).
"""

from __future__ import annotations

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import solve_triangular

from nmpc_jax.qp import riccati
from nmpc_jax.qp import riccati_pallas, riccati_parallel

N, NX, NU = 50, 12, 12


def median_time(f, *args, repeats: int = 20) -> float:
    jax.block_until_ready(f(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def random_lq(batch: int, seed: int = 0):
    """Stage Hessians H (SPD), gradients h, dynamics M = [A B] close to a 40 ms SRBD step."""
    rng = np.random.default_rng(seed)
    n = NX + NU
    X = rng.standard_normal((batch, N, n, n)).astype(np.float32) * 0.3
    H = jnp.asarray(X @ np.swapaxes(X, -1, -2) + 2 * np.eye(n, dtype=np.float32))
    h = jnp.asarray(rng.standard_normal((batch, N, n)).astype(np.float32))
    A = np.eye(NX) + 0.04 * rng.standard_normal((batch, N, NX, NX))
    B = 0.01 * rng.standard_normal((batch, N, NX, NU))
    M = jnp.asarray(np.concatenate([A, B], -1).astype(np.float32))
    b = jnp.asarray(0.01 * rng.standard_normal((batch, N, NX)).astype(np.float32))
    Q_N = jnp.broadcast_to(jnp.eye(NX, dtype=jnp.float32), (batch, NX, NX))
    return H, h, Q_N, h[:, 0, :NX], M, b


def sweep_times(batch: int) -> dict:
    H, h, Q_N, q_N, M, b = random_lq(batch)
    x0 = b[:, 0]
    out = {"batch": batch, "N": N}
    for name, lq in (("sequential", riccati), ("parallel", riccati_parallel),
                     ("pallas", riccati_pallas)):
        factorize = jax.jit(jax.vmap(lq.factorize))
        factor, vector = factorize(H, h, Q_N, q_N, M, b)
        out[f"{name}_factorize_s"] = median_time(factorize, H, h, Q_N, q_N, M, b)
        out[f"{name}_solve_vector_s"] = median_time(jax.jit(jax.vmap(lq.solve_vector)),
                                                    factor, h, q_N, M, b)
        out[f"{name}_forward_s"] = median_time(jax.jit(jax.vmap(lq.forward)),
                                               factor, vector, M, b, x0)
    Z = H[..., NX:, NX:].reshape(-1, NU, NU)
    L = jnp.linalg.cholesky(Z)
    eye = jnp.broadcast_to(jnp.eye(NU, dtype=L.dtype), L.shape)
    out["cholesky_s"] = median_time(jax.jit(jnp.linalg.cholesky), Z)
    out["triangular_inverse_s"] = median_time(
        jax.jit(lambda L: solve_triangular(L, eye, lower=True)), L)
    return out


def main(argv: list[str]) -> None:
    for batch in [int(a) for a in argv] or [1]:
        print(json.dumps(sweep_times(batch)), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
