"""Throughput of the vmapped MJX closed loop (issue 5): one jitted program per batch size.

Each batch runs ``B`` crawl trials on flat ground (NMPC 25 Hz + WBC 250 Hz + physics 1 kHz, the
same program as ``sims/flat_walk.py``) with different commands, pushes, friction and trunk
masses (seeded), as ``jax.jit(jax.vmap(run))``.  Reported per batch size: compile time, wall time
of one run (after compiling), simulated robot-seconds per wall-second (B * simulated time /
wall time), falls, RTI failures.  Writes ``batch_throughput.json`` to --out.

    python sims/batch_throughput.py --batch 64 --seconds 2 --out outputs          # CPU
    python sims/batch_throughput.py --batch 64 1024 4096 --seconds 2 --float32 --out outputs

The same command runs on a GPU (JAX picks the device); ``--float32`` is the GPU configuration.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[64])
    parser.add_argument("--seconds", type=float, default=2.0, help="simulated time per trial")
    parser.add_argument("--float32", action="store_true", help="single precision (GPU)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs"))
    args = parser.parse_args(argv)
    if any(b < 1 for b in args.batch):
        parser.error("--batch sizes must be positive")
    jax.config.update("jax_enable_x64", not args.float32)
    import jax.numpy as jnp
    import numpy as np

    from nmpc_jax import model
    from nmpc_jax.reference import gait as gait_lib
    from nmpc_jax.sim import metrics, rollout

    dtype = jnp.float32 if args.float32 else jnp.float64
    m = model.load_model("flat")
    ticks = int(round(args.seconds / 0.04))
    run = rollout.make_rollout(m, rollout.SimConfig(ticks=ticks, log_every=10),
                               srbd=model.srbd_parameters(m, dtype))
    controller = rollout.default_controller(m, gait_lib.walk(dtype=dtype), dtype=dtype)
    program = jax.jit(jax.vmap(run, in_axes=(0, None)))
    rng = np.random.default_rng(args.seed)
    rows = []
    for b in args.batch:
        trials = [rollout.make_trial(
            ((0.0, 0.0, 0.0), (rng.uniform(0.0, 0.15), rng.uniform(-0.05, 0.05),
                               rng.uniform(-0.1, 0.1))),
            command_times=(0.0, 0.2), push_force=(0.0, rng.uniform(-50, 50), 0.0),
            push_start=rng.uniform(0.5, 1.5), push_duration=0.2,
            friction=rng.uniform(0.8, 1.2), mass_scale=rng.uniform(0.95, 1.05), dtype=dtype)
            for _ in range(b)]
        batch = jax.tree.map(lambda *a: jnp.stack(a), *trials)
        log, compile_s, wall_s = rollout.compile_and_run(program, batch, controller)
        quat = log.qpos_base[..., 3:7]
        euler = model.matrix_to_euler(model.quaternion_to_matrix(quat))
        fell = np.asarray(jnp.any(metrics.fallen(log.qpos_base[..., 2], euler), axis=-1))
        row = {
            "batch": b, "simulated_s": ticks * 0.04, "compile_s": compile_s, "wall_s": wall_s,
            "robot_s_per_wall_s": b * ticks * 0.04 / wall_s,
            "falls": int(fell.sum()),
            "rti_failures": int(np.sum(np.asarray(log.rti_status) > 1)),
            "nonfinite_trials": int(np.sum(~np.all(np.isfinite(np.asarray(log.state)),
                                                   axis=(1, 2)))),
        }
        print(json.dumps(row))
        rows.append(row)
    result = {"device": str(jax.devices()[0]), "dtype": np.dtype(dtype).name,
              "jax": jax.__version__, "rows": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "batch_throughput.json").write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
