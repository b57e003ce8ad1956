"""NMPC weight tuning with optax (issue 7): Adam on log-multipliers of the Table 2 weights, with
bounds, minimising the smooth closed-loop objective J of ``sweep.outcomes`` over a batch of
randomised training scenarios; held-out evaluation against the paper's weights with the sweep
machinery; tuned weights written to a JSON file that ``nmpc-sweep --weights`` loads.

Parameters.  theta_k is the natural log of a multiplier on one group of Table 2 entries, the
same at every stage (``PARAMETERS``); W(theta) = W_paper * exp(theta).  Zero entries of Table 2
(Q_p, Q_roll, Q_pitch) stay zero.  Bounds: after every Adam step theta is projected onto the box
|theta_k| <= log_bound (multipliers within [e^-b, e^b]).

Objective.  L(theta) = mean over the training trials of J (``sweep.outcomes.Objective``):
velocity tracking + ZMP-margin penalty + fall penalty, all smooth in the trajectory.

Plants.
  mjx:   the MJX closed loop (``sim.make_rollout``) on trials sampled from the config's factors
         (pushes, friction, mass error, commands, gait) -- the real tuning;
  srbd:  the NMPC on the SRBD plant (``closed_loop.simulate_srbd``, flat ground): only the
         command and gait factors apply (no pushes, friction, mass error or terrain; a warning
         names those the config sets); cheap, used for CI tests.

Gradient.  ``forward``: jax.jvp along each parameter direction (one batched forward-mode pass;
works through the IPM's while loops, the implicit-midpoint Newton solves and MJX with its
iterative solver); ``reverse``: jax.value_and_grad, which needs a custom_vjp for the RTI
(implicit differentiation of the QP).  Both differentiate the computed closed loop, so the
gradient is that of the simulated trajectories, contact switches included (it sees nothing of
a contact that would have happened at a slightly different theta).

Resumable: a checkpoint after every Adam step (theta, Adam state, learning curve); rerunning
the same command continues (a larger --steps extends the run), and the held-out sweeps resume
like any sweep.

    nmpc-tune configs/tune_push.toml --out outputs/tune
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import pathlib
import sys
import time
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from nmpc_jax import ocp as ocp_lib
from nmpc_jax.types import Weights

SCHEMA = "nmpc-weights/1"

# name: (Weights field, column indices within one stage row); per-foot groups repeat every 3.
_FEET = (0, 3, 6, 9)
PARAMETERS: dict[str, tuple[str, tuple[int, ...]]] = {
    "Q_velocity_xy": ("state", (3, 4)),
    "Q_velocity_z": ("state", (5,)),
    "Q_yaw": ("state", (8,)),
    "Q_omega_xy": ("state", (9, 10)),
    "Q_omega_z": ("state", (11,)),
    "R_tangential": ("force", tuple(f + k for f in _FEET for k in (0, 1))),
    "R_normal": ("force", tuple(f + 2 for f in _FEET)),
    "M_xy": ("mobility", tuple(f + k for f in _FEET for k in (0, 1))),
    "M_z": ("mobility", tuple(f + 2 for f in _FEET)),
    "P_tangential": ("robustness", tuple(f + k for f in _FEET for k in (0, 1))),
    "P_normal": ("robustness", tuple(f + 2 for f in _FEET)),
    "rho": ("rho", ()),
}
DEFAULT_PARAMETERS = ("Q_velocity_xy", "Q_yaw", "Q_omega_xy", "Q_omega_z", "R_tangential",
                      "R_normal", "M_z", "P_tangential")


@dataclasses.dataclass(frozen=True)
class TuneOptions:
    """Static options of a tuning run.

    parameters:     names of ``PARAMETERS`` to tune
    steps:          Adam steps
    learning_rate:  Adam step size (in log-multiplier units)
    log_bound:      |theta_k| <= log_bound after every step
    gradient:       'forward' (jvp per parameter) or 'reverse' (value_and_grad)
    plant:          'mjx' or 'srbd'
    train_trials:   training scenarios (fixed for the whole run)
    train_seed:     their seed (the held-out evaluation uses eval_seed)
    eval_trials, eval_seed: held-out scenarios for the comparison with the paper's weights
    """

    parameters: tuple[str, ...] = DEFAULT_PARAMETERS
    steps: int = 30
    learning_rate: float = 0.1
    log_bound: float = math.log(10.0)
    gradient: str = "forward"
    plant: str = "mjx"
    train_trials: int = 32
    train_seed: int = 1
    eval_trials: int = 64
    eval_seed: int = 1001

    def __post_init__(self):
        object.__setattr__(self, "parameters", tuple(self.parameters))
        unknown = [p for p in self.parameters if p not in PARAMETERS]
        if unknown or not self.parameters or len(set(self.parameters)) != len(self.parameters):
            raise ValueError(f"parameters must be distinct names among {sorted(PARAMETERS)}, "
                             f"got {self.parameters!r}.")
        for name in ("steps", "train_trials", "eval_trials"):
            v, least = getattr(self, name), 0 if name == "steps" else 1
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                raise ValueError(f"{name} must be an int >= {least}, got {v!r}.")
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate!r}.")
        if not (self.log_bound > 0 and math.isfinite(self.log_bound)):
            raise ValueError(f"log_bound must be positive, got {self.log_bound!r}.")
        if self.gradient not in ("forward", "reverse"):
            raise ValueError(f"gradient must be 'forward' or 'reverse', got {self.gradient!r}.")
        if self.plant not in ("mjx", "srbd"):
            raise ValueError(f"plant must be 'mjx' or 'srbd', got {self.plant!r}.")
        if self.train_seed == self.eval_seed:
            raise ValueError("eval_seed must differ from train_seed (held-out scenarios).")


# ----------------------------------------------------------------------------------------------
# Parametrisation and the weights file
# ----------------------------------------------------------------------------------------------


def apply(theta, base: Weights, parameters: tuple[str, ...]) -> Weights:
    """W(theta): ``base`` with each group of ``parameters`` multiplied by exp(theta_k)."""
    fields = base._asdict()
    for k, name in enumerate(parameters):
        field, cols = PARAMETERS[name]
        scale = jnp.exp(theta[k])
        a = fields[field]
        if cols:
            mask = np.zeros(np.shape(a)[-1], bool)
            mask[list(cols)] = True
            scale = jnp.where(mask, scale, 1.0)
        fields[field] = a * scale
    return Weights(**fields)


def project(theta, log_bound: float):
    """Projection onto the box |theta_k| <= log_bound."""
    return jnp.clip(theta, -log_bound, log_bound)


def save_weights(path, weights: Weights, theta=None, parameters=(), info: dict | None = None
                 ) -> None:
    """Write ``weights`` (and the log-multipliers that made them) as JSON."""
    data = {"schema": SCHEMA,
            "horizon": int(np.shape(weights.force)[0]),
            "log_multipliers": {p: float(t) for p, t in zip(parameters, np.asarray(
                theta if theta is not None else np.zeros(len(parameters))))},
            "weights": {k: np.asarray(v, float).tolist() for k, v in weights._asdict().items()},
            "info": info or {}}
    pathlib.Path(path).write_text(json.dumps(data, indent=1))


def load_weights(path, template: Weights | None = None) -> Weights:
    """Weights of a file of ``save_weights``; shapes must match ``template`` (default: Table 2
    at the file's horizon).  ValueError on a wrong schema, shape, or a negative / non-finite
    entry."""
    path = pathlib.Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read weights file {path}: {e}") from None
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        raise ValueError(f"{path}: not an nmpc weights file (schema {SCHEMA!r}).")
    if template is None:
        template = ocp_lib.default_weights(int(data["horizon"]))
    fields = {}
    for name, ref in template._asdict().items():
        if name not in data["weights"]:
            raise ValueError(f"{path}: missing weights field {name!r}.")
        a = np.asarray(data["weights"][name], float)
        if a.shape != np.shape(ref):
            raise ValueError(f"{path}: weights.{name} has shape {a.shape}, expected "
                             f"{np.shape(ref)} (horizon {np.shape(template.force)[0]}).")
        if not np.all(np.isfinite(a)) or np.any(a < 0):
            raise ValueError(f"{path}: weights.{name} must be finite and non-negative.")
        fields[name] = jnp.asarray(a, jnp.asarray(ref).dtype)
    return Weights(**fields)


# ----------------------------------------------------------------------------------------------
# Losses
# ----------------------------------------------------------------------------------------------


def mjx_loss(config, options: TuneOptions, objective=None):
    """(loss(theta, data), data): mean J of the MJX closed loop over the training trials."""
    from nmpc_jax.sim import make_rollout
    from nmpc_jax.sweep import config as config_lib
    from nmpc_jax.sweep import outcomes, runner

    objective = outcomes.Objective() if objective is None else objective
    samples = config_lib.sample(config, seed=options.train_seed, trials=options.train_trials)
    trials, gens = runner.make_trials(config, samples, np.arange(options.train_trials))
    controller = runner.base_controller(config)
    run = make_rollout(runner._mj_model(config.sim["scene"]), runner.sim_config(config))
    settle = float(config.sim["settle"])

    def loss(theta, data):
        trials, gens, controller = data
        weights = apply(theta, controller.weights, options.parameters)

        def one(trial, gen):
            log = run(trial, controller._replace(weights=weights, generator=gen))
            return outcomes.objective_value(log, settle, objective)

        return jnp.mean(jax.vmap(one)(trials, gens))

    return loss, (trials, gens, controller)


# The factors the SRBD plant applies; every other factor is an MJX plant effect.
SRBD_FACTORS = ("gait", "command_vx", "command_vy", "command_yaw_rate")


def srbd_ignored_factors(config) -> list[str]:
    """The config's factors that the SRBD plant cannot apply (pushes, friction, mass error,
    terrain) and that differ from their no-effect defaults or vary."""
    from nmpc_jax.sweep import config as config_lib

    defaults = {**config_lib.FACTORS, **config_lib.TERRAIN_FACTORS}
    ignored = []
    for name, spec in config.factors.items():
        if name in SRBD_FACTORS:
            continue
        if spec["dist"] != "fixed" or spec["value"] != defaults[name][1]:
            ignored.append(name)
    return ignored


def srbd_loss(config, options: TuneOptions, objective=None, rti_options=None):
    """(loss(theta, data), data): mean J of the NMPC on the SRBD plant over the training
    commands / gaits (``closed_loop.simulate_srbd``, flat ground, N = 50; ZMP margins of the
    applied forces at the planned feet, CoM height, roll and pitch).  Factors it cannot apply
    (``srbd_ignored_factors``) are named in a warning."""
    from nmpc_jax import closed_loop, rti, terrain
    from nmpc_jax.reference import gait as gait_lib
    from nmpc_jax.reference import generator
    from nmpc_jax.robot import HYQ_STANDING_HEIGHT, hyq_params
    from nmpc_jax.sim import metrics
    from nmpc_jax.sweep import config as config_lib
    from nmpc_jax.sweep import outcomes, runner

    ignored = srbd_ignored_factors(config)
    if ignored:
        warnings.warn(f"plant 'srbd' trains on flat ground without pushes, friction or mass "
                      f"changes: the factors {ignored} are not applied (plant 'mjx' applies "
                      f"them).", stacklevel=2)
    objective = outcomes.Objective() if objective is None else objective
    rti_options = rti.RTIOptions() if rti_options is None else rti_options
    n = ocp_lib.DEFAULT_HORIZON
    robot = hyq_params()
    model = ocp_lib.make_model_data(robot, n)
    ground = terrain.flat(x_range=(-2.0, 4.0), y_range=(-2.0, 2.0))
    samples = config_lib.sample(config, seed=options.train_seed, trials=options.train_trials)
    params = [generator.generator_params(runner.GAIT_BUILDERS[str(g)]()) for g in samples["gait"]]
    params = jax.tree.map(lambda *a: jnp.stack(a), *params)
    commands = jnp.asarray(np.stack([samples["command_vx"], samples["command_vy"],
                                     samples["command_yaw_rate"]], -1).astype(float))
    x0 = jnp.zeros(12).at[2].set(HYQ_STANDING_HEIGHT - 0.0275)
    feet0 = robot.hip_offsets.at[:, 2].set(0.0)
    ticks = config.ticks
    dt = float(ocp_lib.DEFAULT_DT)
    time_ = jnp.arange(ticks) * dt
    settle = float(config.sim["settle"])

    def loss(theta, data):
        commands, params, base = data
        weights = apply(theta, base, options.parameters)

        def one(command, gen):
            log = closed_loop.simulate_srbd(
                x0, feet0, generator.Command(command[:2], command[2]),
                gait_lib.initial_state(0.0), ground, model, weights, gen, horizon=n,
                ticks=ticks, options=rti_options)
            x = log.states
            margin = metrics.batched_zmp_margin(log.forces, log.foot_positions,
                                                log.contact_flags)
            terms = outcomes.objective_terms_of(
                time_, x[:, 3:6], x[:, 8], x[:, 11], jnp.broadcast_to(command, (ticks, 3)),
                margin, x[:, 2], x[:, 6:8], settle, objective)
            return sum(terms.values())

        return jnp.mean(jax.vmap(one)(commands, params))

    return loss, (commands, params, ocp_lib.default_weights(n))


def make_loss(config, options: TuneOptions, objective=None):
    """The training loss of ``options.plant``: (loss(theta, data), data)."""
    return (mjx_loss if options.plant == "mjx" else srbd_loss)(config, options, objective)


_PROBLEMS: dict = {}


def training_problem(config, options: TuneOptions, objective=None) -> tuple[Callable, object]:
    """(jit(value_and_gradient(loss)), data) of a config and options, built once per process
    for the options that change the program (plant, parameters, gradient, training set)."""
    from nmpc_jax.sweep.config import config_hash
    from nmpc_jax.sweep.outcomes import Objective

    objective = Objective() if objective is None else objective
    key = (config_hash(config), options.plant, options.parameters, options.gradient,
           options.train_trials, options.train_seed, objective)
    if key not in _PROBLEMS:
        loss, data = make_loss(config, options, objective)
        step = jax.jit(value_and_gradient(loss, len(options.parameters), options.gradient))
        _PROBLEMS[key] = (step, data)
    return _PROBLEMS[key]


def value_and_gradient(loss: Callable, num_parameters: int, mode: str = "forward") -> Callable:
    """(theta, data) -> (L, dL/dtheta).  forward: jax.jvp along every unit vector, vmapped (the
    primal is shared); reverse: jax.value_and_grad."""
    if mode == "reverse":
        return jax.value_and_grad(loss)

    def forward(theta, data):
        basis = jnp.eye(num_parameters, dtype=theta.dtype)
        values, tangents = jax.vmap(
            lambda v: jax.jvp(lambda t: loss(t, data), (theta,), (v,)))(basis)
        return values[0], tangents

    return forward


# ----------------------------------------------------------------------------------------------
# The Adam loop
# ----------------------------------------------------------------------------------------------


def train(step_fn: Callable, data, options: TuneOptions, *, progress: bool = True,
          checkpoint=None, checkpoint_key: str = "") -> dict:
    """Adam on theta from 0 (the paper's weights), projected onto the bounds after every step;
    ``step_fn(theta, data) -> (loss, gradient)`` (``training_problem``).

    Returns {"theta": the next iterate, "best_theta": lowest training loss seen, "best_loss", "history":
    one record per evaluated theta (step, loss, grad_norm, theta, gradient, wall_s, finite),
    "stopped"}.  A non-finite loss or gradient stops the loop (recorded); the best theta is then
    the last finite one.  ``checkpoint``: a JSON file written after every step (theta, Adam
    state, history); a run with the same ``checkpoint_key`` continues from it (more ``steps``
    extend it), another key raises ValueError.
    """
    import optax

    p = len(options.parameters)
    opt = optax.adam(options.learning_rate)
    theta = jnp.zeros(p)
    state = opt.init(theta)
    history = []
    best = (math.inf, theta)
    first = 0
    path = None if checkpoint is None else pathlib.Path(checkpoint)
    if path is not None and path.exists():
        saved = json.loads(path.read_text())
        if saved.get("key") != checkpoint_key:
            raise ValueError(f"{path} is the checkpoint of another tuning run (config, options "
                             f"or objective differ); use a new output directory.")
        theta = jnp.asarray(saved["theta"])
        state = jax.tree.unflatten(jax.tree.structure(state),
                                   [jnp.asarray(v) for v in saved["opt_state"]])
        history = saved["history"]
        best = (saved["best_loss"], jnp.asarray(saved["best_theta"]))
        first = saved["next_step"] if history[-1]["finite"] else options.steps + 1
    for step in range(first, options.steps + 1):
        t0 = time.perf_counter()
        try:
            value, grad = jax.block_until_ready(step_fn(theta, data))
        except Exception as e:  # a JAX transformation error names the cause
            if options.gradient == "reverse" and "while_loop" in str(e):
                raise ValueError(
                    "reverse-mode differentiation met a while_loop without a custom_vjp (MJX's "
                    "constraint solver with more than one iteration; the RTI and WBC QPs have "
                    "implicit VJPs); use gradient = 'forward'.") from e
            raise
        value = float(value)
        grad = np.asarray(grad, float)
        finite = math.isfinite(value) and bool(np.all(np.isfinite(grad)))
        record = {"step": step, "loss": value, "grad_norm": float(np.linalg.norm(grad)),
                  "theta": np.asarray(theta, float).tolist(), "gradient": grad.tolist(),
                  "wall_s": time.perf_counter() - t0, "finite": finite}
        history.append(record)
        if progress:
            print(f"tune step {step:3d}  loss {value:.6g}  |grad| {record['grad_norm']:.3g}  "
                  f"{record['wall_s']:.1f}s", file=sys.stderr, flush=True)
        if finite and value < best[0]:
            best = (value, theta)
        if finite:
            updates, state = opt.update(jnp.asarray(grad), state, theta)
            theta = project(optax.apply_updates(theta, updates), options.log_bound)
        if path is not None:
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps({
                "key": checkpoint_key, "next_step": step + 1,
                "theta": np.asarray(theta, float).tolist(),
                "opt_state": [np.asarray(v).tolist() for v in jax.tree.leaves(state)],
                "history": history, "best_loss": best[0],
                "best_theta": np.asarray(best[1], float).tolist()}))
            os.replace(tmp, path)
        if not finite:
            break
    last = history[-1]
    stopped = None if last["finite"] else (
        f"non-finite loss or gradient at step {last['step']} (loss {last['loss']}); the weights "
        f"of the lowest finite loss are kept")
    return {"theta": theta, "best_theta": best[1], "best_loss": best[0], "history": history,
            "stopped": stopped}


def write_learning_curve(history: list[dict], parameters, out_dir) -> None:
    """learning_curve.csv (step, loss, grad_norm, wall_s, theta_*) and learning_curve.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = pathlib.Path(out_dir)
    with open(out / "learning_curve.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "loss", "grad_norm", "wall_s", "finite",
                    *(f"theta_{p}" for p in parameters)])
        for r in history:
            w.writerow([r["step"], repr(r["loss"]), repr(r["grad_norm"]), repr(r["wall_s"]),
                        int(r["finite"]), *(repr(t) for t in r["theta"])])
    steps = [r["step"] for r in history]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    axes[0].plot(steps, [r["loss"] for r in history], "o-")
    axes[0].set_xlabel("Adam step")
    axes[0].set_ylabel("training loss (mean J)")
    theta = np.array([r["theta"] for r in history])
    for k, p in enumerate(parameters):
        axes[1].plot(steps, np.exp(theta[:, k]), label=p)
    axes[1].set_yscale("log")
    axes[1].set_xlabel("Adam step")
    axes[1].set_ylabel("multiplier on Table 2")
    axes[1].legend(fontsize=7)
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "learning_curve.png", dpi=100)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# Held-out evaluation
# ----------------------------------------------------------------------------------------------


def evaluate(config, options: TuneOptions, weights_path, out_dir, objective=None,
             progress: bool = True) -> dict:
    """Paper vs tuned weights on ``options.eval_trials`` held-out MJX trials (``eval_seed``),
    both with ``sweep.run_sweep``; paired per-trial difference of J (tuned - paper) with a
    normal-approximation 95 % interval, success rates with Wilson intervals."""
    from nmpc_jax.sweep import outcomes, runner

    objective = outcomes.Objective() if objective is None else objective
    out = pathlib.Path(out_dir)
    held_out = config.replace(sweep={"seed": options.eval_seed, "trials": options.eval_trials},
                              sim={"weights": None})
    results = {}
    for name, weights in (("paper", None), ("tuned", str(pathlib.Path(weights_path).resolve()))):
        cfg = held_out.replace(sim={"weights": weights})
        summary = runner.run_sweep(cfg, out / f"eval_{name}", progress=progress,
                                   objective=objective)
        results[name] = (summary, runner.read_rows(out / f"eval_{name}"))
    j_paper = results["paper"][1]["objective"]
    j_tuned = results["tuned"][1]["objective"]
    d = j_tuned - j_paper
    n = d.size
    half = 1.959963984540054 * float(np.std(d, ddof=1)) / math.sqrt(n) if n > 1 else math.inf
    return {
        "held_out_trials": n, "eval_seed": options.eval_seed, "train_seed": options.train_seed,
        "mean_objective_paper": float(np.mean(j_paper)),
        "mean_objective_tuned": float(np.mean(j_tuned)),
        "mean_difference_tuned_minus_paper": float(np.mean(d)),
        "difference_ci95": [float(np.mean(d)) - half, float(np.mean(d)) + half],
        "relative_change": float(np.mean(d) / np.mean(j_paper)),
        "trials_tuned_better": int(np.sum(d < 0)),
        "success_paper": results["paper"][0]["success"],
        "success_tuned": results["tuned"][0]["success"],
    }


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------


def options_from_config(config, **overrides) -> tuple[TuneOptions, object]:
    """TuneOptions and Objective of a config's [tune] table (its 'objective' sub-table)."""
    from nmpc_jax.sweep.outcomes import Objective

    raw = dict(config.raw.get("tune", {}))
    objective = Objective(**raw.pop("objective", {}))
    try:
        options = TuneOptions(**{**raw, **{k: v for k, v in overrides.items() if v is not None}})
    except TypeError as e:
        raise ValueError(f"[tune]: {e}") from None
    return options, objective


def run(config, out_dir, options: TuneOptions, objective=None, *, evaluate_held_out=True,
        progress=True) -> dict:
    """Train, write tuned_weights.json and the learning curve, evaluate; returns a report
    (also written as tune_report.json).  Resumable: training continues from
    ``out_dir/checkpoint.json`` and the held-out sweeps from their manifests."""
    from nmpc_jax.sweep import runner

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    from nmpc_jax.sweep.config import config_hash
    from nmpc_jax.sweep.outcomes import Objective

    step_fn, data = training_problem(config, options, objective)
    fields = {k: v for k, v in dataclasses.asdict(options).items()
              if k not in ("steps", "eval_trials", "eval_seed")}
    key = json.dumps([config_hash(config), fields, dataclasses.asdict(
        Objective() if objective is None else objective)], sort_keys=True, default=list)
    t0 = time.perf_counter()
    result = train(step_fn, data, options, progress=progress, checkpoint=out / "checkpoint.json",
                   checkpoint_key=key)
    train_s = time.perf_counter() - t0
    write_learning_curve(result["history"], options.parameters, out)
    base = runner.base_controller(config.replace(sim={"weights": None})).weights
    tuned = apply(result["best_theta"], base, options.parameters)
    info = {"plant": options.plant, "gradient": options.gradient,
            "train_trials": options.train_trials, "train_seed": options.train_seed,
            "steps": options.steps, "best_training_loss": result["best_loss"],
            "initial_training_loss": result["history"][0]["loss"],
            "stopped_early": result["stopped"]}
    path = out / "tuned_weights.json"
    save_weights(path, tuned, result["best_theta"], options.parameters, info)
    report = {"options": dataclasses.asdict(options), "train_s": train_s, **info,
              "multipliers": {p: float(np.exp(t)) for p, t in
                              zip(options.parameters, np.asarray(result["best_theta"]))},
              "weights_file": str(path)}
    if evaluate_held_out:
        report["held_out"] = evaluate(config, options, path, out, objective, progress=progress)
    (out / "tune_report.json").write_text(json.dumps(report, indent=2))
    return report


def main(argv=None) -> dict:
    """``nmpc-tune CONFIG.toml --out DIR`` (see the module docstring)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    p = argparse.ArgumentParser(prog="nmpc-tune", description=__doc__.splitlines()[0])
    p.add_argument("config", type=pathlib.Path, help="TOML: [sweep] [sim] [factors] [tune]")
    p.add_argument("--out", type=pathlib.Path, required=True)
    p.add_argument("--steps", type=int)
    p.add_argument("--plant", choices=("mjx", "srbd"))
    p.add_argument("--gradient", choices=("forward", "reverse"))
    p.add_argument("--train-trials", type=int)
    p.add_argument("--eval-trials", type=int)
    p.add_argument("--no-eval", action="store_true", help="skip the held-out evaluation")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from nmpc_jax.sweep import config as config_lib

    try:
        cfg = config_lib.load(args.config)
        options, objective = options_from_config(
            cfg, steps=args.steps, plant=args.plant, gradient=args.gradient,
            train_trials=args.train_trials, eval_trials=args.eval_trials)
        report = run(cfg, args.out, options, objective, evaluate_held_out=not args.no_eval,
                     progress=not args.no_progress)
    except ValueError as e:
        sys.exit(f"nmpc-tune: {e}")
    print(json.dumps({k: v for k, v in report.items() if k != "options"}, indent=2))
    return report


__all__ = ["DEFAULT_PARAMETERS", "PARAMETERS", "TuneOptions", "apply", "evaluate",
           "load_weights", "main", "make_loss", "mjx_loss", "options_from_config", "project",
           "run", "save_weights", "srbd_loss", "train", "training_problem", "value_and_gradient",
           "write_learning_curve"]


if __name__ == "__main__":
    main()
