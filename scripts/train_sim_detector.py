#!/usr/bin/env python
"""Train ``configs/detector-sim.json``: a detector model for the simulator's images.

The Seville-trained default separates real orange from real foliage; the simulator's shaded
fruit (with white specular highlights) and its leaf colours differ, so simulated sessions use
this model. Recipe: canopy scenario, seeds 101 and 102 (evaluation uses other seeds), the first
4 views of each, left and right images; fruit mask = the simulator's fruit-id buffer
(``render_view``), background = every other pixel; up to 200 000 pixels per class per image;
feature space ``quad``; threshold at the minimum Bayes error with fruit prior 0.5. The model's
region colour bound ``region_max_green_red`` is the largest median G/R of a training fruit region
(≥ 200 visible pixels, from the same id buffers) plus 0.03 (``pipeline.segment.region_green_red_bound``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.segment import (describe_model, region_green_red_bound, save_model, train_lda,  # noqa: E402
                              training_pixels)
from pipeline.sim import build_scenario, render_view  # noqa: E402

SEEDS = (101, 102)
VIEWS = 4


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Train the simulator detector model from id buffers.")
    ap.add_argument("--features", default="quad")
    ap.add_argument("--prior", type=float, default=0.5)
    ap.add_argument("-o", "--output", type=Path, default=REPO / "configs" / "detector-sim.json")
    args = ap.parse_args(argv)
    images, masks, ids_all = [], [], []
    for seed in SEEDS:
        spec = build_scenario("canopy", seed)
        for k, pose in enumerate(spec.true_poses[:VIEWS]):
            view = render_view(spec.scene, spec.rig, pose, seed * 100 + k)
            for img, ids in ((view.left, view.fruit_ids_left), (view.right, view.fruit_ids_right)):
                if img is not None:
                    images.append(img)
                    masks.append((ids >= 0).astype(np.uint8))
                    ids_all.append(ids)
    fruit, background = training_pixels(images, masks=masks)
    model = train_lda(fruit, background, args.features, args.prior, {
        "images": [f"sim canopy seeds {list(SEEDS)}, views 0-{VIEWS - 1}, left+right"],
        "annotation": "simulator fruit-id buffer", "recipe": "scripts/train_sim_detector.py",
        "max_per_class": 200_000, "seed": 0})
    model.region_max_green_red = region_green_red_bound(images, ids_all)
    save_model(model, args.output)
    print(f"wrote {args.output}: {describe_model(model)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
