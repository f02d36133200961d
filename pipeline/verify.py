"""A learned check of each detection: is this ellipse a fruit?

The colour model decides pixel by pixel; the blob → fruit step decides by shape.  Neither looks
at a detection as a whole, and on real photos most false detections are things a whole-region
view tells apart: a sunlit yellow leaf (brighter, less saturated than fruit in the shade), a
small orange fragment of a fruit already found, a patch of an orange-ish region that carries on
outside the ellipse.  The verifier is a logistic regression on a handful of such region
features, trained from box-annotated photos on the detector's own candidates: a candidate is a
fruit when it matches a box one-to-one (Hungarian, IoU ≥ 0.3), as the evaluation counts it.

It lets the detector run with looser gates (more candidates, more of the fruit found) and then
keeps the candidates whose fruit probability reaches the verifier's threshold.  The threshold
is chosen by leave-one-image-out on the training images (each image scored by a verifier
trained on the others), as the one that maximises min(precision, recall) pooled over them, so
it is not tuned on the images it was fitted to.

Logistic regression, not a larger classifier: a few hundred labelled candidates per pair of
photos is enough for ~15 weights, not for a forest.  The fit is an L2-penalised log-loss
minimised with ``scipy.optimize.minimize`` (L-BFGS).

The verifier travels inside the detector model file (key ``verifier``), together with the
detector settings it was trained with (``candidate_settings``): its probabilities only mean
something on candidates made that way, so a detector using it runs with those settings.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .errors import CitrusmapError
from .segment import median_green_red, pixel_scores

# region features of one detection (all computed at processing scale)
FEATURES = (
    "quality",          # the detector's own quality (visible fraction × fit residual term)
    "visible_fraction",  # share of the ellipse outline supported by silhouette
    "residual_rel",     # fit residual / semi-minor axis
    "log_size",         # log(semi-major / smallest expected radius)
    "aspect",           # semi-major / semi-minor
    "fill",             # share of the ellipse covered by fruit pixels
    "score_median",     # median LDA projection inside the ellipse, in training-fruit σ (fruit_z)
    "score_p25",        # its 25th percentile
    "green_red",        # median G/R of the fruit pixels inside
    "value",            # median HSV value inside (0–1)
    "saturation",       # median HSV saturation inside (0–1)
    "hue",              # median HSV hue inside (0–1 of OpenCV's 0–180)
    "ring_fill",        # share of fruit pixels in a ring 1.1–1.45 × the ellipse outside it
    "ring_score",       # median LDA projection in that ring (fruit_z)
    "ring_value",       # median HSV value in that ring
)

# a candidate's box matches an annotated box at this IoU (the evaluation's rule)
IOU_MIN = 0.3

# the detector's gates for candidates: looser than its defaults (more of the fruit found, more
# false ones); the verifier then decides.  Compared on the Seville training photos only
# (docs/detection.md).
CANDIDATE_GATES = {"fit": "arcs", "min_quality": 0.0, "region_min_z": None, "arc_min_coverage": 0.2,
                   "arc_min_fill": 0.45, "min_visible": 0.2}


class VerifierError(CitrusmapError):
    """A verifier block in a model file is malformed."""


@dataclass
class Verifier:
    """Logistic regression on detection features.

    Attributes
    ----------
    features : feature names, a subset of :data:`FEATURES` in that order.
    mean, scale : (k,) standardisation of the features.
    weights : (k,) weights of the standardised features; ``bias`` the intercept.
    threshold : a candidate is kept when its fruit probability is ≥ this.
    candidate_settings : :class:`~pipeline.detect.DetectorConfig` fields the candidates were
        made with; a detector applying this verifier uses them.
    training : provenance (images, counts, the threshold's cross-validated scores).
    """

    features: tuple
    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    bias: float
    threshold: float
    candidate_settings: dict = field(default_factory=dict)
    training: dict = field(default_factory=dict)

    def probability(self, X: np.ndarray) -> np.ndarray:
        """(N,) fruit probability of (N, k) feature rows."""
        X = np.asarray(X, float).reshape(-1, len(self.features))
        z = self.bias + ((X - self.mean) / self.scale) @ self.weights
        return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))

    def to_dict(self) -> dict:
        return {"kind": "logistic regression on detection features", "features": list(self.features),
                "mean": self.mean.tolist(), "scale": self.scale.tolist(), "weights": self.weights.tolist(),
                "bias": float(self.bias), "threshold": float(self.threshold),
                "candidate_settings": self.candidate_settings, "training": self.training}

    @classmethod
    def from_dict(cls, d, source: str = "<dict>") -> "Verifier":
        where = f"{source}: key 'verifier'"
        if not isinstance(d, dict):
            raise VerifierError(f"{where} is {type(d).__name__}, expected an object")
        try:
            names = tuple(d["features"])
            arr = {k: np.asarray(d[k], float) for k in ("mean", "scale", "weights")}
            bias, threshold = float(d["bias"]), float(d["threshold"])
        except KeyError as exc:
            raise VerifierError(f"{where}: key '{exc.args[0]}' is missing") from None
        except (TypeError, ValueError) as exc:
            raise VerifierError(f"{where}: bad value ({exc})") from None
        unknown = [n for n in names if n not in FEATURES]
        if unknown:
            raise VerifierError(f"{where}: unknown feature(s) {unknown}, expected names from {list(FEATURES)}")
        for k, v in arr.items():
            if v.shape != (len(names),):
                raise VerifierError(f"{where}: key '{k}' has shape {v.shape}, expected ({len(names)},)")
            if not np.all(np.isfinite(v)):
                raise VerifierError(f"{where}: key '{k}' contains NaN or infinity")
        if np.any(arr["scale"] <= 0):
            raise VerifierError(f"{where}: key 'scale' must be positive")
        if not (np.isfinite(bias) and 0.0 <= threshold <= 1.0):
            raise VerifierError(f"{where}: 'bias' must be finite and 'threshold' in [0, 1] (got {bias}, {threshold})")
        settings = d.get("candidate_settings", {})
        if not isinstance(settings, dict):
            raise VerifierError(f"{where}: key 'candidate_settings' is not an object")
        from dataclasses import fields

        from .detect import DetectorConfig

        known = {f.name for f in fields(DetectorConfig)} - {"verify"}
        bad = sorted(set(settings) - known)
        if bad:
            raise VerifierError(f"{where}: 'candidate_settings' has unknown detector setting(s) {bad}")
        return cls(names, arr["mean"], arr["scale"], arr["weights"], bias, threshold, settings,
                   d.get("training", {}))


# --------------------------------------------------------------------------------------------
# features
# --------------------------------------------------------------------------------------------

def _hsv_medians(bgr_pixels: np.ndarray) -> np.ndarray:
    """(3,) median H, S, V of (N, 3) BGR pixels, each in [0, 1]."""
    hsv = cv2.cvtColor(np.ascontiguousarray(bgr_pixels, np.uint8).reshape(-1, 1, 3), cv2.COLOR_BGR2HSV)
    return np.median(hsv.reshape(-1, 3), axis=0) / (180.0, 255.0, 255.0)


def detection_features(image_bgr: np.ndarray, mask: np.ndarray, detections, px_scale, r_min: float,
                       model) -> np.ndarray:
    """(N, len(FEATURES)) region features of detections.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8 image at processing scale.
    mask : (H, W) uint8 cleaned fruit mask at processing scale (255 = fruit).
    detections : list of :class:`~pipeline.observation.Detection` (reported in input pixels).
    px_scale : (sx, sy) processing pixel → input pixel factors.
    r_min : smallest expected fruit radius, processing pixels.
    model : the :class:`~pipeline.segment.LDAModel` that made the mask.

    A detection lying off the image gets NaN features (the verifier rejects it).
    """
    from .outlines import _ellipse_roi, _processing_ellipse

    out = np.full((len(detections), len(FEATURES)), np.nan)
    for i, det in enumerate(detections):
        centre, axes = _processing_ellipse(det, px_scale)
        roi, disc = _ellipse_roi(mask.shape, centre, axes, det.angle)
        if roi is None:
            continue
        inside = disc > 0
        if not inside.any():
            continue
        fruit = mask[roi] > 0
        px = image_bgr[roi][inside]
        z = model.fruit_z(pixel_scores(px, model))
        own = image_bgr[roi][inside & fruit]
        hue, sat, val = _hsv_medians(px)
        a, b = float(axes[0]), float(max(axes[1], 1e-6))  # processing pixels
        # the ring outside the ellipse: an orange region that carries on past the outline is a
        # patch of something bigger (a cluster's middle, a yellow leaf), not a whole fruit
        roi2, outer = _ellipse_roi(mask.shape, centre, 1.45 * axes, det.angle)
        inner = np.zeros_like(outer)
        cv2.ellipse(inner, (int(round(centre[0] - roi2[1].start)), int(round(centre[1] - roi2[0].start))),
                    (max(1, int(round(1.1 * axes[0]))), max(1, int(round(1.1 * axes[1])))),
                    float(np.degrees(det.angle)), 0, 360, 255, -1)
        ring = (outer > 0) & (inner == 0)
        if np.count_nonzero(ring) >= 5:
            ring_px = image_bgr[roi2][ring]
            ring_fill = float(np.mean(mask[roi2][ring] > 0))
            ring_score = float(np.median(model.fruit_z(pixel_scores(ring_px, model))))
            ring_value = float(_hsv_medians(ring_px)[2])
        else:  # the ellipse fills its neighbourhood up to the image border
            ring_fill, ring_score, ring_value = 0.0, -5.0, float(val)
        out[i] = (det.quality, det.visible_fraction, det.fit_residual / max(float(det.semi_axes[1]), 1e-6),
                  np.log(a / max(r_min, 1e-6)), a / b, float(np.mean(fruit[inside])),
                  float(np.median(z)), float(np.percentile(z, 25)),
                  median_green_red(own) if len(own) else 1.0, val, sat, hue,
                  ring_fill, ring_score, ring_value)
    return np.clip(np.nan_to_num(out, nan=np.nan, posinf=50.0, neginf=-50.0), -50.0, 50.0)


# --------------------------------------------------------------------------------------------
# boxes: matching candidates to annotations
# --------------------------------------------------------------------------------------------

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


def matched_boxes(pred: np.ndarray, truth: np.ndarray, iou_min: float = IOU_MIN) -> np.ndarray:
    """(N,) bool: predicted box i is matched one-to-one (Hungarian on IoU) to an annotated box
    with IoU ≥ ``iou_min``."""
    from scipy.optimize import linear_sum_assignment

    hit = np.zeros(len(pred), bool)
    if len(pred) and len(truth):
        iou = box_iou(pred, truth)
        rows, cols = linear_sum_assignment(-iou)
        hit[rows[iou[rows, cols] >= iou_min]] = True
    return hit


# --------------------------------------------------------------------------------------------
# training
# --------------------------------------------------------------------------------------------

def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1.0):
    """L2-penalised logistic regression on standardised features.

    Returns (mean (k,), scale (k,), weights (k,), bias).  The intercept is not penalised.
    """
    from scipy.optimize import minimize

    X, y = np.asarray(X, float), np.asarray(y, float)
    mean, scale = X.mean(axis=0), X.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    Z = (X - mean) / scale

    def loss(theta):
        z = theta[0] + Z @ theta[1:]
        # log(1 + e^z) − y z, written stably
        value = np.sum(np.logaddexp(0.0, z) - y * z) + 0.5 * l2 * theta[1:] @ theta[1:]
        p = 1.0 / (1.0 + np.exp(-z))
        grad = np.concatenate([[np.sum(p - y)], Z.T @ (p - y) + l2 * theta[1:]])
        return value, grad

    res = minimize(loss, np.zeros(Z.shape[1] + 1), jac=True, method="L-BFGS-B")
    return mean, scale, res.x[1:], float(res.x[0])


def _pooled_scores(images, threshold):
    """Pooled (precision, recall) over images of (probabilities, candidate boxes, truth boxes)
    when candidates with probability ≥ threshold are kept (matched again after the cut)."""
    tp = n_pred = n_truth = 0
    for prob, boxes, truth in images:
        keep = prob >= threshold
        tp += int(matched_boxes(boxes[keep], truth).sum())
        n_pred += int(keep.sum())
        n_truth += len(truth)
    return (tp / n_pred if n_pred else 0.0), (tp / n_truth if n_truth else 0.0)


def train_verifier(samples, candidate_settings: dict, l2: float = 1.0,
                   thresholds=np.round(np.arange(0.10, 0.901, 0.025), 3), training: dict | None = None) -> Verifier:
    """Fit a verifier from labelled candidates of several images.

    Parameters
    ----------
    samples : list of (X (N, k) features, boxes (N, 4) candidate boxes as scored, truth (M, 4)
        annotated boxes), one per image; labels come from one-to-one box matching.
    candidate_settings : detector settings the candidates were made with (stored).
    l2 : weight penalty of the standardised features.
    thresholds : thresholds tried.

    The threshold maximises min(precision, recall) pooled over the images, each image scored by
    a verifier fitted on the *other* images (with one image: on itself).
    """
    samples = [(np.asarray(X, float), np.asarray(b, float).reshape(-1, 4), np.asarray(t, float).reshape(-1, 4))
               for X, b, t in samples]
    ok = [np.all(np.isfinite(X), axis=1) for X, _, _ in samples]
    samples = [(X[m], b[m], t) for (X, b, t), m in zip(samples, ok)]
    labels = [matched_boxes(b, t) for _, b, t in samples]
    y_all = np.concatenate(labels)
    if len(y_all) < 10 or y_all.all() or not y_all.any():
        images = ", ".join((training or {}).get("images", [])) or f"{len(samples)} image(s)"
        raise CitrusmapError(f"verifier: need both fruit and non-fruit candidates to train; the detector's "
                             f"candidates on {images} gave {int(y_all.sum())} fruit and {int((~y_all).sum())} "
                             f"other(s) (check the boxes, the fruit radius range and the colour model)")
    held_out = []
    for i, (X, b, t) in enumerate(samples):
        others = [j for j in range(len(samples)) if j != i] or [i]
        fold = Verifier(FEATURES, *fit_logistic(np.vstack([samples[j][0] for j in others]),
                                                np.concatenate([labels[j] for j in others]), l2), threshold=0.5)
        held_out.append((fold.probability(X), b, t))
    table = [(float(th), *_pooled_scores(held_out, th)) for th in thresholds]
    best = max(table, key=lambda r: (min(r[1], r[2]), r[1] + r[2]))
    m, s, w, c = fit_logistic(np.vstack([X for X, _, _ in samples]), y_all, l2)
    info = dict(training or {})
    info.update({"candidates": int(len(y_all)), "fruit_candidates": int(y_all.sum()), "l2": l2,
                 "threshold_rule": "max min(precision, recall), leave-one-image-out, pooled",
                 "cross_validated": {"precision": round(best[1], 4), "recall": round(best[2], 4)}})
    return Verifier(FEATURES, m, s, w, c, best[0], dict(candidate_settings), info)
