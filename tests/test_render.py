"""nmpc_jax.render: joint angles from a log against MuJoCo C kinematics, frame sampling, offscreen
frames with decorations, GIF / MP4 files, errors.

Rendering tests need a headless GL backend (EGL or OSMesa, see nmpc_jax.render); without one they
are skipped with the set-up instructions as the reason.
"""

import ctypes

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from nmpc_jax import kinematics, render  # noqa: E402
from nmpc_jax.model import load_model, model_indices, srbd_parameters, srbd_state  # noqa: E402
from nmpc_jax.model import standing_data  # noqa: E402
from nmpc_jax.sim.rollout import SimLog  # noqa: E402

FOOT_RADIUS = 0.02175


@pytest.fixture(scope="module")
def hyq():
    return load_model("flat")


def _random_pose(rng, m):
    """A qpos with random trunk pose (tilt up to ~0.3 rad) and random X-branch joint angles."""
    q = standing_data(m).qpos.copy()
    q[0:3] = rng.uniform([-1, -1, 0.4], [1, 1, 0.7])
    axis = rng.normal(size=3)
    angle = rng.uniform(-0.3, 0.3)
    q[3:7] = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis / np.linalg.norm(axis)])
    lower = kinematics.JOINT_LOWER + 0.1
    upper = kinematics.JOINT_UPPER - 0.1
    upper[:, 0] = 0.2  # keep the foot below the HAA axis (the IK's branch, see its docstring)
    angles = rng.uniform(lower, upper)
    q[list(model_indices(m).joint_qpos)] = angles.reshape(-1)
    return q


def test_qpos_from_feet_matches_mujoco_kinematics(hyq):
    rng = np.random.default_rng(0)
    d = mujoco.MjData(hyq)
    sites = list(model_indices(hyq).foot_sites)
    poses, feet = [], []
    for _ in range(20):
        d.qpos[:] = _random_pose(rng, hyq)
        mujoco.mj_kinematics(hyq, d)
        poses.append(d.qpos.copy())
        feet.append(d.site_xpos[sites].copy())
    poses = np.stack(poses)
    rebuilt = render.qpos_from_feet(hyq, poses[:, 0:7], np.stack(feet))
    np.testing.assert_allclose(rebuilt[:, 7:], poses[:, 7:], atol=1e-9)
    np.testing.assert_allclose(rebuilt[:, 0:7], poses[:, 0:7], atol=1e-12)


def _pd_log(m, seconds=0.4, push=(0.0, 150.0, 0.0)):
    """A SimLog of HyQ held by joint PD at the stand pose in MuJoCo C while pushed sideways:
    real physics, so trunk and legs move; planned fields are the actual ones (no NMPC here)."""
    d = standing_data(m)
    idx = model_indices(m)
    srbd = srbd_parameters(m)
    target = d.qpos[list(idx.joint_qpos)].copy()
    sites = list(idx.foot_sites)
    samples, ticks = [], []
    for step in range(int(round(seconds / m.opt.timestep))):
        if step % 4 == 0:
            mujoco.mj_kinematics(m, d)  # after mj_step, site_xpos is of the previous qpos
            x = np.asarray(srbd_state(d.qpos, d.qvel, srbd.com_in_trunk))
            feet = d.site_xpos[sites].copy()
            samples.append(dict(time=d.time, qpos_base=d.qpos[0:7].copy(), state=x,
                                foot_positions=feet, qpos=d.qpos.copy()))
            if step % 40 == 0:
                ticks.append(dict(tick_time=d.time, planned_feet=feet - [0, 0, FOOT_RADIUS],
                                  planned_flags=np.array([1.0, 0.0, 0.0, 1.0])))
        q = d.qpos[list(idx.joint_qpos)]
        qd = d.qvel[list(idx.joint_dofs)]
        d.ctrl[:] = 800.0 * (target - q) - 20.0 * qd
        d.xfrc_applied[idx.trunk_body, 0:3] = push
        mujoco.mj_step(m, d)
    s = {k: np.stack([e[k] for e in samples]) for k in samples[0]}
    t = {k: np.stack([e[k] for e in ticks]) for k in ticks[0]}
    n, k = len(samples), len(ticks)
    log = SimLog(
        time=s["time"], qpos_base=s["qpos_base"], qvel_base=np.zeros((n, 6)), state=s["state"],
        planned_state=s["state"], command=np.zeros((n, 3)), wbc_forces=np.zeros((n, 12)),
        contact_forces=np.zeros((n, 12)), foot_positions=s["foot_positions"],
        foot_targets=s["foot_positions"],
        contact_flags=np.ones((n, 4)), measured_contacts=np.ones((n, 4)),
        zmp_margin_wbc=np.zeros(n), wbc_qp_status=np.zeros(n, int), tick_time=t["tick_time"],
        planned_forces=np.zeros((k, 12)), planned_flags=t["planned_flags"],
        planned_feet=t["planned_feet"], zmp_margin_plan=np.zeros(k),
        rti_status=np.zeros(k, int), qp_iterations=np.zeros(k, int), gait_phase=np.zeros(k))
    return log, s["qpos"]


@pytest.fixture(scope="module")
def pd_log(hyq):
    return _pd_log(hyq)


def test_frames_from_log_samples_and_rebuilds_the_simulated_pose(hyq, pd_log):
    log, qpos = pd_log
    frames = render.frames_from_log(hyq, log, fps=25.0)
    assert frames.qpos.shape == (10, hyq.nq)  # 0.4 s at 25 frames per second
    np.testing.assert_allclose(frames.time, np.asarray(log.time)[::10], atol=1e-12)
    np.testing.assert_allclose(frames.qpos, qpos[::10], atol=1e-8)
    np.testing.assert_allclose(frames.footholds, np.asarray(log.planned_feet), atol=0)
    assert np.all(frames.swing == [0, 1, 1, 0])
    assert np.ptp(frames.com[:, 1]) > 1e-3  # the push moved the trunk
    fast = render.frames_from_log(hyq, log, fps=25.0, speed=2.0)
    np.testing.assert_allclose(fast.time, np.asarray(log.time)[::20], atol=1e-12)


def test_bad_inputs_raise(hyq, pd_log, tmp_path):
    log, _ = pd_log
    with pytest.raises(ValueError, match="one trial"):
        render.frames_from_log(hyq, log._replace(time=np.stack([log.time, log.time])))
    with pytest.raises(ValueError, match="positive"):
        render.frames_from_log(hyq, log, fps=0.0)
    with pytest.raises(ValueError, match=r"\(S, 7\)"):
        render.qpos_from_feet(hyq, np.zeros((3, 6)), np.zeros((3, 4, 3)))
    with pytest.raises(ValueError, match="qpos"):
        render.render_frames(hyq, render.Frames(np.zeros(1), np.zeros((1, 5))))
    images = np.zeros((2, 16, 16, 3), np.uint8)
    with pytest.raises(ValueError, match=".gif or .mp4"):
        render.write_video(tmp_path / "x.avi", images)
    with pytest.raises(ValueError, match="uint8"):
        render.write_video(tmp_path / "x.gif", images.astype(float))
    with pytest.raises(ValueError, match="backend"):
        render.probe_backend("glx")


def test_missing_osmesa_gives_instructions(tmp_path, monkeypatch):
    try:
        ctypes.CDLL(render.OSMESA_SONAME)
        pytest.skip("libOSMesa is installed system-wide here")
    except OSError:
        pass
    works, err = render.probe_backend("osmesa", osmesa_dir=tmp_path)
    assert not works and render.OSMESA_SONAME in err
    monkeypatch.setattr(render, "_SELECTED", {})
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(render, "_loaded_platform", lambda: "")
    with pytest.raises(render.RenderingUnavailable, match="setup_osmesa.sh"):
        render.select_backend(candidates=["osmesa"], osmesa_dir=tmp_path)


@pytest.fixture(scope="module")
def backend():
    try:
        return render.select_backend()
    except render.RenderingUnavailable as err:
        pytest.skip(str(err))


@pytest.fixture(scope="module")
def rendered(hyq, pd_log, backend):
    frames = render.frames_from_log(hyq, pd_log[0], fps=25.0)
    frames = frames._replace(**{k: getattr(frames, k)[::4] for k in frames._fields})  # 3 frames
    plain = render.render_frames(hyq, frames, width=160, height=120, decorations=False,
                                 grid=None, label=False)
    decorated = render.render_frames(hyq, frames, width=160, height=120, grid=None,
                                     label=False)
    return frames, plain, decorated


def test_render_frames_draw_the_robot_and_the_decorations(rendered):
    frames, plain, decorated = rendered
    assert plain.shape == decorated.shape == (3, 120, 160, 3) and plain.dtype == np.uint8
    for image in plain:
        assert image.std() > 10  # not a blank frame
    # The trunk moved sideways under the push, and the camera follows only its x-y: the pixels
    # of the robot change between the first and the last frame.
    assert np.mean(np.any(plain[0] != plain[-1], axis=-1)) > 0.001
    changed = np.any(plain != decorated, axis=-1)  # (3, H, W)
    assert changed.mean() > 0.002  # discs of 5 cm radius and 8 mm trails at 160 x 120
    # Footholds and the CoM path lie below the look-at point: most drawn pixels are in the lower
    # half of the picture.
    rows = np.nonzero(changed)[1]
    assert np.mean(rows > 60) > 0.5


# imageio-ffmpeg starts ffmpeg with fork + exec, which JAX warns about (harmless with exec).
@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")
def test_write_gif_and_mp4(rendered, tmp_path):
    from PIL import Image

    _, _, images = rendered
    gif = render.write_video(tmp_path / "clip.gif", images, fps=10)
    with Image.open(gif) as picture:
        assert picture.n_frames == 3 and picture.size == (160, 120)
    imageio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    mp4 = render.write_video(tmp_path / "clip.mp4", images, fps=10)
    frames = imageio.mimread(mp4)
    assert len(frames) == 3 and frames[0].shape == (120, 160, 3)
    assert np.abs(frames[0].astype(float) - images[0]).mean() < 8  # lossy, but the same picture


def test_render_log_puts_the_trials_terrain_boxes_into_the_scene(pd_log, backend, tmp_path):
    from nmpc_jax import terrain
    from nmpc_jax.model import box_scene
    from nmpc_jax.sim.rollout import make_trial

    log = pd_log[0]
    log = log._replace(**{k: getattr(log, k)[:1] for k in ("time", "qpos_base", "foot_positions",
                                                            "state", "planned_state")})
    scene = box_scene(1)
    pallet = terrain.pallet_boxes(lengths=[1.0], heights=[0.15], gaps=[], start=0.5, width=1.6)
    options = dict(width=160, height=120, grid=None, label=False, decorations=False)
    bare = render.render_log(scene, log, **options)  # the box stays parked below the floor
    images = render.render_log(scene, log, tmp_path / "pallet.gif", trial=make_trial(
        boxes=pallet), **options)
    assert (tmp_path / "pallet.gif").stat().st_size > 0

    def brown(image):  # the box colour of model.add_boxes, (0.6, 0.45, 0.3), lit
        r, g, b = (image[..., k].astype(int) for k in range(3))
        return np.mean((r > g + 15) & (g > b + 15))

    assert brown(bare[0]) < 0.001 and brown(images[0]) > 0.02


def test_render_batch_trial_picks_one_trial_of_a_vmapped_run(hyq, pd_log, backend):
    import jax

    from nmpc_jax.sim.rollout import make_trial

    log = pd_log[0]
    log = jax.tree.map(lambda a: a[:20], log)._replace(tick_time=log.tick_time[:2],
                                                       planned_feet=log.planned_feet[:2],
                                                       planned_flags=log.planned_flags[:2])
    moved = log._replace(qpos_base=log.qpos_base + np.r_[0.3, 0, 0, 0, 0, 0, 0],
                         foot_positions=log.foot_positions + [0.3, 0, 0])
    logs = jax.tree.map(lambda *a: np.stack(a), log, moved)
    trials = jax.tree.map(lambda *a: np.stack(a), make_trial(), make_trial(friction=0.8))
    options = dict(width=96, height=64, label=False, fps=25.0)
    picked = render.render_batch_trial(hyq, logs, trials, index=1, **options)
    # The software rasteriser is not bit-reproducible at a few edge pixels between two renders
    # of the same scene (seen: 6 of 36,864 values), so compare fractions of differing values.
    same = np.mean(picked != render.render_log(hyq, moved, **options))
    other = np.mean(picked != render.render_log(hyq, log, **options))
    assert same < 1e-3, same
    assert other > 10 * max(same, 1e-3), (same, other)


def test_non_finite_states_are_drawn_at_the_last_finite_pose(hyq, pd_log, backend):
    log = pd_log[0]
    frames = render.frames_from_log(hyq, log, fps=25.0)
    frames = frames._replace(**{k: getattr(frames, k)[:3] for k in frames._fields})
    broken = frames._replace(qpos=frames.qpos.copy(), com=frames.com.copy(),
                             footholds=frames.footholds.copy())
    broken.qpos[2, 0] = np.nan
    broken.com[2] = np.nan
    broken.footholds[2, 0] = np.inf
    options = dict(width=96, height=64, label=False, grid=None)
    images = render.render_frames(hyq, broken, **options)
    held = render.render_frames(hyq, frames._replace(qpos=frames.qpos[[0, 1, 1]],
                                                     com=frames.com[[0, 1, 1]]),
                                decorations=False, **options)
    # The robot stands where it was one frame before; the broken decorations are left out.
    np.testing.assert_array_equal(
        render.render_frames(hyq, broken, decorations=False, **options)[2], held[2])
    assert images.shape == (3, 64, 96, 3)
