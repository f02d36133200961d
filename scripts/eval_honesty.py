#!/usr/bin/env python
"""Per-view covariance honesty: the share of true errors within 3 reported σ, per estimate kind.

For each simulated session given, every view is perceived as ``citrusmap map`` perceives it
(``method='both'`` with dense estimates, so each left detection brings its stereo, dense and
statistical estimates where it has them).  Each left detection is paired (Hungarian) with the true
fruit whose image centre lies within half that fruit's image radius of the detection's centre
(``ground_truth_views.csv``: fruit at least 5 % visible).  An estimate counts as honest when its
error, in the view's **true** camera frame (``ground_truth_poses.csv``), has a Mahalanobis
distance under its reported covariance within χ²₃(99.73 %), the 3-σ region in 3-D.

Why the true frame: per-view estimates are in the camera frame, and the pose error is fusion's to
model (each view's ``pose_sigma``).  Scored through the reported pose instead, a scenario with pose
noise (exp3, exp4: σ 3 mm / 0.1°) charges that error to the estimates: exp4's stereo estimates
came out 33 % within 3σ that way, against 94 % in the true frame.

Usage::

    .venv/bin/python scripts/eval_honesty.py SESSION_DIR [SESSION_DIR ...]
    .venv/bin/python scripts/eval_honesty.py --scenario canopy:1-4 --scenario exp4:1-5

(``--scenario NAME:SEEDS`` simulates the sessions into the evaluation cache, as the other
``eval_*`` scripts do.)  Prints one row per session group (the name before ``-s<seed>``) and
method, and the pooled figures.
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

METHODS = ("stereo", "dense", "statistical")


def paired_detections(detections, truth_rows) -> dict[int, str]:
    """Left detection index → true fruit id, one to one, centre within half the fruit's radius.

    ``truth_rows``: ``ground_truth_views.csv`` rows of the view's left image (``u``, ``v`` image
    centre in raw pixels, ``full_px`` the fruit's unoccluded image area).
    """
    from scipy.optimize import linear_sum_assignment

    if not detections or not truth_rows:
        return {}
    G = np.array([(r["u"], r["v"], np.sqrt(r["full_px"] / np.pi)) for r in truth_rows])
    D = np.array([d.raw_centroid for d in detections], float).reshape(-1, 2)
    dist = np.hypot(D[:, None, 0] - G[None, :, 0], D[:, None, 1] - G[None, :, 1])
    cost = np.where(dist < 0.5 * G[None, :, 2], dist, 1e6)
    rows, cols = linear_sum_assignment(cost)
    return {int(i): truth_rows[j]["fruit"] for i, j in zip(rows, cols) if cost[i, j] < 1e6}


def session_records(root: Path) -> list[tuple[str, float, float]]:
    """(method, squared Mahalanobis distance, error metres) of every paired estimate of a session."""
    from pipeline.frames import invert_transform, transform_points
    from pipeline.perceive import PerceptionConfig, perceive_view
    from pipeline.segment import model_for_session
    from pipeline.session import load_session
    from pipeline.sim import read_true_poses, read_view_visibility

    session = load_session(root)
    model = model_for_session(root)
    centres = {g.id: g.center for g in session.ground_truth()}
    true_poses = read_true_poses(root)
    visibility = read_view_visibility(root)
    config = PerceptionConfig(method="both", dense=True)
    out = []
    for view in session.views:
        result = perceive_view(view, session.rig, model, config)
        rows = [r for r in visibility if r["view"] == view.id and r["camera"] == "left"
                and r["visible_fraction"] >= 0.05]
        fruit_of = paired_detections(result.left_detections, rows)
        left_T_world = invert_transform(true_poses[view.id])
        for o in result.observations:
            if o.det_id not in fruit_of:
                continue
            e = o.p_left - transform_points(left_T_world, centres[fruit_of[o.det_id]])
            out.append((o.method, float(e @ np.linalg.solve(o.cov_left, e)), float(np.linalg.norm(e))))
    return out


def _session_arg(text: str) -> list[Path]:
    from perception_eval import session_dir

    name, _, seeds = text.partition(":")
    if not seeds:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME:SEEDS, e.g. canopy:1-4 or exp4:1,3")
    out = []
    for part in seeds.split(","):
        lo, _, hi = part.partition("-")
        try:
            out += [session_dir(name, s) for s in range(int(lo), int(hi or lo) + 1)]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: seeds must be integers or ranges, e.g. 1-4")
    return out


def main(argv=None) -> int:
    from scipy.stats import chi2

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sessions", nargs="*", type=Path, help="simulated session folders")
    ap.add_argument("--scenario", action="append", type=_session_arg, default=[], metavar="NAME:SEEDS",
                    help="simulate (or reuse from the evaluation cache) these sessions")
    args = ap.parse_args(argv)
    roots = list(args.sessions) + [r for group in args.scenario for r in group]
    if not roots:
        ap.error("give session folders or --scenario NAME:SEEDS")
    bound = chi2.ppf(chi2.cdf(9, 1), 3)
    groups: dict[str, list] = defaultdict(list)
    for root in roots:
        if not (root / "ground_truth_poses.csv").exists():
            ap.error(f"{root}: not a simulated session (no ground_truth_poses.csv)")
        groups[root.name.split("-s")[0]] += session_records(root)
    groups["pooled"] = [r for g in list(groups.values()) for r in g]
    print("| sessions | method | n | within 3σ | median error mm |")
    print("|---|---|---:|---:|---:|")
    for name, records in groups.items():
        for method in METHODS + ("all",):
            rec = [r for r in records if method in ("all", r[0])]
            if not rec:
                continue
            d2 = np.array([r[1] for r in rec])
            err = np.array([r[2] for r in rec])
            print(f"| {name} | {method} | {len(rec)} | {100 * np.mean(d2 <= bound):.1f} % | "
                  f"{1e3 * np.median(err):.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
