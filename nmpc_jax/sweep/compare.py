"""Two runs of one sweep compared trial by trial, with their wall times: the check of a run
sharded over several devices (or hosts) against the same sweep on one device.

``compare(base_dir, other_dir)`` reads both runs' rows (every part) and manifests and returns:

- ``trials_compared``: the trials both runs finished (``complete`` says whether each run has all
  of them); ``identical_trials``: those whose every column (inputs and outcomes, as written to
  rows.csv, full precision) is equal in both; ``close_trials``: those whose every numeric column
  agrees to ``rtol`` / ``atol`` (and every categorical one is equal: a different program, e.g. a
  batch split over more devices, may sum in another order); ``differing_trials``: the first 20
  trials that are not identical;
- ``columns``: per column, the number of trials that differ and the largest absolute difference;
  ``survived_disagreements``: trials that survived in one run and fell in the other;
- ``timing``: per run the devices, processes, compile and run seconds (sums over its chunks)
  and trials per second; ``speedup`` (base run seconds / other run seconds, per finished trial),
  ``device_ratio`` (other devices / base devices) and ``scaling_efficiency`` (speed-up / device
  ratio).

Both runs must come from the same sweep config (hash), else ValueError.
"""

from __future__ import annotations

import pathlib

import numpy as np

from nmpc_jax.sweep import runner

MAX_LISTED = 20


def _manifests(out_dir: pathlib.Path) -> list[dict]:
    manifests = runner.read_manifests(out_dir)
    if not manifests:
        raise ValueError(f"{out_dir}: no manifest*.json (not a sweep output directory).")
    return manifests


def _timing(manifests: list[dict], finished: int) -> dict:
    run_s = sum(sum(m["chunk_wall_s"]) for m in manifests)
    return {"devices": len({d for m in manifests for d in m["devices"]}),
            "device_names": sorted({d for m in manifests for d in m["devices"]}),
            "processes": len(manifests),
            "compile_s": sum(sum(m["compile_s"]) for m in manifests),
            "run_s": run_s, "trials": finished,
            "trials_per_s": finished / run_s if run_s > 0 else None}


def _equal(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if a.dtype == object:
        return a == b
    return (a == b) | (np.isnan(a) & np.isnan(b))


def compare(base_dir, other_dir, *, rtol: float = 1e-9, atol: float = 1e-12) -> dict:
    """Trial-by-trial comparison and scaling of two runs of one sweep (module docstring)."""
    if not (rtol >= 0 and atol >= 0):
        raise ValueError(f"rtol and atol must be >= 0, got {rtol}, {atol}.")
    base_dir, other_dir = pathlib.Path(base_dir), pathlib.Path(other_dir)
    manifests = {name: _manifests(d) for name, d in (("base", base_dir), ("other", other_dir))}
    digests = {name: {m["config_hash"] for m in ms} for name, ms in manifests.items()}
    if len(digests["base"] | digests["other"]) != 1:
        raise ValueError(f"{base_dir} and {other_dir} are runs of different sweep configs "
                         f"({sorted(digests['base'])} against {sorted(digests['other'])}).")
    tables = {"base": runner.read_rows(base_dir), "other": runner.read_rows(other_dir)}
    if list(tables["base"]) != list(tables["other"]):
        raise ValueError("the two runs' rows have different columns.")
    trials = manifests["base"][0]["trials"]
    ids = {name: t["trial"].astype(int) for name, t in tables.items()}
    for name, d in (("base", base_dir), ("other", other_dir)):
        if np.unique(ids[name]).size != ids[name].size:
            raise ValueError(f"{d}: duplicated trial rows.")
    common = np.intersect1d(ids["base"], ids["other"])
    rows = {name: np.searchsorted(ids[name], common) for name in tables}
    a = {k: v[rows["base"]] for k, v in tables["base"].items()}
    b = {k: v[rows["other"]] for k, v in tables["other"].items()}
    same = np.ones(common.size, bool)
    close = np.ones(common.size, bool)
    columns = {}
    for k in a:
        eq = _equal(a[k], b[k])
        same &= eq
        entry = {"differing": int(np.sum(~eq))}
        if a[k].dtype == object:
            close &= eq
        else:
            diff = np.abs(a[k] - b[k])
            close &= eq | (diff <= atol + rtol * np.abs(a[k]))
            finite = diff[np.isfinite(diff)]
            entry["max_abs_difference"] = float(finite.max()) if finite.size else 0.0
        columns[k] = entry
    survived = (a["survived"] > 0.5) != (b["survived"] > 0.5)
    timing = {name: _timing(manifests[name], int(ids[name].size)) for name in tables}
    base_rate, other_rate = timing["base"]["trials_per_s"], timing["other"]["trials_per_s"]
    speedup = other_rate / base_rate if base_rate and other_rate else None
    ratio = timing["other"]["devices"] / timing["base"]["devices"]
    return {
        "base": str(base_dir), "other": str(other_dir),
        "config_hash": next(iter(digests["base"])), "trials": trials,
        "complete": {name: bool(ids[name].size == trials) for name in tables},
        "trials_compared": int(common.size),
        "identical_trials": int(np.sum(same)),
        "close_trials": int(np.sum(close)), "rtol": rtol, "atol": atol,
        "differing_trials": [int(t) for t in common[~same][:MAX_LISTED]],
        "survived_disagreements": int(np.sum(survived)),
        "columns": columns,
        "timing": timing,
        "speedup": speedup, "device_ratio": ratio,
        "scaling_efficiency": speedup / ratio if speedup is not None else None,
    }


def print_report(result: dict) -> None:
    t = result["timing"]
    print(f"{result['trials_compared']} trials compared: {result['identical_trials']} identical "
          f"in every column, {result['close_trials']} equal to rtol {result['rtol']:g} / atol "
          f"{result['atol']:g}, {result['survived_disagreements']} with another survival outcome")
    for k, c in result["columns"].items():
        if c["differing"]:
            print(f"  {k}: {c['differing']} trials differ, largest difference "
                  f"{c.get('max_abs_difference')}")
    for name in ("base", "other"):
        r = t[name]
        print(f"{name}: {r['devices']} device(s), {r['processes']} process(es), "
              f"{r['trials']} trials in {r['run_s']:.1f} s (+ {r['compile_s']:.1f} s compile)")
    if result["speedup"] is not None:
        print(f"speed-up {result['speedup']:.2f}x on {result['device_ratio']:g}x the devices: "
              f"scaling efficiency {result['scaling_efficiency']:.2f}")


__all__ = ["compare", "print_report"]
