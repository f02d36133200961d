#!/usr/bin/env python
"""Per-view covariance honesty: the share of true errors within 3 reported σ, per estimate kind.

For each simulated session given, every view is perceived as ``citrusmap map`` perceives it
(``method='both'`` with right-mask and dense estimates, so each left detection brings its stereo, dense and
statistical estimates where it has them) and scored with the shared helpers of
``scripts/perception_eval.py`` that ``reproduce_thesis.py``'s honesty table uses
(:func:`perception_eval.score_session`: each left detection paired, Hungarian, with the true fruit
whose centre projects within 0.8 of its semi-major axis; :func:`perception_eval.within_3sigma`).
The error is taken in the view's **true** camera frame (``ground_truth_poses.csv``); an estimate
counts when every axis is within 3σ, and in 3-D when its Mahalanobis distance is within
χ²₃(99.73 %).

Why the true frame: per-view estimates are in the camera frame, and the pose error is fusion's to
model (each view's ``pose_sigma``).  Scored through the reported pose instead, a scenario with pose
noise (exp3, exp4: σ 3 mm / 0.1°) charges that error to the estimates: exp4's stereo estimates
came out 33 % within 3σ that way, against 94 % in the true frame.

Usage::

    .venv/bin/python scripts/eval_honesty.py SESSION_DIR [SESSION_DIR ...]
    .venv/bin/python scripts/eval_honesty.py --scenario canopy:1-4 --scenario exp4:1-5

(``--scenario NAME:SEEDS`` simulates the sessions into the evaluation cache, as the other
``eval_*`` scripts do.)  Prints one row per session group (the name before ``-s<seed>``) and
estimate kind, and the pooled figures.
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from perception_eval import score_session, sessions_arg, within_3sigma  # noqa: E402

METHODS = ("stereo", "stereo-mask", "dense", "statistical")


def session_scores(root: Path) -> list:
    """:class:`perception_eval.Scored` estimates of every view of a session, as ``citrusmap map``
    perceives them (``source_method``: 'stereo', 'stereo-mask' (a left outline against the right
    fruit mask), 'dense' or 'statistical')."""
    from pipeline.perceive import map_perception
    from pipeline.segment import model_for_session

    scored, _, _ = score_session(root, map_perception("both"), model_for_session(root))
    return scored


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sessions", nargs="*", type=Path, help="simulated session folders")
    ap.add_argument("--scenario", action="append", type=sessions_arg, default=[], metavar="NAME:SEEDS",
                    help="simulate (or reuse from the evaluation cache) these sessions")
    args = ap.parse_args(argv)
    roots = list(args.sessions) + [r for group in args.scenario for r in group]
    if not roots:
        ap.error("give session folders or --scenario NAME:SEEDS")
    groups: dict[str, list] = defaultdict(list)
    for root in roots:
        if not (root / "ground_truth_poses.csv").exists():
            ap.error(f"{root}: not a simulated session (no ground_truth_poses.csv)")
        groups[root.name.split("-s")[0]] += session_scores(root)
    groups["pooled"] = [s for g in list(groups.values()) for s in g]
    print("| sessions | estimate | n | within 3σ: every axis / 3-D | median error mm |")
    print("|---|---|---:|---:|---:|")
    for name, scored in groups.items():
        for method in METHODS + ("all",):
            part = [s for s in scored if method in ("all", s.source_method)]
            if not part:
                continue
            axis, maha = within_3sigma(part)
            err = np.median([np.linalg.norm(s.err_true_cam) for s in part])
            print(f"| {name} | {method} | {len(part)} | {100 * axis:.1f} % / {100 * maha:.1f} % | {1e3 * err:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
