"""Monte-Carlo robustness sweeps of the MJX closed loop (issue 7; needs the ``[sim]`` extra).

``config`` (distributions over the trial factors, TOML), ``outcomes`` (per-trial scalars and the
tuning objective, traced), ``runner`` (chunked, sharded, resumable execution; CSV + JSON),
``report`` (Wilson intervals, breakdowns, plots), ``compare`` (two runs of one sweep trial by
trial, with their scaling), ``cli`` (``nmpc-sweep`` / ``python -m nmpc_jax.sweep``).
"""

from nmpc_jax.sweep import compare, config, outcomes, report, runner
from nmpc_jax.sweep.config import SweepConfig, config_hash, from_dict, load, sample
from nmpc_jax.sweep.outcomes import OUTCOMES, Objective, objective_value, trial_outcomes
from nmpc_jax.sweep.report import wilson_interval
from nmpc_jax.sweep.runner import read_rows, run_sweep, summarize

__all__ = [
    "OUTCOMES",
    "Objective",
    "SweepConfig",
    "compare",
    "config",
    "config_hash",
    "from_dict",
    "load",
    "objective_value",
    "outcomes",
    "read_rows",
    "report",
    "run_sweep",
    "runner",
    "sample",
    "summarize",
    "trial_outcomes",
    "wilson_interval",
]
