"""``citrusmap train-detector``: fit a Fisher-LDA fruit-colour model from annotated images."""
from __future__ import annotations

import glob
from pathlib import Path

from ..errors import CitrusmapError
from . import non_negative_number, positive_integer, positive_number

HELP = "train the fruit-colour (Fisher LDA) detector model from images with boxes or masks"
DESCRIPTION = (
    "Fit a Fisher linear discriminant separating fruit from background pixels and write it as a "
    "small JSON model. Annotations are either box files next to each image "
    "(IMAGE minus extension + --boxes-suffix, a JSON list of {label,x0,y0,x1,y1}; the ellipse "
    "inscribed in each box is fruit, everything outside all boxes is background) or masks "
    "(--masks GLOB, matched to --images by sorted order; non-zero = fruit). The threshold is "
    "the minimum Bayes error of the two projected histograms with the given fruit prior."
)


def add_arguments(parser) -> None:
    parser.add_argument("--images", required=True, help="glob of training images (quote it)")
    ann = parser.add_mutually_exclusive_group(required=True)
    ann.add_argument("--boxes-suffix", help="box file suffix replacing the image extension, e.g. .boxes.json")
    ann.add_argument("--masks", help="glob of fruit masks, one per image, same sorted order")
    parser.add_argument("--features", default="quad", help="feature space: rgb, nrgb, ohta, logchroma, quad, quadlog, quadmix")
    parser.add_argument("--prior", default="0.2", help="fruit prior for the threshold, or 'empirical'")
    parser.add_argument("--scale", type=positive_number(), default=1.0,
                        help="resize images by this factor first (as the detector will)")
    parser.add_argument("--shrink", type=positive_number(), default=0.8,
                        help="inscribed-ellipse semi-axis factor for boxes")
    parser.add_argument("--margin", type=non_negative_number(), default=0.15,
                        help="ignored ring around boxes, fraction of box size")
    parser.add_argument("--max-per-class", type=positive_integer, default=200_000,
                        help="pixel samples per class per image")
    parser.add_argument("--verifier", action="store_true",
                        help="also train a detection verifier (needs --boxes-suffix; pipeline/verify.py)")
    parser.add_argument("--radius-px", default=None, metavar="MIN,MAX",
                        help="--verifier: fruit radius range in pixels of the training images (they have no calibration)")
    parser.add_argument("--box-scale", type=float, default=1.0,
                        help="--verifier: grow candidate boxes by this factor before matching (loose hand-drawn boxes)")
    parser.add_argument("-o", "--output", required=True, help="model JSON to write")


def _expand(pattern: str, what: str) -> list[Path]:
    paths = sorted(Path(p) for p in glob.glob(pattern, recursive=True))
    if not paths:
        raise CitrusmapError(f"{what} '{pattern}' matches no files")
    return paths


def _box_path(image: Path, boxes_suffix: str) -> Path:
    """The box file of an image: its name without the extension, plus ``boxes_suffix``."""
    return image.with_suffix("").with_name(image.stem + boxes_suffix)


def read_images(images) -> list:
    """The images decoded (BGR uint8), in order; an unreadable one is a CitrusmapError naming it."""
    import cv2

    out = []
    for path in (Path(p) for p in images):
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise CitrusmapError(f"{path}: not a readable image")
        out.append(img)
    return out


def train_from_files(images, boxes_suffix=None, masks=None, feature_space="quad", prior_fruit=0.2,
                     scale=1.0, shrink=0.8, margin=0.15, max_per_class=200_000, decoded=None):
    """Train an :class:`~pipeline.segment.LDAModel` from image files and their annotations.

    Parameters
    ----------
    images : list of image paths.
    boxes_suffix : box-file suffix (replaces the image extension), or
    masks : list of mask paths in the same order as ``images``.
    decoded : the images already decoded (:func:`read_images`), so that a caller training a
        verifier as well decodes them once; None reads them here.
    """
    import cv2

    from ..segment import read_boxes, train_lda, training_pixels

    images = [Path(p) for p in images]
    imgs = read_images(images) if decoded is None else decoded
    anns = []
    for i, (path, img) in enumerate(zip(images, imgs)):
        if boxes_suffix is not None:
            anns.append(read_boxes(_box_path(path, boxes_suffix), image_shape=img.shape[:2]))
        else:
            m = cv2.imread(str(masks[i]), cv2.IMREAD_GRAYSCALE)
            if m is None:
                raise CitrusmapError(f"{masks[i]}: not a readable mask image")
            if m.shape != img.shape[:2]:
                raise CitrusmapError(f"{masks[i]}: mask size {m.shape[::-1]} differs from image {path} {img.shape[1::-1]}")
            anns.append(m)
    if boxes_suffix is not None:
        fruit, background = training_pixels(imgs, boxes=anns, scale=scale, shrink=shrink, margin=margin,
                                            max_per_class=max_per_class)
    else:
        fruit, background = training_pixels(imgs, masks=anns, scale=scale, max_per_class=max_per_class)
    training = {
        "images": [p.stem for p in images],
        "annotation": f"boxes ({boxes_suffix}), inscribed ellipse × {shrink}, margin {margin}"
        if boxes_suffix is not None else "masks",
        "scale": scale, "max_per_class": max_per_class, "seed": 0,
    }
    return train_lda(fruit, background, feature_space, prior_fruit, training)


def run(args) -> int:
    from ..segment import FEATURE_SPACES, describe_model, save_model

    if args.features not in FEATURE_SPACES:
        raise CitrusmapError(f"--features '{args.features}' is not one of {sorted(FEATURE_SPACES)}")
    if args.prior == "empirical":
        prior = None
    else:
        try:
            prior = float(args.prior)
        except ValueError:
            raise CitrusmapError(f"--prior '{args.prior}' is not a number in (0, 1) or 'empirical'") from None
        if not 0 < prior < 1:
            raise CitrusmapError(f"--prior {prior} is not in (0, 1)")
    images = _expand(args.images, "--images")
    masks = None
    if args.masks:
        masks = _expand(args.masks, "--masks")
        if len(masks) != len(images):
            raise CitrusmapError(f"--masks matches {len(masks)} files but --images matches {len(images)}")
    if args.verifier:
        if not args.boxes_suffix:
            raise CitrusmapError("--verifier needs box annotations (--boxes-suffix)")
        if not args.radius_px:
            raise CitrusmapError("--verifier needs --radius-px MIN,MAX (fruit radius in pixels of the training images)")
        try:
            radius = tuple(float(v) for v in args.radius_px.split(","))
        except ValueError:
            radius = ()
        if len(radius) != 2 or not 0 < radius[0] < radius[1]:
            raise CitrusmapError(f"--radius-px '{args.radius_px}' is not MIN,MAX with 0 < MIN < MAX")
        if not args.box_scale > 0:
            raise CitrusmapError(f"--box-scale {args.box_scale} is not positive")
    decoded = read_images(images)  # once, for the colour model and the verifier
    model = train_from_files(images, args.boxes_suffix, masks, args.features, prior, args.scale,
                             args.shrink, args.margin, args.max_per_class, decoded=decoded)
    if args.verifier:
        from ..detect import DetectorConfig

        model = train_verifier_from_files(model, images, args.boxes_suffix,
                                          DetectorConfig(radius_px=radius, scale=args.scale), args.box_scale,
                                          decoded=decoded)
    save_model(model, args.output)
    print(f"wrote {args.output}: {describe_model(model)}")
    return 0


def train_verifier_from_files(model, images, boxes_suffix: str, config, box_scale: float = 1.0,
                              l2: float = 1.0, decoded=None):
    """Train a :class:`~pipeline.verify.Verifier` for ``model`` on box-annotated images and
    attach it to the model (returned).

    Candidates are the detector's detections with ``config`` (its gates replaced by
    :data:`pipeline.verify.CANDIDATE_GATES`); a candidate's bounding box, grown by
    ``box_scale`` about its centre (hand-drawn boxes are loose), is a fruit when it matches an
    annotated box one-to-one with IoU ≥ 0.3. ``decoded``: the images already decoded, as for
    :func:`train_from_files`.
    """
    from dataclasses import replace

    from ..detect import detection_boxes, detection_candidates
    from ..segment import read_boxes
    from ..verify import CANDIDATE_GATES, IOU_MIN, train_verifier

    config = replace(config, **CANDIDATE_GATES, verify=False)
    samples = []
    paths = [Path(p) for p in images]
    for path, img in zip(paths, read_images(paths) if decoded is None else decoded):
        truth = read_boxes(_box_path(path, boxes_suffix), image_shape=img.shape[:2])
        dets, X = detection_candidates(img, None, model, config)
        samples.append((X, detection_boxes(dets, scale=box_scale), truth))
    model.verifier = train_verifier(samples, CANDIDATE_GATES, l2=l2, training={
        "images": [Path(p).stem for p in images], "box_scale": box_scale, "iou_min": IOU_MIN,
        "detector": {k: (list(v) if isinstance(v, tuple) else v) for k, v in
                     (("scale", config.scale), ("radius_px", config.radius_px))}})
    return model
