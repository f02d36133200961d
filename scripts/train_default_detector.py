#!/usr/bin/env python
"""Reproduce the shipped ``configs/detector-default.json`` from the Seville photos.

Recipe (measured choices, see docs/detection.md):

* photos DJI_0047 and DJI_0050 only (one of each tree; the other four are held out for
  ``scripts/eval_detection.py``), resized to half scale (INTER_AREA) as the detector runs;
* fruit pixels: the ellipse inscribed in each box, semi-axes × 0.8 (boxes are loose);
  background: everything outside every box grown by 15 % (the ring between is ignored);
  up to 200 000 random pixels per class per photo (seed 0);
* feature space ``quad`` (R, G, B, their squares and products), Fisher LDA, threshold at the
  minimum Bayes error of the two projected histograms with a fruit prior of 0.2;
* a detection verifier (``pipeline/verify.py``): logistic regression on region features of the
  detector's candidates on the same two photos (Seville detector settings, the verifier's loose
  candidate gates), a candidate being a fruit when its box grown by 1.3 matches a hand-drawn box
  (IoU ≥ 0.3); its threshold chosen by leave-one-photo-out between the two.

Equivalent CLI::

    citrusmap train-detector --images '…/orchard-seville/DJI_00{47,50}.jpg' \\
        --boxes-suffix .boxes.json --scale 0.5 --features quad --prior 0.2 \\
        --verifier --radius-px 17,55 --box-scale 1.3 -o configs/detector-default.json
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from eval_detection import BOX_SCALE, seville_config  # noqa: E402
from pipeline.commands.train_detector import read_images, train_from_files, train_verifier_from_files  # noqa: E402
from pipeline.segment import describe_model, save_model  # noqa: E402

SEVILLE = REPO.parent / "shared" / "data" / "orchard-seville"
TRAIN = ["DJI_0047", "DJI_0050"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Train the default detector model from the Seville photos.")
    ap.add_argument("--root", type=Path, default=SEVILLE)
    ap.add_argument("-o", "--output", type=Path, default=REPO / "configs" / "detector-default.json")
    ap.add_argument("--no-verifier", action="store_true", help="the colour model alone")
    args = ap.parse_args(argv)
    images = [args.root / f"{n}.jpg" for n in TRAIN]
    decoded = read_images(images)
    model = train_from_files(images, boxes_suffix=".boxes.json", feature_space="quad", prior_fruit=0.2, scale=0.5,
                             shrink=0.8, margin=0.15, decoded=decoded)
    if not args.no_verifier:
        model = train_verifier_from_files(model, images, ".boxes.json", seville_config(0.5), box_scale=BOX_SCALE,
                                          decoded=decoded)
    model.training["recipe"] = "scripts/train_default_detector.py"
    save_model(model, args.output)
    print(f"wrote {args.output}: {describe_model(model)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
