"""nmpc-sweep: run (or resume) a Monte-Carlo sweep of the MJX closed loop.

``nmpc-sweep CONFIG.toml --out DIR`` writes rows.csv, manifest.json, summary.json and
breakdown.png to DIR (see ``nmpc_jax.sweep.runner``).  Flags override the config's [sweep] /
[sim] entries.

    nmpc-sweep configs/push_64.toml --out outputs/sweep_push_64
    nmpc-sweep configs/push_1000.toml --out outputs/sweep_push_1000 --chunk-size 512
    nmpc-sweep configs/push_64.toml --out DIR --weights outputs/tune/tuned_weights.json
    nmpc-sweep configs/push_64.toml --out DIR --summarize      # merge parts, no new trials
    nmpc-sweep configs/push_10k.toml --out DIR_8GPU --compare DIR_1GPU   # trial by trial

Several hosts: start the same command on every host with --distributed (calls
``jax.distributed.initialize()``; coordinator, process count and id from the cluster
environment, e.g. SLURM, or from --coordinator / --num-processes / --process-id), with --out on
a shared file system; process p runs the chunks c with c mod P = p on its local devices and
writes rows.p<p>.csv; run ``--summarize`` once all have finished.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="nmpc-sweep", description=__doc__.splitlines()[0])
    p.add_argument("config", type=pathlib.Path, help="TOML sweep config")
    p.add_argument("--out", type=pathlib.Path, required=True, help="output directory")
    p.add_argument("--trials", type=int, help="override [sweep] trials")
    p.add_argument("--seed", type=int, help="override [sweep] seed")
    p.add_argument("--chunk-size", type=int, help="override [sweep] chunk_size")
    p.add_argument("--seconds", type=float, help="override [sim] seconds")
    p.add_argument("--weights", help="NMPC weights file (nmpc-tune output); overrides [sim]")
    p.add_argument("--max-chunks", type=int, help="stop after this many chunks (resumable)")
    p.add_argument("--summarize", action="store_true", help="only (re)write the summary")
    p.add_argument("--compare", type=pathlib.Path, metavar="BASE_DIR",
                   help="no new trials: compare the run in --out with the run of the same "
                   "config in BASE_DIR trial by trial, with the speed-up and scaling "
                   "efficiency; writes --out/compare.json")
    p.add_argument("--distributed", action="store_true",
                   help="jax.distributed.initialize(); one part of the chunks per process")
    p.add_argument("--coordinator", help="with --distributed: coordinator host:port (default: "
                   "from the cluster environment, e.g. SLURM)")
    p.add_argument("--num-processes", type=int, help="with --distributed")
    p.add_argument("--process-id", type=int, help="with --distributed")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def load_config(args):
    from nmpc_jax.sweep import config as config_lib

    cfg = config_lib.load(args.config)
    sweep = {k: v for k, v in (("trials", args.trials), ("seed", args.seed),
                               ("chunk_size", args.chunk_size)) if v is not None}
    sim = {}
    if args.seconds is not None:
        sim["seconds"] = args.seconds
    if args.weights is not None:
        sim["weights"] = str(pathlib.Path(args.weights).resolve())
    return cfg.replace(sweep=sweep, sim=sim) if sweep or sim else cfg


def main(argv=None) -> dict:
    args = parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.distributed:
        jax.distributed.initialize(coordinator_address=args.coordinator,
                                   num_processes=args.num_processes, process_id=args.process_id)
    from nmpc_jax.sweep import runner

    try:
        cfg = load_config(args)
        if args.compare is not None:
            return _compare(cfg, args.config, args.compare, args.out)
        if args.summarize:
            summary = runner.summarize(args.out, cfg)
        else:
            summary = runner.run_sweep(cfg, args.out, max_chunks=args.max_chunks,
                                       progress=not args.no_progress,
                                       process_index=jax.process_index(),
                                       process_count=jax.process_count())
    except ValueError as e:
        sys.exit(f"nmpc-sweep: {e}")
    brief = {k: summary[k] for k in ("complete", "trials_finished", "success", "mean_objective",
                                     "timing")}
    print(json.dumps(brief, indent=2))
    return summary


def _compare(cfg, config_path: pathlib.Path, base_dir: pathlib.Path,
             out_dir: pathlib.Path) -> dict:
    from nmpc_jax.sweep import compare
    from nmpc_jax.sweep.config import config_hash

    result = compare.compare(base_dir, out_dir)
    if result["config_hash"] != config_hash(cfg):
        raise ValueError(f"{out_dir} and {base_dir} are runs of another config than "
                         f"{config_path} (with these flags).")
    (out_dir / "compare.json").write_text(json.dumps(result, indent=1))
    compare.print_report(result)
    return result


if __name__ == "__main__":
    main()
