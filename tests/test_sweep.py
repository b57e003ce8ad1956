"""Monte-Carlo sweeps (nmpc_jax.sweep): configs, sampling, per-trial outcomes against
rollout.summarize and a NumPy objective, Wilson intervals against SciPy, and the 64-trial CI sweep
of configs/push_64.toml end to end (interrupted after one chunk, resumed, repeated).

The end-to-end fixture compiles one chunk program (shared with tests/test_sharding.py when both
run in one session) and simulates 64 + 24 trials of 1.2 s.
"""

import json
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from nmpc_jax import terrain
from nmpc_jax.model import matrix_to_euler, quaternion_to_matrix
from nmpc_jax.sim import SimLog, make_trial, summarize as sim_summarize
from nmpc_jax.sim.metrics import FALL_ANGLE, FALL_HEIGHT
from nmpc_jax.sweep import config as config_lib
from nmpc_jax.sweep import cli, compare, outcomes, report, runner

ROOT = pathlib.Path(__file__).resolve().parent.parent
PUSH_64 = ROOT / "configs" / "push_64.toml"
TERRAIN_MIX = ROOT / "configs" / "terrain_mix.toml"


# ----------------------------------------------------------------------------------------------
# Configs and sampling
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("factors, message", [
    ({"nope": 1.0}, "unknown factor"),
    ({"friction": {"dist": "beta", "a": 1}}, "dist must be"),
    ({"friction": {"dist": "uniform", "low": 1.0, "high": 0.5}}, "high"),
    ({"friction": {"dist": "uniform", "low": 0.5}}, "missing"),
    ({"friction": {"dist": "normal", "mean": 0.7, "std": -1.0}}, "std"),
    ({"friction": {"dist": "choice", "values": [0.5, 1.0], "p": [0.5, 0.6]}}, "probabilities"),
    ({"gait": {"dist": "choice", "values": ["crawl", "gallop"]}}, "gait"),
    ({"gait": {"dist": "uniform", "low": 0, "high": 1}}, "categorical"),
    ({"push_start": "soon"}, "finite number"),
])
def test_bad_factors_raise(factors, message):
    with pytest.raises(ValueError, match=message):
        config_lib.from_dict({"factors": factors})


@pytest.mark.parametrize("raw, message", [
    ({"sweep": {"trials": 0}}, "trials"),
    ({"sweep": {"chunk_size": 2.5}}, "chunk_size"),
    ({"sweep": {"seed": -1}}, "seed"),
    ({"sim": {"seconds": 3.01}}, "multiple of the 40 ms"),
    ({"sim": {"seconds": 1.0, "settle": 2.0}}, "settle < seconds"),
    ({"sim": {"speed": 1}}, "unknown keys"),
    ({"plots": {}}, "unknown config sections"),
])
def test_bad_sections_raise(raw, message):
    with pytest.raises(ValueError, match=message):
        config_lib.from_dict(raw)


@pytest.mark.parametrize("raw, message", [
    ({"factors": {"terrain": {"dist": "choice", "values": ["flat", "lava"]}}}, "among"),
    ({"factors": {"terrain": {"dist": "uniform", "low": 0, "high": 1}}}, "categorical"),
    ({"factors": {"terrain_seed": {"dist": "normal", "mean": 3, "std": 1}}}, "integer"),
    ({"factors": {"terrain_seed": {"dist": "uniform", "low": 0, "high": 2.5}}}, "integer"),
    ({"factors": {"terrain_seed": -1}}, "integer >= 0"),
    ({"factors": {"terrain": "rough"}, "terrain": {"bumps": 3}}, "unknown keys"),
    ({"factors": {"terrain": "rough"}, "terrain": {"num_boxes": -2}}, "num_boxes"),
    ({"terrain": {"num_boxes": 2}}, "need a terrain factor"),
])
def test_bad_terrain_configs_raise(raw, message):
    with pytest.raises(ValueError, match=message):
        config_lib.from_dict(raw)


def test_terrain_factors_only_where_named():
    # A config without terrain factors keeps its factors (columns, hash) and its flat scene.
    push = config_lib.load(PUSH_64)
    assert "terrain" not in push.factors and not push.has_terrain
    assert runner.scene_key(push) == "flat"
    one = config_lib.from_dict({"factors": {"terrain_seed": {"dist": "uniform", "low": 3,
                                                             "high": 5}}})
    assert one.factors["terrain"] == {"dist": "fixed", "value": "flat"}
    seeds = config_lib.sample(one, trials=300)["terrain_seed"]
    assert seeds.dtype == np.int64 and set(seeds.tolist()) == {3, 4, 5}
    mix = config_lib.load(TERRAIN_MIX)
    assert mix.terrain_types() == ("flat", "pallets", "rough")
    _, options, boxes, hfield = runner.scene_key(mix)
    assert (options.num_boxes, boxes, hfield) == (2, 2, True)
    # Re-validating the resolved config (resumption, CLI overrides) changes nothing.
    assert config_lib.config_hash(mix.replace(sweep={})) == config_lib.config_hash(mix)
    assert config_lib.config_hash(mix) != config_lib.config_hash(
        mix.replace(terrain={"rough_amplitude": 0.05}))


def test_trial_terrains_depend_on_type_and_seed_only():
    cfg = config_lib.load(TERRAIN_MIX)
    samples = config_lib.sample(cfg, trials=24)
    rows = np.arange(24)
    batch, _ = runner.make_trials(cfg, samples, rows)
    kinds, seeds = samples["terrain"], samples["terrain_seed"]
    assert set(kinds) == {"flat", "pallets", "rough"}
    options = cfg.terrain_options()
    for i in (0, 7, 19):  # a trial alone, or with the others of its chunk: the same terrain
        alone, _ = runner.make_trials(cfg, samples, np.array([i]))
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(batch)):
            if a.ndim and a.shape[0] == 1 and b.shape[0] == 24:
                np.testing.assert_array_equal(a[0], b[i])
        want = terrain.generate(str(kinds[i]), int(seeds[i]), options)
        np.testing.assert_array_equal(batch.hfield[i], want.hfield)
        np.testing.assert_array_equal(batch.boxes.height[i], want.boxes.height)
    for kind, field in (("rough", batch.hfield), ("pallets", batch.boxes.height)):
        a, b = np.flatnonzero(kinds == kind)[:2]
        assert seeds[a] != seeds[b] and not np.array_equal(field[a], field[b])
    # The controller's map of a trial (built in the chunk program from its plant terrain).
    grid = options.grid()
    maps = jax.jit(jax.vmap(terrain.scene_heightmap, in_axes=(None, 0, 0)))(
        grid, batch.hfield, batch.boxes)
    for i in range(24):
        h = np.asarray(maps.heights[i])
        if kinds[i] == "flat":
            assert np.all(h == 0)
        elif kinds[i] == "pallets":
            assert set(np.unique(h).round(9)) == {0.0, *np.asarray(batch.boxes.height[i]).round(9)}
        else:
            np.testing.assert_array_equal(h, batch.hfield[i])


def test_sampling_is_deterministic_and_per_factor():
    cfg = config_lib.load(PUSH_64)
    a = config_lib.sample(cfg)
    b = config_lib.sample(cfg)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    other = config_lib.sample(cfg, seed=cfg.seed + 1)
    assert not np.array_equal(a["push_magnitude"], other["push_magnitude"])
    # Adding a factor or more trials does not change the values of the others.
    raw = json.loads(json.dumps(cfg.raw))
    raw["factors"]["command_vy"] = {"dist": "uniform", "low": -0.1, "high": 0.1}
    more = config_lib.sample(config_lib.from_dict(raw), trials=cfg.trials + 10)
    for k in ("push_magnitude", "push_direction_deg", "friction", "mass_error"):
        np.testing.assert_array_equal(more[k][:cfg.trials], a[k])
    assert np.all((a["push_magnitude"] >= 150) & (a["push_magnitude"] <= 250))
    assert np.all((a["friction"] >= 0.5) & (a["friction"] <= 1.0))
    assert np.all(a["command_vx"] == 0.1) and np.all(a["gait"] == "crawl")
    assert a["push_direction_deg"].max() - a["push_direction_deg"].min() > 270


def test_normal_is_clipped_and_choice_follows_p():
    cfg = config_lib.from_dict({"factors": {
        "mass_error": {"dist": "normal", "mean": 0.0, "std": 0.2, "low": -0.1, "high": 0.1},
        "gait": {"dist": "choice", "values": ["crawl", "trot"], "p": [0.8, 0.2]}}})
    s = config_lib.sample(cfg, trials=4000)
    assert s["mass_error"].min() == -0.1 and s["mass_error"].max() == 0.1
    assert abs(np.mean(s["gait"] == "crawl") - 0.8) < 0.03


def test_config_hash_sees_changes():
    cfg = config_lib.load(PUSH_64)
    assert config_lib.config_hash(cfg) == config_lib.config_hash(config_lib.load(PUSH_64))
    assert config_lib.config_hash(cfg) != config_lib.config_hash(cfg.replace(sweep={"seed": 8}))


@pytest.mark.parametrize("k, n", [(0, 10), (3, 10), (10, 10), (61, 64), (500, 1000), (1, 1)])
def test_wilson_interval_matches_scipy(k, n):
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose(report.wilson_interval(k, n), (ci.low, ci.high), rtol=1e-12,
                               atol=1e-14)


def test_breakdown_bins():
    v = np.array([0.0, 0.1, 0.5, 0.9, 1.0])
    ok = np.array([1, 1, 0, 0, 1])
    b = report.breakdown(v, ok, bins=2, bounds=(0.0, 1.0))
    assert [(e["n"], e["successes"]) for e in b] == [(2, 2), (3, 1)]
    cat = report.breakdown(np.array(["trot", "crawl", "trot"], dtype=object), np.array([1, 0, 0]))
    assert [(e["value"], e["n"], e["successes"]) for e in cat] == [("crawl", 1, 0),
                                                                   ("trot", 2, 1)]


# ----------------------------------------------------------------------------------------------
# Outcomes of a log: against rollout.summarize and a NumPy objective
# ----------------------------------------------------------------------------------------------


def _random_log(rng, fall_at=None, samples=120, ticks=12) -> SimLog:
    """A SimLog of random but valid values; the trunk sinks below the fall height from
    ``fall_at`` on."""
    t = np.arange(samples) * 0.004
    z = 0.58 + 0.01 * rng.standard_normal(samples)
    if fall_at is not None:
        z[fall_at:] = np.linspace(0.34, 0.2, samples - fall_at)
    angles = 0.1 * rng.standard_normal((samples, 3))
    cr, cp, cy = np.cos(angles / 2).T
    sr, sp, sy = np.sin(angles / 2).T
    quat = np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], -1)
    state = rng.standard_normal((samples, 12)) * 0.1
    state[:, 8] = angles[:, 2]
    forces = rng.standard_normal((samples, 4, 3)) * 30.0
    forces[..., 2] = rng.uniform(-5.0, 300.0, (samples, 4))
    plan = rng.standard_normal((ticks, 4, 3)) * 40.0
    plan[..., 2] = rng.uniform(0.0, 300.0, (ticks, 4))
    margin = rng.uniform(-0.02, 0.1, samples)
    margin[::17] = np.nan
    feet = rng.standard_normal((samples, 4, 3)) * 0.01 + np.array([0.4, 0.2, 0.0])
    flags = (rng.uniform(size=(samples, 4)) > 0.2).astype(float)
    a = jnp.asarray
    return SimLog(
        time=a(t), qpos_base=a(np.concatenate([np.zeros((samples, 2)), z[:, None], quat], 1)),
        qvel_base=a(rng.standard_normal((samples, 6)) * 0.1), state=a(state),
        planned_state=a(state), command=a(np.tile([0.1, 0.0, 0.05], (samples, 1))),
        wbc_forces=a(forces.reshape(samples, 12) * 0.9),
        contact_forces=a(forces.reshape(samples, 12)), foot_positions=a(feet),
        foot_targets=a(feet),
        contact_flags=a(flags), measured_contacts=a((rng.uniform(size=(samples, 4)) > 0.3) * 1.),
        zmp_margin_wbc=a(margin), wbc_qp_status=a(rng.integers(0, 4, samples)),
        tick_time=a(np.arange(ticks) * 0.04), planned_forces=a(plan.reshape(ticks, 12)),
        planned_flags=a((rng.uniform(size=(ticks, 4)) > 0.2) * 1.0),
        planned_feet=a(feet[:ticks]), zmp_margin_plan=a(rng.uniform(-0.01, 0.1, ticks)),
        rti_status=a(rng.integers(0, 5, ticks)), qp_iterations=a(rng.integers(1, 6, ticks)),
        gait_phase=a(rng.uniform(size=ticks)))


@pytest.mark.parametrize("fall_at", [None, 70])
def test_trial_outcomes_match_rollout_summarize(fall_at):
    rng = np.random.default_rng(3 if fall_at is None else 4)
    log = _random_log(rng, fall_at)
    trial = make_trial(friction=0.8)
    settle = 0.2
    got = outcomes.trial_outcomes(log, trial, settle, 0.7)
    want = sim_summarize(log, friction_coefficient=0.7, settle_time=settle)
    assert bool(got["survived"]) == (not want["fell"])
    if want["fell"]:
        assert float(got["time_to_fall_s"]) == pytest.approx(want["fall_time_s"], abs=1e-12)
    else:
        assert np.isnan(float(got["time_to_fall_s"]))
    pairs = {"base_height_min": "base_height_min", "max_abs_roll": "max_abs_roll",
             "max_abs_pitch": "max_abs_pitch", "mean_vx_after_settle": "mean_vx_after_settle",
             "mean_vy_after_settle": "mean_vy_after_settle",
             "min_zmp_margin_wbc_m": "min_zmp_margin_wbc_m",
             "min_zmp_margin_plan_m": "min_zmp_margin_plan_m",
             "max_cone_violation_planned_N": "max_cone_violation_planned_N",
             "max_cone_violation_wbc_N": "max_cone_violation_wbc_N",
             "mean_rti_qp_iterations": "mean_rti_qp_iterations"}
    for mine, theirs in pairs.items():
        assert float(got[mine]) == pytest.approx(want[theirs], rel=1e-12, abs=1e-12), mine
    np.testing.assert_allclose([float(got[k]) for k in ("rms_error_vx", "rms_error_vy",
                                                        "rms_error_yaw_rate")],
                               want["rms_velocity_error_after_settle"], rtol=1e-12)
    for k in ("rti_failures", "rti_max_iterations", "wbc_qp_failures"):
        assert int(got[k]) == want[k], k
    assert float(got["foot_slip_total_m"]) == pytest.approx(sum(want["foot_slip_total_m"]),
                                                            rel=1e-12)
    assert not bool(got["nonfinite"])

    # Cone ratio: a loop over samples and feet.
    f = np.asarray(log.contact_forces).reshape(-1, 4, 3)
    measured = np.asarray(log.measured_contacts)
    ratio = 0.0
    for s in range(f.shape[0]):
        for i in range(4):
            if measured[s, i] > 0.5 and f[s, i, 2] >= outcomes.MIN_NORMAL_FORCE:
                ratio = max(ratio, max(abs(f[s, i, 0]), abs(f[s, i, 1])) / (0.8 * f[s, i, 2]))
    assert float(got["max_cone_ratio"]) == pytest.approx(ratio, rel=1e-12)


def _numpy_objective(log: SimLog, settle: float, o: outcomes.Objective) -> float:
    softplus = lambda x: np.logaddexp(0.0, x)  # noqa: E731
    t = np.asarray(log.time)
    after = t >= settle
    state = np.asarray(log.state)
    yaw = state[:, 8]
    vx = np.cos(yaw) * state[:, 3] + np.sin(yaw) * state[:, 4]
    vy = -np.sin(yaw) * state[:, 3] + np.cos(yaw) * state[:, 4]
    cmd = np.asarray(log.command)
    wz = np.asarray(log.qvel_base)[:, 5]
    velocity = np.mean(((cmd[:, 0] - vx) ** 2 + (cmd[:, 1] - vy) ** 2)[after]) / o.velocity_scale**2
    yaw_rate = np.mean(((cmd[:, 2] - wz) ** 2)[after]) / o.yaw_rate_scale ** 2
    m = np.asarray(log.zmp_margin_wbc)
    m = np.clip(np.where(np.isfinite(m), m, -0.1), -0.1, 0.3)
    zmp = np.mean(o.zmp_softness * softplus((o.zmp_target - m) / o.zmp_softness)) / o.zmp_target
    q = np.asarray(log.qpos_base)
    w, x, y, z = q[:, 3:7].T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
    fall = np.mean(softplus((FALL_HEIGHT + o.height_onset - q[:, 2]) / o.height_softness)
                   + softplus((np.abs(roll) - FALL_ANGLE + o.angle_onset) / o.angle_softness)
                   + softplus((np.abs(pitch) - FALL_ANGLE + o.angle_onset) / o.angle_softness))
    return (o.velocity * velocity + o.yaw_rate * yaw_rate + o.zmp * zmp + o.fall * fall)


@pytest.mark.parametrize("fall_at", [None, 50])
def test_objective_matches_numpy(fall_at):
    log = _random_log(np.random.default_rng(11), fall_at)
    o = outcomes.Objective(velocity=2.0, zmp=0.5, fall=3.0)
    got = float(outcomes.objective_value(log, 0.2, o))
    np.testing.assert_allclose(got, _numpy_objective(log, 0.2, o), rtol=1e-12)
    # The Euler angles of the NumPy reference are those of the model's conversion.
    euler = np.asarray(matrix_to_euler(quaternion_to_matrix(log.qpos_base[:, 3:7])))
    assert np.all(np.abs(euler[:, :2]) < 1.0)


def test_objective_options_are_validated():
    with pytest.raises(ValueError, match="zmp_softness"):
        outcomes.Objective(zmp_softness=0.0)
    with pytest.raises(ValueError, match="non-negative"):
        outcomes.Objective(fall=-1.0)


# ----------------------------------------------------------------------------------------------
# The CI sweep end to end
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sweep_dirs(tmp_path_factory):
    cfg = config_lib.load(PUSH_64)
    base = tmp_path_factory.mktemp("sweep")
    a, b, c = base / "a", base / "b", base / "c"
    first = runner.run_sweep(cfg, a, max_chunks=1, progress=False)
    shutil.copytree(a, c)
    full = runner.run_sweep(cfg, a, progress=False)
    runner.run_sweep(cfg, b, max_chunks=1, progress=False)
    return cfg, a, b, c, first, full


def _lines(path):
    return pathlib.Path(path).read_text().splitlines()


def test_interrupted_sweep_resumes_without_lost_or_duplicated_rows(sweep_dirs):
    cfg, a, _, c, first, full = sweep_dirs
    assert not first["complete"] and first["trials_finished"] == cfg.chunk_size
    assert json.loads((c / "manifest.json").read_text())["finished"] == [0]
    assert full["complete"] and full["trials_finished"] == cfg.trials == 64
    table = runner.read_rows(a)
    np.testing.assert_array_equal(table["trial"], np.arange(64))
    manifest = json.loads((a / "manifest.json").read_text())
    assert manifest["finished"] == [0, 1, 2] and manifest["rows"] == 64
    # The rows of the first chunk were kept, not recomputed.
    assert _lines(a / "rows.csv")[:cfg.chunk_size + 1] == _lines(c / "rows.csv")


def test_same_seed_gives_identical_rows(sweep_dirs):
    cfg, a, b, _, _, _ = sweep_dirs
    assert _lines(b / "rows.csv") == _lines(a / "rows.csv")[:cfg.chunk_size + 1]


def _edited_copy(src, dst, trial, column, value):
    """A copy of the run in ``src`` with one field of one trial's row replaced (the manifest's
    byte count follows, as the runner's would)."""
    shutil.copytree(src, dst)
    lines = _lines(dst / "rows.csv")
    col = lines[0].split(",").index(column)
    fields = lines[trial + 1].split(",")
    fields[col] = value
    lines[trial + 1] = ",".join(fields)
    (dst / "rows.csv").write_text("\n".join(lines) + "\n")
    manifest = json.loads((dst / "manifest.json").read_text())
    manifest["rows_bytes"] = (dst / "rows.csv").stat().st_size
    (dst / "manifest.json").write_text(json.dumps(manifest))
    return dst


def test_compare_finds_identical_runs_and_their_common_trials(sweep_dirs):
    cfg, a, b, _, _, _ = sweep_dirs
    result = compare.compare(a, b)
    assert result["trials_compared"] == cfg.chunk_size  # b ran one chunk
    assert result["identical_trials"] == cfg.chunk_size and result["differing_trials"] == []
    assert result["complete"] == {"base": True, "other": False}
    assert result["survived_disagreements"] == 0
    assert all(c["differing"] == 0 for c in result["columns"].values())
    t = result["timing"]
    assert t["base"]["trials"] == 64 and t["other"]["trials"] == cfg.chunk_size
    assert result["device_ratio"] == 1.0
    rate = lambda r: r["trials"] / r["run_s"]  # noqa: E731
    assert result["speedup"] == pytest.approx(rate(t["other"]) / rate(t["base"]))


def test_compare_reports_each_differing_trial_and_column(sweep_dirs, tmp_path):
    _, a, _, _, _, _ = sweep_dirs
    table = runner.read_rows(a)
    fell = _edited_copy(a, tmp_path / "fell", 5, "survived",
                        "0" if table["survived"][5] > 0.5 else "1")
    result = compare.compare(a, fell)
    assert result["identical_trials"] == result["close_trials"] == 63
    assert result["differing_trials"] == [5] and result["survived_disagreements"] == 1
    assert result["columns"]["survived"]["differing"] == 1
    moved = _edited_copy(a, tmp_path / "moved", 40, "distance_x_m",
                         repr(float(table["distance_x_m"][40]) + 0.25))
    result = compare.compare(a, moved)
    assert result["differing_trials"] == [40] and result["survived_disagreements"] == 0
    assert result["close_trials"] == 63
    assert result["columns"]["distance_x_m"]["max_abs_difference"] == pytest.approx(0.25)
    # a difference inside the tolerance is counted close, not identical
    x = float(table["distance_x_m"][7])
    nudged = _edited_copy(a, tmp_path / "nudged", 7, "distance_x_m", repr(x + 1e-3 * abs(x)))
    result = compare.compare(a, nudged, rtol=1e-2)
    assert result["identical_trials"] == 63 and result["close_trials"] == 64
    assert compare.compare(a, nudged)["close_trials"] == 63
    assert sum(c["differing"] for c in result["columns"].values()) == 1


def test_compare_refuses_runs_of_other_configs(sweep_dirs, tmp_path):
    _, a, _, _, _, _ = sweep_dirs
    other = tmp_path / "other"
    shutil.copytree(a, other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["config_hash"] = "0" * 64
    (other / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="different sweep configs"):
        compare.compare(a, other)
    with pytest.raises(ValueError, match="no manifest"):
        compare.compare(a, tmp_path)


def test_compare_cli_writes_its_report(sweep_dirs, tmp_path):
    _, a, b, _, _, _ = sweep_dirs
    out = tmp_path / "b"
    shutil.copytree(b, out)
    result = cli.main([str(PUSH_64), "--out", str(out), "--compare", str(a)])
    assert json.loads((out / "compare.json").read_text()) == result
    assert result["identical_trials"] == result["trials_compared"] > 0
    with pytest.raises(SystemExit, match="another config"):
        cli.main([str(PUSH_64), "--seed", "8", "--out", str(out), "--compare", str(a)])


def test_partial_chunk_is_discarded_on_resume(sweep_dirs):
    cfg, _, _, c, _, _ = sweep_dirs
    before = (c / "rows.csv").read_bytes()
    with open(c / "rows.csv", "a") as f:
        f.write("24,0.1,0.0,0.0,0.7,cra")  # a chunk cut off mid-write
    runner.run_sweep(cfg, c, max_chunks=0, progress=False)
    assert (c / "rows.csv").read_bytes() == before


def test_resume_with_another_config_raises(sweep_dirs):
    cfg, a, _, _, _, _ = sweep_dirs
    with pytest.raises(ValueError, match="different sweep config"):
        runner.run_sweep(cfg.replace(sweep={"seed": 8}), a, progress=False)


def test_chunk_size_must_divide_over_devices(tmp_path):
    cfg = config_lib.load(PUSH_64).replace(sweep={"chunk_size": 10})
    with pytest.raises(ValueError, match="multiple of the number of devices"):
        runner.run_sweep(cfg, tmp_path, devices=[jax.devices()[0]] * 4)


def test_rows_hold_the_sampled_inputs(sweep_dirs):
    cfg, a, _, _, _, _ = sweep_dirs
    table = runner.read_rows(a)
    samples = config_lib.sample(cfg)
    for k in ("push_magnitude", "push_direction_deg", "push_start", "push_duration", "friction",
              "mass_error", "command_vx"):
        np.testing.assert_array_equal(table[k], samples[k].astype(float), err_msg=k)
    force = runner.push_force(samples, np.arange(cfg.trials))
    np.testing.assert_allclose(np.hypot(table["push_fx"], table["push_fy"]),
                               samples["push_magnitude"], rtol=1e-12)
    np.testing.assert_array_equal(table["push_fx"], force[:, 0])


def test_summary_and_outcomes_are_consistent(sweep_dirs):
    cfg, a, _, _, _, full = sweep_dirs
    table = runner.read_rows(a)
    survived = table["survived"] > 0.5
    s = full["success"]
    assert s["n"] == 64 and s["successes"] == int(survived.sum())
    np.testing.assert_allclose(s["ci95"], report.wilson_interval(s["successes"], 64))
    assert s["ci95"][0] <= s["rate"] <= s["ci95"][1]
    assert set(full["breakdown"]) >= {"push_magnitude", "friction", "push_direction_deg"}
    assert sum(e["n"] for e in full["breakdown"]["push_magnitude"]) == 64
    assert (a / "breakdown.png").stat().st_size > 10_000
    assert json.loads((a / "summary.json").read_text())["success"] == s
    # Outcomes obey their definitions: a fall is below the fall height or past the angle limit,
    # and happens while or after the push acts; survivors stay above it.
    fell = ~survived
    assert np.all(np.isnan(table["time_to_fall_s"][survived]))
    assert np.all(table["time_to_fall_s"][fell] >= table["push_start"][fell])
    assert np.all((table["base_height_min"][fell] < FALL_HEIGHT)
                  | (table["max_abs_roll"][fell] > FALL_ANGLE)
                  | (table["max_abs_pitch"][fell] > FALL_ANGLE))
    assert np.all(table["base_height_min"][survived] >= FALL_HEIGHT)
    assert not np.any(table["nonfinite"] > 0)
    assert np.all(np.isfinite(table["objective"]))
    # The NMPC's own constraints hold on the planned forces of every trial.
    assert np.all(table["max_cone_violation_planned_N"][survived] <= 1e-6)


# ----------------------------------------------------------------------------------------------
# Seeded terrain per trial (configs/terrain_mix.toml) end to end
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def terrain_dirs(tmp_path_factory):
    # One compiled program (a scene with two box slots and a height field); the second run
    # reuses it.
    cfg = config_lib.load(TERRAIN_MIX)
    base = tmp_path_factory.mktemp("terrain")
    summary = runner.run_sweep(cfg, base / "a", progress=False)
    runner.run_sweep(cfg, base / "b", progress=False)
    return cfg, base / "a", base / "b", summary


def test_terrain_sweep_rows_are_reproducible_and_record_the_terrain(terrain_dirs):
    cfg, a, b, summary = terrain_dirs
    assert _lines(a / "rows.csv") == _lines(b / "rows.csv")
    table = runner.read_rows(a)
    samples = config_lib.sample(cfg)
    np.testing.assert_array_equal(table["terrain"], samples["terrain"])
    np.testing.assert_array_equal(table["terrain_seed"], samples["terrain_seed"].astype(float))
    assert summary["complete"] and summary["trials_finished"] == cfg.trials
    by_type = {e["value"]: e["n"] for e in summary["breakdown"]["terrain"]}
    assert by_type == {k: int(np.sum(samples["terrain"] == k)) for k in ("flat", "pallets",
                                                                         "rough")}
    assert "terrain_seed" in summary["breakdown"]


def test_terrain_sweep_outcomes_follow_the_terrain(terrain_dirs):
    _, a, _, _ = terrain_dirs
    table = runner.read_rows(a)
    kinds = table["terrain"]
    assert not np.any(table["nonfinite"] > 0) and np.all(table["survived"] > 0.5)
    # Trunk heights are measured from the terrain under the CoM: the same ~0.58 m everywhere.
    assert np.all(np.abs(table["base_height_min"] - 0.57) < 0.05)
    # Flat trials share one terrain and one command: identical outcomes; the rough and pallet
    # ones differ from them (their feet land on their own terrain).
    flat = np.flatnonzero(kinds == "flat")
    assert len(flat) >= 2
    for k in ("distance_x_m", "objective", "max_abs_pitch"):
        np.testing.assert_array_equal(table[k][flat], table[k][flat[0]])
    for other in np.flatnonzero(kinds != "flat"):
        assert table["objective"][other] != table["objective"][flat[0]]
    rough = np.flatnonzero(kinds == "rough")
    assert len(set(table["objective"][rough].tolist())) == len(rough)
