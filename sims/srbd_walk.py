"""Closed-loop NMPC on the SRBD model: HyQ walks on flat ground at a commanded velocity.

Runs the reference generator, one real-time iteration per 40 ms tick (N = 50, T = 2 s, paper
Tables 1-2) and an SRBD plant, then writes a plot of velocity tracking, base height, orientation
and ground-reaction forces, plus a JSON of numeric checks.

    python sims/srbd_walk.py --gait trot --vx 0.1 --seconds 8 --out outputs
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from nmpc_jax import ocp as ocp_lib  # noqa: E402
from nmpc_jax import terrain  # noqa: E402
from nmpc_jax.closed_loop import simulate_srbd  # noqa: E402
from nmpc_jax.reference import gait as gait_lib  # noqa: E402
from nmpc_jax.reference import generator  # noqa: E402
from nmpc_jax.robot import HYQ_STANDING_HEIGHT, LEG_NAMES, hyq_params  # noqa: E402
from nmpc_jax.types import Status  # noqa: E402

GAITS = {"trot": gait_lib.trot, "crawl": gait_lib.walk, "pace": gait_lib.pace}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gait", choices=sorted(GAITS), default="trot")
    parser.add_argument("--vx", type=float, default=0.1, help="forward velocity command [m/s]")
    parser.add_argument("--vy", type=float, default=0.0, help="lateral velocity command [m/s]")
    parser.add_argument("--yaw-rate", type=float, default=0.0, help="heading rate command [rad/s]")
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--horizon", type=int, default=50)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs"))
    args = parser.parse_args(argv)
    if args.seconds <= 0 or args.horizon < 1:
        parser.error("--seconds must be positive and --horizon at least 1")

    n = args.horizon
    dt = ocp_lib.DEFAULT_DT
    ticks = max(1, int(round(args.seconds / dt)))
    robot = hyq_params()
    model = ocp_lib.make_model_data(robot, n, dt)
    weights = ocp_lib.default_weights(n)
    params = generator.generator_params(GAITS[args.gait](), control_period=dt)
    ground = terrain.flat(x_range=(-2.0, 2.0 + 2.0 * abs(args.vx) * args.seconds),
                          y_range=(-2.0 - abs(args.vy) * args.seconds,
                                   2.0 + abs(args.vy) * args.seconds))
    height = HYQ_STANDING_HEIGHT - 0.0275
    x0 = jnp.zeros(12).at[2].set(height)
    feet0 = robot.hip_offsets.at[:, 2].set(0.0)
    command = generator.make_command((args.vx, args.vy), args.yaw_rate)

    run = jax.jit(simulate_srbd, static_argnames=("horizon", "ticks"))
    start = time.perf_counter()
    log = run(x0, feet0, command, gait_lib.initial_state(0.0), ground, model, weights, params,
              horizon=n, ticks=ticks)
    jax.block_until_ready(log)
    wall = time.perf_counter() - start

    t = dt * np.arange(ticks)
    states = np.asarray(log.states)
    forces = np.asarray(log.forces).reshape(ticks, 4, 3)
    flags = np.asarray(log.contact_flags)
    status = np.asarray(log.status)
    second_half = slice(ticks // 2, None)
    checks = {
        "gait": args.gait,
        "command": {"vx": args.vx, "vy": args.vy, "yaw_rate": args.yaw_rate},
        "ticks": ticks,
        "mean_vx_second_half": float(states[second_half, 3].mean()),
        "mean_vy_second_half": float(states[second_half, 4].mean()),
        "max_abs_roll_pitch": float(np.abs(states[:, 6:8]).max()),
        "qp_failures": int(np.sum(~np.isin(status, [Status.SUCCESS, Status.MAX_ITERATIONS]))),
        "mean_qp_iterations": float(np.mean(log.stats.iterations)),
        "wall_time_s_including_compile": wall,
    }

    args.out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
    axes[0].plot(t, states[:, 3], label="v_x")
    axes[0].plot(t, states[:, 4], label="v_y")
    axes[0].axhline(args.vx, ls="--", c="k", lw=0.8, label="command v_x")
    axes[0].set_ylabel("CoM velocity [m/s]")
    axes[1].plot(t, states[:, 2])
    axes[1].set_ylabel("CoM height [m]")
    axes[2].plot(t, np.degrees(states[:, 6]), label="roll")
    axes[2].plot(t, np.degrees(states[:, 7]), label="pitch")
    axes[2].plot(t, np.degrees(states[:, 8]), label="yaw")
    axes[2].set_ylabel("orientation [deg]")
    for i, name in enumerate(LEG_NAMES):
        axes[3].plot(t, forces[:, i, 2] * flags[:, i], label=name)
    axes[3].set_ylabel("planned f_z [N]")
    axes[3].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"SRBD closed loop, {args.gait}, v_x = {args.vx} m/s, N = {n}")
    fig.tight_layout()
    png = args.out / f"srbd_walk_{args.gait}.png"
    fig.savefig(png, dpi=110)
    (args.out / f"srbd_walk_{args.gait}.json").write_text(json.dumps(checks, indent=2))
    print(json.dumps(checks, indent=2))
    print(f"wrote {png}")
    return checks


if __name__ == "__main__":
    main()
