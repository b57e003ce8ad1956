"""Closed-loop gradient check: d(velocity-tracking loss of an MJX rollout) / d(log NMPC weights)
by automatic differentiation (implicit QP derivatives per solve) against central differences.

The rollout is the full stack of ``nmpc_jax.sim.rollout`` (RTI 25 Hz, WBC 250 Hz, MJX 1 kHz,
crawl at ``--vx``).  Parameters theta: log-scales of weight groups of Table 2 (default Q_v, Q_Phi,
Q_omega, R), the same at every stage; loss: the mean over the log of (v_x - v_cmd)^2 + v_y^2 +
(omega_z - omega_cmd)^2.  Modes:

  forward  jax.jvp along each unit vector (vmapped); MJX keeps its iterative solver (4 Newton
           iterations in a while loop, differentiated by forward mode);
  reverse  jax.grad; needs a loop-free MJX solver, so the plant runs 1 Newton iteration without
           warm start (``reverse_mode_model``) - compared with the default plant in the JSON.

Central differences at every ``--eps`` are evaluated in one vmapped batch.  A difference can only
be compared with the derivative if theta +- eps lie on the same smooth piece of the closed loop:
the JSON records, per parameter and eps, whether every discrete event (measured contacts,
gait re-synchronisation, RTI / WBC QP status and IPM iteration counts) is identical in the
two runs.  Writes ``closed_loop_gradient<tag>.json`` to --out.

    python sims/closed_loop_gradient.py --seconds 0.12 --out outputs            # CPU, minutes
    python sims/closed_loop_gradient.py --seconds 2 --mode reverse --out outputs
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from nmpc_jax import model, rti  # noqa: E402
from nmpc_jax.qp import IPMOptions  # noqa: E402
from nmpc_jax.reference import gait as gait_lib  # noqa: E402
from nmpc_jax.sim import rollout  # noqa: E402

# Weight groups: (field of Weights, columns).
GROUPS = {
    "Q_p": ("state", slice(0, 3)),
    "Q_v": ("state", slice(3, 6)),
    "Q_Phi": ("state", slice(6, 9)),
    "Q_omega": ("state", slice(9, 12)),
    "R": ("force", slice(0, 12)),
    "P": ("robustness", slice(0, 12)),
}
EVENT_FIELDS = ("measured_contacts", "contact_flags", "rti_status", "qp_iterations",
                "wbc_qp_status", "gait_phase")


def reverse_mode_model(mj_model: mujoco.MjModel) -> mujoco.MjModel:
    """The plant for reverse mode: MJX's solver without its while loop (one Newton iteration)
    and without warm start (with warm start one iteration's gradients are wrong, NOTES-stack)."""
    mj_model.opt.iterations = 1
    mj_model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_WARMSTART
    return mj_model


def scaled_weights(weights, groups, theta):
    """Weights with group g multiplied by exp(theta_g)."""
    for g, t in zip(groups, theta):
        field, cols = GROUPS[g]
        a = getattr(weights, field)
        weights = weights._replace(**{field: a.at[..., cols].multiply(jnp.exp(t))})
    return weights


def tracking_loss(log: rollout.SimLog) -> jax.Array:
    v = log.state[:, 3:5]
    omega_z = log.qvel_base[:, 5]
    return jnp.mean((v[:, 0] - log.command[:, 0]) ** 2 + (v[:, 1] - log.command[:, 1]) ** 2
                    + (omega_z - log.command[:, 2]) ** 2)


def build(seconds: float, vx: float, mode: str, groups, qp_tolerance: float):
    m = model.load_model("flat")
    if mode == "reverse":
        m = reverse_mode_model(m)
    ticks = max(1, int(round(seconds / 0.04)))
    config = rollout.SimConfig(
        ticks=ticks, rti=rti.RTIOptions(qp=IPMOptions(max_iterations=100,
                                                      tolerance=qp_tolerance)))
    run = rollout.make_rollout(m, config)
    controller = rollout.default_controller(m, gait_lib.walk())
    trial = rollout.make_trial(((vx, 0.0, 0.0),))

    def simulate(theta):
        c = controller._replace(weights=scaled_weights(controller.weights, groups, theta))
        log = run(trial, c)
        return tracking_loss(log), log

    return simulate, ticks


def gradient_fn(simulate, k: int, mode: str):
    loss = lambda theta: simulate(theta)[0]  # noqa: E731
    if mode == "reverse":
        return jax.grad(loss)

    def forward(theta):
        basis = jnp.eye(k, dtype=theta.dtype)
        return jax.vmap(lambda v: jax.jvp(loss, (theta,), (v,))[1])(basis)

    return forward


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.12, help="simulated time [s]")
    parser.add_argument("--vx", type=float, default=0.1, help="forward command [m/s]")
    parser.add_argument("--mode", choices=("forward", "reverse"), default="forward")
    parser.add_argument("--groups", nargs="+", choices=sorted(GROUPS),
                        default=["Q_v", "Q_Phi", "Q_omega", "R"])
    parser.add_argument("--eps", type=float, nargs="+", default=[1e-4, 1e-5, 1e-6])
    parser.add_argument("--qp-tolerance", type=float, default=1e-10,
                        help="IPM tolerance of the RTI (tight, so differences are not noise)")
    parser.add_argument("--tag", default="")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs"))
    args = parser.parse_args(argv)
    groups = tuple(args.groups)
    k = len(groups)
    simulate, ticks = build(args.seconds, args.vx, args.mode, groups, args.qp_tolerance)
    theta0 = jnp.zeros(k)

    t0 = time.perf_counter()
    grad = np.asarray(jax.block_until_ready(jax.jit(gradient_fn(simulate, k, args.mode))(theta0)))
    t_grad = time.perf_counter() - t0

    # theta0 and every theta0 +- eps e_i, in one batch.
    thetas = [np.zeros(k)] + [s * e * np.eye(k)[i] for e in args.eps for i in range(k)
                              for s in (1.0, -1.0)]
    t0 = time.perf_counter()
    values, logs = jax.block_until_ready(jax.jit(jax.vmap(simulate))(jnp.asarray(thetas)))
    t_fd = time.perf_counter() - t0
    values = np.asarray(values)
    events = {f: np.asarray(getattr(logs, f)) for f in EVENT_FIELDS}

    checks = []
    grad_norm = max(float(np.linalg.norm(grad)), 1e-300)
    j = 1
    for e in args.eps:
        for i, g in enumerate(groups):
            plus, minus = j, j + 1
            j += 2
            fd = (values[plus] - values[minus]) / (2 * e)
            same = all(np.array_equal(events[f][plus], events[f][minus])
                       and np.array_equal(events[f][plus], events[f][0]) for f in EVENT_FIELDS)
            checks.append({
                "group": g, "eps": e, "ad": float(grad[i]), "fd": float(fd),
                "rel_error": float(abs(grad[i] - fd) / max(abs(fd), 1e-12)),
                "error_over_gradient_norm": float(abs(grad[i] - fd) / grad_norm),
                "events_identical": bool(same),
            })
    base = jax.tree.map(lambda a: np.asarray(a[0]), logs)
    summary = rollout.summarize(base, settle_time=0.0)
    result = {
        "mode": args.mode, "seconds": ticks * 0.04, "ticks": ticks, "vx": args.vx,
        "groups": list(groups), "loss": float(values[0]), "gradient": grad.tolist(),
        "checks": checks,
        "max_rel_error_events_identical": max(
            [c["rel_error"] for c in checks if c["events_identical"]], default=None),
        "max_error_over_gradient_norm_events_identical": max(
            [c["error_over_gradient_norm"] for c in checks if c["events_identical"]],
            default=None),
        "contact_changes": int(np.sum(np.abs(np.diff(events["measured_contacts"][0], axis=0)))),
        "fell": summary["fell"], "rti_failures": summary["rti_failures"],
        "wbc_qp_failures": summary["wbc_qp_failures"],
        "wall_s": {"gradient_compile_and_run": t_grad, "differences_compile_and_run": t_fd},
        "device": str(jax.devices()[0]),
    }
    if args.mode == "reverse":
        # How far the loop-free plant is from the default one (4 Newton iterations, warm start).
        default_sim, _ = build(args.seconds, args.vx, "forward", groups, args.qp_tolerance)
        value_default, log_default = jax.jit(default_sim)(theta0)
        result["default_plant_loss"] = float(value_default)
        result["max_state_difference_vs_default_plant"] = float(
            np.max(np.abs(np.asarray(log_default.state) - base.state)))
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"closed_loop_gradient{args.tag}.json"
    path.write_text(json.dumps(result, indent=2))
    for c in checks:
        print(f"{c['group']:8s} eps {c['eps']:.0e}  ad {c['ad']:+.9e}  fd {c['fd']:+.9e}  "
              f"rel {c['rel_error']:.1e}  events identical: {c['events_identical']}")
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
