#!/usr/bin/env python
"""How often can a fused map beat the luckiest single view, when only the poses are wrong?

An idealised model of issue 4's "fused error lower than the best single view's": ``N`` views
see the same fruit (about 1 m ahead) and measure them *perfectly* in their own camera frame;
each view's reported pose is off by a translation (σ ``--sigma-t-mm`` per axis) and a small
rotation (σ ``--sigma-r-deg`` per axis), as in the simulator's exp3/exp4.  A view's error on
the fruit is then its pose error acting on them.  The best any fusion can do with these pose
priors is to recover the relative poses exactly from the fruit and place the whole set by the
priors' mean, so its error is the mean pose error acting on the fruit.  The "best single view"
is chosen with the truth (the lowest error), which no estimator can do.

Prints, per ``N``, the share of trials where the fused error is below the best view's and the
median ratio fused / best.  The real chain's figure with perfect perception is
``scripts/eval_fusion.py --exact-measurements`` (docs/fusion.md).

Usage:  .venv/bin/python scripts/oracle_view_odds.py [--trials 4000] [--views 3,5,8,10,15]
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

# fruit in a view's frame (metres): a small cluster about 1 m ahead, as in exp3/exp4
FRUIT = np.array([[0.0, 0.0, 1.0], [0.1, 0.05, 1.0], [-0.1, -0.05, 1.1]])


def rms_error(t: np.ndarray, w: np.ndarray, points: np.ndarray = FRUIT) -> float:
    """RMS displacement (m) of ``points`` under a small pose error: translation ``t`` (3,) and
    rotation vector ``w`` (3,) radians (first order: δp = t + w × p)."""
    return float(np.sqrt(np.mean(np.sum((t + np.cross(w, points)) ** 2, axis=1))))


def odds(n_views: int, trials: int, sigma_t_m: float, sigma_r_rad: float, rng) -> tuple[float, float]:
    """(share of trials with fused < oracle-best view, median fused / best)."""
    wins, ratios = 0, []
    for _ in range(trials):
        t = rng.normal(0.0, sigma_t_m, (n_views, 3))
        w = rng.normal(0.0, sigma_r_rad, (n_views, 3))
        best = min(rms_error(t[i], w[i]) for i in range(n_views))
        fused = rms_error(t.mean(axis=0), w.mean(axis=0))
        wins += fused < best
        ratios.append(fused / best)
    return wins / trials, float(np.median(ratios))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=4000)
    ap.add_argument("--views", default="3,5,8,10,15")
    ap.add_argument("--sigma-t-mm", type=float, default=3.0)
    ap.add_argument("--sigma-r-deg", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    print(f"pose σ {args.sigma_t_mm} mm / {args.sigma_r_deg}° per axis, perfect measurements, "
          f"{args.trials} trials per row (seed {args.seed})")
    print("| views | fused < oracle-best view | median fused / best |")
    print("|---:|---:|---:|")
    for n in (int(x) for x in args.views.split(",")):
        share, ratio = odds(n, args.trials, 1e-3 * args.sigma_t_mm, np.radians(args.sigma_r_deg), rng)
        print(f"| {n} | {share:.2f} | {ratio:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
