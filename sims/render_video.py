"""Video of HyQ crossing a pallet (paper VIII-B1) in MJX under the NMPC + WBC, rendered offscreen.

One trial at the paper's rates (physics / PD 1 kHz, WBC 250 Hz, RTI 25 Hz): the crawl at
``--vx`` towards a pallet ``--length`` m long and ``--height`` m high (0.13-0.17 m in the
paper) whose rear face is at x = ``--start``, until the hind feet are past it; or ``--scenario
flat``.  The log is rendered by ``nmpc_jax.render`` (planned footholds: green stance, orange
swing target; CoM path: blue actual, red planned) to a GIF or MP4 (``[render]`` extra), with a
JSON of ``rollout.summarize`` next to it.  Needs a headless GL backend (EGL, or OSMesa:
``bash scripts/setup_osmesa.sh``); on a GPU machine use ``MUJOCO_GL=egl``.

    python sims/render_video.py --out outputs/pallet_crossing.mp4          # ~24 s simulated
    python sims/render_video.py --out docs/media/pallet_crossing.gif --width 400 --fps 8 \\
        --speed 4                                                          # the README's GIF
    python sims/render_video.py --scenario flat --seconds 4 --out outputs/crawl.gif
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

import numpy as np  # noqa: E402

from nmpc_jax import model, render, terrain  # noqa: E402
from nmpc_jax.reference import gait as gait_lib  # noqa: E402
from nmpc_jax.sim import rollout  # noqa: E402

HIND_FEET_BEHIND_COM = 0.37  # [m] at the standing pose


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, required=True, help=".gif or .mp4")
    parser.add_argument("--scenario", choices=("pallet", "flat"), default="pallet")
    parser.add_argument("--vx", type=float, default=0.1, help="forward command [m/s]")
    parser.add_argument("--seconds", type=float, default=None,
                        help="simulated time (default: until the hind feet are 0.3 m past the "
                             "pallet; 6 s on flat ground)")
    parser.add_argument("--start", type=float, default=0.7, help="pallet rear face x [m]")
    parser.add_argument("--length", type=float, default=1.0, help="pallet length [m]")
    parser.add_argument("--height", type=float, default=0.15, help="pallet height [m]")
    parser.add_argument("--fps", type=float, default=25.0, help="video frames per second")
    parser.add_argument("--speed", type=float, default=2.0, help="playback speed (x real time)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height-px", type=int, default=None,
                        help="image height (default: width * 9 / 16)")
    args = parser.parse_args(argv)
    if args.vx <= 0:
        parser.error("--vx must be positive")
    if args.out.suffix.lower() not in (".gif", ".mp4"):
        parser.error("--out must end in .gif or .mp4")

    if args.scenario == "pallet":
        boxes = terrain.pallet_boxes(lengths=[args.length], heights=[args.height], gaps=[],
                                     start=args.start, width=1.6)
        far_edge = args.start + args.length
        seconds = args.seconds or 0.5 + (far_edge + HIND_FEET_BEHIND_COM + 0.3) / args.vx
        m = model.box_scene(1)
        ground = terrain.flat(x_range=(-1.0, far_edge + 1.5), y_range=(-1.0, 1.0))
        heightmap = terrain.add_boxes(ground, boxes)
    else:
        boxes, seconds, m = None, args.seconds or 6.0, model.load_model("flat")
        heightmap = None
    ticks = int(np.ceil(seconds / 0.04))
    trial = rollout.make_trial(((0.0, 0.0, 0.0), (args.vx, 0.0, 0.0)), command_times=(0.0, 0.2),
                               boxes=boxes)
    controller = rollout.default_controller(m, gait_lib.walk(), heightmap=heightmap)
    run = jax.jit(rollout.make_rollout(m, rollout.SimConfig(ticks=ticks)))
    log, compile_s, run_s = rollout.compile_and_run(run, trial, controller)
    log = jax.tree.map(np.asarray, log)

    start = time.perf_counter()
    height_px = args.height_px or args.width * 9 // 16
    images = render.render_log(m, log, args.out, trial=trial, fps=args.fps, speed=args.speed,
                               width=args.width, height=height_px)
    render_s = time.perf_counter() - start

    summary = rollout.summarize(log, settle_time=min(2.0, seconds / 2))
    result = {
        "scenario": {"name": args.scenario, "vx": args.vx, "seconds": ticks * 0.04,
                     "pallet": None if boxes is None else {
                         "start": args.start, "length": args.length, "height": args.height}},
        "crossed": None if boxes is None else bool(
            np.min(log.foot_positions[-1, :, 0]) > args.start + args.length),
        "metrics": summary,
        "video": {"path": str(args.out), "frames": len(images), "fps": args.fps,
                  "speed": args.speed, "size": [args.width, height_px],
                  "bytes": args.out.stat().st_size, "gl_backend": render.select_backend()},
        "timing": {"compile_s": compile_s, "run_s": run_s, "render_s": render_s,
                   "device": str(jax.devices()[0])},
    }
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
