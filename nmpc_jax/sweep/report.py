"""Sweep summaries: success rate with a Wilson score interval, per-factor breakdowns, plots.

Wilson 95 % interval of k successes in n trials (z = 1.95996):

  centre = (p + z^2 / 2n) / (1 + z^2 / n)
  half   = z sqrt(p (1 - p) / n + z^2 / 4n^2) / (1 + z^2 / n)

with p = k / n; it stays inside [0, 1] and is not degenerate at k = 0 or k = n.
"""

from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """(low, high) of the Wilson score interval; (0, 1) for n = 0."""
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}.")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))


def rate(survived: np.ndarray) -> dict:
    """n, successes, rate and its Wilson 95 % interval of a 0/1 array."""
    n = int(survived.size)
    k = int(np.sum(survived))
    low, high = wilson_interval(k, n)
    return {"n": n, "successes": k, "rate": k / n if n else None, "ci95": [low, high]}


def breakdown(values: np.ndarray, survived: np.ndarray, bins: int = 5,
              bounds: tuple[float, float] | None = None) -> list[dict]:
    """Success rate per value (categorical) or per equal-width bin of a numeric factor over
    ``bounds`` (default: the range of ``values``)."""
    if values.dtype == object:
        return [{"value": str(v), **rate(survived[values == v])} for v in sorted(set(values))]
    lo, hi = (float(np.min(values)), float(np.max(values))) if bounds is None else bounds
    if hi <= lo:
        return [{"low": lo, "high": hi, **rate(survived)}]
    edges = np.linspace(lo, hi, bins + 1)
    index = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, bins - 1)
    return [{"low": float(edges[b]), "high": float(edges[b + 1]),
             **rate(survived[index == b])} for b in range(bins)]


def plot_breakdowns(breakdowns: dict[str, list[dict]], path, title: str) -> None:
    """One panel per factor: success rate per bin with its Wilson interval (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(breakdowns)
    cols = min(3, max(1, len(names)))
    rows = max(1, math.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 3.4 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        entries = [e for e in breakdowns[name] if e["n"] > 0]
        if entries and "value" in entries[0]:
            x = np.arange(len(entries))
            ax.set_xticks(x, [e["value"] for e in entries])
        else:
            x = np.array([(e["low"] + e["high"]) / 2 for e in entries])
        r = np.array([e["rate"] for e in entries])
        lo = np.array([e["ci95"][0] for e in entries])
        hi = np.array([e["ci95"][1] for e in entries])
        ax.errorbar(x, r, yerr=[np.maximum(r - lo, 0.0), np.maximum(hi - r, 0.0)], fmt="o-",
                    capsize=3)
        for xi, e in zip(x, entries):
            ax.annotate(f"n={e['n']}", (xi, 0.02), ha="center", fontsize=7)
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel(name)
        ax.set_ylabel("success rate (95 % Wilson)")
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(names):]:
        ax.set_visible(False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


__all__ = ["Z95", "breakdown", "plot_breakdowns", "rate", "wilson_interval"]
