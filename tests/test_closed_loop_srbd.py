"""Closed loop of RTI on the SRBD plant (implicit midpoint solved to round-off), N = 50, 200 ticks:
trot and crawl track v_x = 0.1 m/s within 2 % over the last 100 ticks with no QP failure (trot
also in float32)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nmpc_jax import ocp as ocp_lib
from nmpc_jax import terrain
from nmpc_jax.closed_loop import simulate_srbd
from nmpc_jax.reference import gait as gait_lib
from nmpc_jax.reference import generator
from nmpc_jax.robot import HYQ_STANDING_HEIGHT, hyq_params
from nmpc_jax.types import Status

N = 50
TICKS = 200
_simulate = jax.jit(simulate_srbd, static_argnames=("horizon", "ticks", "options", "keep_plans",
                                                    "plant_newton_iterations"))


@pytest.mark.parametrize(
    "gait_name,dtype",
    [("trot", jnp.float64), ("crawl", jnp.float64), ("trot", jnp.float32)],
    ids=["trot", "crawl", "trot-float32"],
)
def test_rti_tracks_forward_velocity_on_the_srbd_plant(gait_name, dtype):
    gait = (gait_lib.trot if gait_name == "trot" else gait_lib.walk)(dtype=dtype)
    robot = hyq_params(dtype)
    model = ocp_lib.make_model_data(robot, N)
    weights = ocp_lib.default_weights(N, dtype)
    params = generator.generator_params(gait, dtype=dtype)
    ground = terrain.flat(x_range=(-1.0, 3.0), y_range=(-1.0, 1.0), dtype=dtype)
    height = HYQ_STANDING_HEIGHT - 0.0275
    x0 = jnp.zeros(12, dtype).at[2].set(height)
    feet0 = robot.hip_offsets.at[:, 2].set(0.0)
    command = generator.make_command((0.1, 0.0), 0.0, dtype=dtype)
    log = _simulate(x0, feet0, command, gait_lib.initial_state(0.0, dtype), ground, model,
                    weights, params, horizon=N, ticks=TICKS)
    assert log.states.dtype == dtype
    status = np.asarray(log.status)
    assert np.all(status == Status.SUCCESS), np.bincount(status)
    vx = np.asarray(log.states[TICKS // 2:, 3])
    assert abs(vx.mean() - 0.1) <= 0.002, vx.mean()
    states = np.asarray(log.states)
    assert np.all(np.abs(states[:, 6:8]) < 0.2)  # roll, pitch stay small
    assert np.all(np.abs(states[:, 2] - height) < 0.05)
    # Planned forces obey the friction pyramid and bounds on stance feet.
    forces = np.asarray(log.forces).reshape(TICKS, 4, 3)
    stance = np.asarray(log.contact_flags) > 0.5
    fz = forces[..., 2]
    slack = 1e-6 if dtype == jnp.float64 else 1e-2  # newtons
    assert np.all(fz[stance] >= -slack) and np.all(fz[stance] <= 500.0 + slack)
    assert np.all(np.abs(forces[..., :2])[stance] <= 0.7 * fz[stance][:, None] + slack)
