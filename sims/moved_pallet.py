"""Traversing a repositioned pallet (paper VIII-C3, Fig. 17): while HyQ crawls forward at
0.05 m/s under the NMPC + WBC in MJX, a pallet (0.13 m high, 0.8 m long) is pushed in front of
it; the heightmap sees it, the footholds adapt and the NMPC pitches the trunk up.

Plant: one box of a ``model.box_scene(1)`` that starts beside the robot (y = ``--side``) and
slides sideways in front of it between ``--move-at`` and ``--move-at + --move-for``
(``rollout.BoxMove``: the geom's pose is set at every physics step).  Controller: its heightmap
holds the pallet at the side until ``--move-at + --move-for + --delay`` and then where it was
pushed (``rollout.MapUpdate``, built with ``terrain.move_box``; the paper's map comes from a
camera at 30 Hz, so a short delay).  The footholds of (13) are re-planned on the new map at every
tick (with the foothold adaptation keeping them ``stepping.DEFAULT_EDGE_MARGIN`` off the edges).

Checks (JSON): no fall; a front foot lands on the pallet; every planned front touchdown after
the map update is either on the pallet top or before its rear edge, off the edge by the margin;
the plan pitches the trunk nose up (pitch < 0) before the first front foot lands on the pallet
(the paper: "the NMPC decides to adjust the base pitch while swinging the RF leg onto the pallet").
Reported: planned and actual pitch vs time, the touchdown time and point of the first front foot
on the pallet, the planned front footholds before and after the update, the real-time budget
(``sim.budget.replay_timing``).  Plot: ``moved_pallet.png``.

    python sims/moved_pallet.py --out outputs            # 0.05 m/s, 11 s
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

from nmpc_jax import model, terrain  # noqa: E402
from nmpc_jax.reference import gait as gait_lib  # noqa: E402
from nmpc_jax.reference import stepping  # noqa: E402
from nmpc_jax.robot import LEG_NAMES  # noqa: E402
from nmpc_jax.sim import budget, rollout  # noqa: E402

FRONT = (0, 1)  # LF, RF
EDGE_CHECK = 0.045  # the foothold margin less the edge field's interpolation tolerance [m]


def setup(args):
    """(MjModel, Trial, ControllerParams, the pallet before / after)."""
    m = model.box_scene(1)
    size = (args.length, args.width)
    before = terrain.make_box((args.rear + 0.5 * args.length, args.side), size, args.height)
    ground = terrain.flat(x_range=(-1.0, args.rear + args.length + 1.5),
                          y_range=(-1.0, args.side + 0.5 * args.width + 0.3))
    seen_before = terrain.add_boxes(ground, before)
    seen_after, after = terrain.move_box(seen_before, before,
                                         jnp.asarray([before.center[0], 0.0]))
    stack = lambda box: jax.tree.map(lambda a: a[None], box)  # noqa: E731
    trial = rollout.make_trial(((0.0, 0.0, 0.0), (args.speed, 0.0, 0.0)),
                               command_times=(0.0, 0.2), boxes=stack(before))
    trial = trial._replace(box_move=rollout.make_box_move(args.move_at, args.move_for,
                                                          stack(after)))
    controller = rollout.default_controller(m, gait_lib.walk(), heightmap=seen_before)
    update_time = args.move_at + args.move_for + args.delay
    controller = controller._replace(map_update=rollout.MapUpdate(
        jnp.asarray(update_time), seen_after))
    return m, trial, controller, before, after, update_time


def front_touchdowns(log):
    """(time, leg, position) of the detected touchdowns of the front feet."""
    measured = np.asarray(log.measured_contacts)
    feet = np.asarray(log.foot_positions)
    t = np.asarray(log.time)
    out = []
    for leg in FRONT:
        for i in np.flatnonzero((measured[1:, leg] > 0.5) & (measured[:-1, leg] < 0.5)) + 1:
            out.append((float(t[i]), leg, feet[i, leg]))
    return sorted(out, key=lambda e: e[0])


def planned_front_footholds(log):
    """(tick time, leg, planned touchdown point) of the front legs while in swing (stage 0)."""
    flags = np.asarray(log.planned_flags)
    feet = np.asarray(log.planned_feet)
    t = np.asarray(log.tick_time)
    return [(float(t[k]), leg, feet[k, leg]) for k in range(len(t)) for leg in FRONT
            if flags[k, leg] < 0.5]


def analyse(args, log, controller, after, update_time, foot_radius):
    t = np.asarray(log.time)
    euler, _, fell = rollout.fall_over_terrain(log, controller.map_update.heightmap)
    rear, front = float(after.center[0] - 0.5 * after.size[0]), float(
        after.center[0] + 0.5 * after.size[0])
    on_top = lambda p: p[2] > args.height - 0.02  # noqa: E731
    landed = [(tt, leg, p) for tt, leg, p in front_touchdowns(log)
              if p[2] - foot_radius > args.height - 0.02]
    first = landed[0] if landed else None
    planned = planned_front_footholds(log)
    after_update = [(tt, leg, p) for tt, leg, p in planned if tt >= update_time]
    before_update = [(tt, leg, p) for tt, leg, p in planned if tt < update_time]

    def edge_distance(p):  # to the pallet's outline (front, rear or side edge)
        return float(terrain.box_outline_distance(after, p[:2]))

    adapted = all((on_top(p) and p[0] >= rear) or p[0] <= rear for _, _, p in after_update)
    off_edges = all(edge_distance(p) >= EDGE_CHECK for _, _, p in after_update)
    pitch_plan = np.asarray(log.planned_state[:, 7])
    window = (t >= update_time) & (t < (first[0] if first else t[-1]))
    lead = None
    # Nose up: 1 deg beyond the planned pitch's range on the floor before the update (the
    # crawl's own pitch oscillation).
    threshold = min(pitch_plan[t < update_time].min(), 0.0) - np.radians(1.0)
    if first is not None and window.any():
        nose_up = window & (pitch_plan < threshold)
        lead = float(first[0] - t[nose_up][0]) if nose_up.any() else None

    def unique(entries):  # one entry per swing (the planned touchdown changes little in one)
        out, seen = [], set()
        for tt, leg, p in entries:
            key = (leg, round(float(p[0]), 2), round(float(p[2]), 2))
            if key not in seen:
                seen.add(key)
                out.append({"tick_time": tt, "leg": LEG_NAMES[leg],
                            "point": np.round(p, 3).tolist()})
        return out

    return {
        "fell": bool(fell.any()),
        "fall_time_s": float(t[np.argmax(fell)]) if fell.any() else None,
        "pallet_after": {"rear_x": rear, "front_x": front, "height": args.height},
        "map_update_time_s": update_time,
        "first_front_touchdown_on_pallet": None if first is None else {
            "time_s": first[0], "leg": LEG_NAMES[first[1]],
            "point": np.round(first[2], 4).tolist(),
            "distance_to_rear_edge_m": float(first[2][0] - rear)},
        "planned_front_footholds_before_update": unique(before_update)[-4:],
        "planned_front_footholds_after_update": unique(after_update),
        "min_planned_front_foothold_edge_distance_after_update_m":
            min((edge_distance(p) for _, _, p in after_update), default=None),
        "planned_pitch_before_update_deg": [
            float(np.degrees(pitch_plan[t < update_time].min())),
            float(np.degrees(pitch_plan[t < update_time].max()))],
        "min_planned_pitch_before_touchdown_deg": float(np.degrees(pitch_plan[window].min()))
        if window.any() else None,
        "planned_pitch_at_touchdown_deg": None if first is None else float(
            np.degrees(np.interp(first[0], t, pitch_plan))),
        "actual_pitch_at_touchdown_deg": None if first is None else float(
            np.degrees(np.interp(first[0], t, euler[:, 1]))),
        "nose_up_threshold_deg": float(np.degrees(threshold)),
        "nose_up_lead_before_touchdown_s": lead,
        "rti_failures": int(np.sum(np.asarray(log.rti_status) > 1)),
    }, {"adapted": adapted, "off_edges": off_edges}, euler


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", type=float, default=0.05)
    parser.add_argument("--seconds", type=float, default=11.0)
    parser.add_argument("--height", type=float, default=0.13)
    parser.add_argument("--length", type=float, default=0.8)
    parser.add_argument("--width", type=float, default=1.2)
    parser.add_argument("--rear", type=float, default=0.62,
                        help="x of the pallet's rear face once pushed [m]")
    parser.add_argument("--side", type=float, default=1.7, help="its y before the push [m]")
    parser.add_argument("--move-at", type=float, default=2.0)
    parser.add_argument("--move-for", type=float, default=1.0)
    parser.add_argument("--delay", type=float, default=0.1,
                        help="perception delay of the map update after the push [s]")
    parser.add_argument("--no-timing", action="store_true", help="skip the real-time replay")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs"))
    args = parser.parse_args(argv)
    if min(args.speed, args.seconds, args.height, args.length, args.width) <= 0 or min(
            args.move_at, args.move_for, args.delay) < 0:
        parser.error("sizes, --speed, --seconds must be positive, times non-negative")
    if args.side - 0.5 * args.width < 0.6:
        parser.error("--side must keep the pallet clear of the robot (>= 0.6 m + width / 2)")

    m, trial, controller, before, after, update_time = setup(args)
    ticks = int(round(args.seconds / 0.04))
    config = rollout.SimConfig(ticks=ticks, log_every=5)
    run = rollout.make_rollout(m, config)
    log, compile_s, run_s = rollout.compile_and_run(jax.jit(run), trial, controller)
    log_np = jax.tree.map(np.asarray, log)
    foot_radius = float(m.geom_size[model.model_indices(m).foot_geoms[0], 0])
    summary, flags, euler = analyse(args, log_np, controller, after, update_time, foot_radius)
    first = summary["first_front_touchdown_on_pallet"]
    checks = {
        "no_fall": not summary["fell"],
        "front_foot_lands_on_pallet": first is not None,
        "footholds_adapt_to_the_moved_pallet": flags["adapted"] and flags["off_edges"],
        "plan_pitches_up_before_touchdown": summary["nose_up_lead_before_touchdown_s"]
        is not None and summary["nose_up_lead_before_touchdown_s"] > 0.0,
    }
    result = {
        "scenario": {k: getattr(args, k) for k in ("speed", "seconds", "height", "length",
                                                   "width", "rear", "side", "move_at",
                                                   "move_for", "delay")},
        "checks": checks, "all_passed": bool(all(checks.values())), "trial": summary,
        "edge_margin_m": stepping.DEFAULT_EDGE_MARGIN,
        "timing": {"compile_s": compile_s, "run_s": run_s, "ticks": ticks,
                   "device": str(jax.devices()[0])},
    }
    if not args.no_timing:
        result["realtime"] = budget.replay_timing(m, config, trial, controller, log)

    args.out.mkdir(parents=True, exist_ok=True)
    t = log_np.time
    fig, (ax_p, ax_f) = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    ax_p.plot(t, np.degrees(log_np.planned_state[:, 7]), "r-", label="planned")
    ax_p.plot(t, np.degrees(euler[:, 1]), "b--", label="actual")
    for tt, style, label in ((args.move_at, "k:", "push starts"),
                             (args.move_at + args.move_for, "k-.", "push ends"),
                             (update_time, "g--", "map update")):
        ax_p.axvline(tt, ls=style[1:], c=style[0], lw=0.8, label=label)
    if first:
        ax_p.axvline(first["time_s"], c="m", lw=0.8, label=f"{first['leg']} lands on pallet")
    ax_p.set_ylabel("pitch [deg] (< 0: nose up)")
    ax_p.legend(fontsize=7)
    ax_p.grid(alpha=0.3)
    for leg in FRONT:
        ax_f.plot(t, log_np.foot_positions[:, leg, 2], lw=0.8, label=f"{LEG_NAMES[leg]} foot z")
    ax_f.axhline(args.height, c="0.5", lw=0.6, label="pallet top")
    ax_f.set_xlabel("time [s]")
    ax_f.set_ylabel("z [m]")
    ax_f.legend(fontsize=7)
    ax_f.grid(alpha=0.3)
    fig.suptitle(f"Repositioned pallet (Fig. 17), {args.speed:g} m/s, {args.height:g} m high; "
                 f"checks passed: {all(checks.values())}", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out / "moved_pallet.png", dpi=100)
    (args.out / "moved_pallet.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
