#!/usr/bin/env python
"""Score box detections on the Seville orchard photos (development data, ../shared).

For each photo: detect fruit with a detector model, turn each ellipse into its bounding box,
match detections to the hand-drawn boxes one-to-one by IoU (Hungarian assignment,
``scipy.optimize.linear_sum_assignment``), count a match when IoU ≥ 0.3, and print
precision, recall and F1 per image and overall (micro-averaged over all boxes).

The photos are 3968×2976 with fruit ~45–100 px across; they are processed at half scale
(``--scale 0.5``), which is faster and, with fruit then 22–50 px across, as accurate.

Usage::

    .venv/bin/python scripts/eval_detection.py [--model configs/detector-default.json]
        [--images DJI_0048,DJI_0051] [--scale 0.5] [--iou 0.3] [--overlays DIR]

With ``--canopy SEEDS`` it scores the simulator's canopy sessions instead (``evaluate_session``:
fruit at least half visible, both cameras, touching pairs split), pooled over the seeds::

    .venv/bin/python scripts/eval_detection.py --canopy 27-29 [--match iou] [--touching 3d]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.detect import DetectorConfig, detect_fruits, detection_boxes  # noqa: E402
from pipeline.segment import load_model, read_boxes  # noqa: E402
from pipeline.verify import matched_boxes  # noqa: E402

sys.path.insert(0, str(REPO / "scripts"))
from perception_eval import sessions_arg  # noqa: E402

SEVILLE = REPO.parent / "shared" / "data" / "orchard-seville"
IMAGES = ["DJI_0047", "DJI_0048", "DJI_0050", "DJI_0051", "DJI_0052", "DJI_0067"]
# fruit radius in full-resolution pixels of these photos (45–100 px across, loose boxes)
SEVILLE_RADIUS_PX = (17.0, 55.0)


def seville_config(scale: float = 0.5, **overrides) -> DetectorConfig:
    """Detector settings for the Seville photos (no calibration: fruit size given in pixels)."""
    # the default 'arcs' detector.  With the shipped model's verifier (pipeline/verify.py) its
    # gates are the verifier's candidate gates and the verifier decides; without one
    # (verify=False) the quality floor 0.48 applies, the floor that maximises
    # min(precision, recall) on the model's training photos (DJI_0047, DJI_0050).  The splitting
    # settings serve fit='robust' (seeds deeper and further apart than the simulator's defaults).
    settings = dict(radius_px=SEVILLE_RADIUS_PX, scale=scale, peak_merge=1.5, peak_min_frac=0.7, fit="arcs",
                    min_quality=0.48)
    settings.update(overrides)
    return DetectorConfig(**settings)


def match_boxes(pred: np.ndarray, truth: np.ndarray, iou_min: float = 0.3) -> tuple[int, int, int]:
    """One-to-one Hungarian matching; returns (true positives, n_pred, n_truth)."""
    return int(matched_boxes(pred, truth, iou_min).sum()), len(pred), len(truth)


def prf(tp: int, n_pred: int, n_truth: int) -> tuple[float, float, float]:
    p = tp / n_pred if n_pred else 0.0
    r = tp / n_truth if n_truth else 0.0
    return p, r, (2 * p * r / (p + r) if p + r else 0.0)


# The hand-drawn boxes are loose (a margin around each fruit); growing detection boxes by this
# factor was chosen on the two training photos only (0047, 0050: P/R 0.652/0.598 at 1.0,
# 0.705/0.648 at 1.3, 0.710/0.652 at 1.4) and then applied to the held-out photos.
BOX_SCALE = 1.3


def evaluate(model, names=IMAGES, config: DetectorConfig | None = None, iou_min: float = 0.3,
             overlays: Path | None = None, root: Path = SEVILLE, verbose: bool = True,
             box_scale: float = BOX_SCALE):
    """Per-image and overall scores; returns {name: (tp, n_pred, n_truth, seconds)}."""
    config = seville_config() if config is None else config
    out = {}
    for name in names:
        img = cv2.imread(str(root / f"{name}.jpg"))
        truth = read_boxes(root / f"{name}.boxes.json")
        t0 = time.perf_counter()
        dets = detect_fruits(img, None, model, config)
        dt = time.perf_counter() - t0
        pred = detection_boxes(dets, scale=box_scale)
        out[name] = (*match_boxes(pred, truth, iou_min), dt)
        if overlays is not None:
            draw_overlay(img, dets, truth, Path(overlays) / f"{name}.png")
    if verbose:
        print_table(out, model)
    return out


def draw_overlay(img, dets, truth, path: Path, scale: float = 0.5):
    vis = img.copy()
    for x0, y0, x1, y1 in truth:
        cv2.rectangle(vis, (int(x0), int(y0)), (int(x1), int(y1)), (255, 0, 255), 3)
    for d in dets:
        cv2.ellipse(vis, (tuple(float(v) for v in d.raw_centroid), tuple(float(v) for v in 2 * d.semi_axes),
                          float(np.rad2deg(d.angle))), (255, 255, 0), 3)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.resize(vis, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA))


def print_table(results: dict, model=None):
    train = set((model.training or {}).get("images", [])) if model is not None else set()
    print(f"{'image':10s} {'split':5s} {'boxes':>5s} {'dets':>5s} {'TP':>4s} {'prec':>6s} {'recall':>6s} {'F1':>6s} {'s':>6s}")
    totals = {"train": [0, 0, 0], "test": [0, 0, 0]}
    for name, (tp, npred, ntruth, sec) in results.items():
        split = "train" if name in train else "test"
        p, r, f = prf(tp, npred, ntruth)
        print(f"{name:10s} {split:5s} {ntruth:5d} {npred:5d} {tp:4d} {p:6.3f} {r:6.3f} {f:6.3f} {sec:6.2f}")
        for k, v in zip((0, 1, 2), (tp, npred, ntruth)):
            totals[split][k] += v
    for split, (tp, npred, ntruth) in totals.items():
        if ntruth:
            p, r, f = prf(tp, npred, ntruth)
            print(f"{'all ' + split:10s} {'':5s} {ntruth:5d} {npred:5d} {tp:4d} {p:6.3f} {r:6.3f} {f:6.3f}")
    tp, npred, ntruth = (sum(v[k] for v in totals.values()) for k in range(3))
    p, r, f = prf(tp, npred, ntruth)
    print(f"{'overall':10s} {'':5s} {ntruth:5d} {npred:5d} {tp:4d} {p:6.3f} {r:6.3f} {f:6.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=None, help="detector model JSON (default: shipped default)")
    ap.add_argument("--images", default=",".join(IMAGES), help="comma-separated photo names")
    ap.add_argument("--scale", type=float, default=0.5, help="processing scale")
    ap.add_argument("--fit", default="arcs", choices=["arcs", "robust", "thesis"])
    ap.add_argument("--min-quality", type=float, default=None,
                    help="drop detections below this quality ('arcs'; default: seville_config's 0.48)")
    ap.add_argument("--no-verify", action="store_true",
                    help="ignore the model's detection verifier (colour model and detector gates alone)")
    ap.add_argument("--iou", type=float, default=0.3)
    ap.add_argument("--box-scale", type=float, default=BOX_SCALE,
                    help="grow detection boxes by this factor before scoring (boxes are drawn loosely)")
    ap.add_argument("--overlays", type=Path, default=None, help="write overlay PNGs here")
    ap.add_argument("--root", type=Path, default=SEVILLE)
    ap.add_argument("--canopy", default=None, metavar="SEEDS", type=lambda seeds: sessions_arg(f"canopy:{seeds}"),
                    help="score the simulator's canopy sessions instead (seeds '27-29' or '0,1,2'; simulated "
                         "into the evaluation cache), pooled, with the sim model unless --model")
    ap.add_argument("--match", default="centre", choices=["centre", "iou"],
                    help="--canopy: a detection is a fruit's when its centre is within half a radius, or by IoU")
    ap.add_argument("--touching", default="image", choices=["image", "3d"],
                    help="--canopy: touching pairs by their image discs or by their 3D distance")
    ap.add_argument("--no-highlights", action="store_true", help="--canopy: without the highlight pass")
    args = ap.parse_args(argv)
    if args.canopy is not None:
        return score_canopy(args)
    model = load_model(args.model)
    verifier = model.verifier is not None and not args.no_verify
    print(f"model: {args.model or 'configs/detector-default.json'} ({model.feature_space}"
          f"{', with its verifier' if verifier else ''}); "
          f"training images: {', '.join(model.training.get('images', [])) or 'unknown'}")
    over = {"fit": args.fit, "verify": not args.no_verify} | (
        {} if args.min_quality is None else {"min_quality": args.min_quality})
    evaluate(model, args.images.split(","), seville_config(args.scale, **over), args.iou,
             args.overlays, args.root, box_scale=args.box_scale)
    return 0



# --------------------------------------------------------------------------------------------
# simulated sessions (ground truth from the simulator's ground_truth_views.csv)
# --------------------------------------------------------------------------------------------

def ellipse_disc_iou(det, u: float, v: float, r: float) -> float:
    """IoU of a detection's ellipse (raw centre, semi-axes, angle; pixels) with the disc of radius
    ``r`` about (u, v), both drawn on a 4× finer grid around them."""
    a, b = (float(x) for x in det.semi_axes)
    cx, cy = (float(x) for x in det.raw_centroid)
    if not (np.isfinite(cx + cy + a + b) and a > 0 and b > 0 and r > 0):
        return 0.0
    if np.hypot(cx - u, cy - v) >= a + r:
        return 0.0
    x0, y0 = min(cx - a, u - r) - 1, min(cy - a, v - r) - 1
    w, h = max(cx + a, u + r) + 1 - x0, max(cy + a, v + r) + 1 - y0
    s = 4.0
    shape = (int(np.ceil(h * s)) + 1, int(np.ceil(w * s)) + 1)
    e_img, c_img = np.zeros(shape, np.uint8), np.zeros(shape, np.uint8)
    sh = 4  # cv2's fixed-point shift: sub-pixel centres and axes
    q = s * 2 ** sh
    cv2.ellipse(e_img, (round((cx - x0) * q), round((cy - y0) * q)), (round(a * q), round(b * q)),
                float(np.degrees(det.angle)), 0, 360, 1, -1, cv2.LINE_8, sh)
    cv2.circle(c_img, (round((u - x0) * q), round((v - y0) * q)), round(r * q), 1, -1, cv2.LINE_8, sh)
    inter = np.count_nonzero(e_img & c_img)
    union = np.count_nonzero(e_img | c_img)
    return inter / union if union else 0.0


def evaluate_session(session_dir, model, config: DetectorConfig | None = None, min_visible: float = 0.5,
                     cameras=("left", "right"), verbose: bool = True, match: str = "centre",
                     min_iou: float = 0.3, touching: str = "image"):
    """Detection recall/precision on a simulated session and the share of touching fruit split.

    With ``match='centre'`` (the default, strict: what a 3D estimate needs) a detection matches a
    fruit (Hungarian on centre distance) when its raw centre lies within half the fruit's image
    radius (r = √(full_px/π)) of the fruit's projected centre (for two equal discs that is an IoU
    of about 0.52).  With ``match='iou'`` it is the criterion the Seville photos are scored by
    (Hungarian on 1 − IoU, a match when IoU ≥ ``min_iou``), with the fruit's whole image disc
    (hidden parts included) against the detection's ellipse.

    With ``touching='image'`` (the default) two fruit touch when their image discs nearly
    overlap, which includes a fruit seen behind another one further back.  With ``'3d'`` they
    touch in the scene: centres closer than 1.1 × the sum of their equatorial semi-axes
    (``ground_truth.csv``), the simulator's clusters.
    Recall counts fruit at least ``min_visible`` visible; precision counts detections matched
    to any fruit with ≥ 5 % visible as right, detections matched only to fruit between 5 % and
    ``min_visible`` visible are left out, the rest are false. Two fruits (both ≥ ``min_visible``)
    touch when their image discs overlap or nearly (centre distance < 1.1 (r₁ + r₂)); a pair is
    split when both are matched to different detections.

    Returns a dict of counts and rates.
    """
    import csv

    if match not in ("centre", "iou"):
        raise ValueError(f"match {match!r}: must be 'centre' or 'iou'")
    if touching not in ("image", "3d"):
        raise ValueError(f"touching {touching!r}: must be 'image' or '3d'")

    from pipeline.session import load_session

    session_dir = Path(session_dir)
    session = load_session(session_dir)
    rows = list(csv.DictReader(open(session_dir / "ground_truth_views.csv", newline="")))
    scene = {f.id: f for f in session.ground_truth()} if touching == "3d" else {}
    truth: dict = {}
    for r in rows:
        truth.setdefault((r["view"], r["camera"]), []).append(
            (float(r["u"]), float(r["v"]), float(r["visible_fraction"]), np.sqrt(int(r["full_px"]) / np.pi),
             r["fruit"]))
    c = dict(fruit=0, found=0, dets=0, right=0, wrong=0, pairs=0, split=0, seconds=0.0, images=0)
    for view in session.views:
        for cam_name in cameras:
            cam = session.rig.left if cam_name == "left" else session.rig.right
            if cam is None:
                continue
            img = view.load_left() if cam_name == "left" else view.load_right()
            t0 = time.perf_counter()
            dets = detect_fruits(img, cam, model, config, camera_name=cam_name)
            c["seconds"] += time.perf_counter() - t0
            c["images"] += 1
            seen = [t for t in truth.get((view.id, cam_name), []) if t[2] >= 0.05]
            gt = np.array([t[:4] for t in seen]).reshape(-1, 4)
            ids = [t[4] for t in seen]
            det_uv = np.array([d.raw_centroid for d in dets]).reshape(-1, 2)
            matched_gt = {}
            if len(gt) and len(dets) and match == "iou":
                iou = np.array([[ellipse_disc_iou(d, *g[:2], g[3]) for g in gt] for d in dets])
                cost = np.where(iou >= min_iou, 1.0 - iou, 1e6)
                ri, ci = linear_sum_assignment(cost)
                matched_gt = {int(j): int(i) for i, j in zip(ri, ci) if cost[i, j] < 1e6}
            elif len(gt) and len(dets):
                dist = np.hypot(det_uv[:, None, 0] - gt[None, :, 0], det_uv[:, None, 1] - gt[None, :, 1])
                cost = np.where(dist < 0.5 * gt[None, :, 3], dist, 1e6)
                ri, ci = linear_sum_assignment(cost)
                matched_gt = {int(j): int(i) for i, j in zip(ri, ci) if cost[i, j] < 1e6}
            mostly = gt[:, 2] >= min_visible if len(gt) else np.zeros(0, bool)
            c["fruit"] += int(np.count_nonzero(mostly))
            c["found"] += sum(1 for j in matched_gt if mostly[j])
            c["dets"] += len(dets)
            c["right"] += sum(1 for j in matched_gt if mostly[j])
            c["wrong"] += len(dets) - len(matched_gt)
            idx = np.flatnonzero(mostly)
            for a in range(len(idx)):
                for b in range(a + 1, len(idx)):
                    i, j = idx[a], idx[b]
                    if touching == "3d":
                        fi, fj = scene[ids[i]], scene[ids[j]]
                        close = (np.linalg.norm(np.subtract(fi.center, fj.center))
                                 < 1.1 * (fi.semi_axes[0] + fj.semi_axes[0]))
                    else:
                        close = np.hypot(*(gt[i, :2] - gt[j, :2])) < 1.1 * (gt[i, 3] + gt[j, 3])
                    if close:
                        c["pairs"] += 1
                        c["split"] += int(i in matched_gt and j in matched_gt)
    c["recall"] = c["found"] / c["fruit"] if c["fruit"] else float("nan")
    c["precision"] = c["right"] / (c["right"] + c["wrong"]) if c["right"] + c["wrong"] else float("nan")
    c["split_rate"] = c["split"] / c["pairs"] if c["pairs"] else float("nan")
    c["ms_per_image"] = 1e3 * c["seconds"] / max(1, c["images"])
    if verbose:
        print(f"{session_dir}: {c['images']} images, fruit ≥ {min_visible:.0%} visible: {c['fruit']}, "
              f"found {c['found']} (recall {c['recall']:.3f}); detections {c['dets']}, "
              f"precision {c['precision']:.3f}; touching pairs {c['pairs']}, split {c['split']} "
              f"({c['split_rate']:.3f}); {c['ms_per_image']:.1f} ms/image")
    return c


def score_canopy(args) -> int:
    """``--canopy``: pooled recall, precision and touching pairs split over simulated sessions."""
    model = load_model(args.model or "sim")
    config = DetectorConfig(highlight_pass=not args.no_highlights)
    total = dict(fruit=0, found=0, right=0, wrong=0, pairs=0, split=0, seconds=0.0, images=0)
    for root in args.canopy:
        c = evaluate_session(root, model, config, match=args.match, touching=args.touching)
        for k in total:
            total[k] += c[k]
    print(f"{', '.join(root.name for root in args.canopy)} ({args.match} rule, touching in the {args.touching}"
          f"{', no highlight pass' if args.no_highlights else ''}): fruit ≥ half visible {total['fruit']}, "
          f"found {total['found']} (recall {total['found'] / max(1, total['fruit']):.3f}); "
          f"precision {total['right'] / max(1, total['right'] + total['wrong']):.3f} "
          f"({total['wrong']} false); touching pairs {total['pairs']}, split {total['split']} "
          f"({total['split'] / max(1, total['pairs']):.3f}); "
          f"{1e3 * total['seconds'] / max(1, total['images']):.1f} ms/image")
    return 0


if __name__ == "__main__":
    sys.exit(main())
