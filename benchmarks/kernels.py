"""How many kernels a compiled program launches, and the least time that many launches take.

XLA runs a jitted program as a sequence of kernels (CPU: thunks; GPU: CUDA kernels and library
calls), each with a fixed cost of its own whatever its arithmetic, and every step of a while loop
(a ``lax.scan`` is one) adds the cost of its loop condition.  For one robot the RTI's kernels are
tiny, so these fixed costs weigh as much as its FLOPs.  This module counts them in the optimised
HLO of the compiled program and measures them on the device:

* ``count_kernels(hlo_text)``: every instruction that is a kernel (fusions, dots, custom calls,
  copies, ...; not parameters, constants, tuples, bitcasts), loops with a known trip count
  (scans) expanded, and the loops whose trip count depends on the data (the IPM's and SQP's
  while loops) kept as a tree, one count per execution of their body;
* ``executed(count, trips)``: the totals for given executions of the data-dependent loops (the
  measured IPM / SQP iterations);
* ``measure_launch_costs``: scans of N and 2 N steps whose body makes k 12 x 12 matrix-vector
  products, each using the previous one's result or all using the carry, for several k; the
  least-squares fit of their fastest times against the kernels and loop steps each launches
  (counted by ``count_kernels`` on that very program) gives the fixed cost of a kernel and of a
  loop step.

The launch floor of a program is kernels x per-kernel cost + loop steps x per-step cost: what
it would take if each of its kernels cost no more than a 12 x 12 matrix-vector product.  The
smaller per-kernel cost of the dependent and the independent chains is used, so a runtime that
overlaps independent kernels (XLA's CPU thread pool) still gets a lower bound.
"""

from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common

# Instructions that launch nothing: they name buffers XLA already has.
_FREE = frozenset({"parameter", "constant", "get-tuple-element", "tuple", "bitcast",
                   "after-all", "partition-id", "replica-id", "opt-barrier"})
_COMPUTATION = re.compile(r"^(ENTRY )?%(\S+) \(.*\{\s*$")
_INSTRUCTION = re.compile(r"^\s+(?:ROOT )?%\S+ = (.*)$")
_OPCODE = re.compile(r"\s([a-z][a-z0-9-]*)\(")


@dataclasses.dataclass
class KernelCount:
    """Kernels and loop steps of one execution of a computation: ``kernels`` and ``loop_steps``
    include every loop with a known trip count; ``loops`` are the data-dependent while loops
    inside, each a KernelCount of one execution of its body (condition included), whose
    condition also runs once more on exit (``exit_kernels``)."""

    kernels: int = 0
    loop_steps: int = 0
    by_opcode: dict = dataclasses.field(default_factory=dict)
    loops: list = dataclasses.field(default_factory=list)
    name: str = ""
    exit_kernels: int = 0


def _parse(text: str) -> tuple[dict, str]:
    computations, entry, current = {}, None, None
    for line in text.splitlines():
        m = _COMPUTATION.match(line)
        if m:
            current = m.group(2)
            computations[current] = []
            if m.group(1):
                entry = current
            continue
        if line.startswith("}"):
            current = None
            continue
        if current is None:
            continue
        m = _INSTRUCTION.match(line)
        if m:
            op = _OPCODE.search(" " + m.group(1))
            computations[current].append((op.group(1) if op else "?", m.group(1)))
    if entry is None:
        raise ValueError("no ENTRY computation in the HLO text")
    return computations, entry


def _attr(rest: str, key: str) -> str:
    m = re.search(key + r"=%([\w.\-]+)", rest)
    if not m:
        raise ValueError(f"HLO instruction without {key}: {rest[:200]}")
    return m.group(1)


def _count(computations: dict, name: str) -> KernelCount:
    out = KernelCount(name=name)

    def add(sub: KernelCount, times: int):
        out.kernels += times * sub.kernels
        out.loop_steps += times * sub.loop_steps
        for op, n in sub.by_opcode.items():
            out.by_opcode[op] = out.by_opcode.get(op, 0) + times * n
        if sub.loops and times != 1:
            # A data-dependent loop inside a loop of known trip count: its executions per
            # outer execution are not known from the program alone.
            raise ValueError(f"data-dependent loop nested in a counted loop ({name})")
        out.loops.extend(sub.loops)

    for op, rest in computations[name]:
        if op in _FREE:
            continue
        if op == "while":
            body = _count(computations, _attr(rest, "body"))
            cond = _count(computations, _attr(rest, "condition"))
            trips = re.search(r'known_trip_count":\{"n":"(\d+)"', rest)
            if trips:
                n = int(trips.group(1))
                add(body, n)
                add(cond, n + 1)
                out.loop_steps += n
            else:
                by_opcode = dict(body.by_opcode)
                for k, v in cond.by_opcode.items():
                    by_opcode[k] = by_opcode.get(k, 0) + v
                out.loops.append(KernelCount(
                    kernels=body.kernels + cond.kernels,
                    loop_steps=body.loop_steps + cond.loop_steps + 1, by_opcode=by_opcode,
                    loops=body.loops + cond.loops, name=body.name, exit_kernels=cond.kernels))
            continue
        if op in ("call", "async-start"):
            target = re.search(r"(?:to_apply|calls)=%([\w.\-]+)", rest)
            if target:
                add(_count(computations, target.group(1)), 1)
                continue
        if op == "conditional":
            branches = re.findall(r"%([\w.\-]+)", rest.split("branch_computations=")[-1]
                                  .split("}")[0]) if "branch_computations" in rest else []
            subs = [_count(computations, b) for b in branches]
            out.kernels += 1
            if subs:
                add(max(subs, key=lambda s: s.kernels), 1)
            continue
        out.kernels += 1
        out.by_opcode[op] = out.by_opcode.get(op, 0) + 1
    return out


def count_kernels(hlo_text: str) -> KernelCount:
    """The kernel tree of an optimised HLO module (``compiled.as_text()``)."""
    computations, entry = _parse(hlo_text)
    return _count(computations, entry)


def executed(count: KernelCount, trips: list[int]) -> dict:
    """Kernels and loop steps of one run, given the total executions of the data-dependent
    loops' bodies by nesting depth (``trips[0]`` for the outermost loop, ``trips[1]`` for the
    loop inside it over all its outer iterations, ...).  Each depth must hold one loop."""
    kernels, steps = count.kernels, count.loop_steps
    level, depth = count.loops, 0
    while level:
        if len(level) != 1:
            raise ValueError(f"{len(level)} data-dependent loops at depth {depth}; expected 1")
        if depth >= len(trips):
            raise ValueError(f"no trip count given for the loop at depth {depth}")
        loop, n = level[0], int(trips[depth])
        kernels += n * loop.kernels + loop.exit_kernels
        steps += n * loop.loop_steps
        level, depth = loop.loops, depth + 1
    return {"kernels": int(kernels), "loop_steps": int(steps)}


def program_counts(fn, *args, **kwargs) -> KernelCount:
    """``count_kernels`` of ``jax.jit(fn)`` compiled for these arguments (``fn`` may be jitted)."""
    jitted = fn if hasattr(fn, "lower") else jax.jit(fn)
    return count_kernels(jitted.lower(*args, **kwargs).compile().as_text())


def _chain_point(N: int, k: int, dtype, repeats: int, dependent: bool) -> dict:
    """One scan of N steps whose body makes k 12 x 12 matrix-vector products, each using the
    previous one's result (``dependent``) or all using the carry (independent: a runtime that
    runs kernels concurrently may overlap them)."""
    nx = 12
    mats = jax.random.normal(jax.random.PRNGKey(3), (N, k, nx, nx), dtype) / nx

    def sweep(m, v):
        def body(c, a):
            outs = []
            for j in range(a.shape[0]):
                # The barrier keeps each product its own kernel: without it XLA's GPU fusion
                # turns a dependent chain into one fusion that recomputes every producer (its
                # compile did not end in 200 s at 8 products).
                outs.append(jax.lax.optimization_barrier(
                    a[j] @ (outs[-1] if dependent and outs else c)))
            return outs[-1], jnp.stack([o[0] for o in outs])
        return jax.lax.scan(body, v, m)

    v = jnp.ones((nx,), dtype)
    fn = jax.jit(sweep).lower(mats, v).compile()   # compiled once: counted and timed
    count = count_kernels(fn.as_text())
    jax.block_until_ready(fn(mats, v))
    # The fastest of the repeats: the least these launches can cost (a lower floor).
    t = float(np.min([common.timed(fn, mats, v)[1] for _ in range(max(repeats, 50))]))
    return {"chain": k, "dependent": dependent, "kernels": count.kernels,
            "loop_steps": count.loop_steps, "s": t}


def fit_launch_costs(rows: list) -> dict:
    """Least-squares s = kernels x s_per_kernel + loop_steps x s_per_loop_step over ``rows``
    (dicts with "kernels", "loop_steps", "s"); ``determined`` is False where the kernels
    (nearly) follow the loop steps, so that the split between the two costs is set by noise:
    the smaller singular value of the column-normalised counts below 1 % of the larger (GPU
    scans of independent products, fused into one kernel: 0.16 %; the chains of dependent
    products: 23-33 %)."""
    a = np.array([[r["kernels"], r["loop_steps"]] for r in rows], float)
    y = np.array([r["s"] for r in rows], float)
    (per_kernel, per_step), *_ = np.linalg.lstsq(a, y, rcond=None)
    scaled = a / np.linalg.norm(a, axis=0)
    singular = np.linalg.svd(scaled, compute_uv=False)
    return {"s_per_kernel": float(per_kernel), "s_per_loop_step": float(per_step),
            "determined": bool(singular[-1] > 1e-2 * singular[0])}


def measure_launch_costs(N: int, dtype, repeats: int, chain=(2, 8, 16)) -> dict:
    """Fixed cost of a loop step and of a kernel on this device (module docstring): the
    least-squares fit s = kernels x s_per_kernel + loop_steps x s_per_loop_step over scans of
    N and 2 N steps with dependent and with independent products; the smaller per-kernel
    cost of the two kinds whose fit is determined (``fit_launch_costs``) is kept."""
    points, fits = [], {}
    for dependent in (True, False):
        rows = [_chain_point(n, k, dtype, repeats, dependent) for n in (N, 2 * N) for k in chain]
        fits["dependent" if dependent else "independent"] = fit_launch_costs(rows)
        points += rows
    # A fit counts where the scans separate the two costs and neither comes out negative (on a
    # GPU, XLA fuses the independent products into one kernel whatever their number, so that
    # chain's kernels only follow its loop steps).
    usable = [f for f in fits.values() if f["determined"] and f["s_per_loop_step"] >= 0
              and f["s_per_kernel"] > 0] or list(fits.values())
    best = min(usable, key=lambda f: f["s_per_kernel"])
    return {"N": N, "points": points, "fits": fits,
            "s_per_kernel": max(best["s_per_kernel"], 0.0),
            "s_per_loop_step": max(best["s_per_loop_step"], 0.0)}


def launch_floor(counts: dict, costs: dict) -> float:
    """Seconds the ``executed`` counts take at the ``measure_launch_costs`` rates."""
    return counts["kernels"] * costs["s_per_kernel"] + counts["loop_steps"] * costs[
        "s_per_loop_step"]
