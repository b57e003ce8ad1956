"""Lateral push while crawling (paper Fig. 12): ZMP margin (9) with the paper's weights and with
R_z lowered 100x, HyQ in MJX under the NMPC + WBC.

The robot crawls (walk gait of Fig. 6) at v_x = 0.1 m/s and is pushed laterally on the trunk
CoM with ``--force`` N (world y) for ``--duration`` s from ``--start`` s.  One vmapped program
runs every (controller, force) pair at ``--force`` and at each ``--extra-force``:

* ``paper``: Table 2 weights, with the NMPC's external-force estimate
  (``generator.update_disturbance``, gain ``generator.PUSH_DISTURBANCE_GAIN``);
* ``rz_over_100``: the same with R_z / 100 (the paper's "lower weight on GRFs Z");
* ``paper_no_estimate``: Table 2 weights without the estimate (``disturbance_gain = 0``, the
  default controller: the paper's NMPC as written; it falls, see below).  ``--no-baseline``
  drops it.

Checks (JSON): with the paper's weights the robot keeps walking (no fall: trunk height > 0.35 m,
|roll|, |pitch| < 0.5 rad, for ``--seconds``); the mean ZMP margin of the planned u_0 over the
three-leg support ticks (from 0.5 s to the end of the push or the fall) is smaller with
R_z / 100.  The JSON also holds, per case, the margin during the push, the drift, and the
estimated external force against the applied one.

Why the estimate: the SRBD model (3) knows no external force, so under 200 N every plan expects
the lateral velocity to die out with modest forces (and the crawl lifts the left front leg just
after the push starts, when no lateral force can be resisted inside the support triangle).
Without the estimate the CoM drifts 0.3 m onto the left feet at 0.6 m/s, the NMPC asks the two
left legs for their 500 N bound (Table 1) and accepts roll, and HyQ rolls over its left feet
at 2.9 s (the case ``paper_no_estimate``).

    python sims/push.py --out outputs                       # 200 N for 1 s at 2 s, 8 s (Fig. 12)
    python sims/push.py --force -200 --out outputs          # pushed to the right
    python sims/push.py --force 100 --start 1 --seconds 2.5 --out outputs   # short (slow test)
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
from nmpc_jax.reference import generator  # noqa: E402
from nmpc_jax.sim import budget, rollout  # noqa: E402

R_Z_SCALE = 0.01  # Fig. 12: "penalized relatively more (100 times)"
STYLE = {  # the paper's colours: red = Table 2 weights, blue = R_z / 100
    "paper": ("tab:red", "-", "Table 2 weights"),
    "rz_over_100": ("tab:blue", "-", "R_z / 100"),
    "paper_no_estimate": ("0.45", "--", "Table 2, no force estimate"),
}


def stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def three_leg_margin(log, start: float, end: float) -> float:
    """Mean planned ZMP margin over ticks with three stance legs in [start, end)."""
    t = np.asarray(log.tick_time)
    flags = np.asarray(log.planned_flags)
    margin = np.asarray(log.zmp_margin_plan)
    sel = (t >= start) & (t < end) & (flags.sum(-1) == 3) & np.isfinite(margin)
    return float(margin[sel].mean()) if sel.any() else float("nan")


def controllers(m, baseline: bool) -> dict:
    plain = rollout.default_controller(m, gait_lib.walk())  # disturbance_gain 0: the paper's
    paper = plain._replace(generator=plain.generator._replace(
        disturbance_gain=jnp.full_like(plain.generator.disturbance_gain,
                                       generator.PUSH_DISTURBANCE_GAIN)))
    out = {
        "paper": paper,
        "rz_over_100": paper._replace(weights=paper.weights._replace(
            force=paper.weights.force.at[:, 2::3].multiply(R_Z_SCALE))),
    }
    if baseline:
        out["paper_no_estimate"] = plain
    return out


def case_result(log, args, force: float) -> dict:
    s = rollout.summarize(log, settle_time=args.start + args.duration)
    push_end = args.start + args.duration
    end = min(s["fall_time_s"], push_end) if s["fell"] else push_end
    t_tick = np.asarray(log.tick_time)
    # Estimated force over the second half of the push (the estimate has settled) vs applied.
    late = (t_tick >= args.start + 0.5 * args.duration) & (t_tick < min(end, push_end))
    estimate = np.asarray(log.external_force)[:, 1]
    return {
        "fell": s["fell"], "fall_time_s": s["fall_time_s"],
        "mean_three_leg_zmp_margin_plan_m": three_leg_margin(log, 0.5, end),
        "mean_three_leg_zmp_margin_plan_before_push_m": three_leg_margin(log, 0.5, args.start),
        "mean_three_leg_zmp_margin_plan_during_push_m": three_leg_margin(log, args.start, end),
        "min_zmp_margin_plan_before_fall_m": float(np.nanmin(np.where(
            t_tick < end, np.asarray(log.zmp_margin_plan), np.nan))),
        "max_abs_roll": s["max_abs_roll"], "rti_failures": s["rti_failures"],
        "lateral_drift_m": float(log.state[-1, 1] - log.state[0, 1]),
        "max_abs_lateral_velocity": float(np.max(np.abs(np.asarray(log.state[:, 4])))),
        "mean_vx_after_push": s["mean_vx_after_settle"],
        "estimated_push_late_half_N": float(estimate[late].mean()) if late.any() else None,
        "applied_push_N": force,
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--force", type=float, default=200.0, help="lateral push (world y) [N]")
    parser.add_argument("--extra-force", type=float, nargs="*", default=None,
                        help="further push magnitudes run in the same batch [N] (without a "
                             "value: 100)")
    parser.add_argument("--start", type=float, default=2.0, help="[s]")
    parser.add_argument("--duration", type=float, default=1.0, help="[s]")
    parser.add_argument("--vx", type=float, default=0.1)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--no-baseline", action="store_true",
                        help="skip the paper's NMPC without the external-force estimate")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs"))
    budget.add_timing_argument(parser, 100, "the first case")
    parser.add_argument("--video", type=pathlib.Path, default=None, help=render.VIDEO_HELP)
    args = parser.parse_args(argv)
    extra = [100.0] if args.extra_force == [] else list(args.extra_force or [])
    forces = [args.force] + extra

    m = model.load_model("flat")
    ticks = int(round(args.seconds / 0.04))
    config = rollout.SimConfig(ticks=ticks, log_every=1)
    run = rollout.make_rollout(m, config)
    ctrls = controllers(m, not args.no_baseline)
    cases = [(name, ctrl, f) for f in forces for name, ctrl in ctrls.items()]
    trials = [rollout.make_trial(((0.0, 0.0, 0.0), (args.vx, 0.0, 0.0)), command_times=(0.0, 0.2),
                                 push_force=(0.0, f, 0.0), push_start=args.start,
                                 push_duration=args.duration) for _, _, f in cases]
    program = jax.jit(jax.vmap(run))
    batch_t, batch_c = stack(trials), stack([c for _, c, _ in cases])
    logs, compile_s, wall_s = rollout.compile_and_run(program, batch_t, batch_c)
    if args.video:
        render.render_batch_trial(m, logs, batch_t, args.video, speed=2.0)

    results, per_case = {}, []
    for i, (name, _, f) in enumerate(cases):
        log = jax.tree.map(lambda a: a[i], logs)
        key = f"{name}_{f:+.0f}N"
        results[key] = case_result(log, args, f)
        per_case.append((key, name, f, log))
    main_paper = results[f"paper_{args.force:+.0f}N"]
    main_low = results[f"rz_over_100_{args.force:+.0f}N"]
    checks = {
        "paper_weights_keep_walking": not main_paper["fell"],
        "rz_over_100_has_smaller_margin": bool(
            main_low["mean_three_leg_zmp_margin_plan_m"]
            < main_paper["mean_three_leg_zmp_margin_plan_m"]),
    }
    for f in extra:
        checks[f"paper_weights_keep_walking_{f:+.0f}N"] = not results[f"paper_{f:+.0f}N"]["fell"]
    result = {
        "scenario": {"force_N": forces, "start_s": args.start, "duration_s": args.duration,
                     "vx": args.vx, "seconds": args.seconds, "gait": "walk (crawl), T_c = 2 s",
                     "rz_scale": R_Z_SCALE, "controllers": list(ctrls)},
        "checks": checks, "all_passed": bool(all(checks.values())), "cases": results,
        "timing": {"compile_s": compile_s, "run_s": wall_s, "trials": len(cases),
                   "robot_s_per_wall_s": len(cases) * args.seconds / wall_s,
                   "device": str(jax.devices()[0])},
    }

    if args.timing_ticks > 0:  # the first case (Table 2 weights, the first force)
        result["realtime"] = budget.replay_timing(
            m, config, trials[0], cases[0][1], jax.tree.map(lambda a: a[0], logs),
            ticks=args.timing_ticks)
    args.out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(len(forces), 3, figsize=(17, 3.8 * len(forces)), squeeze=False)
    for row, f in enumerate(forces):
        ax_m, ax_r, ax_f = axes[row]
        for key, name, ff, log in per_case:
            if ff != f:
                continue
            colour, ls, label = STYLE[name]
            fell, fall = results[key]["fell"], results[key]["fall_time_s"]
            # A fallen robot is drawn until shortly after its fall (then it lies, rolled over).
            until = fall + 0.2 if fell else np.inf
            tt, ts = np.asarray(log.tick_time), np.asarray(log.time)
            kt, ks = tt <= until, ts <= until
            ax_m.plot(tt[kt], 100 * np.asarray(log.zmp_margin_plan)[kt], c=colour, ls=ls, lw=0.9,
                      label=f"{label} (fell: {fell})")
            ax_r.plot(ts[ks], np.degrees(np.asarray(log.state[:, 6]))[ks], c=colour, ls=ls,
                      lw=0.9, label=f"{label}: roll [deg]")
            ax_r.plot(ts[ks], 100 * np.asarray(log.state[:, 1])[ks], c=colour, lw=0.6, ls=":",
                      label=f"{label}: CoM y [cm]")
            ax_f.plot(tt[kt], np.asarray(log.external_force[:, 1])[kt], c=colour, ls=ls, lw=0.9,
                      label=f"{label}: estimate")
        t = np.asarray(per_case[0][3].tick_time)
        applied = np.where((t >= args.start) & (t < args.start + args.duration), f, 0.0)
        ax_f.plot(t, applied, c="k", lw=0.8, label="applied push")
        for ax in (ax_m, ax_r, ax_f):
            ax.axvspan(args.start, args.start + args.duration, color="0.92")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="lower left")
        ax_m.set_ylim(-5, 30)
        ax_m.set_ylabel(f"ZMP margin (9) of u_0 [cm], push {f:+.0f} N")
        ax_r.set_ylim(-40, 40)
        ax_r.set_ylabel("roll [deg] / CoM y [cm]")
        ax_f.set_ylabel("lateral external force on the CoM [N]")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(f"Lateral push (grey band) while crawling at {args.vx} m/s: checks {checks}",
                 fontsize=9)
    fig.tight_layout()
    png = args.out / "push_zmp_margin.png"
    fig.savefig(png, dpi=100)
    (args.out / "push.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    print(f"wrote {png}")
    return result


if __name__ == "__main__":
    main()
