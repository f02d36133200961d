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
"""
from __future__ import annotations

import argparse
import json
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

SEVILLE = REPO.parent / "shared" / "data" / "orchard-seville"
IMAGES = ["DJI_0047", "DJI_0048", "DJI_0050", "DJI_0051", "DJI_0052", "DJI_0067"]
# fruit radius in full-resolution pixels of these photos (45–100 px across, loose boxes)
SEVILLE_RADIUS_PX = (17.0, 55.0)


def seville_config(scale: float = 0.5, **overrides) -> DetectorConfig:
    """Detector settings for the Seville photos (no calibration: fruit size given in pixels)."""
    return DetectorConfig(radius_px=SEVILLE_RADIUS_PX, scale=scale, **overrides)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of boxes a (N, 4) and b (M, 4), x0 y0 x1 y1."""
    a = np.asarray(a, float).reshape(-1, 4)
    b = np.asarray(b, float).reshape(-1, 4)
    ix = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    iy = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = ix * iy
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-12)


def match_boxes(pred: np.ndarray, truth: np.ndarray, iou_min: float = 0.3) -> tuple[int, int, int]:
    """One-to-one Hungarian matching; returns (true positives, n_pred, n_truth)."""
    if len(pred) == 0 or len(truth) == 0:
        return 0, len(pred), len(truth)
    iou = box_iou(pred, truth)
    rows, cols = linear_sum_assignment(-iou)
    return int(np.count_nonzero(iou[rows, cols] >= iou_min)), len(pred), len(truth)


def prf(tp: int, n_pred: int, n_truth: int) -> tuple[float, float, float]:
    p = tp / n_pred if n_pred else 0.0
    r = tp / n_truth if n_truth else 0.0
    return p, r, (2 * p * r / (p + r) if p + r else 0.0)


def evaluate(model, names=IMAGES, config: DetectorConfig | None = None, iou_min: float = 0.3,
             overlays: Path | None = None, root: Path = SEVILLE, verbose: bool = True):
    """Per-image and overall scores; returns {name: (tp, n_pred, n_truth, seconds)}."""
    config = seville_config() if config is None else config
    out = {}
    for name in names:
        img = cv2.imread(str(root / f"{name}.jpg"))
        truth = read_boxes(root / f"{name}.boxes.json")
        t0 = time.perf_counter()
        dets = detect_fruits(img, None, model, config)
        dt = time.perf_counter() - t0
        pred = detection_boxes(dets)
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
    ap.add_argument("--fit", default="robust", choices=["robust", "thesis"])
    ap.add_argument("--iou", type=float, default=0.3)
    ap.add_argument("--overlays", type=Path, default=None, help="write overlay PNGs here")
    ap.add_argument("--root", type=Path, default=SEVILLE)
    args = ap.parse_args(argv)
    model = load_model(args.model)
    print(f"model: {args.model or 'configs/detector-default.json'} ({model.feature_space}); "
          f"training images: {', '.join(model.training.get('images', [])) or 'unknown'}")
    evaluate(model, args.images.split(","), seville_config(args.scale, fit=args.fit), args.iou,
             args.overlays, args.root)
    return 0


if __name__ == "__main__":
    sys.exit(main())
