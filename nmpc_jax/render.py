"""Offscreen rendering of a closed-loop log (``sim.rollout.SimLog``) to images, GIF or MP4.

Needs the ``[sim]`` extra (MuJoCo); MP4 also needs the ``[render]`` extra (imageio,
imageio-ffmpeg), GIF only Pillow (a matplotlib dependency).

Robot pose per frame.  The log holds the trunk pose (``qpos_base``) and the foot centres
(``foot_positions``, world) but no joint angles; each leg's three joints follow from its foot by
the analytic inverse kinematics of ``kinematics.inverse_kinematics``:

    C p_foot = R_b^T (p_foot - p_b) - C p_haa,   q_leg = IK(C p_foot)   ("X" knees)

with (p_b, R_b) the trunk pose and C p_haa the HAA joint in the trunk frame (from the MJCF at the
"stand" keyframe).  This is exact while the knees stay in the "X" branch (every walking log);
after a fall a flipped knee is drawn on the other branch.  A pose sequence recorded from the
MuJoCo C path (``sim.mujoco_c``, ``callback``) can be rendered as it is (``Frames.qpos``).

Decorations, world frame, drawn as extra scene geoms after ``mjv_updateScene``:

* planned footholds of the current RTI tick (``planned_feet``, stage 0 of the plan): discs,
  green under stance feet, orange at the touchdown target of a swinging foot (at a swing stage
  the plan holds the touchdown point, ``reference.stepping``), with a line from the foot;
* CoM path: the actual CoM up to the frame (blue) and the CoM of the plan re-sampled at the WBC
  rate (``planned_state``, red).

GL backends (headless): ``egl`` (GPU drivers, or Mesa's software EGL where libegl-mesa0 is
installed) and ``osmesa`` (Mesa's software rasteriser, ``libOSMesa``; without root:
``scripts/setup_osmesa.sh`` extracts Debian's libosmesa6 under ``.cache/osmesa``, found here
without ``LD_LIBRARY_PATH``).  ``MUJOCO_GL=egl|osmesa`` chooses one; otherwise each is tried in a
subprocess (one process can load only one PyOpenGL platform) and the first that works is used.
When none works, ``RenderingUnavailable`` says what to install.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import os
import pathlib
import subprocess
import sys
import textwrap
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from nmpc_jax import kinematics
from nmpc_jax.model import model_indices, quaternion_to_matrix, standing_data
from nmpc_jax.ocp import DEFAULT_DT
from nmpc_jax.types import NUM_FEET

BACKENDS = ("egl", "osmesa")
OSMESA_SONAME = "libOSMesa.so.8"
REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
# Where scripts/setup_osmesa.sh extracts Debian's libosmesa6 (and any missing dependencies).
DEFAULT_OSMESA_DIR = REPO_ROOT / ".cache" / "osmesa"
OSMESA_LIB_SUBDIR = pathlib.Path("usr") / "lib" / "x86_64-linux-gnu"
# The ``--video`` flag of the sims/ scripts.
VIDEO_HELP = ("also render (the first trial of) the run to this .gif / .mp4 at twice real time "
              "(nmpc_jax.render; needs EGL or OSMesa)")

STANCE_RGBA = (0.1, 0.8, 0.2, 1.0)
SWING_RGBA = (1.0, 0.5, 0.0, 1.0)
COM_RGBA = (0.15, 0.35, 0.95, 1.0)
PLANNED_COM_RGBA = (0.9, 0.1, 0.1, 1.0)
GRID_RGBA = (0.25, 0.25, 0.25, 1.0)
RENDER_EXTENT = 2.0  # [m] scale of the rendered scene (shadow region, clip planes)


class RenderingUnavailable(RuntimeError):
    """No headless OpenGL backend works in this process."""


class Frames(NamedTuple):
    """What one video shows, per frame (leading axis F).

    time:           [s]                                                      (F,)
    qpos:           MuJoCo qpos of the robot                                 (F, nq)
    com:            actual CoM, world (None: not drawn)                      (F, 3)
    planned_com:    CoM of the plan at that instant (None: not drawn)        (F, 3)
    footholds:      planned footholds of the current tick (None: not drawn)  (F, 4, 3)
    swing:          1 where ``footholds`` is a swing foot's touchdown target (F, 4)
    """

    time: np.ndarray
    qpos: np.ndarray
    com: np.ndarray | None = None
    planned_com: np.ndarray | None = None
    footholds: np.ndarray | None = None
    swing: np.ndarray | None = None


class Camera(NamedTuple):
    """A free camera that follows the trunk in x-y (MuJoCo's ``mjvCamera`` conventions).

    distance [m], azimuth and elevation [deg], lookat_height [m] (world z of the look-at point).
    """

    distance: float = 2.6
    azimuth: float = 125.0
    elevation: float = -18.0
    lookat_height: float = 0.35


def qpos_from_feet(mj_model: mujoco.MjModel, qpos_base, foot_positions) -> np.ndarray:
    """Full qpos (S, nq) from the trunk pose (S, 7) (position, quaternion w x y z) and the foot
    centres (S, 4, 3) (world), by the leg IK of the module docstring."""
    qpos_base = np.asarray(qpos_base, float)
    feet = np.asarray(foot_positions, float)
    if qpos_base.ndim != 2 or qpos_base.shape[1] != 7:
        raise ValueError(f"qpos_base must have shape (S, 7), got {qpos_base.shape}.")
    if feet.shape != (qpos_base.shape[0], NUM_FEET, 3):
        raise ValueError(f"foot_positions must have shape ({qpos_base.shape[0]}, 4, 3), got "
                         f"{feet.shape}.")
    indices = model_indices(mj_model)
    stand = standing_data(mj_model)
    trunk_rot = stand.xmat[indices.trunk_body].reshape(3, 3)
    haa = np.stack([stand.xanchor[j] for j in indices.haa_joints])
    haa_in_trunk = (haa - stand.xpos[indices.trunk_body]) @ trunk_rot  # (4, 3)
    quat = qpos_base[:, 3:7] / np.linalg.norm(qpos_base[:, 3:7], axis=1, keepdims=True)
    rot = np.asarray(quaternion_to_matrix(jnp.asarray(quat)))  # (S, 3, 3) trunk -> world
    rel = np.einsum("sji,skj->ski", rot, feet - qpos_base[:, None, 0:3]) - haa_in_trunk
    legs = np.arange(NUM_FEET)
    angles = np.asarray(kinematics.inverse_kinematics(jnp.asarray(rel), legs))  # (S, 4, 3)
    qpos = np.tile(stand.qpos, (qpos_base.shape[0], 1))
    qpos[:, 0:3] = qpos_base[:, 0:3]
    qpos[:, 3:7] = quat
    qpos[:, list(indices.joint_qpos)] = angles.reshape(-1, 3 * NUM_FEET)
    return qpos


def frames_from_log(mj_model: mujoco.MjModel, log, fps: float = 25.0, speed: float = 1.0,
                    tick_dt: float = DEFAULT_DT) -> Frames:
    """Frames of one trial's ``SimLog`` at ``fps`` video frames per second; ``speed`` > 1 plays
    faster than real time.  Each frame takes the last log sample at or before its instant."""
    if fps <= 0 or speed <= 0:
        raise ValueError(f"fps and speed must be positive, got {fps}, {speed}.")
    time = np.asarray(log.time, float)
    if time.ndim != 1:
        raise ValueError(
            f"log.time has shape {time.shape}: pass the log of one trial (for a vmapped batch, "
            f"jax.tree.map(lambda a: a[i], log)).")
    if time.size == 0:
        raise ValueError("the log is empty.")
    sample_dt = time[1] - time[0] if time.size > 1 else tick_dt
    duration = time[-1] - time[0] + sample_dt
    count = max(int(np.floor(duration * fps / speed + 1e-9)), 1)
    instants = time[0] + np.arange(count) * speed / fps
    sample = np.clip(np.searchsorted(time, instants + 1e-9, side="right") - 1, 0, time.size - 1)
    tick_time = np.asarray(log.tick_time, float)
    tick = np.clip(np.searchsorted(tick_time, time[sample] + 1e-9, side="right") - 1, 0,
                   tick_time.size - 1)
    qpos = qpos_from_feet(mj_model, np.asarray(log.qpos_base)[sample],
                          np.asarray(log.foot_positions)[sample])
    return Frames(
        time=time[sample], qpos=qpos, com=np.asarray(log.state)[sample, 0:3],
        planned_com=np.asarray(log.planned_state)[sample, 0:3],
        footholds=np.asarray(log.planned_feet)[tick],
        swing=(np.asarray(log.planned_flags)[tick] < 0.5).astype(float))


# ----------------------------------------------------------------------------- GL backends

def osmesa_library_dir(osmesa_dir=None) -> pathlib.Path:
    """Directory holding a user-space libOSMesa: ``osmesa_dir`` or $NMPC_OSMESA_DIR or
    ``.cache/osmesa`` (the root of an extracted .deb; its usr/lib/x86_64-linux-gnu is used)."""
    root = pathlib.Path(osmesa_dir or os.environ.get("NMPC_OSMESA_DIR") or DEFAULT_OSMESA_DIR)
    return root / OSMESA_LIB_SUBDIR if (root / OSMESA_LIB_SUBDIR).is_dir() else root


def _preload_osmesa(osmesa_dir=None) -> None:
    """Make ``libOSMesa.so.8`` loadable by PyOpenGL: from the system if it has it, else from the
    user-space copy (dependencies of the copy first; RTLD_GLOBAL, so the later dlopen by soname
    finds it already loaded)."""
    try:
        ctypes.CDLL(OSMESA_SONAME, mode=ctypes.RTLD_GLOBAL)
        return
    except OSError:
        pass
    lib_dir = osmesa_library_dir(osmesa_dir)
    path = lib_dir / OSMESA_SONAME
    if not path.is_file():
        raise OSError(f"{OSMESA_SONAME} is neither installed nor in {lib_dir}")
    for dep in ("libglapi.so.0", "libLLVM-15.so.1"):
        if (lib_dir / dep).is_file():
            ctypes.CDLL(str(lib_dir / dep), mode=ctypes.RTLD_GLOBAL)
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)


def _context_class(backend: str, osmesa_dir=None):
    """MuJoCo's GL context class of ``backend`` (imports PyOpenGL with that platform)."""
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        _preload_osmesa(osmesa_dir)
        from mujoco.osmesa import GLContext
    else:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")
    return GLContext


_PROBE = textwrap.dedent("""
    import sys
    sys.path.insert(0, sys.argv[3])
    from nmpc_jax import render
    context = render._context_class(sys.argv[1], sys.argv[2] or None)(8, 8)
    context.make_current()
    context.free()
""")


def probe_backend(backend: str, osmesa_dir=None, timeout: float = 120.0) -> tuple[bool, str]:
    """Whether ``backend`` can create a GL context, tried in a fresh subprocess (so this
    process can still choose another one).  Returns (works, error text)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env["MUJOCO_GL"] = "disable"
    try:
        done = subprocess.run(
            [sys.executable, "-c", _PROBE, backend, str(osmesa_dir or ""), str(REPO_ROOT)],
            env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, f"no GL context within {timeout} s"
    if done.returncode == 0:
        return True, ""
    lines = [line for line in done.stderr.strip().splitlines() if line.strip()]
    return False, lines[-1] if lines else f"exit status {done.returncode}"


_SELECTED: dict = {}


def _loaded_platform() -> str:
    """PyOpenGL's platform if PyOpenGL is already loaded in this process (it cannot change)."""
    if "OpenGL.platform" not in sys.modules:
        return ""
    return os.environ.get("PYOPENGL_PLATFORM", "").lower() or "unknown"


def _help(errors: dict) -> str:
    tried = "\n".join(f"  {name}: {err}" for name, err in errors.items())
    return (
        "No headless OpenGL backend works here:\n" + tried + "\n"
        "On a GPU machine: set MUJOCO_GL=egl (NVIDIA driver with EGL).  On a CPU: install Mesa "
        "(apt-get install libegl-mesa0 or libosmesa6), or without root run "
        "`bash scripts/setup_osmesa.sh` (extracts Debian's libosmesa6 into .cache/osmesa) and "
        "rerun (it is found there; other programs need the variables the script prints).")


def select_backend(candidates=None, osmesa_dir=None) -> str:
    """The GL backend this process renders with (chosen once).

    ``MUJOCO_GL=egl|osmesa`` (or an already imported PyOpenGL platform) fixes it; otherwise the
    ``candidates`` (default ``BACKENDS``) are probed in turn.  Raises ``RenderingUnavailable``
    with set-up instructions when none works.
    """
    if "backend" in _SELECTED:
        return _SELECTED["backend"]
    fixed = _loaded_platform()
    requested = os.environ.get("MUJOCO_GL", "").lower()
    if fixed:
        if fixed not in BACKENDS:
            raise RenderingUnavailable(
                f"PyOpenGL is already loaded with platform {fixed!r}; headless rendering needs "
                f"one of {BACKENDS}: start a new process with MUJOCO_GL=egl or osmesa.")
        _SELECTED["backend"] = fixed
        return fixed
    if requested in BACKENDS:
        _SELECTED["backend"] = requested
        return requested
    errors = {}
    for backend in candidates or BACKENDS:
        works, err = probe_backend(backend, osmesa_dir)
        if works:
            _SELECTED["backend"] = backend
            return backend
        errors[backend] = err
    raise RenderingUnavailable(_help(errors))


@contextlib.contextmanager
def gl_context(width: int, height: int, backend: str | None = None, osmesa_dir=None):
    """A current headless GL context (``select_backend`` unless ``backend`` is given)."""
    backend = backend or select_backend(osmesa_dir=osmesa_dir)
    try:
        context = _context_class(backend, osmesa_dir)(width, height)
        context.make_current()
    except Exception as err:  # the GL stacks raise ImportError, OSError, RuntimeError, GLError
        raise RenderingUnavailable(_help({backend: f"{type(err).__name__}: {err}"})) from err
    try:
        yield context
    finally:
        context.free()


# ----------------------------------------------------------------------------- drawing

def _add_geom(scene: mujoco.MjvScene, kind, size, pos, rgba, mat=None) -> mujoco.MjvGeom | None:
    if scene.ngeom >= scene.maxgeom:
        return None
    geom = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(geom, kind, np.asarray(size, float), np.asarray(pos, float),
                        np.eye(3).ravel() if mat is None else np.asarray(mat, float).ravel(),
                        np.asarray(rgba, np.float32))
    scene.ngeom += 1
    return geom


def _add_segment(scene: mujoco.MjvScene, start, end, radius, rgba) -> None:
    length = np.linalg.norm(np.asarray(end) - np.asarray(start))
    if not np.isfinite(length) or length < 1e-6:
        return
    geom = _add_geom(scene, mujoco.mjtGeom.mjGEOM_CAPSULE, (radius, 0, 0), start, rgba)
    if geom is not None:
        geom.emission = 0.5  # thin lines keep their colour whatever the lighting
        mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, radius,
                             np.asarray(start, float), np.asarray(end, float))


def _add_grid(scene: mujoco.MjvScene, center, spacing: float, half_extent: float) -> None:
    """Floor lines every ``spacing`` m within ``half_extent`` of ``center`` (x, y): the plain
    floor shows no motion otherwise."""
    ticks = np.arange(-half_extent, half_extent + 1e-9, spacing)
    for axis in (0, 1):
        for offset in np.floor(center[axis] / spacing) * spacing + ticks:
            start, end = np.zeros(3), np.zeros(3)
            start[axis] = end[axis] = offset
            start[1 - axis] = center[1 - axis] - half_extent
            end[1 - axis] = center[1 - axis] + half_extent
            start[2] = end[2] = 0.001
            geom = _add_geom(scene, mujoco.mjtGeom.mjGEOM_LINE, (1.5, 0, 0), start, GRID_RGBA)
            if geom is not None:
                mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_LINE, 1.5, start, end)


def decorate(scene: mujoco.MjvScene, frames: Frames, index: int, foot_centres=None,
             trail_radius: float = 0.008, disc_radius: float = 0.05) -> None:
    """Append the decorations of frame ``index`` (module docstring) to ``scene``."""
    for path, rgba in ((frames.com, COM_RGBA), (frames.planned_com, PLANNED_COM_RGBA)):
        if path is None:
            continue
        for a, b in zip(path[:index], path[1:index + 1]):
            _add_segment(scene, a, b, trail_radius, rgba)
    if frames.footholds is None:
        return
    swing = np.zeros(NUM_FEET) if frames.swing is None else frames.swing[index]
    for leg in range(NUM_FEET):
        rgba = SWING_RGBA if swing[leg] > 0.5 else STANCE_RGBA
        target = frames.footholds[index, leg]
        if not np.all(np.isfinite(target)):
            continue
        _add_geom(scene, mujoco.mjtGeom.mjGEOM_CYLINDER, (disc_radius, 0.004, 0),
                  target + np.array([0.0, 0.0, 0.004]), rgba)
        if swing[leg] > 0.5 and foot_centres is not None:
            _add_segment(scene, foot_centres[leg], target, 0.5 * trail_radius, rgba)


def _follow_with_lights(scene: mujoco.MjvScene, position) -> None:
    """Centre the directional lights over the robot: their shadow maps cover a region around
    the light's position (about the model's extent), outside which shadows break up."""
    for light in scene.lights[:scene.nlight]:
        if light.type == mujoco.mjtLightType.mjLIGHT_DIRECTIONAL and not light.headlight:
            light.pos[0:2] = position[0:2]


def render_frames(mj_model: mujoco.MjModel, frames: Frames, *, width: int = 640,
                  height: int = 360, camera: Camera = Camera(), decorations: bool = True,
                  grid: float | None = 0.5, label: bool = True, backend: str | None = None,
                  osmesa_dir=None) -> np.ndarray:
    """RGB images (F, height, width, 3) uint8 of ``frames`` in the scene of ``mj_model`` (use
    the trial's plant, e.g. ``sim.mujoco_c.plant_model``, so terrain boxes are where they were).
    ``grid``: spacing [m] of floor lines around the trunk (None: none); ``label`` writes the
    time in the top-left corner."""
    qpos = np.asarray(frames.qpos, float)
    if qpos.ndim != 2 or qpos.shape[1] != mj_model.nq:
        raise ValueError(f"frames.qpos must have shape (F, {mj_model.nq}), got {qpos.shape}.")
    if width < 16 or height < 16:
        raise ValueError(f"width and height must be at least 16 pixels, got {width}x{height}.")
    # A non-finite state (a diverged trial) is drawn at the last finite pose, labelled so.
    finite = np.all(np.isfinite(qpos), axis=1)
    last = np.maximum.accumulate(np.where(finite, np.arange(len(qpos)), -1))
    qpos = np.where((last >= 0)[:, None], qpos[np.maximum(last, 0)],
                    standing_data(mj_model).qpos)
    m = copy.deepcopy(mj_model)
    m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), width)
    m.vis.global_.offheight = max(int(m.vis.global_.offheight), height)
    # The shadow maps and clip planes scale with the model's extent, which parked terrain boxes
    # (model.box_scene) inflate to ~11 m: blurred, broken shadows.  Use the robot's scale.
    m.stat.extent = RENDER_EXTENT
    data = mujoco.MjData(m)
    indices = model_indices(m)
    trunk = indices.trunk_body
    sites = list(indices.foot_sites)
    images = np.empty((qpos.shape[0], height, width, 3), np.uint8)
    with gl_context(width, height, backend, osmesa_dir):
        scene = mujoco.MjvScene(m, maxgeom=max(2000, 2 * qpos.shape[0] + 400))
        option = mujoco.MjvOption()
        context = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, context)
        viewport = mujoco.MjrRect(0, 0, width, height)
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.distance, cam.azimuth, cam.elevation = camera.distance, camera.azimuth, \
            camera.elevation
        try:
            for i, q in enumerate(qpos):
                data.qpos[:] = q
                mujoco.mj_kinematics(m, data)
                mujoco.mj_camlight(m, data)
                cam.lookat[:] = (data.xpos[trunk, 0], data.xpos[trunk, 1], camera.lookat_height)
                mujoco.mjv_updateScene(m, data, option, None, cam, mujoco.mjtCatBit.mjCAT_ALL,
                                       scene)
                _follow_with_lights(scene, data.xpos[trunk])
                if grid:
                    _add_grid(scene, data.xpos[trunk, 0:2], grid, 4.0)
                if decorations:
                    decorate(scene, frames, i, data.site_xpos[sites])
                mujoco.mjr_render(viewport, scene, context)
                if label:
                    mujoco.mjr_overlay(mujoco.mjtFont.mjFONT_NORMAL,
                                       mujoco.mjtGridPos.mjGRID_TOPLEFT, viewport,
                                       f"t = {float(frames.time[i]):5.2f} s"
                                       + ("" if finite[i] else "  (state not finite)"), "",
                                       context)
                mujoco.mjr_readPixels(images[i], None, viewport, context)
                images[i] = images[i][::-1]
        finally:
            context.free()
    return images


def write_video(path, images, fps: float = 25.0) -> pathlib.Path:
    """Write RGB frames (F, H, W, 3) uint8 to ``path``: ``.gif`` with Pillow, ``.mp4`` with
    imageio + imageio-ffmpeg (``pip install -e ".[render]"``)."""
    path = pathlib.Path(path)
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8 or not len(images):
        raise ValueError(f"images must be a non-empty uint8 array (F, H, W, 3), got "
                         f"{images.dtype} {images.shape}.")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}.")
    suffix = path.suffix.lower()
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        from PIL import Image

        pictures = [Image.fromarray(image) for image in images]
        # One adaptive palette, from frames spread over the video (decorations appear late),
        # keeps the file small and the colours steady.
        sample = images[np.linspace(0, len(images) - 1, min(len(images), 8)).astype(int)]
        palette = Image.fromarray(np.concatenate(list(sample), axis=0)).quantize(
            colors=160, method=Image.Quantize.MEDIANCUT)
        pictures = [p.quantize(palette=palette, dither=Image.Dither.NONE) for p in pictures]
        pictures[0].save(path, save_all=True, append_images=pictures[1:],
                         duration=int(round(1000.0 / fps)), loop=0, optimize=True)
    elif suffix == ".mp4":
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401
        except ImportError as err:
            raise ImportError('MP4 needs imageio and imageio-ffmpeg: pip install -e ".[render]" '
                              '(or write a .gif).') from err
        with imageio.get_writer(path, fps=fps, codec="libx264", quality=7,
                                macro_block_size=8) as writer:
            for image in images:
                writer.append_data(image)
    else:
        raise ValueError(f"the video path must end in .gif or .mp4, got {path.name!r}.")
    return path


def render_log(mj_model: mujoco.MjModel, log, path=None, *, trial=None, fps: float = 25.0,
               speed: float = 1.0, **options) -> np.ndarray:
    """Render one trial's ``SimLog`` (``frames_from_log`` + ``render_frames``) and write it to
    ``path`` (.gif / .mp4) if given.  ``trial``: the log's ``sim.Trial``, whose terrain boxes
    (and friction, mass) are put into the scene (``sim.mujoco_c.plant_model``); without it
    ``mj_model`` is drawn as it is.  ``options`` go to ``render_frames``.  Returns the images."""
    if trial is not None:
        from nmpc_jax.sim.mujoco_c import plant_model

        mj_model = plant_model(mj_model, trial)
    images = render_frames(mj_model, frames_from_log(mj_model, log, fps, speed), **options)
    if path is not None:
        write_video(path, images, fps)
    return images


def render_batch_trial(mj_model: mujoco.MjModel, logs, trials, path=None, *, index: int = 0,
                       **options) -> np.ndarray:
    """``render_log`` of trial ``index`` of a vmapped run: ``logs`` (``SimLog``) and ``trials``
    (``sim.Trial``) with a leading batch axis."""
    pick = lambda tree: jax.tree.map(lambda a: np.asarray(a)[index], tree)  # noqa: E731
    return render_log(mj_model, pick(logs), path, trial=pick(trials), **options)


__all__ = [
    "BACKENDS",
    "Camera",
    "Frames",
    "RenderingUnavailable",
    "decorate",
    "frames_from_log",
    "gl_context",
    "osmesa_library_dir",
    "probe_backend",
    "qpos_from_feet",
    "render_batch_trial",
    "render_frames",
    "render_log",
    "select_backend",
    "write_video",
]
