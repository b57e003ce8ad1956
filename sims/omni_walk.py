"""Omni-directional walk (paper VIII-C1, Figs. 13-15): HyQ in MJX under the NMPC + WBC follows
forward / backward, lateral, then turning commands.

Command schedule (horizontal frame, crawl gait of Fig. 6), each segment ``--segment`` s long
after 0.2 s of standing: v_x = +v, v_x = -v, v_y = +v/2, v_y = -v/2, omega_z = +w, omega_z = -w.
The segments (one trial each, with its own command schedule) run as one vmapped batch when
``--split`` is given, otherwise the whole schedule is one trial.

Checks (JSON): no fall; the actual CoM follows the plan (RMS of planned minus actual: x-y
position, horizontal velocities, yaw, yaw rate); per segment the mean velocity follows the
command (within 35 % of the commanded value or 0.02 m/s / 0.02 rad/s, after 1 s of each
segment).  Plots: CoM x-y and yaw (Fig. 13), velocities (Fig. 14), one gait cycle of f_z
(WBC, planned, reference; Fig. 15).

    python sims/omni_walk.py --out outputs                   # 6 segments of 4 s (24.2 s)
    python sims/omni_walk.py --segment 2.5 --out outputs     # shorter
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from nmpc_jax import model, render  # noqa: E402
from nmpc_jax.reference import gait as gait_lib  # noqa: E402
from nmpc_jax.robot import LEG_NAMES  # noqa: E402
from nmpc_jax.sim import budget, metrics, rollout  # noqa: E402

START_DELAY = 0.2


def schedule(v: float, w: float):
    return [("forward", (v, 0.0, 0.0)), ("backward", (-v, 0.0, 0.0)),
            ("left", (0.0, v / 2, 0.0)), ("right", (0.0, -v / 2, 0.0)),
            ("turn_left", (0.0, 0.0, w)), ("turn_right", (0.0, 0.0, -w))]


def segment_checks(log, segments, segment_s: float) -> dict:
    t = np.asarray(log.time)
    state = np.asarray(log.state)
    vel = np.asarray(metrics.horizontal_velocity(jnp.asarray(state[:, 3:6]),
                                                 jnp.asarray(state[:, 8])))
    omega_z = np.gradient(np.unwrap(state[:, 8]), t)
    out = {}
    for i, (name, cmd) in enumerate(segments):
        t0 = START_DELAY + i * segment_s
        sel = (t >= t0 + 1.0) & (t < t0 + segment_s)
        actual = np.array([vel[sel, 0].mean(), vel[sel, 1].mean(), omega_z[sel].mean()])
        tol = np.maximum(0.35 * np.abs(cmd), 0.02)
        out[name] = {"command": list(cmd), "mean_actual": actual.tolist(),
                     "follows_command": bool(np.all(np.abs(actual - np.asarray(cmd)) <= tol))}
    return out


def tracking(log) -> dict:
    state = np.asarray(log.state)
    planned = np.asarray(log.planned_state)
    vel = np.asarray(metrics.horizontal_velocity(jnp.asarray(state[:, 3:6]),
                                                 jnp.asarray(state[:, 8])))
    pvel = np.asarray(metrics.horizontal_velocity(jnp.asarray(planned[:, 3:6]),
                                                  jnp.asarray(planned[:, 8])))
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
    return {
        "rms_position_xy_m": rms(planned[:, 0:2] - state[:, 0:2]),
        "rms_velocity_xy_m_s": rms(pvel - vel),
        "rms_yaw_rad": rms(np.angle(np.exp(1j * (planned[:, 8] - state[:, 8])))),
        "rms_yaw_rate_rad_s": rms(planned[:, 11] - state[:, 11]),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--v", type=float, default=0.1, help="forward / backward speed [m/s]")
    parser.add_argument("--w", type=float, default=0.15, help="turning rate [rad/s]")
    parser.add_argument("--segment", type=float, default=4.0, help="segment length [s]")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs"))
    budget.add_timing_argument(parser, 100)
    parser.add_argument("--video", type=pathlib.Path, default=None, help=render.VIDEO_HELP)
    args = parser.parse_args(argv)
    if args.segment < 1.5:
        parser.error("--segment must be at least 1.5 s")
    segments = schedule(args.v, args.w)
    seconds = START_DELAY + len(segments) * args.segment
    m = model.load_model("flat")
    ticks = int(np.ceil(seconds / 0.04))
    config = rollout.SimConfig(ticks=ticks, log_every=1)
    run = jax.jit(rollout.make_rollout(m, config))
    controller = rollout.default_controller(m, gait_lib.walk())
    trial = rollout.make_trial(
        [(0.0, 0.0, 0.0)] + [c for _, c in segments],
        command_times=[0.0] + [START_DELAY + i * args.segment for i in range(len(segments))])
    log, compile_s, run_s = rollout.compile_and_run(run, trial, controller)
    if args.video:
        render.render_log(m, log, args.video, trial=trial, speed=2.0)

    s = rollout.summarize(log, settle_time=1.0)
    seg = segment_checks(log, segments, args.segment)
    trk = tracking(log)
    checks = {
        "no_fall": not s["fell"],
        "actual_follows_planned": trk["rms_position_xy_m"] < 0.02
        and trk["rms_velocity_xy_m_s"] < 0.05 and trk["rms_yaw_rad"] < 0.02,
        **{f"{k}_follows_command": v["follows_command"] for k, v in seg.items()},
        "grf_inside_pyramid_planned_and_wbc": s["max_cone_violation_planned_N"] <= 1e-6
        and s["max_cone_violation_wbc_N"] <= 1e-6,
    }
    result = {
        "scenario": {"segments": [[n, list(c)] for n, c in segments],
                     "segment_s": args.segment, "seconds": ticks * 0.04},
        "checks": checks, "all_passed": bool(all(checks.values())),
        "tracking_planned_vs_actual": trk, "segments": seg,
        "metrics": s,
        "timing": {"compile_s": compile_s, "run_s": run_s,
                   "simulated_s_per_wall_s": ticks * 0.04 / run_s,
                   "device": str(jax.devices()[0])},
    }

    if args.timing_ticks > 0:
        result["realtime"] = budget.replay_timing(m, config, trial, controller, log,
                                                  ticks=args.timing_ticks)
    args.out.mkdir(parents=True, exist_ok=True)
    t = np.asarray(log.time)
    state, planned = np.asarray(log.state), np.asarray(log.planned_state)
    cmd = np.asarray(log.command)
    yaw_ref = np.concatenate([[0.0], np.cumsum(cmd[1:, 2] * np.diff(t))])
    vel = np.asarray(metrics.horizontal_velocity(jnp.asarray(state[:, 3:6]),
                                                 jnp.asarray(state[:, 8])))
    pvel = np.asarray(metrics.horizontal_velocity(jnp.asarray(planned[:, 3:6]),
                                                  jnp.asarray(planned[:, 8])))
    fig, axes = plt.subplots(3, 2, figsize=(13, 10))
    for ax, j, label in ((axes[0, 0], 0, "CoM x [m]"), (axes[1, 0], 1, "CoM y [m]")):
        ax.plot(t, state[:, j], label="actual")
        ax.plot(t, planned[:, j], ":", c="tab:red", label="planned")
        ax.set_ylabel(label)
    axes[2, 0].plot(t, np.unwrap(state[:, 8]), label="actual")
    axes[2, 0].plot(t, np.unwrap(planned[:, 8]), ":", c="tab:red", label="planned")
    axes[2, 0].plot(t, yaw_ref, "--", c="tab:green", label="reference (integrated command)")
    axes[2, 0].set_ylabel("yaw [rad]")
    for ax, a, p, c, label in ((axes[0, 1], vel[:, 0], pvel[:, 0], cmd[:, 0], "H v_x [m/s]"),
                               (axes[1, 1], vel[:, 1], pvel[:, 1], cmd[:, 1], "H v_y [m/s]"),
                               (axes[2, 1], state[:, 11], planned[:, 11], cmd[:, 2],
                                "omega_z (body z) [rad/s]")):
        ax.plot(t, a, lw=0.7, label="actual")
        ax.plot(t, p, ":", c="tab:red", lw=0.8, label="planned")
        ax.plot(t, c, "--", c="tab:green", label="reference")
        ax.set_ylabel(label)
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        ax.set_xlabel("time [s]")
    fig.suptitle(f"Omni-directional walk (Figs. 13-14), all checks passed: {result['all_passed']}")
    fig.tight_layout()
    fig.savefig(args.out / "omni_walk.png", dpi=100)

    # Fig. 15: one gait cycle (2 s) of f_z during the forward segment.
    cycle = float(controller.generator.gait.cycle_time)
    t0 = START_DELAY + 1.5
    sel = (t >= t0) & (t < t0 + cycle)
    tick_t = np.asarray(log.tick_time)
    tsel = (tick_t >= t0) & (tick_t < t0 + cycle)
    flags = np.asarray(log.planned_flags)[tsel]
    mg = float(model.srbd_parameters(m).robot.mass) * 9.81
    reference = flags * mg / np.maximum(flags.sum(-1, keepdims=True), 1)
    fig2, axes2 = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    for i, ax in enumerate(axes2):
        ax.plot(t[sel], np.asarray(log.wbc_forces)[sel, 3 * i + 2], c="tab:green",
                label="WBC f^d_z")
        ax.step(tick_t[tsel], np.asarray(log.planned_forces)[tsel, 3 * i + 2], ":", c="tab:red",
                where="post", label="planned u_0 z")
        ax.step(tick_t[tsel], reference[:, i], "--", c="tab:blue", where="post",
                label="reference m g / n_stance")
        ax.set_ylabel(f"{LEG_NAMES[i]} f_z [N]")
        ax.grid(alpha=0.3)
    axes2[0].legend(fontsize=7)
    axes2[-1].set_xlabel("time [s]")
    fig2.suptitle("GRFs over one gait cycle (Fig. 15)")
    fig2.tight_layout()
    fig2.savefig(args.out / "omni_walk_grf_cycle.png", dpi=100)
    (args.out / "omni_walk.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
