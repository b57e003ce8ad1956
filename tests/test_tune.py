"""Weight tuning (nmpc_jax.tune): the log-multiplier parametrisation, bounds, the weights file,
the forward-mode gradient of the SRBD closed-loop objective against central finite differences,
Adam steps with the projection, and ``tune.run`` end to end (training on the SRBD plant, the
held-out comparison with the paper's weights on the MJX sweep of configs/push_64.toml).

One training program (forward-mode SRBD closed loop, 2 trials, 2 parameters) is compiled for the
module; the held-out sweeps reuse the chunk program of tests/test_sweep.py in one session.
"""

import csv
import json
import math
import pathlib
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax import ocp as ocp_lib
from nmpc_jax import tune
from nmpc_jax.sweep import config as config_lib
from nmpc_jax.sweep import runner

ROOT = pathlib.Path(__file__).resolve().parent.parent
PUSH_64 = ROOT / "configs" / "push_64.toml"
PARAMETERS = ("Q_velocity_xy", "R_normal")


def _config():
    """push_64 with random forward commands (the factors the SRBD plant sees) and [tune]."""
    raw = json.loads(json.dumps(config_lib.load(PUSH_64).raw))
    raw["factors"]["command_vx"] = {"dist": "uniform", "low": 0.05, "high": 0.15}
    raw["tune"] = {"plant": "srbd", "parameters": list(PARAMETERS), "train_trials": 2,
                   "eval_trials": 24, "steps": 2, "learning_rate": 0.1}
    return config_lib.from_dict(raw, ROOT / "configs")


@pytest.fixture(scope="module")
def problem():
    cfg = _config()
    options, objective = tune.options_from_config(cfg)
    with warnings.catch_warnings():   # push_64's pushes on the SRBD plant, on purpose
        warnings.simplefilter("ignore", UserWarning)
        step_fn, data = tune.training_problem(cfg, options, objective)
    return cfg, options, objective, step_fn, data


def test_apply_multiplies_the_groups_of_table_2():
    base = ocp_lib.default_weights(5)
    names = ("Q_velocity_xy", "Q_omega_z", "R_normal", "P_tangential", "rho")
    theta = jnp.asarray([0.5, -1.0, 2.0, 0.25, -0.3])
    got = tune.apply(theta, base, names)
    want = {k: np.array(v) for k, v in base._asdict().items()}
    want["state"][:, [3, 4]] *= math.exp(0.5)
    want["state"][:, 11] *= math.exp(-1.0)
    want["force"][:, [2, 5, 8, 11]] *= math.exp(2.0)
    want["robustness"][:, [0, 1, 3, 4, 6, 7, 9, 10]] *= math.exp(0.25)
    want["rho"] *= math.exp(-0.3)
    for k, v in got._asdict().items():
        np.testing.assert_allclose(v, want[k], rtol=1e-14, err_msg=k)
    # theta = 0 gives the paper's weights; zero entries of Table 2 stay zero.
    same = tune.apply(jnp.zeros(len(tune.PARAMETERS)), base, tuple(tune.PARAMETERS))
    for a, b in zip(same, base):
        np.testing.assert_array_equal(a, b)
    assert np.all(np.asarray(got.state)[:, [0, 1, 2, 6, 7]] == 0.0)


def test_projection_onto_bounds():
    theta = jnp.asarray([-3.0, -0.1, 0.0, 0.7, 9.0])
    np.testing.assert_array_equal(tune.project(theta, 0.5), [-0.5, -0.1, 0.0, 0.5, 0.5])


@pytest.mark.parametrize("kwargs, message", [
    ({"parameters": ("Q_nope",)}, "parameters"),
    ({"parameters": ("rho", "rho")}, "distinct"),
    ({"parameters": ()}, "parameters"),
    ({"steps": -1}, "steps"),
    ({"learning_rate": 0.0}, "learning_rate"),
    ({"log_bound": -1.0}, "log_bound"),
    ({"gradient": "central"}, "gradient"),
    ({"plant": "pybullet"}, "plant"),
    ({"train_seed": 5, "eval_seed": 5}, "held-out"),
])
def test_bad_options_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        tune.TuneOptions(**kwargs)


def test_unknown_tune_key_raises():
    cfg = config_lib.from_dict({"tune": {"stpes": 3}})
    with pytest.raises(ValueError, match=r"\[tune\]"):
        tune.options_from_config(cfg)


def test_weights_file_round_trip_and_errors(tmp_path):
    base = ocp_lib.default_weights(50)
    w = tune.apply(jnp.asarray([0.3, -0.4]), base, PARAMETERS)
    path = tmp_path / "w.json"
    tune.save_weights(path, w, jnp.asarray([0.3, -0.4]), PARAMETERS, {"note": "test"})
    back = tune.load_weights(path, base)
    for a, b in zip(back, w):
        np.testing.assert_array_equal(a, b)
    data = json.loads(path.read_text())
    assert data["log_multipliers"] == {"Q_velocity_xy": 0.3, "R_normal": -0.4}
    assert tune.load_weights(path).force.shape == (50, 12)
    with pytest.raises(ValueError, match="horizon 20"):
        tune.load_weights(path, ocp_lib.default_weights(20))
    data["weights"]["force"][0][0] = -1.0
    (tmp_path / "neg.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="non-negative"):
        tune.load_weights(tmp_path / "neg.json", base)
    (tmp_path / "other.json").write_text(json.dumps({"schema": "something-else"}))
    with pytest.raises(ValueError, match="not an nmpc weights file"):
        tune.load_weights(tmp_path / "other.json", base)
    with pytest.raises(ValueError, match="cannot read"):
        tune.load_weights(tmp_path / "missing.json", base)


def test_forward_gradient_matches_central_differences(problem):
    _, _, _, step_fn, data = problem
    theta = jnp.asarray([0.3, -0.2])
    value, grad = step_fn(theta, data)
    assert np.isfinite(float(value)) and np.all(np.isfinite(np.asarray(grad)))
    h = 1e-4
    fd = [(float(step_fn(theta + h * e, data)[0]) - float(step_fn(theta - h * e, data)[0]))
          / (2 * h) for e in np.eye(2)]
    np.testing.assert_allclose(np.asarray(grad), fd, rtol=1e-5)
    assert np.all(np.abs(fd) > 1e-3)  # the weights matter to the closed loop


def test_adam_steps_stay_in_bounds(problem):
    _, options, _, step_fn, data = problem
    bound = 0.15
    opts = tune.TuneOptions(**{**options.__dict__, "steps": 3, "log_bound": bound})
    result = tune.train(step_fn, data, opts, progress=False)
    history = result["history"]
    assert [r["step"] for r in history] == [0, 1, 2, 3]
    assert all(r["finite"] for r in history)
    thetas = np.array([r["theta"] for r in history])
    np.testing.assert_array_equal(thetas[0], 0.0)
    # Adam's first step is -lr * g / (|g| + eps) per component: -lr sign(g).
    g0 = np.asarray(history[0]["gradient"])
    np.testing.assert_allclose(thetas[1], -opts.learning_rate * np.sign(g0), rtol=1e-6)
    assert np.all(np.abs(thetas) <= bound + 1e-15)
    assert np.any(np.isclose(np.abs(thetas[2:]), bound))  # the projection acted
    assert result["best_loss"] == min(r["loss"] for r in history)


def test_interrupted_training_resumes_from_its_checkpoint(problem, tmp_path):
    cfg, options, _, step_fn, data = problem
    path = tmp_path / "checkpoint.json"
    short = tune.TuneOptions(**{**options.__dict__, "steps": 1})
    longer = tune.TuneOptions(**{**options.__dict__, "steps": 3})
    tune.train(step_fn, data, short, progress=False, checkpoint=path, checkpoint_key="k")
    resumed = tune.train(step_fn, data, longer, progress=False, checkpoint=path,
                         checkpoint_key="k")
    fresh = tune.train(step_fn, data, longer, progress=False)
    assert [r["step"] for r in resumed["history"]] == [0, 1, 2, 3]
    for a, b in zip(resumed["history"], fresh["history"]):
        assert a["theta"] == b["theta"] and a["loss"] == b["loss"]
    with pytest.raises(ValueError, match="another tuning run"):
        tune.train(step_fn, data, longer, progress=False, checkpoint=path, checkpoint_key="x")


def test_run_writes_weights_curve_and_held_out_comparison(problem, tmp_path):
    cfg, options, objective, _, _ = problem
    report = tune.run(cfg, tmp_path, options, objective, progress=False)
    rows = list(csv.DictReader(open(tmp_path / "learning_curve.csv")))
    assert [int(r["step"]) for r in rows] == [0, 1, 2]
    assert (tmp_path / "learning_curve.png").stat().st_size > 5_000
    best = min(float(r["loss"]) for r in rows)
    assert report["best_training_loss"] == pytest.approx(best, rel=1e-12)

    weights = tune.load_weights(tmp_path / "tuned_weights.json")
    best_row = min(rows, key=lambda r: float(r["loss"]))
    theta = jnp.asarray([float(best_row[f"theta_{p}"]) for p in PARAMETERS])
    for a, b in zip(weights, tune.apply(theta, ocp_lib.default_weights(50), PARAMETERS)):
        np.testing.assert_allclose(a, b, rtol=1e-12)

    held = report["held_out"]
    assert held["held_out_trials"] == 24 and held["eval_seed"] != held["train_seed"]
    paper = runner.read_rows(tmp_path / "eval_paper")
    tuned = runner.read_rows(tmp_path / "eval_tuned")
    np.testing.assert_array_equal(paper["push_magnitude"], tuned["push_magnitude"])
    assert held["mean_objective_paper"] == pytest.approx(float(np.mean(paper["objective"])))
    assert held["mean_difference_tuned_minus_paper"] == pytest.approx(
        float(np.mean(tuned["objective"] - paper["objective"])))
    lo, hi = held["difference_ci95"]
    assert lo <= held["mean_difference_tuned_minus_paper"] <= hi
    # The held-out scenarios are not the training ones.
    train = config_lib.sample(cfg, seed=options.train_seed, trials=2)
    assert not np.any(np.isin(paper["command_vx"], train["command_vx"]))
    # The tuned sweep used the file: other weights, other outcomes (unless Adam found nothing
    # better than the paper's weights, theta = 0).
    if np.any(np.asarray(theta) != 0):
        assert not np.array_equal(paper["objective"], tuned["objective"])
    else:
        np.testing.assert_array_equal(paper["objective"], tuned["objective"])


@pytest.mark.slow
def test_reverse_gradient_equals_forward(problem):
    cfg, options, objective, step_fn, data = problem
    reverse = tune.TuneOptions(**{**options.__dict__, "gradient": "reverse"})
    rev_fn, rev_data = tune.training_problem(cfg, reverse, objective)
    theta = jnp.asarray([0.3, -0.2])
    v_f, g_f = step_fn(theta, data)
    v_r, g_r = rev_fn(theta, rev_data)
    assert float(v_r) == pytest.approx(float(v_f), rel=1e-12)
    np.testing.assert_allclose(np.asarray(g_r), np.asarray(g_f), rtol=1e-6)


@pytest.mark.slow
def test_mjx_forward_gradient_matches_central_differences():
    """Forward mode through the MJX closed loop (RTI, WBC QP, MJX physics with contacts): 0.4 s
    with a push, two trials.  Discrete events (contact detection, gait re-synchronisation) are
    not differentiated, so the derivative is that of the smooth pieces between them; with
    steps small enough not to cross an event, central differences agree to about 1 %."""
    cfg = config_lib.from_dict({
        "sim": {"seconds": 0.4, "settle": 0.2},
        "factors": {"push_magnitude": 100.0, "push_start": 0.1, "push_duration": 0.2,
                    "push_direction_deg": {"dist": "uniform", "low": 0.0, "high": 360.0}}})
    options = tune.TuneOptions(parameters=PARAMETERS, plant="mjx", train_trials=2)
    step_fn, data = tune.training_problem(cfg, options)
    theta = jnp.asarray([0.2, -0.1])
    value, grad = step_fn(theta, data)
    assert np.all(np.isfinite(np.asarray(grad))), (
        "non-finite forward-mode gradient through the MJX loop (a norm at zero, e.g. "
        "rotations.rotation_vector at the identity)")
    h = 1e-5
    fd = [(float(step_fn(theta + h * e, data)[0]) - float(step_fn(theta - h * e, data)[0]))
          / (2 * h) for e in np.eye(2)]
    np.testing.assert_allclose(np.asarray(grad), fd, rtol=3e-2)


def test_srbd_plant_names_the_factors_it_does_not_apply():
    cfg = _config()   # push_64: pushes (and the commands the SRBD plant does apply)
    ignored = tune.srbd_ignored_factors(cfg)
    assert "push_magnitude" in ignored and "command_vx" not in ignored
    options, objective = tune.options_from_config(cfg)
    with pytest.warns(UserWarning, match="push_magnitude"):
        tune.srbd_loss(cfg, options, objective)
    terrain = config_lib.load(ROOT / "configs" / "terrain_mix.toml")
    assert "terrain" in tune.srbd_ignored_factors(terrain)
    raw = json.loads(json.dumps(cfg.raw))
    raw["factors"] = {"command_vx": {"dist": "uniform", "low": 0.05, "high": 0.15},
                      "gait": "trot"}
    assert tune.srbd_ignored_factors(config_lib.from_dict(raw, ROOT / "configs")) == []
