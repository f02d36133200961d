#!/usr/bin/env python
"""Reproduce the thesis's per-view experiments on the simulator and compare with its figures.

Runs the simulator's exp1 (block, 25 distances), exp2 (4 fake fruit, 6 views backing away),
exp3 (one fruit, robot viewpoints) and exp4 (three partly hidden fruit, robot viewpoints) with
the thesis's rig and fixed seeds, estimates every target in every view with each method, and
prints the analogues of Tables 5-3 … 5-10: mean absolute error per axis per target, standard
deviation, mean percentage error in depth (mm, as in the thesis), beside the thesis's published
figures.  Errors are single views against the truth, in the left-camera frame of the *reported*
pose (exp3/exp4 report poses off by 3 mm / 0.1°, as the thesis's robot did).

Also measured: covariance honesty (share of true errors within 3σ) on exp2, exp3, exp4 and canopy
(the seeds scripts/calibrate_noise.py holds out),
stereo-matching correctness, and detection recall/precision on canopy (fruit ≥ half visible).
Draws docs/thesis-error-vs-distance.png (Fig. 5-9 analogue) and
docs/thesis-estimated-vs-actual.png (Figs. 5-26 … 5-31 analogue).

Usage:  .venv/bin/python scripts/reproduce_thesis.py [--quick] [--no-figures]
Sessions are cached in /tmp/citrusmap-perception-eval/<simulator fingerprint>/.
"""
from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))

from perception_eval import (assign_dets, detector_model, invert_transform, match_quality, read_true_poses,  # noqa: E402
                             read_visibility, score_session, session_dir, transform_points, within_3sigma)
from pipeline.perceive import PerceptionConfig  # noqa: E402

THESIS = {  # mean % depth error, (statistical, stereo), from the thesis's chapter 5
    "exp1": ("1.18", "0.57"), "exp2": ("2.43", "1.76"),
    "exp3": ("3.03–4.55", "1.34–1.99"), "exp4": ("3.03–4.55", "1.34–1.99"),
}
SEEDS = {"exp1": [1, 2, 3], "exp2": [1, 2, 3, 4, 5, 6], "exp3": [1, 2, 3], "exp4": [1, 2, 3]}
QUICK_SEEDS = {"exp1": [1], "exp2": [1, 2], "exp3": [1], "exp4": [1]}

# method label → (PerceptionConfig, which observation method to keep)
FRUIT_METHODS = {
    "statistical, thesis (Z = f·P_o/P_i)": (PerceptionConfig(method="statistical", statistical_mode="thesis"), "statistical"),
    "statistical, cone (major axis)": (PerceptionConfig(method="statistical", statistical_mode="cone"), "statistical"),
    "statistical, spheroid (default)": (PerceptionConfig(method="statistical"), "statistical"),
    "stereo, thesis (greedy, centroids)": (PerceptionConfig(method="stereo", matching="greedy", stereo_centre="centroid",
                                                            stereo_disparity="centres"), "stereo"),
    "stereo, cone axes' disparity only": (PerceptionConfig(method="stereo", stereo_disparity="centres"), "stereo"),
    "stereo (default: Hungarian, cone axes, edges)": (PerceptionConfig(method="stereo"), "stereo"),
}
BLOCK_METHODS = {"thesis": "statistical, thesis (Z = f·P_o/P_i)", "pnp": "statistical, PnP of the known rectangle",
                 "stereo": "stereo (corners triangulated)"}


def is_stat(label: str) -> bool:
    return label.startswith("statistical")


# --------------------------------------------------------------------------- collecting errors
def block_errors(seeds) -> list[dict]:
    """exp1: the block's centre (mean of the front-face corners) per view and method."""
    from pipeline.block import block_estimates
    from pipeline.session import load_session
    rows = []
    for seed in seeds:
        root = session_dir("exp1", seed)
        s = load_session(root)
        true_poses = read_true_poses(root)
        gt = {g.id: g.center for g in s.ground_truth()}
        corners = np.array([gt[f"c{i}"] for i in range(4)])
        for v in s.views:
            est = block_estimates(v.load_left(), v.load_right(), s.rig)
            rep = invert_transform(v.world_T_left)
            true_cam = transform_points(invert_transform(true_poses[v.id]), corners).mean(axis=0)
            truth_rep = transform_points(rep, corners).mean(axis=0)
            for key, label in BLOCK_METHODS.items():
                if key in est:
                    rows.append(dict(exp="exp1", seed=seed, view=v.id, target="block", method=label,
                                     err=est[key] - truth_rep, truth=true_cam, cov=None))
    return rows


def fruit_errors(name: str, seeds, model, **overrides) -> list[dict]:
    rows = []
    for seed in seeds:
        root = session_dir(name, seed, **overrides)
        for label, (config, keep) in FRUIT_METHODS.items():
            scored, _, _ = score_session(root, config, model, method_label=label)
            for sc in scored:
                rows.append(dict(exp=name, seed=seed, view=sc.view, target=f"s{seed}:{sc.target}", method=label,
                                 err=sc.err_cam, truth=sc.truth_cam, cov=sc.cov, err_true=sc.err_true_cam,
                                 visible=sc.visible))
    return rows


# --------------------------------------------------------------------------- tables
def stats(rows) -> dict:
    e = np.array([r["err"] for r in rows]) * 1000.0
    z = np.array([r["truth"][2] for r in rows]) * 1000.0
    rel = np.abs(e[:, 2]) / z
    # the estimates the method itself calls confident: σ_Z ≤ 10 % of Z (all, when no covariance)
    conf = np.array([r["cov"] is None or np.sqrt(r["cov"][2, 2]) <= 0.1 * r["truth"][2] for r in rows])
    return dict(n=len(rows), mae=np.abs(e).mean(axis=0), sd=e.std(axis=0), depth_pct=100 * np.mean(rel),
                depth_pct_median=100 * np.median(rel), n_conf=int(conf.sum()),
                depth_pct_conf=100 * np.mean(rel[conf]) if conf.any() else float("nan"))


def print_tables(name: str, rows: list[dict], per_target: bool = True) -> dict:
    methods = list(dict.fromkeys(r["method"] for r in rows))
    summary = {}
    print(f"\n=== {name}: {len({(r['seed'], r['view']) for r in rows})} views, seeds "
          f"{sorted({r['seed'] for r in rows})} ===")
    if per_target:
        targets = list(dict.fromkeys(r["target"] for r in rows if r["seed"] == rows[0]["seed"]))
        print(f"per target (seed {rows[0]['seed']}): mean |error| X Y Z mm, std-dev X Y Z mm, mean % depth error")
        for m in methods:
            print(f"  {m}")
            for t in targets:
                sel = [r for r in rows if r["method"] == m and r["target"] == t]
                if not sel:
                    print(f"    {t:10s}  (not detected)")
                    continue
                s = stats(sel)
                print(f"    {t:10s} n={s['n']:2d}  |e| {s['mae'][0]:6.2f} {s['mae'][1]:6.2f} {s['mae'][2]:7.2f}   "
                      f"sd {s['sd'][0]:6.2f} {s['sd'][1]:6.2f} {s['sd'][2]:7.2f}   depth {s['depth_pct']:5.2f} %")
    print(f"all targets and seeds: {'method':42s} {'n':>4s}  {'|eX|':>6s} {'|eY|':>6s} {'|eZ|':>7s} mm  "
          f"{'depth %':>7s} (median) [σZ≤10%: n, %]  thesis %")
    for m in methods:
        sel = [r for r in rows if r["method"] == m]
        s = stats(sel)
        th = THESIS[name][0 if is_stat(m) else 1]
        print(f"  {m:59s} {s['n']:4d}  {s['mae'][0]:6.2f} {s['mae'][1]:6.2f} {s['mae'][2]:7.2f}     "
              f"{s['depth_pct']:6.2f}  ({s['depth_pct_median']:5.2f})  [{s['n_conf']:4d}, {s['depth_pct_conf']:5.2f}]   {th}")
        summary[m] = s
    return summary


def stereo_variants(model, seeds) -> None:
    """Depth error of the stereo choices (matching, centre, triangulation) on exp2 and exp4."""
    from pipeline.estimate import MatchGates
    print("\n=== stereo variants: mean % depth error (n) ===")
    variants = [("Hungarian + size prior, cone axes, midpoint (default)", PerceptionConfig(method="stereo")),
                ("Hungarian + size prior, cone axes, cv2.triangulatePoints", PerceptionConfig(method="stereo", triangulation="opencv")),
                ("Hungarian + size prior, cone axes, rectified Q", PerceptionConfig(method="stereo", triangulation="rectified")),
                ("Hungarian + size prior, ellipse centroids, midpoint", PerceptionConfig(method="stereo", stereo_centre="centroid")),
                ("Hungarian, no size prior, cone axes", PerceptionConfig(method="stereo", gates=MatchGates(use_size_prior=False))),
                ("greedy (thesis cost), cone axes", PerceptionConfig(method="stereo", matching="greedy")),
                ("greedy (thesis cost), ellipse centroids (thesis)", PerceptionConfig(method="stereo", matching="greedy", stereo_centre="centroid",
                                                                                       stereo_disparity="centres")),
                ("Hungarian + size prior, cone axes, no edge disparity", PerceptionConfig(method="stereo", stereo_disparity="centres"))]
    for label, config in variants:
        cells = []
        for name in ("exp2", "exp4", "canopy"):
            rows = []
            for seed in seeds[name]:
                sc, _, _ = score_session(session_dir(name, seed), config, model, method_label=label)
                rows += sc
            z = np.array([r.truth_cam[2] for r in rows])
            e = np.array([r.err_true_cam[2] for r in rows])
            cells.append(f"{name} {100 * np.mean(np.abs(e) / z):5.2f} % ({len(rows):3d})")
        print(f"  {label:58s} " + "   ".join(cells))


# --------------------------------------------------------------------------- honesty, recall
# seeds not used by scripts/calibrate_noise.py to fit the noise model (its TEST seeds)
HELD_OUT_SEEDS = {"exp2": [5, 6, 7, 8], "exp3": [2, 3], "exp4": [4, 5], "canopy": [3, 4]}


def honesty(model, seeds: dict[str, list[int]], noise=None) -> None:
    """Shares of true errors within 3σ per scenario (``seeds``: scenario → seeds)."""
    from pipeline.estimate import DEFAULT_NOISE
    noise = noise or DEFAULT_NOISE
    print("\n=== covariance honesty: share of true errors within 3σ (every axis |e_i| ≤ 3σ_i / "
          "Mahalanobis d² ≤ 14.16), true camera frame; seeds " + ", ".join(f"{k} {v}" for k, v in seeds.items())
          + " ===")
    pooled = collections.defaultdict(list)
    for name in seeds:
        for label, config in (("statistical, spheroid (default)", PerceptionConfig(method="statistical", noise=noise)),
                              ("statistical, thesis", PerceptionConfig(method="statistical", statistical_mode="thesis",
                                                                       noise=noise)),
                              ("stereo (default)", PerceptionConfig(method="stereo", noise=noise)),
                              # what fusion gets: stereo where matched, statistical for the rest
                              ("best, stereo part", PerceptionConfig(method="best", noise=noise)),
                              ("best, statistical part", PerceptionConfig(method="best", noise=noise))):
            scored, n_match = [], collections.Counter()
            for seed in seeds[name]:
                root = session_dir(name, seed)
                sc, results, session = score_session(root, config, model, method_label=label)
                if label.startswith("best, "):
                    part = label.split(", ")[1].split()[0]
                    sc = [x for x in sc if x.source_method == part]
                scored += sc
                if config.method == "stereo":
                    n_match.update(match_quality(results, session, root))
            pooled[label] += scored
            axis, maha = within_3sigma(scored)
            extra = ""
            if n_match:
                extra = (f"   matches: {n_match['correct']}/{n_match['found']} correct, "
                         f"{n_match['found']}/{n_match['possible']} of the pairs detected in both images")
            print(f"  {name:7s} {label:34s} n={len(scored):4d}  {100 * axis:5.1f} % / {100 * maha:5.1f} %{extra}")
    for label, scored in pooled.items():
        axis, maha = within_3sigma(scored)
        print(f"  {'pooled':7s} {label:34s} n={len(scored):4d}  {100 * axis:5.1f} % / {100 * maha:5.1f} %")


def canopy_detection(model, seeds) -> None:
    from pipeline.detect import detect_fruits
    from pipeline.session import load_session
    print("\n=== canopy detection (left images; fruit at least half visible; centre inside 0.8 semi-major) ===")
    tp = fp = fn = n_det = 0
    for seed in seeds:
        root = session_dir("canopy", seed)
        s = load_session(root)
        truth = {g.id: g.center for g in s.ground_truth()}
        poses = read_true_poses(root)
        vis = read_visibility(root)
        for v in s.views:
            dets = detect_fruits(v.load_left(), s.rig.left, model)
            tc = {k: transform_points(invert_transform(poses[v.id]), c) for k, c in truth.items()}
            in_view = {k: c for k, c in tc.items() if vis.get((v.id, "left", k), 0.0) > 0.0}
            pairing = assign_dets(dets, in_view, s.rig.left)
            half = {k for k in in_view if vis.get((v.id, "left", k), 0.0) >= 0.5}
            found = set(pairing.values())
            tp += len(half & found)
            fn += len(half - found)
            n_det += len(dets)
            fp += len(dets) - len(pairing)
    print(f"  recall {tp}/{tp + fn} = {100 * tp / max(1, tp + fn):.1f} %   precision "
          f"{n_det - fp}/{n_det} = {100 * (n_det - fp) / max(1, n_det):.1f} %  (a detection is correct when it "
          f"lies on any visible fruit)")


# --------------------------------------------------------------------------- figures
def figures(block_rows, fruit_rows, out_dir: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out_dir.mkdir(parents=True, exist_ok=True)
    labels = list(BLOCK_METHODS.values()) + list(FRUIT_METHODS)
    tab10 = plt.get_cmap("tab10").colors

    def colour(m):
        return tab10[labels.index(m) % 10]

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
    for ax, rows, title in ((axes[0], block_rows, "exp1: block"), (axes[1], [r for r in fruit_rows if r["exp"] == "exp2"],
                                                                       "exp2: fake fruit")):
        for m in dict.fromkeys(r["method"] for r in rows):
            sel = [r for r in rows if r["method"] == m]
            z = np.array([r["truth"][2] for r in sel])
            e = np.array([100 * r["err"][2] / r["truth"][2] for r in sel])
            ax.scatter(z, e, s=12, alpha=0.7, label=m, color=colour(m))
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("true depth Z (m)")
        ax.set_ylabel("depth error (% of Z)")
        ax.set_title(f"{title}: depth error vs distance (cf. thesis Fig. 5-9)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "thesis-error-vs-distance.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(3, 3, figsize=(13, 12))
    keep = ["statistical, thesis (Z = f·P_o/P_i)", "statistical, spheroid (default)", "stereo (default: Hungarian, cone axes, edges)"]
    for row, name in enumerate(("exp2", "exp3", "exp4")):
        for k, axis in enumerate("XYZ"):
            ax = axes[row, k]
            lo, hi = np.inf, -np.inf
            for m in keep:
                sel = [r for r in fruit_rows if r["exp"] == name and r["method"] == m]
                if not sel:
                    continue
                t = np.array([r["truth"][k] for r in sel])
                est = t + np.array([r["err"][k] for r in sel])
                ax.scatter(t, est, s=12, alpha=0.7, label=m, color=colour(m))
                lo, hi = min(lo, t.min(), est.min()), max(hi, t.max(), est.max())
            if np.isfinite(lo):
                ax.plot([lo, hi], [lo, hi], "k-", lw=0.6)
            ax.set_xlabel(f"actual {axis} (m, left camera)")
            ax.set_ylabel(f"estimated {axis} (m)")
            ax.set_title(f"{name}: {axis}")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Estimated vs actual fruit position, single views (cf. thesis Figs. 5-26 … 5-31)")
    fig.tight_layout()
    fig.savefig(out_dir / "thesis-estimated-vs-actual.png", dpi=100)
    plt.close(fig)
    print(f"\nfigures: {out_dir / 'thesis-error-vs-distance.png'}, {out_dir / 'thesis-estimated-vs-actual.png'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one or two seeds per experiment")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--figures-dir", default=str(REPO / "docs"))
    args = ap.parse_args(argv)
    seeds = QUICK_SEEDS if args.quick else SEEDS
    t0 = time.time()
    model, source = detector_model()
    print(f"detector model: {source}")
    block_rows = block_errors(seeds["exp1"])
    print_tables("exp1", block_rows, per_target=False)
    print("  per distance (seed %d): depth error mm  " % seeds["exp1"][0] + "  ".join(
        f"{m.split(' (')[0].split(', ')[-1]}" for m in BLOCK_METHODS.values()))
    by_view = collections.defaultdict(dict)
    for r in block_rows:
        if r["seed"] == seeds["exp1"][0]:
            by_view[r["view"]][r["method"]] = r
    for vid, d in sorted(by_view.items()):
        z = next(iter(d.values()))["truth"][2]
        vals = "  ".join(f"{1000 * d[m]['err'][2]:7.2f}" if m in d else "      —" for m in BLOCK_METHODS.values())
        print(f"    {vid} Z={z:.2f} m  {vals}")
    fruit_rows = []
    for name in ("exp2", "exp3", "exp4"):
        rows = fruit_errors(name, seeds[name], model)
        print_tables(name, rows)
        fruit_rows += rows
    print("\n--- the same with identical fruit (size σ = 0, like the thesis's fake fruit; the estimator still "
          "assumes σ 1.5 mm) ---")
    for name in ("exp2", "exp4"):
        print_tables(name, fruit_errors(name, seeds[name], model, size_sigma=0.0), per_target=False)
    stereo_variants(model, {"exp2": seeds["exp2"], "exp4": seeds["exp4"], "canopy": [1] if args.quick else [1, 2]})
    honesty(model, {k: v[:1] for k, v in HELD_OUT_SEEDS.items()} if args.quick else HELD_OUT_SEEDS)
    canopy_detection(model, [1] if args.quick else [1, 2])
    if not args.no_figures:
        figures(block_rows, fruit_rows, Path(args.figures_dir))
    print(f"\n({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
