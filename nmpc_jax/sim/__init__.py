"""HyQ in MJX under the NMPC + WBC: the 1 kHz closed loop (``rollout``) and its metrics."""

from nmpc_jax.sim import metrics
from nmpc_jax.sim.rollout import (
    ControllerParams,
    SimConfig,
    SimLog,
    Trial,
    default_controller,
    make_rollout,
    make_trial,
    summarize,
)

__all__ = [
    "ControllerParams",
    "SimConfig",
    "SimLog",
    "Trial",
    "default_controller",
    "make_rollout",
    "make_trial",
    "metrics",
    "summarize",
]
