"""Rough terrain (paper VIII-B, issue 6 item 4): HyQ in MJX under the NMPC + WBC walks forward
at 0.3 m/s over randomly generated rough ground, one seed per trial, all in one vmapped program.

Terrain of seed s: ``terrain.generate("rough", s, options)``, a Gaussian random field (white
noise smoothed by a Gaussian of standard deviation ``--correlation``, RMS ``--amplitude``,
clipped to +-``--limit``) behind a flat start zone.  The plant's ground is an MJX height field
on the grid of the controller's heightmap (``model.terrain_scene``, ``Trial.hfield``; MJX and
MuJoCo C agree on the sphere-foot contacts, tests/test_terrain.py), the controller's map holds
the same heights (``terrain.scene_heightmap``): footholds, their heights and normals come from it.

Gait: the paper names none for this scenario; its walk (crawl, Fig. 6; ``gait.walk``, T_c =
2 s) is used.  At 0.3 m/s it crosses this terrain; the trot of ``gait.trot`` (T_c = 0.8 s) fell
on flat ground at 0.3 m/s in this MJX stack (0.76 s), so it is not the default.

A trial succeeds when it does not fall (trunk height above the terrain under the CoM > 0.35 m,
|roll|, |pitch| < 0.5 rad) and its CoM advances at least ``--min-progress`` of the commanded
distance.  JSON: success rate with its Wilson 95 % interval, per seed (fell, fall time,
distance, mean v_x, roll / pitch / clearance extremes, foot slip, RTI / WBC failures), terrain
statistics.  PNG: the first seed's terrain with its CoM path and touchdowns, CoM paths of all
seeds, CoM and terrain height along x, distance per seed (success coloured).

    python sims/rough_terrain.py --out outputs                       # 20 seeds, 0.3 m/s, 10 s
    python sims/rough_terrain.py --seeds 3 --seconds 2 --out outputs  # short (CI, slow test)

``realtime``: the real-time budget of the first seed (``sim.budget.replay_timing``).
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

from nmpc_jax import model, render, terrain  # noqa: E402
from nmpc_jax.reference import gait as gait_lib  # noqa: E402
from nmpc_jax.robot import LEG_NAMES  # noqa: E402
from nmpc_jax.sim import budget, rollout  # noqa: E402
from nmpc_jax.sweep import report  # noqa: E402

GAITS = {"crawl": gait_lib.walk, "trot": gait_lib.trot}
COMMAND_START = 0.2  # s


def touchdown_points(log):
    """Legs (n,) and foot positions (n, 3) at every detected touchdown (contact onset)."""
    contact = np.asarray(log.measured_contacts) > 0.5
    sample, leg = np.nonzero(contact[1:] & ~contact[:-1])
    return leg, np.asarray(log.foot_positions)[sample + 1, leg]


def terrain_statistics(hm: terrain.Heightmap, x_min: float) -> dict:
    """Height range, RMS and slope of the map where it is rough (x >= x_min)."""
    centres = np.asarray(terrain.cell_centers(hm))
    rough = centres[..., 0] >= x_min
    h = np.asarray(hm.heights)[rough]
    slope = np.degrees(np.asarray(terrain.slope(hm, jnp.asarray(centres[rough]))))
    return {"height_min_m": float(h.min()), "height_max_m": float(h.max()),
            "height_rms_m": float(np.sqrt(np.mean(h ** 2))),
            "slope_p95_deg": float(np.percentile(slope, 95)),
            "slope_max_deg": float(slope.max())}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="trials (terrain seeds 0..n-1)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--vx", type=float, default=0.3, help="forward command [m/s]")
    parser.add_argument("--gait", choices=sorted(GAITS), default="crawl")
    parser.add_argument("--cycle-time", type=float, default=None,
                        help="gait cycle time [s] (default: the gait's)")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--amplitude", type=float, default=0.03, help="RMS height [m]")
    parser.add_argument("--correlation", type=float, default=0.15,
                        help="smoothing length (Gaussian standard deviation) [m]")
    parser.add_argument("--limit", type=float, default=0.12, help="|height| clip [m]")
    parser.add_argument("--resolution", type=float, default=terrain.DEFAULT_RESOLUTION,
                        help="cell size of the height field and the heightmap [m]")
    parser.add_argument("--half-width", type=float, default=1.5,
                        help="the terrain spans |y| <= this [m]; beyond it the floor is 0.15 m "
                        "lower (a robot that drifts off the patch falls into the step)")
    parser.add_argument("--min-progress", type=float, default=0.5,
                        help="success needs this fraction of the commanded distance")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs"))
    parser.add_argument("--video", type=pathlib.Path, default=None, help=render.VIDEO_HELP)
    budget.add_timing_argument(parser, 100, "the first seed")
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.seconds <= 1.0 or args.vx <= 0:
        parser.error("need --seeds >= 1, --seconds > 1 and --vx > 0")

    ticks = int(round(args.seconds / 0.04))
    seconds = ticks * 0.04
    commanded = args.vx * (seconds - COMMAND_START)
    options = terrain.TerrainOptions(
        x_range=(-1.0, max(3.0, commanded + 1.5)), y_range=(-args.half_width, args.half_width),
        resolution=args.resolution, num_boxes=0, rough_amplitude=args.amplitude,
        rough_correlation=args.correlation, height_limits=(-args.limit, args.limit))
    grid = options.grid()
    m = model.terrain_scene(0, grid)
    config = rollout.SimConfig(ticks=ticks, log_every=5)
    run = rollout.make_rollout(m, config)
    gait = GAITS[args.gait]() if args.cycle_time is None else GAITS[args.gait](args.cycle_time)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    samples = [terrain.generate("rough", s, options) for s in seeds]
    trials = [rollout.make_trial(((0.0, 0.0, 0.0), (args.vx, 0.0, 0.0)),
                                 command_times=(0.0, COMMAND_START), hfield=t.hfield)
              for t in samples]
    controller = rollout.default_controller(m, gait, heightmap=grid)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731

    def one(trial, c):
        c = c._replace(heightmap=terrain.scene_heightmap(c.heightmap, trial.hfield, None))
        return run(trial, c), c.heightmap

    bt = stack(trials)
    (logs, maps), compile_s, wall_s = rollout.compile_and_run(
        jax.jit(jax.vmap(one, in_axes=(0, None))), bt, controller)
    if args.video:
        render.render_batch_trial(m, logs, bt, args.video, speed=2.0)

    per_seed, paths = {}, []
    for i, seed in enumerate(seeds):
        log = jax.tree.map(lambda a: np.asarray(a[i]), logs)
        hm = jax.tree.map(lambda a: a[i], maps)
        state = log.state
        euler, clearance, fell = rollout.fall_over_terrain(log, hm)
        ground = np.asarray(log.qpos_base[:, 2]) - clearance  # terrain under the CoM
        distance = float(state[-1, 0] - state[0, 0])
        s = rollout.summarize(log, settle_time=1.0)
        survived = not fell.any()
        per_seed[str(seed)] = {
            "success": bool(survived and distance >= args.min_progress * commanded),
            "fell": not survived,
            "fall_time_s": float(log.time[np.argmax(fell)]) if fell.any() else None,
            "distance_x_m": distance,
            "mean_vx_after_1s": s["mean_vx_after_settle"],
            "max_abs_roll_deg": float(np.degrees(np.abs(euler[:, 0]).max())),
            "max_abs_pitch_deg": float(np.degrees(np.abs(euler[:, 1]).max())),
            "min_clearance_m": float(clearance.min()),
            "max_abs_y_m": float(np.abs(state[:, 1]).max()),
            "max_abs_yaw_deg": float(np.degrees(np.abs(euler[:, 2]).max())),
            "feet_left_the_terrain": bool(np.any(
                (log.foot_positions[..., 0] > options.x_range[1])
                | (np.abs(log.foot_positions[..., 1]) > args.half_width))),
            "foot_slip_total_m": float(sum(s["foot_slip_total_m"])),
            "rti_failures": s["rti_failures"],
            "wbc_qp_failures": s["wbc_qp_failures"],
            "max_cone_violation_planned_N": s["max_cone_violation_planned_N"],
            "terrain": terrain_statistics(hm, options.clear_until),
        }
        paths.append((seed, log, ground, hm))

    success = np.array([r["success"] for r in per_seed.values()])
    rate = report.rate(success)
    checks = {
        "success_rate": rate["rate"],
        "success_ci95": rate["ci95"],
        "all_finite": bool(all(np.all(np.isfinite(p[1].state)) for p in paths)),
        "no_rti_failures_in_successes": all(
            r["rti_failures"] == 0 for r in per_seed.values() if r["success"]),
    }
    result = {
        "scenario": {"seeds": seeds, "vx": args.vx, "gait": args.gait,
                     "cycle_time_s": float(gait.cycle_time), "seconds": seconds,
                     "commanded_distance_m": commanded, "min_progress": args.min_progress,
                     "terrain_options": {k: getattr(options, k) for k in (
                         "x_range", "y_range", "resolution", "rough_amplitude",
                         "rough_correlation", "clear_until", "clear_ramp", "height_limits")}},
        "checks": checks, "success": rate, "trials": per_seed,
        "failure_reasons": {seed: ("fell at %.2f s" % r["fall_time_s"]) if r["fell"] else
                            "too slow" for seed, r in per_seed.items() if not r["success"]},
        "timing": {"compile_s": compile_s, "run_s": wall_s, "trials": len(seeds),
                   "robot_s_per_wall_s": len(seeds) * seconds / wall_s,
                   "device": str(jax.devices()[0])},
    }

    if args.timing_ticks > 0:  # the first seed's controller: its own map of the terrain
        result["realtime"] = budget.replay_timing(
            m, config, trials[0], controller._replace(heightmap=jax.tree.map(
                lambda a: a[0], maps)), jax.tree.map(lambda a: a[0], logs),
            ticks=args.timing_ticks)
    args.out.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(12, 11))
    ax_map = fig.add_subplot(3, 1, 1)
    seed0, log0, ground0, hm0 = paths[0]
    h = np.asarray(hm0.heights)
    ox, oy = np.asarray(hm0.origin)
    res = float(hm0.resolution)
    extent = (ox - res / 2, ox + res * (h.shape[0] - 0.5), oy - res / 2,
              oy + res * (h.shape[1] - 0.5))
    image = ax_map.imshow(h.T, origin="lower", extent=extent, cmap="terrain", aspect="equal")
    fig.colorbar(image, ax=ax_map, label="height [m]", fraction=0.025)
    ax_map.plot(log0.state[:, 0], log0.state[:, 1], "k-", lw=1.2, label="CoM")
    legs, points = touchdown_points(log0)
    for leg, name in enumerate(LEG_NAMES):
        ax_map.plot(points[legs == leg, 0], points[legs == leg, 1], "o", ms=3, c=f"C{leg}",
                    label=f"{name} touchdowns")
    ax_map.set_xlim(extent[0], min(extent[1], float(log0.state[:, 0].max()) + 1.0))
    ax_map.set_title(f"seed {seed0}: terrain, CoM path, touchdowns "
                     f"({'success' if per_seed[str(seed0)]['success'] else 'failure'})",
                     fontsize=9)
    ax_map.legend(fontsize=7, ncol=5, loc="upper right")
    ax_paths = fig.add_subplot(3, 2, 3)
    for seed, log, _, _ in paths:
        ok = per_seed[str(seed)]["success"]
        ax_paths.plot(log.state[:, 0], log.state[:, 1], c="tab:green" if ok else "tab:red",
                      lw=0.8)
    ax_paths.set_xlabel("CoM x [m]")
    ax_paths.set_ylabel("CoM y [m]")
    ax_paths.set_title("CoM paths (green: success, red: failure)", fontsize=9)
    ax_z = fig.add_subplot(3, 2, 4)
    ax_z.plot(log0.state[:, 0], log0.state[:, 2], label="CoM z")
    ax_z.plot(log0.state[:, 0], ground0, label="terrain under CoM")
    ax_z.plot(log0.state[:, 0], log0.qpos_base[:, 2] - ground0, label="trunk clearance")
    ax_z.set_xlabel("CoM x [m]")
    ax_z.set_ylabel("[m]")
    ax_z.legend(fontsize=7)
    ax_z.set_title(f"seed {seed0}", fontsize=9)
    ax_bar = fig.add_subplot(3, 1, 3)
    dist = [per_seed[str(s)]["distance_x_m"] for s in seeds]
    ax_bar.bar([str(s) for s in seeds], dist,
               color=["tab:green" if per_seed[str(s)]["success"] else "tab:red" for s in seeds])
    ax_bar.axhline(args.min_progress * commanded, c="k", ls="--", lw=0.8,
                   label=f"{args.min_progress:g} x commanded distance")
    ax_bar.set_xlabel("terrain seed")
    ax_bar.set_ylabel("distance travelled [m]")
    ax_bar.legend(fontsize=7)
    for ax in fig.axes:
        if ax is not ax_map and ax.get_label() != "<colorbar>":
            ax.grid(alpha=0.3)
    fig.suptitle(f"Rough terrain, {args.gait} at {args.vx} m/s, {seconds:g} s: success "
                 f"{rate['successes']}/{rate['n']} (95 % CI {rate['ci95'][0]:.2f}-"
                 f"{rate['ci95'][1]:.2f})", fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out / "rough_terrain.png", dpi=100)
    (args.out / "rough_terrain.json").write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("checks", "success", "failure_reasons",
                                             "timing")}, indent=2))
    return result


if __name__ == "__main__":
    main()
