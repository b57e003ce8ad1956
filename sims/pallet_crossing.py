"""Pallet crossing (paper VIII-B1, Figs. 8-9): HyQ in MJX under the NMPC + WBC crawls over
pallets 1 m long, 0.13-0.17 m high, with gaps of 0.2-0.7 m.

Each trial has its own seeded pallet layout (heights and gaps drawn uniformly from the paper's
ranges), the same boxes in the MJX plant (``model.box_scene``: per-trial box geoms) and in the
controller's heightmap (foothold adaptation keeps feet ``edge_margin`` off the edges), and a
forward command (``--speeds``, default 0.05 and 0.1 m/s, ``--trials`` layouts each).  All trials
run as one vmapped program.  ``--mobility-off`` adds, for the first layout at the first speed,
two trials without the mobility cost (Fig. 8): ``mobility_off``, the conventional NMPC that the
mobility cost replaces (paper IV-A: with mobility "there is no need to separately specify
tracking cost for roll and pitch", nor "the relative tracking task for the CoM Z position"),
i.e. M = 0, roll and pitch tracked to the level reference 0 and the CoM height tracked at the
nominal height above the stance footholds (``GeneratorParams.height_above_feet``), with the
weights the mobility cost itself puts on (z, roll, pitch) at the nominal stance (the diagonal
of its Gauss-Newton Hessian, ``level_baseline``; the paper gives no values); and
``mobility_off_table2``, M = 0 with Table 2 unchanged (no weight on roll, pitch or height at
all: the attitude is then left to drift), reported only.

Checks (JSON): every trial crosses (its hind feet end beyond the last pallet) without a fall
(trunk height above the terrain under the CoM > 0.35 m, |roll|, |pitch| < 0.5 rad); no planned
touchdown point within 4.5 cm of a pallet edge (the actual touchdowns' distance is reported:
they land 1-4 cm from the plan); with mobility on, the pitch rises while climbing and
falls while descending (pitch range reported); with mobility off (if run) the base stays level
(|planned and actual pitch| <= ``LEVEL_CHECK_DEG``) and both pitch ranges are reported.
Plots: pitch and CoM z vs x with the pallet edges (Fig. 9), foot trajectories of one trial,
pitch with and without mobility (Fig. 8).  ``realtime``: the real-time budget of the first trial
(``sim.budget.replay_timing``: one robot's reference generator + RTI step per tick vs 40 ms).

    python sims/pallet_crossing.py --out outputs                  # 2 x 5 trials, 3 pallets
    python sims/pallet_crossing.py --pallets 1 --trials 1 --speeds 0.1 --out outputs   # one, short
    python sims/pallet_crossing.py --pallets 1 --trials 1 --speeds 0.1 --mobility-off --out outputs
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
from nmpc_jax import ocp as ocp_lib  # noqa: E402
from nmpc_jax.reference import gait as gait_lib  # noqa: E402
from nmpc_jax.robot import LEG_NAMES  # noqa: E402
from nmpc_jax.sim import budget, rollout  # noqa: E402

FIRST_PALLET = 0.7  # x of the first pallet's rear face [m]; the front feet start at 0.37 m
PALLET_WIDTH = 1.6
# The foothold adaptation's margin (stepping.DEFAULT_EDGE_MARGIN) less the interpolation
# tolerance of the edge field: planned touchdowns closer than this fail the check [m].
EDGE_CHECK = 0.045
# Mobility-off baseline (Fig. 8): the level check on planned and actual pitch [deg].
LEVEL_CHECK_DEG = 3.0


def layouts(n_trials: int, n_pallets: int, seed: int):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_trials):
        heights = rng.uniform(0.13, 0.17, n_pallets)
        gaps = rng.uniform(0.2, 0.7, n_pallets - 1)
        out.append(terrain.pallet_boxes(lengths=np.ones(n_pallets), heights=heights, gaps=gaps,
                                        start=FIRST_PALLET, width=PALLET_WIDTH))
    return out


def edges_x(boxes) -> np.ndarray:
    c, s = np.asarray(boxes.center[:, 0]), np.asarray(boxes.size[:, 0])
    return np.sort(np.concatenate([c - 0.5 * s, c + 0.5 * s]))


def touchdowns(log):
    """(leg, position) of every detected touchdown."""
    measured = np.asarray(log.measured_contacts)
    feet = np.asarray(log.foot_positions)
    events = []
    for leg in range(4):
        k = np.flatnonzero((measured[1:, leg] > 0.5) & (measured[:-1, leg] < 0.5)) + 1
        events += [(leg, feet[i, leg]) for i in k]
    return events


def level_baseline(controller, hip_offsets):
    """(Q of z, roll, pitch (3,), nominal CoM height above the feet) of the conventional NMPC
    without mobility: the mobility cost's (2c) Gauss-Newton Hessian diagonal in (z, roll,
    pitch) at the level nominal stance (all four feet at hip + C p_hf^ref), and that stance's
    height -mean(hip z + C p_hf,z^ref)."""
    ref = controller.generator.hip_to_foot_ref
    height = -jnp.mean(hip_offsets[:, 2] + ref[:, 2])
    x0 = jnp.zeros(12, hip_offsets.dtype).at[2].set(height)
    feet = x0[:3] + hip_offsets + ref

    def residual(zrp):
        return ocp_lib.hip_to_foot(x0.at[jnp.array([2, 6, 7])].set(zrp), feet,
                                   hip_offsets).reshape(-1)

    jac = jax.jacfwd(residual)(x0[jnp.array([2, 6, 7])])
    return jnp.einsum("ri,r,ri->i", jac, controller.weights.mobility[0], jac), height


def case_controller(controller, mode: str, hip_offsets):
    """The controller of a case: Table 2 ("mobility"), M = 0 ("table2"), or M = 0 with z, roll
    and pitch tracked (``level_baseline``; "level", the conventional NMPC of Fig. 8)."""
    if mode == "mobility":
        return controller
    weights = controller.weights._replace(mobility=0.0 * controller.weights.mobility)
    if mode == "level":
        q, height = level_baseline(controller, hip_offsets)
        weights = weights._replace(state=weights.state.at[:, jnp.array([2, 6, 7])].set(q))
        controller = controller._replace(generator=controller.generator._replace(
            height_above_feet=height))
    return controller._replace(weights=weights)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pallets", type=int, default=3)
    parser.add_argument("--trials", type=int, default=5, help="layouts per speed")
    parser.add_argument("--speeds", type=float, nargs="+", default=[0.05, 0.1])
    parser.add_argument("--seconds", type=float, default=None,
                        help="simulated time (default: long enough to cross at each speed)")
    parser.add_argument("--mobility-off", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs"))
    parser.add_argument("--video", type=pathlib.Path, default=None, help=render.VIDEO_HELP)
    budget.add_timing_argument(parser, 250, "the first trial")
    args = parser.parse_args(argv)
    if args.pallets < 1 or args.trials < 1 or min(args.speeds) <= 0:
        parser.error("--pallets and --trials must be positive, --speeds positive")

    boxes_per_trial = layouts(args.trials, args.pallets, args.seed)
    end_x = max(float(edges_x(b)[-1]) for b in boxes_per_trial)
    # The hind feet (0.37 m behind the CoM) must pass the last edge, plus a margin.
    distance = end_x + 0.37 + 0.3
    seconds = args.seconds or 0.5 + distance / min(args.speeds)
    ticks = int(np.ceil(seconds / 0.04))
    m = model.box_scene(args.pallets)
    config = rollout.SimConfig(ticks=ticks, log_every=5)
    run = rollout.make_rollout(m, config)
    ground = terrain.flat(x_range=(-1.0, end_x + 1.5), y_range=(-1.0, 1.0))

    cases = []  # (name, speed, boxes, mode): "mobility", "level" or "table2" (module docstring)
    for v in args.speeds:
        cases += [(f"v{v:g}_layout{i}", v, b, "mobility") for i, b in enumerate(boxes_per_trial)]
    if args.mobility_off:
        cases += [(f"v{args.speeds[0]:g}_layout0_{name}", args.speeds[0], boxes_per_trial[0],
                   mode) for name, mode in (("mobility_off", "level"),
                                            ("mobility_off_table2", "table2"))]
    trials, controllers = [], []
    hips = model.srbd_parameters(m).robot.hip_offsets
    for _, v, boxes, mode in cases:
        trials.append(rollout.make_trial(((0.0, 0.0, 0.0), (v, 0.0, 0.0)),
                                         command_times=(0.0, 0.2), boxes=boxes))
        c = rollout.default_controller(m, gait_lib.walk(),
                                       heightmap=terrain.add_boxes(ground, boxes))
        controllers.append(case_controller(c, mode, hips))
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    program = jax.jit(jax.vmap(run))
    bt, bc = stack(trials), stack(controllers)
    logs, compile_s, wall_s = rollout.compile_and_run(program, bt, bc)
    if args.video:
        render.render_batch_trial(m, logs, bt, args.video, speed=2.0)

    results, per_case = {}, []
    for i, (name, v, boxes, mode) in enumerate(cases):
        log = jax.tree.map(lambda a: np.asarray(a[i]), logs)
        hm = controllers[i].heightmap
        state = log.state
        euler, _, fell = rollout.fall_over_terrain(log, hm)
        edges = edges_x(boxes)
        tds = touchdowns(log)
        # Horizontal distance to the nearest pallet outline (front, rear or side edge).
        td_edge = min((float(terrain.box_outline_distance(boxes, p[:2])) for _, p in tds),
                      default=np.inf)
        # Planned touchdown points: stage-0 footholds of the legs planned in swing.
        swing = log.planned_flags < 0.5
        targets = log.planned_feet[swing]  # (K, 3)
        planned_edge = float(np.min(terrain.box_outline_distance(boxes, targets[:, :2]))) \
            if targets.size else np.inf
        hind_x = float(log.foot_positions[-1, 2:, 0].max())
        on_first = (state[:, 0] > edges[0]) & (state[:, 0] < edges[1])
        results[name] = {
            "speed": v, "mode": mode, "mobility": mode == "mobility",
            "z_roll_pitch_weights": controllers[i].weights.state[0, [2, 6, 7]].tolist(),
            "height_above_feet_m": float(controllers[i].generator.height_above_feet),
            "heights": np.asarray(boxes.height).round(3).tolist(),
            "edges_x": edges.round(3).tolist(),
            "crossed": bool(np.min(log.foot_positions[-1, :, 0]) > edges[-1]),
            "fell": bool(fell.any()),
            "fall_time_s": float(log.time[np.argmax(fell)]) if fell.any() else None,
            "final_hind_foot_x": hind_x,
            "min_touchdown_distance_to_edge_m": td_edge,
            "min_planned_touchdown_distance_to_edge_m": planned_edge,
            "pitch_range_deg": [float(np.degrees(euler[:, 1].min())),
                                float(np.degrees(euler[:, 1].max()))],
            "planned_pitch_range_deg": [float(np.degrees(log.planned_state[:, 7].min())),
                                        float(np.degrees(log.planned_state[:, 7].max()))],
            "pitch_on_first_pallet_deg": [float(np.degrees(euler[on_first, 1].min())),
                                          float(np.degrees(euler[on_first, 1].max()))]
            if on_first.any() else None,
            "rti_failures": int(np.sum(log.rti_status > 1)),
            "rti_max_iterations_ticks": int(np.sum(log.rti_status == 1)),
            "mean_rti_qp_iterations": float(np.mean(log.qp_iterations)),
        }
        per_case.append((name, log, euler, boxes, tds))

    on = [r for r in results.values() if r["mobility"]]
    checks = {
        "all_cross_without_fall": all(r["crossed"] and not r["fell"] for r in on),
        "planned_touchdowns_off_edges": all(
            r["min_planned_touchdown_distance_to_edge_m"] >= EDGE_CHECK for r in on),
        # Climbing (pitch < 0: nose up in ZYX with x forward, z up) and descending (> 0).
        "pitch_rises_and_falls_with_mobility": all(r["pitch_range_deg"][0] < -2.0
                                                   and r["pitch_range_deg"][1] > 2.0 for r in on),
    }
    by_mode = {r["mode"]: r for r in reversed(list(results.values()))}  # first of each mode
    level = by_mode.get("level")
    if level is not None:
        checks["level_base_with_mobility_off"] = bool(
            not level["fell"] and max(abs(a) for a in level["pitch_range_deg"]
                                      + level["planned_pitch_range_deg"]) <= LEVEL_CHECK_DEG)
    result = {
        "scenario": {"pallets": args.pallets, "trials_per_speed": args.trials,
                     "speeds": args.speeds, "seconds": ticks * 0.04, "seed": args.seed,
                     "first_pallet_x": FIRST_PALLET},
        "checks": checks, "all_passed": bool(all(checks.values())), "trials": results,
        "mobility_off": level,
        "mobility_off_table2": by_mode.get("table2"),
        "timing": {"compile_s": compile_s, "run_s": wall_s, "trials": len(cases),
                   "robot_s_per_wall_s": len(cases) * ticks * 0.04 / wall_s,
                   "vmapped_program_ms_per_tick": 1e3 * wall_s / ticks,
                   "device": str(jax.devices()[0])},
    }
    if args.timing_ticks > 0:
        result["realtime"] = budget.replay_timing(
            m, config, trials[0], controllers[0], jax.tree.map(lambda a: a[0], logs),
            ticks=args.timing_ticks)

    args.out.mkdir(parents=True, exist_ok=True)
    fig, (ax_p, ax_z, ax_f) = plt.subplots(3, 1, figsize=(11, 10), sharex=True)
    colours = {v: c for v, c in zip(args.speeds, ("tab:red", "tab:blue", "tab:green"))}
    for name, log, euler, boxes, _ in per_case:
        if not results[name]["mobility"]:
            continue
        c = colours.get(results[name]["speed"], "k")
        ax_p.plot(log.state[:, 0], np.degrees(euler[:, 1]), c=c, lw=0.7)
        ax_z.plot(log.state[:, 0], log.state[:, 2], c=c, lw=0.7)
    for edge in edges_x(per_case[0][3]):
        ax_p.axvline(edge, c="k", ls="--", lw=0.5)
    ax_p.set_ylabel("pitch [deg] (< 0: nose up)")
    ax_z.set_ylabel("CoM z [m]")
    name, log, _, boxes, tds = [c for c in per_case if results[c[0]]["mobility"]][-1]
    for leg in range(4):
        line, = ax_f.plot(log.foot_positions[:, leg, 0], log.foot_positions[:, leg, 2], lw=0.7,
                          label=LEG_NAMES[leg])
        for lg, p in tds:
            if lg == leg:
                ax_f.plot(p[0], p[2], "o", ms=3, c=line.get_color())
    for cx, sx, h in zip(np.asarray(boxes.center[:, 0]), np.asarray(boxes.size[:, 0]),
                         np.asarray(boxes.height)):
        ax_f.add_patch(plt.Rectangle((cx - sx / 2, 0.0), sx, h, color="0.8"))
    ax_f.set_ylabel(f"feet z [m] ({name})")
    ax_f.set_xlabel("CoM x / foot x [m]")
    ax_f.legend(fontsize=7)
    for ax in (ax_p, ax_z, ax_f):
        ax.grid(alpha=0.3)
    fig.suptitle("Pallet crossing (Fig. 9): " + ", ".join(
        f"{v} m/s {colours[v].split(':')[1]}" for v in args.speeds) + f"; checks {checks}",
        fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out / "pallet_crossing.png", dpi=100)
    if level is not None:
        fig8, ax = plt.subplots(figsize=(9, 4))
        for name, log, euler, _, _ in per_case:
            if name.startswith(f"v{args.speeds[0]:g}_layout0"):
                label = {"mobility": "mobility on", "level": "mobility off (level tracking)",
                         "table2": "M = 0, Table 2"}[results[name]["mode"]]
                ax.plot(log.time, np.degrees(euler[:, 1]), label=f"actual, {label}")
                ax.plot(log.time, np.degrees(log.planned_state[:, 7]), ":",
                        label=f"planned, {label}")
        ax.set_ylim(-30, 30)  # a fall's planned pitch is unbounded
        ax.set_xlabel("time [s]")
        ax.set_ylabel("pitch [deg] (< 0: nose up)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig8.suptitle("Pitch with and without the mobility cost (Fig. 8)")
        fig8.tight_layout()
        fig8.savefig(args.out / "pallet_mobility_on_off.png", dpi=100)
    (args.out / "pallet_crossing.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
