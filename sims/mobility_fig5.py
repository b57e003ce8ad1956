"""Mobility factor of the HyQ RF leg (paper section IV-A, Fig. 5) under every reading of eq. (8).

Writes ``mobility_fig5.json`` (maximiser and m_f of every reading, and m_f at the paper's
(0, 0, -0.55) m) and ``mobility_fig5.png`` (the two slices of Fig. 5: m_f over x-y at the
maximiser's z, and m_f over z at x = y = 0) for the chosen reading (``MobilityReading()``, see
``nmpc_jax.mobility``) and, for comparison, the text taken literally (``LITERAL_READING``).

    python sims/mobility_fig5.py [--out DIR] [--resolution 0.01]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from nmpc_jax import mobility  # noqa: E402

LEG = mobility.RF
CHOSEN = (mobility.MobilityReading(), mobility.LITERAL_READING)


def evaluate(reading: mobility.MobilityReading, resolution: float) -> dict:
    ranges = mobility.mobility_ranges(LEG, reading)
    best = mobility.maximize_mobility(LEG, reading, ranges, resolution=resolution)
    paper_m_f, _, _, paper_reachable = mobility.mobility_factor(
        jnp.asarray(mobility.PAPER_HIP_TO_FOOT), LEG, ranges, reading
    )
    return {
        "reading": reading._asdict(),
        "ranges": {k: float(v) for k, v in ranges._asdict().items()},
        "maximiser": [round(float(c), 4) for c in best.hip_to_foot],
        "m_f_max": float(best.value),
        "volume_term": float(best.volume),
        "eccentricity_term": float(best.eccentricity),
        "m_f_at_paper_point": float(paper_m_f) if bool(paper_reachable) else None,
        "distance_to_paper_point": float(
            np.linalg.norm(np.asarray(best.hip_to_foot) - np.asarray(mobility.PAPER_HIP_TO_FOOT))
        ),
    }


def plot(results: list[dict], path: str) -> None:
    fig, axes = plt.subplots(len(results), 2, figsize=(11, 4.2 * len(results)), squeeze=False)
    for row, result in zip(axes, results):
        reading = mobility.MobilityReading(**result["reading"])
        ranges = mobility.MobilityRanges(**{k: jnp.asarray(v) for k, v in result["ranges"].items()})
        z_star = result["maximiser"][2]
        xs = np.linspace(-0.5, 0.5, 201)
        grid = np.stack(np.meshgrid(xs, xs, indexing="ij"), -1)
        points = np.concatenate([grid, np.full(grid.shape[:-1] + (1,), z_star)], -1)
        m_f = np.asarray(mobility.mobility_factor(jnp.asarray(points), LEG, ranges, reading)[0])
        m_f = np.where(np.isfinite(m_f), m_f, np.nan)
        image = row[0].pcolormesh(xs, xs, m_f.T, shading="auto")
        fig.colorbar(image, ax=row[0], label="$m_f$")
        row[0].plot(*result["maximiser"][:2], "r.", markersize=10)
        row[0].set(xlabel="x [m]", ylabel="y [m]", title=f"z = {z_star:.3f} m")
        zs = np.linspace(-0.8, -0.1, 351)
        line = np.stack([np.zeros_like(zs), np.zeros_like(zs), zs], -1)
        m_z = np.asarray(mobility.mobility_factor(jnp.asarray(line), LEG, ranges, reading)[0])
        row[1].plot(zs, np.where(np.isfinite(m_z), m_z, np.nan))
        row[1].axvline(mobility.PAPER_HIP_TO_FOOT[2], color="k", linestyle="--",
                       label="paper: -0.55 m")
        row[1].set(xlabel="z [m] (x = y = 0)", ylabel="$m_f$",
                   title=", ".join(f"{v}" for v in result["reading"].values()))
        row[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join("outputs", "mobility"))
    parser.add_argument("--resolution", type=float, default=0.01,
                        help="coarse grid step of the maximiser search [m]")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    readings = [
        mobility.MobilityReading(*combo)
        for combo in itertools.product(
            mobility.VOLUMES, mobility.ECCENTRICITIES, mobility.NORMALIZATIONS, mobility.HIPS,
            mobility.WORKSPACES,
        )
    ]
    results = [evaluate(r, args.resolution) for r in readings]
    for result in results:
        r = result["reading"]
        paper = result["m_f_at_paper_point"]
        print(
            f"{r['volume']:18s} {r['eccentricity']:16s} {r['normalization']:6s} {r['hip']:3s} "
            f"{r['workspace']:12s} p* = {np.round(result['maximiser'], 3)}  "
            f"m_f* = {result['m_f_max']:9.4f}  m_f(paper point) = "
            f"{'unreachable' if paper is None else f'{paper:9.4f}'}"
        )
    chosen = [results[readings.index(r)] for r in CHOSEN]
    with open(os.path.join(args.out, "mobility_fig5.json"), "w") as f:
        json.dump({"leg": "RF", "paper_maximiser": mobility.PAPER_HIP_TO_FOOT,
                   "paper_m_f": mobility.PAPER_MOBILITY_FACTOR, "chosen": chosen,
                   "all": results}, f, indent=1)
    plot(chosen, os.path.join(args.out, "mobility_fig5.png"))


if __name__ == "__main__":
    main()
