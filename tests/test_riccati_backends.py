"""The LQ backends of the IPM (qp.riccati_parallel: associative scans; qp.riccati_pallas: fused
kernels, interpreted on CPUs) against the sequential sweeps and references.

Every backend must be the same method: every sweep equal to ``qp.riccati`` to round-off
(float64, random QPs of several sizes incl. the locomotion size and sizes that are no power of
two), the IPM on it equal to the dense reference with the same iteration count (float32 RTI on the
HyQ problem: the parametrized tests/test_rti.py::test_float32_rti_stays_close_to_float64)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax.qp import IPMOptions, riccati, solve_qp
from nmpc_jax.qp import riccati_pallas as rl
from nmpc_jax.qp import riccati_pallas_parallel as rlp
from nmpc_jax.qp import riccati_parallel as rp
from nmpc_jax.types import Status
from references import casadi_qp as cq
from test_qp import _rel

BACKENDS = {"parallel": rp, "pallas": rl, "pallas_parallel": rlp}
SIZES = [(1, 2, 1, 2), (7, 4, 2, 4), (5, 17, 3, 2), (50, 12, 12, 24)]
IDS = ["N%d-nx%d-nu%d-nc%d" % s for s in SIZES]


@functools.lru_cache(maxsize=None)
def _lq(size, seed):
    qp = cq.random_qp(np.random.default_rng(seed), *size, active=True)
    H = riccati.stage_hessians(qp.Q, qp.S, qp.R)
    h = jnp.concatenate([qp.q[:-1], qp.r], axis=-1)
    return qp, H, h, riccati.stage_dynamics(qp.A, qp.B)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("size", SIZES, ids=IDS)
def test_sweeps_equal_sequential(size, backend):
    lq = BACKENDS[backend]
    qp, H, h, M = _lq(size, 5)
    f_s, v_s = riccati.factorize(H, h, qp.Q[-1], qp.q[-1], M, qp.b)
    f_p, v_p = jax.jit(lq.factorize)(H, h, qp.Q[-1], qp.q[-1], M, qp.b)
    for name in ("P", "L_inv", "K"):
        assert _rel(getattr(f_p, name), getattr(f_s, name)) <= 1e-12, name
    assert _rel(v_p.p, v_s.p) <= 1e-12 and _rel(v_p.k, v_s.k) <= 1e-12
    # a second right-hand side through the stored factorisation, and the forward pass
    rng = np.random.default_rng(1)
    h2, q2, b2 = (jnp.asarray(rng.standard_normal(a.shape)) for a in (h, qp.q[-1], qp.b))
    w_s = riccati.solve_vector(f_s, h2, q2, M, b2)
    w_p = jax.jit(lq.solve_vector)(f_p, h2, q2, M, b2)
    assert _rel(w_p.p, w_s.p) <= 1e-12 and _rel(w_p.k, w_s.k) <= 1e-12
    xs_s, us_s = riccati.forward(f_s, w_s, M, b2, qp.x0)
    xs_p, us_p = jax.jit(lq.forward)(f_p, w_p, M, b2, qp.x0)
    assert _rel(xs_p, xs_s) <= 1e-12 and _rel(us_p, us_s) <= 1e-12


def _split_cases(sizes):
    """(size, split, backend) cases; the parallel kernels (interpreted, the slowest to compile
    here, and forming the barrier with the code of the sequential ones) in the default run on
    the first size's IPM splits only, the rest under -m slow."""
    for i, size in enumerate(sizes):
        for split in ("all", "inputs", "other"):
            for backend in ("sequential", *BACKENDS):
                slow = backend == "pallas_parallel" and (i > 0 or split == "other")
                yield pytest.param(size, split, backend, id=f"{'x'.join(map(str, size))}-"
                                   f"{split}-{backend}",
                                   marks=[pytest.mark.slow] if slow else [])


@pytest.mark.parametrize("size,split,backend", list(_split_cases([(7, 4, 2, 4), (5, 17, 3, 2)])))
def test_factorize_forms_the_barrier_hessian(size, split, backend):
    """factorize(H, ..., barrier) is the factorisation of H + G^T diag(sigma) G on the barrier's
    columns (formed here in NumPy): all of z, the inputs' block (the IPM's two cases, which the
    fused kernel forms in registers) and any other trailing block (formed before the kernel)."""
    lq = {"sequential": riccati, **BACKENDS}[backend]
    qp, H, h, M = _lq(size, 7)
    N, nx, nu, nc = size
    lo = {"all": 0, "inputs": nx, "other": 1}[split]
    rng = np.random.default_rng(11)
    G = rng.standard_normal((N, nc, nx + nu - lo))
    sigma = rng.uniform(0.1, 10.0, (N, nc))
    H_tilde = np.array(H)
    H_tilde[:, lo:, lo:] += np.einsum("kci,kc,kcj->kij", G, sigma, G)
    barrier = riccati.Barrier(jnp.asarray(G), jnp.asarray(sigma))
    f_b, v_b = jax.jit(lq.factorize)(H, h, qp.Q[-1], qp.q[-1], M, qp.b, barrier=barrier)
    f_s, v_s = riccati.factorize(jnp.asarray(H_tilde), h, qp.Q[-1], qp.q[-1], M, qp.b)
    for name in ("P", "L_inv", "K"):
        assert _rel(getattr(f_b, name), getattr(f_s, name)) <= 1e-12, name
    assert _rel(v_b.p, v_s.p) <= 1e-12 and _rel(v_b.k, v_s.k) <= 1e-12


@pytest.mark.parametrize("size,split,backend", list(_split_cases([(7, 4, 2, 4)])))
def test_sweeps_take_loop_operands(size, split, backend):
    """The blocks made once per solve by ``operands`` (padded for the fused kernels) give the
    sweeps' results on the raw arrays exactly: factorisation with each barrier split, second
    vector pass, forward pass and the costates' affine recursion."""
    lq = {"sequential": riccati, **BACKENDS}[backend]
    qp, H, h, M = _lq(size, 7)
    N, nx, nu, nc = size
    lo = {"all": 0, "inputs": nx, "other": 1}[split]
    rng = np.random.default_rng(13)
    G = jnp.asarray(rng.standard_normal((N, nc, nx + nu - lo)))
    sigma = jnp.asarray(rng.uniform(0.1, 10.0, (N, nc)))
    Phi = jnp.swapaxes(qp.A[1:], -1, -2)
    phi = jnp.asarray(rng.standard_normal((N - 1, nx)))

    def sweeps(H_, M_, G_, Phi_, QN_, x0_):
        f, v = lq.factorize(H_, h, QN_, qp.q[-1], M_, qp.b,
                            barrier=riccati.Barrier(G_, sigma))
        w = lq.solve_vector(f, 2.0 * h, qp.q[-1], M_, qp.b)
        xs, us = lq.forward(f, w, M_, qp.b, x0_)
        return f.P, f.L_inv, f.K, v.p, v.k, w.p, w.k, xs, us, lq.affine_backward(
            Phi_, phi, qp.x0[:nx])

    blocks = (H, M, G, Phi, qp.Q[-1], qp.x0)
    raw = jax.jit(sweeps)(*blocks)
    hoisted = jax.jit(lambda *a: sweeps(*lq.operands(*a)))(*blocks)
    for a, b in zip(hoisted, raw):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("backend", BACKENDS)
def test_affine_backward_equals_loop(backend):
    rng = np.random.default_rng(3)
    Phi = jnp.asarray(rng.standard_normal((9, 5, 5)) * 0.5)
    phi = jnp.asarray(rng.standard_normal((9, 5)))
    v_end = jnp.asarray(rng.standard_normal(5))
    bwd, v = [None] * 9, np.asarray(v_end)
    for k in reversed(range(9)):
        v = np.asarray(Phi[k]) @ v + np.asarray(phi[k])
        bwd[k] = v
    assert _rel(BACKENDS[backend].affine_backward(Phi, phi, v_end), np.stack(bwd)) <= 1e-13


def test_affine_scans_equal_loops():
    rng = np.random.default_rng(2)
    Phi = jnp.asarray(rng.standard_normal((9, 5, 5)) * 0.5)
    phi = jnp.asarray(rng.standard_normal((9, 5)))
    v0 = jnp.asarray(rng.standard_normal(5))
    fwd, v = [], np.asarray(v0)
    for k in range(9):
        v = np.asarray(Phi[k]) @ v + np.asarray(phi[k])
        fwd.append(v)
    assert _rel(rp.affine_forward(Phi, phi, v0), np.stack(fwd)) <= 1e-13
    bwd, v = [None] * 9, np.asarray(v0)
    for k in reversed(range(9)):
        v = np.asarray(Phi[k]) @ v + np.asarray(phi[k])
        bwd[k] = v
    assert _rel(rp.affine_backward(Phi, phi, v0), np.stack(bwd)) <= 1e-13


SEQUENTIAL = IPMOptions(max_iterations=100)
_solve = jax.jit(solve_qp, static_argnames=("options",))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("size", [(7, 4, 2, 4), (8, 12, 12, 24)], ids=["N7", "N8-locomotion"])
def test_ipm_on_backend_matches_dense_reference(size, backend):
    qp, *_ = _lq(size, 11)
    xs, us = cq.solve_qp_dense(qp)[:2]
    par = _solve(qp, options=IPMOptions(max_iterations=100, riccati=backend))
    seq = _solve(qp, options=SEQUENTIAL)
    assert int(par.status) == Status.SUCCESS
    assert int(par.stats.iterations) == int(seq.stats.iterations)
    assert _rel(par.iterate.x, xs) <= 1e-7 and _rel(par.iterate.u, us) <= 1e-7
    for name in ("x", "u", "pi", "lam"):
        assert _rel(getattr(par.iterate, name), getattr(seq.iterate, name)) <= 1e-9, name


def test_unknown_backend_is_a_value_error():
    with pytest.raises(ValueError, match="riccati must be one of"):
        IPMOptions(riccati="banded")


@pytest.mark.parametrize("backend", BACKENDS)
def test_implicit_derivatives_on_backend_equal_sequential(backend):
    """The IFT tangent (qp.implicit) solves its KKT systems with the backend of the options."""
    qp, *_ = _lq((7, 4, 2, 4), 11)
    rng = np.random.default_rng(4)
    dqp = jax.tree.map(lambda a: jnp.asarray(rng.standard_normal(a.shape)), qp)

    def jvp(options):
        return jax.jit(lambda q, d: jax.jvp(lambda q: solve_qp(q, options=options).iterate,
                                            (q,), (d,))[1])(qp, dqp)

    par, seq = jvp(IPMOptions(max_iterations=100, riccati=backend)), jvp(SEQUENTIAL)
    for name in ("x", "u", "pi", "lam"):
        assert _rel(getattr(par, name), getattr(seq, name)) <= 1e-8, name
    assert _rel(seq.u, np.zeros_like(seq.u)) > 1e-6  # a nonzero tangent was compared


def test_pallas_padding_sizes():
    assert [rl._padded(n) for n in (1, 12, 16, 17, 33)] == [16, 16, 16, 32, 64]


@pytest.mark.parametrize("backend", ["pallas", "pallas_parallel"])
def test_pallas_batch_keeps_each_problem_and_flags_an_indefinite_one(backend):
    """vmap gives the kernels a grid axis, one program per problem (times the stages, for the
    parallel kernels): each problem's factors equal its own unbatched sweep, and a problem whose
    reduced input Hessian is indefinite gets NaN factors (the IPM's failure flag) without
    changing the others."""
    probs = [_lq((6, 5, 3, 4), seed) for seed in (21, 22, 23)]
    H = jnp.stack([p[1] for p in probs])
    H = H.at[1, 2, 6, 6].set(-50.0)  # stage 2 of problem 1: R_00 very negative
    h = jnp.stack([p[2] for p in probs])
    M = jnp.stack([p[3] for p in probs])
    Q_N = jnp.stack([p[0].Q[-1] for p in probs])
    q_N = jnp.stack([p[0].q[-1] for p in probs])
    b = jnp.stack([p[0].b for p in probs])
    batched, _ = jax.vmap(BACKENDS[backend].factorize)(H, h, Q_N, q_N, M, b)
    for i in range(3):
        seq, _ = riccati.factorize(H[i], h[i], Q_N[i], q_N[i], M[i], b[i])
        if i == 1:
            assert not np.all(np.isfinite(np.asarray(seq.L_inv)))
            assert not np.all(np.isfinite(np.asarray(batched.L_inv[i])))
            continue
        assert np.all(np.isfinite(np.asarray(batched.L_inv[i])))
        for name in ("P", "L_inv", "K"):
            assert _rel(getattr(batched, name)[i], getattr(seq, name)) <= 1e-12, name


def test_auto_backend_is_pallas_on_gpus_and_sequential_elsewhere(monkeypatch):
    from nmpc_jax.qp import implicit

    assert IPMOptions().riccati == "auto"
    assert implicit.resolve_backend("auto") == ("pallas" if jax.default_backend() == "gpu"
                                                else "sequential")
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert implicit.resolve_backend("auto") == "pallas"
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    assert implicit.resolve_backend("auto") == "sequential"
    assert implicit.resolve_backend("parallel") == "parallel"


@pytest.mark.parametrize("backend", ["pallas", "pallas_parallel"])
def test_pallas_kernels_lower_to_triton_for_a_gpu(backend, monkeypatch):
    """The IPM on the fused kernels lowers for a CUDA GPU on this CPU (JAX's Triton lowering runs
    without a GPU; what would fail there, an operation Triton's lowering lacks, fails here), one
    Triton call per kernel launch site: per iteration one factorisation, one vector pass, two
    forward passes, and the costates of the two measurements (initial point and loop).  The
    parallel kernels at N = 8: 4 combination levels over the factorisation's 9 elements (the
    elements made in the first, the gains in the last); for each forward and vector pass 4
    levels over the 8 stages (the stage maps made in the first, the values read off in the
    last); 3 levels over the costates' 7."""
    monkeypatch.setattr(rl, "_on_gpu", lambda: True)
    qp, *_ = _lq((8, 12, 12, 24), 11)
    qp = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), qp)
    options = IPMOptions(riccati=backend, kernel="xla")
    lowered = jax.jit(lambda q: solve_qp(q, options=options)).trace(qp).lower(
        lowering_platforms=("cuda",))
    calls = lowered.as_text().count("__gpu$xla.gpu.triton")
    if backend == "pallas":
        assert calls == 1 + 1 + 2 + 2
    else:
        factorize, forward, vector, costates = 4, 4, 4, 3
        assert calls == factorize + 2 * forward + vector + 2 * costates
