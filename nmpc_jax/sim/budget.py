"""Real-time budget (issue 6, item 7): one robot's computation per control tick, timed on the
data of a simulated trial, against the 40 ms period of the 25 Hz loop (paper VIII-A2: the
NMPC and the reference generator must fit in 40 ms).

Inside a vmapped MJX program the controllers of all trials and the physics run fused, so the
program's time per tick is not one robot's.  ``replay_timing`` replays the ticks of one logged
trial instead: at tick k the logged state estimate, foot sites and detected contacts at t_k
(the log sample of the tick's first WBC update, which is the state the closed loop planned
from) enter

  * the reference generator (section V: gait counter re-synchronisation, footholds with the
    heightmap, x_ref, u_ref), jitted, and
  * ``rti.rti_step`` (prepare + feedback, section VII), jitted,

warm-started from the replay's previous tick (``rti.shift``) as in the closed loop, with the
tick's logged external-force estimate (``SimLog.external_force``, computed from the previous
plan) in the model, so the replayed plans are the logged ones (``max_u0_deviation_N`` checks
it).  Each call is timed
with ``block_until_ready`` after a first, untimed call (compilation).  Like ``sim.mujoco_c``
this is a Python loop that jits its pieces itself.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from nmpc_jax import rti
from nmpc_jax.model import SRBDParameters
from nmpc_jax.reference import generator
from nmpc_jax.sim.rollout import ControllerParams, SimConfig, SimLog, Trial, _make_loop

PERIOD_MS = 40.0  # 25 Hz (Table 1: T_s = 0.04 s)


def _stats(ms) -> dict:
    ms = np.asarray(ms, float)
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)),
            "max": float(ms.max()), "mean": float(ms.mean())}


def add_timing_argument(parser, default: int, whose: str = "") -> None:
    """The scenario scripts' ``--timing-ticks`` option (ticks replayed by ``replay_timing``;
    0: none).  ``whose``: which trial is replayed, e.g. "the first trial"."""
    of = f" of {whose}" if whose else ""
    parser.add_argument("--timing-ticks", type=int, default=default,
                        help=f"ticks{of} replayed for the real-time budget (sim.budget; 0: none)")


def replay_timing(mj_model, config: SimConfig, trial: Trial, controller: ControllerParams,
                  log: SimLog, *, srbd: SRBDParameters | None = None,
                  ticks: int | None = None) -> dict:
    """Time the reference generator and the RTI step of every tick of one trial's ``log``.

    mj_model, config, srbd: those of the rollout that produced ``log``; trial, controller,
    log: one trial's (no batch axis).  ``ticks``: replay only the first ``ticks``.
    Returns milliseconds (median / p95 / max / mean) of the generator, of ``rti_step`` and of
    their sum per tick, the ticks over the 40 ms period, the replayed plan's largest deviation
    from the logged u_0 and the device.
    """
    if config.replan_every != 1:
        raise ValueError("replay_timing replays a loop that re-plans every tick "
                         "(SimConfig.replan_every = 1).")
    if config.wbc_per_tick % config.log_every:
        raise ValueError("log_every must divide wbc_per_tick.")
    per_tick = config.wbc_per_tick // config.log_every
    available = int(np.shape(log.tick_time)[0])
    n = available if ticks is None else min(int(ticks), available)
    if n < 1:
        raise ValueError("the log has no ticks to replay.")
    loop = _make_loop(mj_model, config, srbd)

    def start(tr, c):
        one = loop(tr, c)
        up = np.asarray([0.0, 0.0, 1.0])
        return one.carry0.rti, one.carry0.gait, one.carry0.feet.touchdown - one.foot_radius * up

    def reference(tr, c, gait, x, sites, measured, t, force, locked):
        problem, gait_next = loop(tr, c).reference(gait, x, sites, measured, t, locked)
        if force is not None:  # the closed loop's external-force estimate of this tick
            problem = problem._replace(model=generator.with_external_force(problem.model,
                                                                           force))
        return problem, gait_next

    init = jax.jit(start)
    reference = jax.jit(reference)
    step = jax.jit(lambda problem, state, x: rti.rti_step(problem, state, x, config.rti))
    shift = jax.jit(rti.shift)

    state, gait, locked0 = init(trial, controller)
    t_ref, t_rti, deviation, iterations = [], [], 0.0, []
    for k in range(-1, n):  # k = -1: the compiling call on tick 0's data, not timed
        i = max(k, 0)
        s = i * per_tick
        force = None if getattr(log, "external_force", None) is None else log.external_force[i]
        # The footholds held late in a swing are the last plan's (its stage-0 footholds are
        # those of the swings in progress); tick 0 has none in progress.
        locked = log.planned_feet[i - 1] if i > 0 else locked0
        args = (log.state[s], log.foot_positions[s], log.measured_contacts[s], log.tick_time[i],
                force, locked)
        t0 = time.perf_counter()
        problem, gait_next = jax.block_until_ready(reference(trial, controller, gait, *args))
        t1 = time.perf_counter()
        new_state, result = jax.block_until_ready(step(problem, state, args[0]))
        t2 = time.perf_counter()
        if k < 0:
            continue
        t_ref.append(1e3 * (t1 - t0))
        t_rti.append(1e3 * (t2 - t1))
        iterations.append(int(result.stats.iterations))
        u0 = np.asarray(result.trajectory.us[0])
        if np.all(np.isfinite(u0)):
            deviation = max(deviation, float(np.max(np.abs(u0 - np.asarray(
                log.planned_forces[i])))))
        state, gait = shift(new_state), gait_next
    total = np.asarray(t_ref) + np.asarray(t_rti)
    return {
        "period_ms": PERIOD_MS,
        "ticks_timed": n,
        "reference_generator_ms": _stats(t_ref),
        "rti_step_ms": _stats(t_rti),
        "tick_ms": _stats(total),
        "ticks_over_period": int(np.sum(total > PERIOD_MS)),
        "mean_qp_iterations": float(np.mean(iterations)),
        "max_u0_deviation_N": deviation,
        "device": str(jax.devices()[0]),
        "measured": "one robot: the jitted reference generator and rti_step (prepare + "
                    "feedback) replayed on the trial's logged states, one call per tick, "
                    "compilation excluded",
    }


__all__ = ["PERIOD_MS", "add_timing_argument", "replay_timing"]
