"""Fruit blobs to fruit detections: clean-up, splitting of touching fruit, ellipse fits.

Steps (see ``docs/detection.md``): Fisher-LDA segmentation (:mod:`pipeline.segment`) →
morphological opening and closing, holes filled → then, by ``DetectorConfig.fit``:

* ``'arcs'`` (default): each blob outline → circular arcs (:mod:`pipeline.arcs`) → one ellipse
  grown from each arc (Fitzgibbon's direct fit) → the fruit pixels no detection explains searched
  again (the left-over pass) → fruit seeded at the specular highlights no detection explains
  (:mod:`pipeline.highlights`) — these three in :mod:`pipeline.outlines` → region colour tests →
  the model's verifier, when it has one (:mod:`pipeline.verify`);
* ``'robust'`` / ``'thesis'``: connected components kept when their area suits the expected
  fruit size → touching fruits split at the peaks of the distance transform → boundary
  extraction with occluder edges marked (concavities, cuts between split fruit, the image
  border) → Fitzgibbon's direct fit inside RANSAC over the free boundary, or the thesis's
  least-squares conic on all of it.

Every detection carries a quality from its visible-boundary fraction and fit residual.  Geometry
is fitted in *ideal* pixels (boundary points undistorted by the camera first).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from .ellipse import angular_coverage, ellipse_distance, fit_conic_thesis, fit_ellipse_direct, ramanujan_perimeter
from .highlights import HighlightConfig
from .observation import Detection
from .outlines import (BOUNDARY_OFFSET_PX, _detect_arcs, _disc, _ellipse_roi, _processing_ellipse, _to_input,
                       _to_processing)
from .segment import (LDAModel, channel_scores, channels_green_red, finite_median, load_model, median_green_red,
                      pixel_scores, segment)


@dataclass
class DetectorConfig:
    """Detector parameters.

    Attributes
    ----------
    fit : 'arcs' (default: circular arcs of the blob outline extracted one by one, each refined
        by Fitzgibbon's direct fit — :mod:`pipeline.arcs`), 'robust' (distance-transform split,
        then Fitzgibbon + RANSAC per region) or 'thesis' (split, then the thesis's least-squares
        conic on all boundary points).
    split : 'distance' (distance-transform peaks, default) or 'none'.
    radius_px : (min, max) expected fruit radius in pixels of the input image; None derives it
        from the camera's focal length, ``fruit_radius_m`` and ``distance_m``.
    fruit_radius_m : (min, max) fruit semi-axis, metres (thesis fruit: 37.5 / 44.5 mm).
    distance_m : (min, max) camera-to-fruit distance, metres.
    scale : process the image resized by this factor (e.g. 0.5 for 4000-px photos); geometry
        is reported in input-image pixels.
    open_frac, close_frac : radius of the opening / closing disc as a fraction of the minimum
        fruit radius (at processing scale).
    min_area_frac : smallest blob kept, as a fraction of the area of the smallest fruit.
    max_fruits_per_blob : largest blob kept, in areas of the largest fruit.
    peak_min_frac : a distance-transform peak seeds a fruit when its depth is at least this
        fraction of the minimum fruit radius.
    peak_merge : two peaks belong to one fruit when closer than ``peak_merge`` × the larger
        peak depth.
    concavity_frac : boundary inside a convexity defect deeper than this fraction of the blob's
        inscribed radius (plus 1 px) is an occluder edge.
    ransac_iters : RANSAC hypotheses per blob (robust fit).
    inlier_px : boundary points within this distance of an ellipse support it (processing
        pixels).
    min_major_frac : smallest semi-major axis accepted, as a fraction of the minimum radius
        (the semi-minor axis may go down to half the minimum radius: fruit seen edge-on or
        clipped).
    max_aspect : largest semi-major / semi-minor ratio accepted.
    min_visible : smallest visible-boundary fraction accepted.
    min_fill : smallest blob-area / ellipse-area ratio accepted.
    seed : RANSAC random seed (results are deterministic).
    arc_min_coverage : 'arcs': least share of a fruit's outline that must be visible silhouette.
    arc_min_fill : 'arcs': least share of a fruit's disc covered by fruit pixels.
    region_min_z : 'arcs': a detection whose fruit pixels' median discriminant projection is more
        than this many training-fruit σ below the fruit mean is dropped (orange-ish leaves);
        None: no colour test.
    min_quality : 'arcs': drop detections of lower quality (0: keep all; the Seville evaluation
        uses 0.48, chosen on its training photos).
    region_chroma : 'arcs': drop a detection whose fruit pixels' median G/R exceeds the model's
        ``region_max_green_red`` (when the model has one; yellow leaves).
    verify : apply the model's verifier when it has one (:mod:`pipeline.verify`); the detector
        then runs with the verifier's ``candidate_settings`` in place of these fields.
    residual_pass : 'arcs': search the fruit pixels no detection explains once more (fruit
        inside clusters).
    residual_open_frac, residual_min_area_frac : that pass opens the left-over pixels with a disc
        of this fraction of the minimum radius and keeps regions of at least this fraction of the
        smallest fruit's area.
    highlight_pass : 'arcs': seed fruit at the specular highlights no detection explains and drop
        the clump ellipses over them (:mod:`pipeline.highlights`; not when searching ``near`` a
        known fruit, and off for candidates of a verifier trained without it).
    highlights : the pass's settings (:class:`pipeline.highlights.HighlightConfig`; a dict is
        taken as its fields).
    """

    fit: str = "arcs"
    split: str = "distance"
    radius_px: tuple[float, float] | None = None
    fruit_radius_m: tuple[float, float] = (0.0375, 0.0445)
    distance_m: tuple[float, float] = (0.25, 1.6)
    scale: float = 1.0
    open_frac: float = 0.12
    close_frac: float = 0.3
    min_area_frac: float = 0.2
    max_fruits_per_blob: float = 12.0
    peak_min_frac: float = 0.5
    peak_merge: float = 1.0
    concavity_frac: float = 0.12
    ransac_iters: int = 40
    inlier_px: float = 1.2
    min_major_frac: float = 1.0
    max_aspect: float = 1.6
    min_visible: float = 0.3
    min_fill: float = 0.35
    seed: int = 0
    arc_min_coverage: float = 0.3
    arc_min_fill: float = 0.55
    residual_pass: bool = True
    region_min_z: float | None = -2.0
    region_chroma: bool = True
    min_quality: float = 0.0
    residual_open_frac: float = 0.35
    residual_min_area_frac: float = 0.35
    residual_min_coverage: float = 0.25
    residual_min_own: float = 0.45
    residual_min_quality: float = 0.35
    highlight_pass: bool = True
    highlights: HighlightConfig = field(default_factory=HighlightConfig)
    verify: bool = True

    def __post_init__(self):
        if isinstance(self.highlights, dict):  # as read from JSON
            self.highlights = HighlightConfig(**self.highlights)


# --------------------------------------------------------------------------------------------
# the robust fit (fit='robust'); the ellipse geometry is in pipeline.ellipse
# --------------------------------------------------------------------------------------------

def _robust_fit(points: np.ndarray, free: np.ndarray, tol: float, radius_range, iters: int, rng):
    """RANSAC over Fitzgibbon fits of the free boundary points.

    Score = inliers among free points − 2 × boundary points (any kind) lying more than
    2·tol outside the ellipse: the visible part of a fruit lies inside its outline.
    Stops early once a hypothesis explains 85 % of the free points.

    Parameters
    ----------
    points : (M, 2) all boundary points.
    free : (M,) bool, the points that are not occluder edges (hypotheses are drawn from these).

    Returns
    -------
    (centre, axes, angle, inlier mask over ``points``) or None.
    """
    r_lo, r_hi = radius_range
    free_pts = points[free]
    n_free = len(free_pts)

    def score(model):
        centre, axes, angle = model
        if not (r_lo <= axes[1] and axes[0] <= r_hi):
            return -np.inf, None
        d = ellipse_distance(points, centre, axes, angle)
        inl = (np.abs(d) <= tol) & free
        return np.count_nonzero(inl) - 2.0 * np.count_nonzero(d > 2 * tol), inl

    best, best_score, best_inl = None, -np.inf, None
    first = fit_ellipse_direct(free_pts)
    if first is not None:
        best_score, best_inl = score(first)
        best = first
    k = 6
    if n_free >= k:
        for _ in range(iters):
            if best_inl is not None and np.count_nonzero(best_inl) >= 0.85 * n_free:
                break
            model = fit_ellipse_direct(free_pts[rng.choice(n_free, k, replace=False)])
            if model is None:
                continue
            sc, inl = score(model)
            if sc > best_score:
                best, best_score, best_inl = model, sc, inl
    if best is None or best_inl is None or np.count_nonzero(best_inl) < 5:
        return None
    refit = fit_ellipse_direct(points[best_inl])
    if refit is not None:
        sc, inl = score(refit)
        if sc >= best_score:
            best, best_inl = refit, inl
    return best[0], best[1], best[2], best_inl


# --------------------------------------------------------------------------------------------
# blobs
# --------------------------------------------------------------------------------------------


def clean_mask(mask: np.ndarray, r_min: float, config: DetectorConfig) -> np.ndarray:
    """Opening (removes specks and thin bridges), closing (bridges small gaps), hole filling."""
    out = mask
    ro = int(round(config.open_frac * r_min))
    rc = int(round(config.close_frac * r_min))
    if ro >= 1:
        out = cv2.morphologyEx(out, cv2.MORPH_OPEN, _disc(ro))
    if rc >= 1:
        out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, _disc(rc))
    # fill holes (specular highlights, a twig across the fruit): fruit are solid
    contours, _ = cv2.findContours(out, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if contours:
        out = out.copy()
        cv2.drawContours(out, contours, -1, 255, -1)
    return out


def split_blob(blob: np.ndarray, r_min: float, config: DetectorConfig) -> np.ndarray:
    """Label the fruits of one blob.

    Seeds are the peaks of the distance transform deeper than ``peak_min_frac · r_min``,
    merged greedily when closer than ``peak_merge`` × the larger depth; each pixel then goes to
    the seed minimising ``|p − c_i| − depth_i`` (the additively weighted Voronoi split, which
    for touching discs cuts along their common tangent points).

    Parameters
    ----------
    blob : (h, w) uint8, non-zero = blob.

    Returns
    -------
    (h, w) int32 labels, 0 = outside, 1..n = fruit.
    """
    inside = blob > 0
    if config.split == "none":
        return inside.astype(np.int32)
    dt = cv2.distanceTransform(blob, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    min_depth = config.peak_min_frac * r_min
    k = max(3, int(2 * round(0.5 * r_min) + 1))
    is_peak = (dt >= cv2.dilate(dt, np.ones((k, k), np.uint8))) & (dt >= min_depth)
    ys, xs = np.nonzero(is_peak)
    if len(ys) <= 1:
        return inside.astype(np.int32)
    depth = dt[ys, xs]
    order = np.argsort(-depth, kind="stable")
    seeds = []
    for i in order:
        p = np.array([xs[i], ys[i]], float)
        if all(np.hypot(*(p - q)) > config.peak_merge * max(dq, depth[i]) for q, dq in seeds):
            seeds.append((p, depth[i]))
    if len(seeds) <= 1:
        return inside.astype(np.int32)
    py, px = np.nonzero(inside)
    centres = np.array([s[0] for s in seeds])
    depths = np.array([s[1] for s in seeds])
    cost = np.hypot(px[:, None] - centres[:, 0], py[:, None] - centres[:, 1]) - depths
    labels = np.zeros(blob.shape, np.int32)
    labels[py, px] = np.argmin(cost, axis=1) + 1
    return labels


def _boundary(region: np.ndarray, blob: np.ndarray, at_border: np.ndarray, config: DetectorConfig):
    """Boundary points of one fruit region and a mask of which are free (not occluder edges).

    Parameters
    ----------
    region : (h, w) uint8 mask of this fruit.
    blob : (h, w) uint8 mask of the whole blob (other fruits of a split blob included).
    at_border : (h, w) bool, True at pixels on the image border.

    Returns
    -------
    (points (M, 2) float pixel coordinates in the crop, free (M,) bool).
    """
    contours, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2)), np.zeros(0, bool)
    cnt = max(contours, key=len)
    pts = cnt.reshape(-1, 2)
    free = ~at_border[pts[:, 1], pts[:, 0]]
    # cut edges: touching another fruit of the same blob
    others = cv2.dilate(((blob > 0) & (region == 0)).astype(np.uint8), np.ones((3, 3), np.uint8))
    free &= others[pts[:, 1], pts[:, 0]] == 0
    # concavities: an occluder (leaf, branch, another fruit) biting into the outline
    if len(pts) >= 8:
        hull = cv2.convexHull(cnt, returnPoints=False)
        try:
            defects = cv2.convexityDefects(cnt, hull) if hull is not None and len(hull) > 3 else None
        except cv2.error:
            defects = None
        if defects is not None:
            r_in = float(cv2.distanceTransform(region, cv2.DIST_L2, 3).max())
            tol = config.concavity_frac * r_in + 1.0
            for s, e, _, depth in defects.reshape(-1, 4):
                if depth / 256.0 > tol:
                    if s <= e:
                        free[s:e + 1] = False
                    else:
                        free[s:] = False
                        free[:e + 1] = False
    return pts.astype(float), free


def _radius_range(image_shape, camera, config: DetectorConfig) -> tuple[float, float]:
    """Expected fruit radius range in input-image pixels."""
    if config.radius_px is not None:
        return float(config.radius_px[0]), float(config.radius_px[1])
    if camera is None:
        return 5.0, max(10.0, 0.25 * min(image_shape[:2]))
    f = 0.5 * (camera.fx + camera.fy)
    r_lo = f * config.fruit_radius_m[0] / config.distance_m[1]
    r_hi = f * config.fruit_radius_m[1] / config.distance_m[0]
    return float(r_lo), float(r_hi)


# --------------------------------------------------------------------------------------------
# the detector
# --------------------------------------------------------------------------------------------

def detect_fruits(image_bgr, camera=None, model: LDAModel | None = None,
                  config: DetectorConfig | None = None, camera_name: str = "left",
                  return_mask: bool = False, near=None):
    """Detect fruits in one image.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8 BGR image (grey (H, W) accepted; None/empty gives no fruit).
    camera : :class:`pipeline.rig.Camera` of the image, used to undistort boundary points and
        to derive the expected fruit size; None = no distortion (ideal = raw pixels).
    model : segmentation model; None = the shipped default (``configs/detector-default.json``).
    config : :class:`DetectorConfig`; None = defaults.
    camera_name : 'left' or 'right', copied into each detection.
    return_mask : also return the cleaned fruit mask.
    near : optional (u, v, radius) in input-image pixels: only the fruit blobs reaching into that
        disc are searched (a fruit whose place is known, :mod:`pipeline.track`); None = all.

    Returns
    -------
    list of :class:`pipeline.observation.Detection` (geometry in ideal pixels of the input
    image), and, with ``return_mask``, the (H, W) uint8 cleaned mask (255 = fruit).
    """
    config = DetectorConfig() if config is None else config
    model = load_model() if model is None else model
    verifier = model.verifier if config.verify else None
    if verifier is not None:  # its probabilities hold for candidates made as it was trained
        # (a verifier trained before the highlight pass existed saw no highlight-seeded candidates)
        config = replace(config, **({"highlight_pass": False} | verifier.candidate_settings))
    found = _detect(image_bgr, camera, model, config, camera_name, near)
    if found is None:
        img = None if image_bgr is None else np.asarray(image_bgr)
        shape = (0, 0) if img is None or img.ndim < 2 else img.shape[:2]
        return ([], np.zeros(shape, np.uint8)) if return_mask else []
    detections, work, mask, px_scale, r_min, shape = found
    if verifier is not None and detections:
        from .verify import detection_features

        prob = verifier.probability(detection_features(work, mask, detections, px_scale, r_min, model))
        detections = [d for d, p in zip(detections, prob) if p >= verifier.threshold]  # NaN: dropped
    if return_mask:
        full = mask if mask.shape == shape else cv2.resize(mask, shape[::-1], interpolation=cv2.INTER_NEAREST)
        return detections, full
    return detections


def detection_candidates(image_bgr, camera=None, model: LDAModel | None = None,
                         config: DetectorConfig | None = None, camera_name: str = "left"):
    """Detections before any verifier, with their verifier features (for training one).

    Returns (list of :class:`~pipeline.observation.Detection`, (N, k) features of
    :data:`pipeline.verify.FEATURES`).
    """
    from .verify import FEATURES, detection_features

    config = DetectorConfig() if config is None else config
    model = load_model() if model is None else model
    found = _detect(image_bgr, camera, model, config, camera_name)
    if found is None or not found[0]:
        return [], np.zeros((0, len(FEATURES)))
    detections, work, mask, px_scale, r_min, _ = found
    return detections, detection_features(work, mask, detections, px_scale, r_min, model)


def _detect(image_bgr, camera, model: LDAModel, config: DetectorConfig, camera_name: str, near=None):
    """The detector without the verifier: (detections, processing image, cleaned mask at
    processing scale, (sx, sy) processing → input pixel factors, smallest radius in processing
    pixels, input image (H, W)), or None for an unusable image."""
    img = None if image_bgr is None else np.asarray(image_bgr)
    if img is None or img.size == 0 or img.ndim not in (2, 3) or min(img.shape[:2]) < 2:
        return None
    if img.ndim == 2:
        img = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_GRAY2BGR)
    H, W = img.shape[:2]
    r_lo, r_hi = _radius_range(img.shape, camera, config)
    s = float(config.scale)
    work = img if s == 1.0 else cv2.resize(img, (max(2, round(W * s)), max(2, round(H * s))),
                                           interpolation=cv2.INTER_AREA)
    sx, sy = W / work.shape[1], H / work.shape[0]  # processing px → input px
    r_min, r_max = r_lo / sx, r_hi / sx
    mask = clean_mask(segment(work, model), r_min, config)
    near_px = None if near is None else (*_to_processing(near[:2], (sx, sy)), near[2] / sx)
    if near_px is not None:
        mask = _blobs_near(mask, *near_px)
    if config.fit == "arcs":
        detections = _detect_arcs(work, mask, (sx, sy), (r_min, r_max), camera, config, camera_name, near_px)
        if config.min_quality > 0:
            detections = [d for d in detections if d.quality >= config.min_quality]
        gr_max = model.region_max_green_red if config.region_chroma else None
        if config.region_min_z is not None or gr_max is not None:
            keep = []
            for d in detections:
                z, gr = region_colour(work, mask, d, (sx, sy), model)
                if (config.region_min_z is None or z >= config.region_min_z) and (gr_max is None or gr <= gr_max):
                    keep.append(d)
            detections = keep
        return detections, work, mask, (sx, sy), r_min, (H, W)
    n, cc, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    area_lo = config.min_area_frac * np.pi * r_min ** 2
    area_hi = config.max_fruits_per_blob * np.pi * r_max ** 2
    rng = np.random.default_rng(config.seed)
    undistort = camera is not None and np.any(np.asarray(camera.D) != 0)
    h_w, w_w = mask.shape
    detections: list[Detection] = []
    for i in range(1, n):
        x, y, w, h, area = stats[i]
        if not area_lo <= area <= area_hi:
            continue
        x0, y0 = max(0, x - 1), max(0, y - 1)
        x1, y1 = min(w_w, x + w + 1), min(h_w, y + h + 1)
        blob = np.where(cc[y0:y1, x0:x1] == i, 255, 0).astype(np.uint8)
        yy, xx = np.mgrid[y0:y1, x0:x1]
        at_border = (xx == 0) | (yy == 0) | (xx == w_w - 1) | (yy == h_w - 1)
        labels = split_blob(blob, r_min, config)
        for lab in range(1, labels.max() + 1):
            region = np.where(labels == lab, 255, 0).astype(np.uint8)
            det = _fit_region(region, blob, at_border, (x0, y0), (sx, sy), (r_min, r_max),
                              camera if undistort else None, config, rng, camera_name)
            if det is not None:
                detections.append(det)
    return detections, work, mask, (sx, sy), r_min, (H, W)


def _blobs_near(mask: np.ndarray, u: float, v: float, radius: float) -> np.ndarray:
    """``mask`` with only the blobs that reach into the disc (u, v, radius) (processing pixels)."""
    n_labels, labels = cv2.connectedComponents(mask, connectivity=8)
    cx, cy, r = int(round(u)), int(round(v)), max(1, int(round(radius)))
    # the disc drawn in its box (the square of side 2r + 1 about its centre, clipped to the
    # mask), not in an image of the whole window: the same pixels
    x0, y0 = max(0, cx - r), max(0, cy - r)
    x1, y1 = min(mask.shape[1], cx + r + 1), min(mask.shape[0], cy + r + 1)
    # a lookup table over the labels is much cheaper than np.isin on the whole window
    wanted = np.zeros(n_labels, np.uint8)
    if x1 > x0 and y1 > y0:
        disc = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.circle(disc, (cx - x0, cy - y0), r, 255, -1)
        wanted[labels[y0:y1, x0:x1][(disc > 0) & (mask[y0:y1, x0:x1] > 0)]] = 255
    wanted[0] = 0
    return np.take(wanted, labels)


def region_colour(image, mask, det: Detection, px_scale, model: LDAModel) -> tuple[float, float]:
    """Colour of a detection's fruit pixels (inside its ellipse; ``image`` (H, W, 3) BGR and
    ``mask`` at processing scale): (median discriminant projection
    as a standard score of the training fruit class (:meth:`LDAModel.fruit_z`), median G/R).

    Pixel by pixel an orange-ish leaf passes the threshold like a fruit, but its pixels sit just
    above it while a fruit's spread around the fruit class mean: the median over the region tells
    them apart (simulated canopy: fruit ≥ −1.3, old leaves ≤ −2.8).  A sunlit yellow leaf scores
    as high as a fruit but is yellower (median G/R 0.73–0.87 against ≤ 0.72 for fruit).
    """
    roi, disc = _ellipse_roi(mask.shape, *_processing_ellipse(det, px_scale), det.angle)
    if roi is None:
        return -np.inf, np.inf
    sel = (disc > 0) & (mask[roi] > 0)
    if not sel.any():
        return -np.inf, np.inf
    box = image[roi]
    if box.ndim != 3 or box.shape[2] != 3:
        px = box[sel]
        return float(model.fruit_z(finite_median(pixel_scores(px, model)))), median_green_red(px)
    # a BGR image's pixels channel by channel: a 2-D selection of each channel costs far less
    # than gathering (N, 3) pixels through a 2-D mask
    b, g, r = box[..., 0][sel], box[..., 1][sel], box[..., 2][sel]
    scores = channel_scores(*(np.asarray(c, np.uint8) for c in (b, g, r)), model)
    return float(model.fruit_z(finite_median(scores))), channels_green_red(g, r)


def _fit_region(region, blob, at_border, offset, px_scale, radius_range, camera, config, rng,
                camera_name) -> Detection | None:
    """Fit one fruit region (processing pixels) and build its Detection (input pixels)."""
    area_px = float(np.count_nonzero(region))
    if area_px < 5:
        return None
    pts, free = _boundary(region, blob, at_border, config)
    if len(pts) < 6:
        return None
    sx, sy = px_scale
    # pixel centres → input-image pixel coordinates (pixel centre convention: integer = centre)
    raw = _to_input(pts + np.asarray(offset, float), (sx, sy))
    ideal = camera.undistort_pixels(raw) if camera is not None else raw
    k = 0.5 * (sx + sy)
    r_min, r_max = radius_range[0] * k, radius_range[1] * k
    tol = config.inlier_px * k
    if config.fit == "thesis":
        res = fit_conic_thesis(ideal)
        if res is None:
            return None
        centre, axes, angle = res
        inl = np.abs(ellipse_distance(ideal, centre, axes, angle)) <= tol
        support = ideal
    else:
        use = free if np.count_nonzero(free) >= 8 else np.ones_like(free)
        res = _robust_fit(ideal, use, tol, (0.5 * r_min, 1.6 * r_max), config.ransac_iters, rng)
        if res is None:
            return None
        centre, axes, angle, inl = res
        support = ideal
    if not np.all(np.isfinite(axes)) or axes[1] <= 0:
        return None
    d = ellipse_distance(support, centre, axes, angle)
    inliers = support[inl] if inl.any() else support
    residual = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float(np.sqrt(np.mean(d ** 2)))
    axes = axes + BOUNDARY_OFFSET_PX * k
    visible = angular_coverage(inliers, centre, axes, angle)
    area = area_px * sx * sy
    fill = area / (np.pi * axes[0] * axes[1])
    if (axes[0] / axes[1] > config.max_aspect or visible < config.min_visible or fill < config.min_fill
            or axes[1] < 0.5 * r_min or axes[0] < config.min_major_frac * r_min or axes[0] > 1.6 * r_max):
        return None
    # residuals up to half a pixel are the rasterisation of a perfect outline
    quality = float(np.clip(visible * np.exp(-max(0.0, residual - 0.5 * k) / max(k, 0.05 * axes[1])), 0, 1))
    if camera is not None:
        raw_c = camera.project(camera.rays(centre[None]), distort=True)[0]
    else:
        raw_c = centre.copy()
    return Detection(centroid=centre, semi_axes=axes, angle=float(angle),
                     perimeter=ramanujan_perimeter(*axes), area=area, quality=quality,
                     visible_fraction=visible, fit_residual=residual, raw_centroid=raw_c,
                     boundary=ideal, camera=camera_name)


def detection_boxes(detections: list[Detection], raw: bool = True, scale: float = 1.0) -> np.ndarray:
    """Axis-aligned boxes (N, 4) x0, y0, x1, y1 around each detection's ellipse.

    With ``raw`` the box is centred on the raw centroid (for scoring against boxes drawn on
    recorded images); otherwise on the ideal centroid.  ``scale`` grows each box about its
    centre (hand-drawn boxes carry a margin around the fruit).
    """
    out = np.zeros((len(detections), 4))
    for i, d in enumerate(detections):
        a, b = d.semi_axes
        c, s = np.cos(d.angle), np.sin(d.angle)
        hw = scale * np.sqrt((a * c) ** 2 + (b * s) ** 2)
        hh = scale * np.sqrt((a * s) ** 2 + (b * c) ** 2)
        cx, cy = d.raw_centroid if raw else d.centroid
        out[i] = [cx - hw, cy - hh, cx + hw, cy + hh]
    return out
