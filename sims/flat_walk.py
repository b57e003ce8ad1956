"""HyQ crawling on flat ground in MJX under the NMPC + WBC (issue 5: flat walk).

The full stack at the paper's rates (physics / PD 1 kHz, WBC 250 Hz, RTI 25 Hz, N = 50) from the
MJCF's standing pose: crawl (the walk gait of Fig. 6) at v_x = 0.1 m/s for 10 s.  Checks (issue
5): no fall (base height > 0.35 m, |roll|, |pitch| < 0.5 rad), mean v_x within 20 % of the
command (after ``--settle`` seconds), GRFs inside the friction pyramid (planned u_0 and WBC f^d
with the controller's mu; simulated contact forces reported).  Writes a PNG and a JSON to --out.

    python sims/flat_walk.py --out outputs                 # crawl, 0.1 m/s, 10 s
    python sims/flat_walk.py --gait stand --vx 0 --seconds 5 --out outputs   # standing check
    python sims/flat_walk.py --push 0 200 0 --seconds 6 --tag _push --out outputs  # Fig. 12
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from nmpc_jax import model, render  # noqa: E402
from nmpc_jax.reference import gait as gait_lib  # noqa: E402
from nmpc_jax.robot import LEG_NAMES  # noqa: E402
from nmpc_jax.sim import budget, rollout  # noqa: E402

GAITS = {"crawl": gait_lib.walk, "trot": gait_lib.trot, "stand": gait_lib.stand}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gait", choices=sorted(GAITS), default="crawl")
    parser.add_argument("--vx", type=float, default=0.1, help="forward velocity command [m/s]")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--settle", type=float, default=2.0,
                        help="start of the window of the mean-velocity check [s]")
    parser.add_argument("--start-delay", type=float, default=0.2,
                        help="the command is 0 before this time [s]")
    parser.add_argument("--push", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                        metavar=("FX", "FY", "FZ"), help="push on the trunk, world frame [N]")
    parser.add_argument("--push-start", type=float, default=2.0, help="[s]")
    parser.add_argument("--push-duration", type=float, default=1.0, help="[s]")
    parser.add_argument("--force-z-weight-scale", type=float, default=1.0,
                        help="factor on R_z of Table 2 (Fig. 12 lowers it 100x)")
    parser.add_argument("--tag", default="", help="suffix of the output file names")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs"))
    parser.add_argument("--video", type=pathlib.Path, default=None, help=render.VIDEO_HELP)
    budget.add_timing_argument(parser, 100)
    args = parser.parse_args(argv)
    if args.seconds <= args.settle:
        parser.error("--seconds must exceed --settle")

    m = model.load_model("flat")
    ticks = int(round(args.seconds / 0.04))
    config = rollout.SimConfig(ticks=ticks, log_every=1)
    run = jax.jit(rollout.make_rollout(m, config))
    controller = rollout.default_controller(m, GAITS[args.gait]())
    force_weight = controller.weights.force
    controller = controller._replace(weights=controller.weights._replace(
        force=force_weight.at[:, 2::3].multiply(args.force_z_weight_scale)))
    trial = rollout.make_trial(((0.0, 0.0, 0.0), (args.vx, 0.0, 0.0)),
                               command_times=(0.0, args.start_delay), push_force=args.push,
                               push_start=args.push_start,
                               push_duration=args.push_duration if any(args.push) else 0.0)
    log, compile_s, run_s = rollout.compile_and_run(run, trial, controller)
    if args.video:
        render.render_log(m, log, args.video, trial=trial, speed=2.0)

    mu = float(controller.generator.friction_coefficient[0])
    s = rollout.summarize(log, friction_coefficient=mu, settle_time=args.settle)
    z = np.asarray(log.qpos_base[:, 2])
    t = np.asarray(log.time)
    state = np.asarray(log.state)
    planned = np.asarray(log.planned_state)
    sim_forces = np.asarray(log.contact_forces).reshape(-1, 4, 3)
    measured = np.asarray(log.measured_contacts)
    viol_sim_mu = float(np.max(np.where(
        measured > 0.5,
        np.maximum(np.abs(sim_forces[..., :2]).max(-1) - mu * sim_forces[..., 2], 0.0), 0.0)))
    mean_vx = s["mean_vx_after_settle"]
    if args.gait == "stand":
        checks = {
            "no_fall": not s["fell"],
            "base_height_within_2cm_of_start": bool(np.max(np.abs(z - z[0])) < 0.02),
        }
    else:
        checks = {
            "no_fall": not s["fell"],
            "mean_vx_within_20pct": bool(abs(mean_vx - args.vx) <= 0.2 * abs(args.vx)),
            "grf_inside_pyramid_planned_and_wbc": s["max_cone_violation_planned_N"] <= 1e-6
            and s["max_cone_violation_wbc_N"] <= 1e-6,
        }
    result = {
        "scenario": {"gait": args.gait, "vx": args.vx, "seconds": args.seconds,
                     "settle_s": args.settle, "friction_model_mu": mu, "plant_friction": 1.0,
                     "push_N": list(args.push), "push_start_s": args.push_start,
                     "push_duration_s": args.push_duration,
                     "force_z_weight_scale": args.force_z_weight_scale},
        "checks": checks,
        "all_passed": bool(all(checks.values())),
        "metrics": {**s, "max_cone_violation_simulated_mu_model_N": viol_sim_mu,
                    "distance_x_m": float(state[-1, 0] - state[0, 0]),
                    "max_abs_height_deviation_m": float(np.max(np.abs(z - z[0]))),
                    "rms_planned_vs_actual_velocity": float(np.sqrt(np.mean(
                        (planned[:, 3:5] - state[:, 3:5]) ** 2)))},
        "timing": {"compile_s": compile_s, "run_s": run_s,
                   "simulated_s_per_wall_s": args.seconds / run_s,
                   "device": str(jax.devices()[0])},
    }
    if args.timing_ticks > 0:
        result["realtime"] = budget.replay_timing(m, config, trial, controller, log,
                                                  ticks=args.timing_ticks)

    args.out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(3, 2, figsize=(13, 10), sharex=True)
    ax = axes[0, 0]
    ax.plot(t, state[:, 3], label="v_x actual", lw=0.8)
    ax.plot(t, planned[:, 3], label="v_x planned", lw=0.8)
    ax.plot(t, np.asarray(log.command[:, 0]), "k--", label="command", lw=0.8)
    ax.plot(t, state[:, 4], label="v_y actual", lw=0.6)
    ax.set_ylabel("CoM velocity [m/s]")
    ax = axes[1, 0]
    ax.plot(t, z, label="trunk z")
    ax.axhline(z[0], c="k", ls="--", lw=0.6)
    ax.set_ylabel("trunk height [m]")
    ax = axes[2, 0]
    ax.plot(t, np.degrees(state[:, 6]), label="roll")
    ax.plot(t, np.degrees(state[:, 7]), label="pitch")
    ax.plot(t, np.degrees(state[:, 8]), label="yaw")
    ax.set_ylabel("orientation [deg]")
    ax.set_xlabel("time [s]")
    ax = axes[0, 1]
    wbc_f = np.asarray(log.wbc_forces).reshape(-1, 4, 3)
    for i, name in enumerate(LEG_NAMES):
        line, = ax.plot(t, wbc_f[:, i, 2], lw=0.8, label=f"{name} WBC f_z")
        ax.plot(t, sim_forces[:, i, 2], lw=0.5, ls=":", c=line.get_color())
    ax.set_ylabel("f_z [N] (dotted: simulated)")
    ax = axes[1, 1]
    ax.plot(t, np.asarray(log.zmp_margin_wbc) * 100, lw=0.8, label="WBC forces")
    ax.plot(np.asarray(log.tick_time), np.asarray(log.zmp_margin_plan) * 100, lw=0.8,
            label="planned u_0")
    ax.set_ylabel("ZMP margin (9) [cm]")
    ax = axes[2, 1]
    flags = np.asarray(log.contact_flags)
    for i, name in enumerate(LEG_NAMES):
        ax.plot(t, 2.5 * i + flags[:, i], lw=0.8, label=f"{name} planned")
        ax.plot(t, 2.5 * i + 1.2 + measured[:, i], lw=0.8, ls="--")
    ax.set_ylabel("contacts (solid planned, dashed measured)")
    ax.set_xlabel("time [s]")
    for a in axes.ravel():
        a.grid(alpha=0.3)
        a.legend(loc="upper right", fontsize=7)
    fig.suptitle(f"HyQ in MJX, NMPC + WBC, {args.gait}, v_x = {args.vx} m/s "
                 f"(mean {mean_vx:.3f} after {args.settle} s), fell: {s['fell']}")
    fig.tight_layout()
    stem = f"flat_walk_{args.gait}{args.tag}"
    png = args.out / f"{stem}.png"
    fig.savefig(png, dpi=100)
    (args.out / f"{stem}.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    print(f"wrote {png}")
    return result


if __name__ == "__main__":
    main()
