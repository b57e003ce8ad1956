"""Re-planning rate (paper VIII-B, second simulation of Fig. 12's paragraph): a constant forward
and heading command with the NMPC re-planning at 25 Hz and at 0.8 Hz (same horizon, 2 s).

Between two re-plannings at 0.8 Hz (every 31 ticks of 40 ms) the WBC follows the last plan open
loop ("it is no more NMPC but an online open-loop trajectory optimization"), contact schedule
included.  Checks (JSON): at 25 Hz the robot walks without a fall; for both rates the fall /
no fall, the fall time and the RMS velocity tracking error (v_x, v_y, omega_z after 1 s, until
a fall) are reported, and the paper's outcome (0.8 Hz falls) is compared.  ``realtime``: the
real-time budget of the 25 Hz run (``sim.budget.replay_timing``).

    python sims/replanning.py --out outputs              # 0.1 m/s + 0.1 rad/s, 10 s
    python sims/replanning.py --mass-scale 1.2 --out outputs   # plant trunk 20 % heavier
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

from nmpc_jax import model  # noqa: E402
from nmpc_jax.reference import gait as gait_lib  # noqa: E402
from nmpc_jax.sim import budget, metrics, rollout  # noqa: E402

RATES = {"25Hz": 1, "0.8Hz": 31}  # ticks per re-planning (31 x 40 ms = 1.24 s)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vx", type=float, default=0.1)
    parser.add_argument("--yaw-rate", type=float, default=0.1)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--mass-scale", type=float, default=1.0,
                        help="plant trunk mass / inertia over the MPC's (model uncertainty)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs"))
    budget.add_timing_argument(parser, 250, "the 25 Hz run")
    args = parser.parse_args(argv)
    m = model.load_model("flat")
    ticks = int(round(args.seconds / 0.04))
    controller = rollout.default_controller(m, gait_lib.walk())
    trial = rollout.make_trial(((0.0, 0.0, 0.0), (args.vx, 0.0, args.yaw_rate)),
                               command_times=(0.0, 0.2), mass_scale=args.mass_scale)
    results, logs = {}, {}
    for name, every in RATES.items():
        config = rollout.SimConfig(ticks=ticks, log_every=2, replan_every=every)
        run = jax.jit(rollout.make_rollout(m, config))
        log, compile_s, run_s = rollout.compile_and_run(run, trial, controller)
        if every == 1 and args.timing_ticks > 0:
            realtime = budget.replay_timing(m, config, trial, controller, log,
                                            ticks=args.timing_ticks)
        s = rollout.summarize(log, settle_time=1.0)
        end = s["fall_time_s"] if s["fell"] else args.seconds
        t = np.asarray(log.time)
        sel = (t >= 1.0) & (t < end)
        state = np.asarray(log.state)
        err = np.asarray(metrics.velocity_tracking_error(
            state[:, 3:6], state[:, 8], np.asarray(log.qvel_base[:, 5]),
            np.asarray(log.command)))
        results[name] = {
            "replan_every_ticks": every, "replan_hz": 25.0 / every,
            "fell": s["fell"], "fall_time_s": s["fall_time_s"],
            "rms_velocity_error_before_fall": np.sqrt(np.mean(err[sel] ** 2, axis=0)).tolist()
            if sel.any() else None,
            "rti_failures": s["rti_failures"],
            "compile_s": compile_s, "run_s": run_s,
        }
        logs[name] = log
    checks = {"walks_at_25Hz": not results["25Hz"]["fell"],
              "paper_outcome_0.8Hz_falls": results["0.8Hz"]["fell"]}
    result = {"scenario": {"vx": args.vx, "yaw_rate": args.yaw_rate, "seconds": args.seconds,
                           "mass_scale": args.mass_scale},
              "checks": checks, "all_passed": bool(all(checks.values())), "rates": results,
              "device": str(jax.devices()[0])}
    if args.timing_ticks > 0:
        result["realtime"] = realtime  # at 0.8 Hz the same computation runs on 1 tick in 31
    args.out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for name, log in logs.items():
        t = np.asarray(log.time)
        axes[0].plot(t, np.asarray(log.qpos_base[:, 2]), label=name)
        axes[1].plot(t, np.unwrap(np.asarray(log.state[:, 8])), label=name)
        axes[2].plot(t, np.asarray(log.state[:, 3]), lw=0.7, label=name)
    axes[1].plot(t, args.yaw_rate * np.clip(t - 0.2, 0.0, None), "k--", label="command")
    for ax, label in zip(axes, ("trunk z [m]", "yaw [rad]", "CoM v_x world [m/s]")):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"Re-planning at 25 Hz vs 0.8 Hz: {checks}", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out / "replanning.png", dpi=100)
    (args.out / "replanning.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
