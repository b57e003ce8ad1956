"""Run a sweep: sampled trials in chunks of one compiled program, sharded over the local devices,
one CSV row per trial, a manifest for resumption, a JSON summary and breakdown plots.

Execution.  Trials are cut into chunks of ``chunk_size`` (the last one padded by repeating its
last trial; padded rows are dropped).  One chunk is one call of

    jit(vmap(trial -> trial_outcomes(rollout(trial, controller))))

whose batch axis is sharded over ``Mesh(local devices, ('trials',))`` with
``NamedSharding(mesh, PartitionSpec('trials'))`` (controller replicated) and run per device by
``shard_map``, so ``chunk_size`` must be a multiple of the local device count.  Only per-trial
scalars leave the devices.  Each trial's computation is independent of the others in its chunk,
so sharding changes no result.

Several processes (hosts): each process ``p`` of ``P`` runs chunks c with c mod P = p on its own
devices and writes ``rows.p<p>.csv`` / ``manifest.p<p>.json``; ``summarize(out_dir)`` merges
every part present.

Files in ``out_dir`` (``part`` = "" for one process):

  rows{part}.csv        one row per finished trial: inputs, then outcomes (``outcomes.OUTCOMES``)
  manifest{part}.json   config hash, finished chunks, byte length of the rows file after each
  summary.json          success rate (Wilson 95 %), breakdowns, aggregates, timing, machine
  breakdown.png         success rate per factor bin

Resumption: rows are appended and flushed (fsync) before the manifest, which is replaced
atomically; a rerun with the same config truncates the rows file to the manifest's length (a
chunk cut off mid-write is discarded) and continues with the next unfinished chunk.  A different
config (hash) raises ValueError.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import os
import pathlib
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from nmpc_jax import terrain
from nmpc_jax.reference import gait as gait_lib
from nmpc_jax.sim import SimConfig, Trial, default_controller, make_rollout, make_trial
from nmpc_jax.sweep import report
from nmpc_jax.sweep.config import CATEGORICAL, SweepConfig, config_hash, sample
from nmpc_jax.sweep.outcomes import OUTCOMES, Objective, trial_outcomes

SCHEMA = "nmpc-sweep/1"
GAIT_BUILDERS = {"crawl": gait_lib.walk, "trot": gait_lib.trot, "pace": gait_lib.pace,
                 "stand": gait_lib.stand}
DERIVED = ("push_fx", "push_fy")


def input_columns(config: SweepConfig) -> list[str]:
    return list(config.factors) + list(DERIVED)


def columns(config: SweepConfig) -> list[str]:
    return ["trial", *input_columns(config), *OUTCOMES]


@functools.lru_cache(maxsize=4)
def _mj_model(scene):
    """The plant of a scene key (``scene_key``): a scene name, or (name, TerrainOptions,
    box slots, height field?) for sweeps with seeded terrain (``model.terrain_scene``)."""
    from nmpc_jax import model

    if isinstance(scene, str):
        return model.load_model(scene)
    name, options, num_boxes, hfield = scene
    return model.terrain_scene(num_boxes, options.grid() if hfield else None, scene=name)


def scene_key(config: SweepConfig):
    """Hashable key of the sweep's plant: ``[sim] scene``, or with terrain factors (scene,
    options, box slots (if pallets can be drawn), height field (if rough terrain can))."""
    if not config.has_terrain:
        return config.sim["scene"]
    types = config.terrain_types()
    options = config.terrain_options()
    return (config.sim["scene"], options, options.num_boxes if "pallets" in types else 0,
            "rough" in types)


@functools.lru_cache(maxsize=8)
def _generator(scene, gait: str):
    return default_controller(_mj_model(scene), GAIT_BUILDERS[gait]()).generator


def base_controller(config: SweepConfig, weights=None):
    """Paper defaults (``default_controller``), the weights of ``[sim] weights`` or ``weights``;
    with terrain factors, the heightmap is the terrain grid (each trial's map is built from its
    terrain inside the chunk program, ``terrain.scene_heightmap``)."""
    heightmap = config.terrain_options().grid() if config.has_terrain else None
    controller = default_controller(_mj_model(scene_key(config)), heightmap=heightmap)
    if weights is None and config.weights_path() is not None:
        from nmpc_jax import tune

        weights = tune.load_weights(config.weights_path(), controller.weights)
    return controller if weights is None else controller._replace(weights=weights)


def push_force(samples: dict[str, np.ndarray], rows: np.ndarray) -> np.ndarray:
    """World push forces (n, 3): magnitude along the horizontal direction, plus vertical."""
    direction = np.radians(samples["push_direction_deg"][rows].astype(float))
    magnitude = samples["push_magnitude"][rows].astype(float)
    return np.stack([magnitude * np.cos(direction), magnitude * np.sin(direction),
                     samples["push_vertical"][rows].astype(float)], -1)


def make_trials(config: SweepConfig, samples: dict[str, np.ndarray], rows: np.ndarray
                ) -> tuple[Trial, object]:
    """Batched Trial and generator parameters (per-trial gait) of ``rows`` of ``samples``.

    Commands: zero until ``[sim] command_start``, then (command_vx, command_vy,
    command_yaw_rate).  Push: magnitude along the horizontal direction, plus the vertical part.
    Fields of ``Trial`` the sweep does not set keep ``make_trial``'s defaults.
    """
    s = {k: v[rows] for k, v in samples.items()}
    n = len(rows)
    template = make_trial(((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                          command_times=(0.0, config.sim["command_start"]))
    commands = np.zeros((n, 2, 3))
    commands[:, 1] = np.stack([s["command_vx"], s["command_vy"], s["command_yaw_rate"]], -1)
    values = {
        "commands": commands,
        "push_force": push_force(samples, rows),
        "push_start": s["push_start"], "push_duration": s["push_duration"],
        "friction": s["friction"], "mass_scale": 1.0 + s["mass_error"].astype(float),
    }
    if config.has_terrain:
        values.update(trial_terrains(config, s["terrain"], s["terrain_seed"]))
    fields = {}
    for name in Trial._fields:
        default = getattr(template, name)
        if name in values:
            fields[name] = jax.tree.map(lambda v, d: jnp.asarray(np.asarray(v, float), d.dtype),
                                        values[name], default)
        else:
            fields[name] = jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), default)
    generators = [_generator(scene_key(config), str(g)) for g in s["gait"]]
    gens = jax.tree.map(lambda *a: jnp.stack(a), *generators)
    return Trial(**fields), gens


def trial_terrains(config: SweepConfig, kinds, seeds) -> dict:
    """Trial fields ``boxes`` (n, B, ...) and ``hfield`` (n, nx, ny) of the terrains
    ``terrain.generate(kind, seed, options)`` of n trials, cut to the scene's box slots and
    height field (``scene_key``)."""
    _, options, num_boxes, hfield = scene_key(config)
    samples = [terrain.generate(str(k), int(seed), options) for k, seed in zip(kinds, seeds)]
    boxes = terrain.Box(*(np.stack([np.asarray(t.boxes[f])[:num_boxes] for t in samples])
                          for f in range(len(terrain.Box._fields))))
    n = len(samples)
    heights = np.stack([t.hfield for t in samples]) if hfield else np.zeros((n, 0, 0))
    return {"boxes": boxes, "hfield": heights}


def trial_mesh(devices=None) -> Mesh:
    """1-D mesh ('trials',) over ``devices`` (default: this process's local devices)."""
    devices = jax.local_devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), ("trials",))


@functools.lru_cache(maxsize=8)
def chunk_program(scene, sim_config: SimConfig, settle: float, objective: Objective,
                  devices: tuple) -> Callable:
    """jit(vmap) of one trial's outcomes, batch axis sharded over ``devices`` (cached per
    configuration, so tests and repeated sweeps share the compiled program).  ``scene``: a
    ``scene_key``; with seeded terrain each trial's heightmap is built from its plant terrain
    and falls are measured from the terrain under the CoM."""
    mj_model = _mj_model(scene)
    run = make_rollout(mj_model, sim_config)
    seeded_terrain = not isinstance(scene, str)

    def one(trial, generator, controller):
        c = controller._replace(generator=generator)
        ground = None
        if seeded_terrain:
            c = c._replace(heightmap=terrain.scene_heightmap(c.heightmap, trial.hfield,
                                                             trial.boxes))
        log = run(trial, c)
        if seeded_terrain:
            ground = terrain.height(c.heightmap, log.state[:, 0:2])
        return trial_outcomes(log, trial, settle, c.generator.friction_coefficient[0],
                              objective, ground_height=ground)

    return sharded_program(jax.vmap(one, in_axes=(0, 0, None)), trial_mesh(devices), 3,
                           replicated=(2,))


def sharded_program(batched: Callable, mesh: Mesh, n_args: int, replicated: tuple = ()):
    """jit of ``batched`` (a function of ``n_args`` batched arguments, leading axis the trials,
    except those at the positions ``replicated``) with the trials sharded over ``mesh``, each
    device running its shard as a program of its own (``shard_map``).

    Under jit's automatic partitioning alone, custom calls (the native CPU IPM, the GPU's fused
    Riccati kernels) are replicated: XLA gathers the whole batch onto every device and each
    solves all of it (36 all-gathers around the native IPM of a 4-device CPU program; none this
    way, ``tests/test_sharding.py``).  check_vma=False: the IPM's platform_dependent branches
    differ in their varying axes."""
    spec, whole = PartitionSpec("trials"), PartitionSpec()
    specs = tuple(whole if i in replicated else spec for i in range(n_args))
    per_device = jax.shard_map(batched, mesh=mesh, in_specs=specs, out_specs=spec,
                               check_vma=False)
    return jax.jit(per_device, in_shardings=tuple(NamedSharding(mesh, s) for s in specs),
                   out_shardings=NamedSharding(mesh, spec))


# Compiled chunk programs of this process, so repeated sweeps (tests, evaluations of several
# weights) compile once per configuration and chunk size.
_COMPILED: dict = {}


def _signature(tree) -> tuple:
    leaves, treedef = jax.tree.flatten(tree)
    return (treedef, tuple((np.shape(a), str(jnp.asarray(a).dtype)) for a in leaves))


def sim_config(config: SweepConfig) -> SimConfig:
    return SimConfig(ticks=config.ticks, log_every=config.sim["log_every"])


def _format(value) -> str:
    if isinstance(value, (bool, np.bool_)):
        return str(int(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return "" if math.isnan(value) else repr(float(value))
    return str(value)


def _part(process_index: int, process_count: int) -> str:
    return "" if process_count == 1 else f".p{process_index}"


def _write_json_atomic(path: pathlib.Path, data: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def _progress(total: int, initial: int, enabled: bool):
    try:
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc="sweep", unit="trial",
                    disable=not enabled)
    except ImportError:
        from benchmarks.progress import Progress

        bar = Progress(total, "sweep", enabled=enabled)
        bar.count = initial
        return bar


def run_sweep(config: SweepConfig, out_dir, *, max_chunks: int | None = None,
              progress: bool = True, weights=None, objective: Objective = Objective(),
              process_index: int = 0, process_count: int = 1, devices=None) -> dict:
    """Run (or resume) ``config`` into ``out_dir``; returns the summary (see module docstring).

    max_chunks: stop after this many chunks of this call (the sweep can be resumed);
    weights: NMPC ``Weights`` instead of the config's / the paper's; devices: the mesh devices
    (default: all local devices).
    """
    if max_chunks is not None and (not isinstance(max_chunks, int) or max_chunks < 0):
        raise ValueError(f"max_chunks must be a non-negative int, got {max_chunks!r}.")
    if not 0 <= process_index < process_count:
        raise ValueError(f"need 0 <= process_index < process_count, got {process_index}, "
                         f"{process_count}.")
    devices = tuple(jax.local_devices() if devices is None else devices)
    if config.chunk_size % len(devices):
        raise ValueError(f"chunk_size ({config.chunk_size}) must be a multiple of the number "
                         f"of devices ({len(devices)}).")
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    part = _part(process_index, process_count)
    rows_path = out / f"rows{part}.csv"
    manifest_path = out / f"manifest{part}.json"
    digest = config_hash(config)
    cols = columns(config)
    n_chunks = math.ceil(config.trials / config.chunk_size)
    mine = [c for c in range(n_chunks) if c % process_count == process_index]

    if manifest_path.exists():
        manifest = json.loads(manifest_path.read_text())
        if manifest.get("config_hash") != digest:
            raise ValueError(
                f"{manifest_path} belongs to a different sweep config (hash "
                f"{manifest.get('config_hash')}, this config {digest}); use a new output "
                f"directory or delete the old one.")
        if (manifest["process_index"], manifest["process_count"]) != (process_index,
                                                                       process_count):
            raise ValueError(f"{manifest_path} was written by process {manifest['process_index']}"
                             f" of {manifest['process_count']}.")
        with open(rows_path, "r+b") as f:
            f.truncate(manifest["rows_bytes"])
    else:
        if rows_path.exists():
            raise ValueError(f"{rows_path} exists without {manifest_path.name}: not a sweep "
                             f"output directory (or a corrupt one); use a new directory.")
        header = io.StringIO()
        csv.writer(header, lineterminator="\n").writerow(cols)
        rows_path.write_text(header.getvalue())
        manifest = {"schema": SCHEMA, "config_hash": digest, "config": config.raw,
                    "trials": config.trials, "chunk_size": config.chunk_size,
                    "chunks": n_chunks, "process_index": process_index,
                    "process_count": process_count, "devices": [str(d) for d in devices],
                    "finished": [], "rows": 0, "rows_bytes": rows_path.stat().st_size,
                    "compile_s": [], "chunk_wall_s": []}
        _write_json_atomic(manifest_path, manifest)

    todo = [c for c in mine if c not in set(manifest["finished"])]
    if max_chunks is not None:
        todo = todo[:max_chunks]
    if todo:
        samples = sample(config)
        controller = base_controller(config, weights)
        program = chunk_program(scene_key(config), sim_config(config),
                                float(config.sim["settle"]), objective, devices)
        mesh = trial_mesh(devices)
        sharded = NamedSharding(mesh, PartitionSpec("trials"))
        replicated = NamedSharding(mesh, PartitionSpec())
        controller = jax.device_put(controller, replicated)
        my_trials = sum(min(config.chunk_size, config.trials - c * config.chunk_size)
                        for c in mine)
        bar = _progress(my_trials, manifest["rows"], progress)
        key = (scene_key(config), sim_config(config), float(config.sim["settle"]), objective,
               devices, config.chunk_size, _signature(controller))
        compiled = _COMPILED.get(key)
        try:
            for c in todo:
                start = c * config.chunk_size
                count = min(config.chunk_size, config.trials - start)
                rows = np.arange(start, start + config.chunk_size).clip(max=start + count - 1)
                trials, gens = make_trials(config, samples, rows)
                trials, gens = jax.device_put((trials, gens), sharded)
                if compiled is None:
                    t0 = time.perf_counter()
                    compiled = program.lower(trials, gens, controller).compile()
                    _COMPILED[key] = compiled
                    manifest["compile_s"].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                result = jax.device_get(jax.block_until_ready(compiled(trials, gens, controller)))
                wall = time.perf_counter() - t0
                _append_rows(rows_path, config, samples, rows[:count], result)
                manifest["finished"].append(c)
                manifest["rows"] += count
                manifest["rows_bytes"] = rows_path.stat().st_size
                manifest["chunk_wall_s"].append(wall)
                _write_json_atomic(manifest_path, manifest)
                bar.update(count)
        finally:
            bar.close()
    return summarize(out, config)


def _append_rows(path: pathlib.Path, config: SweepConfig, samples: dict, rows: np.ndarray,
                 result: dict) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    factors = list(config.factors)
    forces = push_force(samples, rows)
    for j, i in enumerate(rows):
        writer.writerow([_format(int(i)), *(_format(samples[k][i]) for k in factors),
                         *(_format(v) for v in forces[j, :2]),
                         *(_format(np.asarray(result[k])[j]) for k in OUTCOMES)])
    with open(path, "a") as f:
        f.write(buf.getvalue())
        f.flush()
        os.fsync(f.fileno())


def read_rows(out_dir) -> dict[str, np.ndarray]:
    """Every finished row of every part in ``out_dir``, sorted by trial: {column: (n,)}."""
    out = pathlib.Path(out_dir)
    records = []
    header = None
    for path in sorted(out.glob("rows*.csv")):
        manifest = json.loads((out / path.name.replace("rows", "manifest", 1).replace(
            ".csv", ".json")).read_text())
        text = path.read_bytes()[:manifest["rows_bytes"]].decode()
        reader = csv.reader(io.StringIO(text))
        head = next(reader)
        if header is not None and head != header:
            raise ValueError(f"{path}: columns differ from the other parts.")
        header = head
        records.extend(reader)
    if header is None:
        raise ValueError(f"{out}: no rows*.csv.")
    records.sort(key=lambda r: int(r[0]))
    table = {}
    for k, name in enumerate(header):
        raw = [r[k] for r in records]
        if name in CATEGORICAL:
            table[name] = np.asarray(raw, dtype=object)
        else:
            table[name] = np.asarray([float(v) if v != "" else np.nan for v in raw], float)
    return table


def read_manifests(out_dir) -> list[dict]:
    """The manifest of every part in ``out_dir`` (manifest*.json, sorted)."""
    paths = sorted(pathlib.Path(out_dir).glob("manifest*.json"))
    return [json.loads(p.read_text()) for p in paths]


def _write_parquet(path: pathlib.Path, table: dict) -> None:
    """All rows as Parquet, where pyarrow is installed (the CSV parts stay the record)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return
    pq.write_table(pa.table({k: (v.astype(str) if v.dtype == object else v)
                             for k, v in table.items()}), path)


def _bounds(spec: dict) -> tuple[float, float] | None:
    return (spec["low"], spec["high"]) if spec["dist"] == "uniform" else None


def summarize(out_dir, config: SweepConfig, plot: bool = True) -> dict:
    """summary.json (and breakdown.png) of the rows in ``out_dir``; returns the summary."""
    from benchmarks.common import machine_info

    out = pathlib.Path(out_dir)
    table = read_rows(out)
    manifests = read_manifests(out)
    digests = {m["config_hash"] for m in manifests}
    if digests != {config_hash(config)}:
        raise ValueError(f"{out}: manifests of other sweep configs ({sorted(digests)}).")
    n = len(table["trial"])
    if len(set(table["trial"].tolist())) != n:
        raise ValueError(f"{out}: duplicated trial rows.")
    survived = table["survived"] > 0.5
    varying = config.varying()
    breakdowns = {k: report.breakdown(table[k], survived, bounds=_bounds(config.factors[k]))
                  for k in varying}
    finite = lambda v: v[np.isfinite(v)]  # noqa: E731

    def stats(name):
        v = finite(table[name])
        if v.size == 0:
            return None
        return {"median": float(np.median(v)), "p05": float(np.percentile(v, 5)),
                "p95": float(np.percentile(v, 95)), "min": float(v.min()), "max": float(v.max())}

    compile_s = sum(sum(m["compile_s"]) for m in manifests)
    run_s = sum(sum(m["chunk_wall_s"]) for m in manifests)
    summary = {
        "schema": SCHEMA,
        "config_hash": config_hash(config),
        "complete": n == config.trials,
        "trials_finished": n,
        "trials": config.trials,
        "success": report.rate(survived),
        "varying_factors": varying,
        "breakdown": breakdowns,
        "outcomes": {k: stats(k) for k in OUTCOMES if k not in ("survived", "nonfinite")},
        "time_to_fall_s_of_falls": stats("time_to_fall_s"),
        "trials_with_rti_failures": int(np.sum(table["rti_failures"] > 0)),
        "trials_with_wbc_qp_failures": int(np.sum(table["wbc_qp_failures"] > 0)),
        "trials_nonfinite": int(np.sum(table["nonfinite"] > 0)),
        "mean_objective": float(np.mean(table["objective"])) if n else None,
        "timing": {"compile_s": compile_s, "run_s": run_s,
                   "trials_per_s": n / run_s if run_s > 0 else None,
                   "simulated_s_per_trial": config.sim["seconds"],
                   "chunk_size": config.chunk_size,
                   "devices": sorted({d for m in manifests for d in m["devices"]}),
                   "processes": len(manifests)},
        "machine": machine_info(),
        "config": config.raw,
    }
    _write_json_atomic(out / "summary.json", summary)
    _write_parquet(out / "rows.parquet", table)
    if plot and breakdowns:
        s = summary["success"]
        report.plot_breakdowns(
            breakdowns, out / "breakdown.png",
            f"{n} trials, success {s['successes']}/{s['n']} "
            f"(95 % CI {s['ci95'][0]:.2f}-{s['ci95'][1]:.2f}), {config.sim['seconds']} s each")
    return summary


__all__ = ["base_controller", "chunk_program", "columns", "make_trials", "push_force",
           "read_manifests", "read_rows", "run_sweep", "scene_key", "sharded_program", "summarize", "trial_mesh",
           "trial_terrains"]
