"""Walk into a V-shaped chimney (paper VIII-B2, Figs. 10-11): HyQ in MJX under the NMPC + WBC
crawls at 0.03 m/s into a chimney whose walls are inclined at 35 deg, friction mu = 0.7.

Plant: the two walls are four inclined boxes (``model.chimney_walls``: per side a funnel, where
the floor narrows from ``--entry-width`` to ``--floor-width`` over ``--entry-length``, then
parallel walls), set per trial in a ``model.box_scene(4)`` (``Trial.boxes`` as a
``model.BoxGeometry``); every geom has the friction ``--mu``.  Controller: the same chimney as a
heightmap (``terrain.v_chimney``, identical surface up to the bilinear interpolation at the
floor line); the reference generator takes the contact normals of the footholds from it, the
OCP's friction pyramids (7) and the force-robustness cost (2d) are written in those contact
frames K, and the WBC's QP (17) uses the same normals.  On a 35 deg wall a vertical force has
|f_t| / f_n = tan 35 deg = 0.7002: it is just outside the cone, so the legs must squeeze the
walls.

On the funnel the walls' normals lean backwards (n_x = -0.17 with the defaults): the
force-robustness cost penalises the forward tangential force that walking in needs (rho P_x =
3e-3 N^-2 against Q_v = 100 on a 0.03 m/s command), so with it the NMPC advances slowly
(``progress_fraction_of_command``).

Trials (one vmapped program): the paper's weights (rho = 3e-5, P = (100, 100, 1)) and the same
without the robustness cost (rho = 0); ``--plant-mu`` adds both for plant frictions other than
the controller's mu (the robustness cost is meant to give margin against such errors).
Checks (JSON): with the robustness cost the robot enters without a fall and its LF foot stands
on the wall; the LF ground-reaction force (planned u_0, WBC f^d and the simulated contact force)
stays inside mu f_n in the wall's contact frame: the largest |f_t| / (mu f_n) (Euclidean,
Fig. 11), max(|f_t1|, |f_t2|) / (mu f_n) (the pyramid (7)) and the fraction of samples above
0.9 are reported; the simulated force keeps ``MARGIN`` off the cone, and at most a fifth as
many planned samples come above 0.9 as with rho = 0; with rho = 0: fall / no fall, the same
ratios and the LF slip on the wall (all before a fall).
The real-time budget (``sim.budget.replay_timing``) of the first trial is in ``realtime``.
Plots: ``chimney_grf.png`` (Figs. 10-11: LF f_t1, f_t2 with +-mu f_n over one gait cycle, and
f_n vs |f_t| with the cone bound), ``chimney_walk.png`` (CoM x, trunk height, roll, LF foot y-z).

    python sims/chimney.py --out outputs                 # 0.03 m/s, 30 s, rho on / off
    python sims/chimney.py --seconds 8 --speed 0.08 --out outputs     # short
    python sims/chimney.py --plant-mu 0.6 0.5 0.4 --out outputs       # + friction errors
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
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
from nmpc_jax.rotations import contact_frame  # noqa: E402
from nmpc_jax.sim import budget, metrics, rollout  # noqa: E402

LF = 0
MARGIN = 0.05  # of |f_t| / (mu f_n) from the cone, for the simulated LF force with rho
WALL_TILT = math.radians(20.0)  # a foothold whose normal is tilted more than this is on a wall
MAP_X = (-1.0, 4.0)
MAP_Y = (-1.0, 1.0)


def geometry(args) -> dict:
    return dict(start=args.start, entry_length=args.entry_length, entry_width=args.entry_width,
                floor_width=args.floor_width, incline=math.radians(args.incline))


def scene(args):
    """(MjModel, wall geometry, controller heightmap) of the chimney of ``args``."""
    g = geometry(args)
    walls = model.chimney_walls(**g, end=MAP_X[1], reach=MAP_Y[1])
    hm = terrain.v_chimney(**g, wall_height=10.0, x_range=MAP_X, y_range=MAP_Y)
    return model.box_scene(4), walls, hm


def cases(m, walls, hm, args):
    """[(name, Trial, ControllerParams)]: rho = 3e-5 (Table 1) and rho = 0 with the plant's
    friction = the controller's mu, then both for every ``--plant-mu`` (controller mu kept)."""
    out = []
    variants = [("", args.mu)] + [(f"_plant_mu{v:g}", v) for v in args.plant_mu]
    for (suffix, plant_mu), (name, rho_scale) in itertools.product(
            variants, (("robustness_on", 1.0), ("robustness_off", 0.0))):
        name += suffix
        trial = rollout.make_trial(((0.0, 0.0, 0.0), (args.speed, 0.0, 0.0)),
                                   command_times=(0.0, 0.2), friction=plant_mu, boxes=walls)
        c = rollout.default_controller(m, gait_lib.walk(), heightmap=hm)
        mu = jnp.full((4,), args.mu)
        c = c._replace(weights=c.weights._replace(rho=rho_scale * c.weights.rho),
                       generator=c.generator._replace(friction_coefficient=mu),
                       wbc=c.wbc._replace(friction_coefficient=mu))
        out.append((name, trial, c))
    return out


def cone_ratios(forces, normals, mu):
    """Euclidean |f_t| / (mu f_n) and pyramid max(|f_t1|, |f_t2|) / (mu f_n) in the contact
    frame K of ``normals``; forces (..., 3) world, normals (..., 3)."""
    local = np.einsum("...ji,...j->...i", np.asarray(contact_frame(jnp.asarray(normals))),
                      np.asarray(forces))
    fn = np.maximum(local[..., 2], 1e-9)
    return (np.linalg.norm(local[..., :2], axis=-1) / (mu * fn),
            np.max(np.abs(local[..., :2]), axis=-1) / (mu * fn), local)


def lf_forces(log, hm, mu, until=np.inf):
    """LF force ratios on the wall: planned u_0 (per tick), WBC f^d and simulated (per sample),
    before time ``until`` (a fall)."""
    out = {}
    feet_plan = np.asarray(log.planned_feet[:, LF])
    n_plan = np.asarray(terrain.normal(hm, jnp.asarray(feet_plan[:, :2])))
    on_wall_plan = (np.asarray(log.planned_flags[:, LF]) > 0.5) & (n_plan[:, 2] < math.cos(
        WALL_TILT))
    feet = np.asarray(log.foot_positions[:, LF])
    n_feet = np.asarray(terrain.normal(hm, jnp.asarray(feet[:, :2])))
    wall = n_feet[:, 2] < math.cos(WALL_TILT)
    sources = {
        "planned": (np.asarray(log.planned_forces[:, 0:3]), n_plan, on_wall_plan),
        "wbc": (np.asarray(log.wbc_forces[:, 0:3]), n_feet,
                wall & (np.asarray(log.contact_flags[:, LF]) > 0.5)),
        "simulated": (np.asarray(log.contact_forces[:, 0:3]), n_feet,
                      wall & (np.asarray(log.measured_contacts[:, LF]) > 0.5)),
    }
    for name, (f, normals, sel) in sources.items():
        euclid, pyramid, local = cone_ratios(f, normals, mu)
        # Landing and lift-off samples carry a few newtons: ratios of them mean nothing.  The
        # simulated force is the sum over the foot's contacts (floor and wall at the floor
        # line), read in the heightmap's frame: there it can exceed MuJoCo's own cone a little.
        times = np.asarray(log.tick_time if name == "planned" else log.time)
        loaded = sel & (local[:, 2] > 20.0) & (times < until)
        out[name] = {
            "samples_on_wall": int(loaded.sum()),
            "max_tangential_over_mu_fn": float(euclid[loaded].max()) if loaded.any() else None,
            "p95_tangential_over_mu_fn": float(np.percentile(euclid[loaded], 95))
            if loaded.any() else None,
            "max_pyramid_ratio": float(pyramid[loaded].max()) if loaded.any() else None,
            "fraction_above_0.9": float(np.mean(euclid[loaded] > 0.9)) if loaded.any() else None,
            "_local": local, "_mask": loaded,
        }
    return out


def run_cases(args, seconds):
    m, walls, hm = scene(args)
    ticks = int(round(seconds / 0.04))
    config = rollout.SimConfig(ticks=ticks, log_every=5)
    run = rollout.make_rollout(m, config)
    named = cases(m, walls, hm, args)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    trials, controllers = stack([t for _, t, _ in named]), stack([c for _, _, c in named])
    logs, compile_s, run_s = rollout.compile_and_run(jax.jit(jax.vmap(run)), trials,
                                                     controllers)
    return m, config, hm, named, logs, {"compile_s": compile_s, "run_s": run_s, "ticks": ticks}


def summarize_case(log, hm, mu):
    euler, clearance, fell = rollout.fall_over_terrain(log, hm)
    state = np.asarray(log.state)
    t = np.asarray(log.time)
    until = t[np.argmax(fell)] if fell.any() else np.inf  # ratios and slip before a fall
    forces = lf_forces(log, hm, mu, until=until)
    feet = np.asarray(log.foot_positions[:, LF])
    n_feet = np.asarray(terrain.normal(hm, jnp.asarray(feet[:, :2])))
    contact = np.asarray(log.measured_contacts[:, LF]) > 0.5
    on_wall = contact & (n_feet[:, 2] < math.cos(WALL_TILT)) & (t < until)
    slip = np.asarray(metrics.foot_slip(jnp.asarray(log.foot_positions),
                                        jnp.asarray(log.measured_contacts)))[:, LF]
    status = np.asarray(log.rti_status)
    return {
        "fell": bool(fell.any()),
        "fall_time_s": float(t[np.argmax(fell)]) if fell.any() else None,
        "final_com_x": float(state[-1, 0]),
        "progress_fraction_of_command": float((state[-1, 0] - state[0, 0]) / max(
            np.sum(np.asarray(log.command[:, 0])) * (t[1] - t[0]), 1e-9)),
        "final_lf_foot": feet[-1].round(4).tolist(),
        "max_lf_foot_height_on_wall": float(feet[on_wall, 2].max()) if on_wall.any() else None,
        "lf_samples_on_wall": int(on_wall.sum()),
        "lf_slip_on_wall_m": float(slip[on_wall[1:] & on_wall[:-1]].sum()),
        "max_abs_roll_deg": float(np.degrees(np.abs(euler[:, 0]).max())),
        "trunk_height_range": [float(log.qpos_base[:, 2].min()),
                               float(log.qpos_base[:, 2].max())],
        "lf_force": {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")}
                     for k, v in forces.items()},
        "rti_failures": int(np.sum(status > 1)),
        "mean_rti_qp_iterations": float(np.mean(np.asarray(log.qp_iterations))),
    }, forces, euler, on_wall


def plot(args, named, logs, per_case, out):
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    colours = ("tab:blue", "tab:red")
    for c, (name, _, _) in zip(colours, named):
        log, forces = per_case[name]["log"], per_case[name]["forces"]
        wbc = forces["wbc"]
        t = np.asarray(log.time)
        mask = wbc["_mask"]
        if mask.any():  # one gait cycle (2 s) ending at the last LF sample on the wall
            t_end = t[mask][-1]
            cycle = mask & (t > t_end - 2.0)
            local = wbc["_local"]
            ax = axes[0, 0] if name == "robustness_on" else axes[0, 1]
            ax.plot(t[cycle], local[cycle, 0], ".", ms=3, label="f_t1 (K x)")
            ax.plot(t[cycle], local[cycle, 1], ".", ms=3, label="f_t2 (K y)")
            ax.plot(t[cycle], args.mu * local[cycle, 2], "r-", lw=0.8, label="+- mu f_n")
            ax.plot(t[cycle], -args.mu * local[cycle, 2], "r-", lw=0.8)
            ax.set_title(f"LF WBC force in the wall's contact frame, {name}", fontsize=9)
            ax.set_xlabel("time [s]")
            ax.set_ylabel("[N]")
            ax.legend(fontsize=7)
            ax.grid(alpha=0.3)
        for source, marker in (("wbc", "."), ("planned", "x"), ("simulated", "+")):
            f = forces[source]
            if f["_mask"].any():
                loc = f["_local"][f["_mask"]]
                axes[1, 0].plot(loc[:, 2], np.linalg.norm(loc[:, :2], axis=-1), marker, c=c,
                                ms=3, alpha=0.5, label=f"{name} {source}")
    fn = np.linspace(0.0, 500.0, 2)
    axes[1, 0].plot(fn, args.mu * fn, "r-", label="mu f_n")
    axes[1, 0].set_xlabel("f_n (contact frame) [N]")
    axes[1, 0].set_ylabel("|f_t| [N]")
    axes[1, 0].set_title("LF on the wall: normal vs tangential force (Fig. 11)", fontsize=9)
    axes[1, 0].legend(fontsize=6)
    axes[1, 0].grid(alpha=0.3)
    for c, (name, _, _) in zip(colours, named):
        log = per_case[name]["log"]
        feet = np.asarray(log.foot_positions[:, LF])
        axes[1, 1].plot(feet[:, 1], feet[:, 2], c=c, lw=0.7, label=f"LF foot y-z, {name}")
    axes[1, 1].set_xlabel("y [m]")
    axes[1, 1].set_ylabel("z [m]")
    axes[1, 1].legend(fontsize=7)
    axes[1, 1].grid(alpha=0.3)
    fig.suptitle(f"V-chimney, {args.incline:g} deg walls, mu = {args.mu:g}, "
                 f"{args.speed:g} m/s (Figs. 10-11)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "chimney_grf.png", dpi=100)

    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for c, (name, _, _) in zip(colours, named):
        log, euler = per_case[name]["log"], per_case[name]["euler"]
        t = np.asarray(log.time)
        axes[0].plot(t, np.asarray(log.state[:, 0]), c=c, label=name)
        axes[1].plot(t, np.asarray(log.qpos_base[:, 2]), c=c, label=name)
        axes[2].plot(t, np.degrees(euler[:, 0]), c=c, label=name)
    for ax, label in zip(axes, ("CoM x [m]", "trunk z [m]", "roll [deg]")):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(out / "chimney_walk.png", dpi=100)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", type=float, default=0.03)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--incline", type=float, default=35.0, help="wall incline [deg]")
    parser.add_argument("--mu", type=float, default=0.7)
    parser.add_argument("--start", type=float, default=0.25, help="x of the chimney entry [m]")
    parser.add_argument("--entry-length", type=float, default=1.0, help="funnel length [m]")
    parser.add_argument("--entry-width", type=float, default=0.8)
    parser.add_argument("--floor-width", type=float, default=0.2)
    parser.add_argument("--plant-mu", type=float, nargs="*", default=[],
                        help="extra trials (rho on / off) whose plant friction differs from "
                             "the controller's --mu (friction uncertainty)")
    parser.add_argument("--no-timing", action="store_true", help="skip the real-time replay")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs"))
    args = parser.parse_args(argv)
    if args.speed <= 0 or args.seconds <= 0 or not 0 < args.incline < 90 or args.mu <= 0:
        parser.error("--speed, --seconds, --mu must be positive and --incline in (0, 90) deg")

    m, config, hm, named, logs, timing = run_cases(args, args.seconds)
    results, per_case = {}, {}
    for i, (name, trial, controller) in enumerate(named):
        log = jax.tree.map(lambda a: np.asarray(a[i]), logs)
        summary, forces, euler, _ = summarize_case(log, hm, args.mu)
        results[name] = summary
        per_case[name] = {"log": log, "forces": forces, "euler": euler}
    on, off = results["robustness_on"], results["robustness_off"]
    ratio = lambda r, s: r["lf_force"][s]["max_tangential_over_mu_fn"]  # noqa: E731
    checks = {
        "enters_without_fall_with_robustness": (not on["fell"]) and on["lf_samples_on_wall"] > 0
        and (on["max_lf_foot_height_on_wall"] or 0.0) > 0.03,
        "lf_inside_cone_planned": ratio(on, "planned") is not None
        and on["lf_force"]["planned"]["max_pyramid_ratio"] <= 1.0 + 1e-6,
        "lf_inside_cone_wbc": ratio(on, "wbc") is not None
        and on["lf_force"]["wbc"]["max_pyramid_ratio"] <= 1.0 + 1e-6,
        "robustness_moves_lf_force_towards_normal": ratio(on, "planned") is not None
        and ratio(off, "planned") is not None and ratio(on, "planned") < ratio(off, "planned"),
        # The force that acts (MuJoCo's contact force) keeps MARGIN off the cone with rho, and
        # at most a fifth as many planned samples come within 0.9 of it as without.
        "lf_simulated_force_keeps_margin": ratio(on, "simulated") is not None
        and ratio(on, "simulated") <= 1.0 - MARGIN,
        "robustness_keeps_planned_forces_off_the_cone": ratio(off, "planned") is not None
        and on["lf_force"]["planned"]["fraction_above_0.9"]
        <= 0.2 * off["lf_force"]["planned"]["fraction_above_0.9"],
    }
    result = {
        "scenario": {"speed": args.speed, "seconds": args.seconds, "incline_deg": args.incline,
                     "mu": args.mu, "chimney": {k: v for k, v in geometry(args).items()
                                                if k != "incline"}},
        "checks": checks, "all_passed": bool(all(checks.values())), "trials": results,
        "timing": {**timing, "trials": len(named),
                   "vmapped_program_ms_per_tick": 1e3 * timing["run_s"] / timing["ticks"],
                   "device": str(jax.devices()[0])},
    }
    if not args.no_timing:
        _, trial0, controller0 = named[0]
        log0 = jax.tree.map(lambda a: a[0], logs)
        result["realtime"] = budget.replay_timing(m, config, trial0, controller0, log0)
    args.out.mkdir(parents=True, exist_ok=True)
    plot(args, named, logs, per_case, args.out)
    (args.out / "chimney.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
