"""Dense stereo (SGBM) depth, and a fruit's depth from the dense depth of its own pixels.

A left detection with no right match (the right camera sees the fruit partly, or its right
detection failed or was gated out) only gets a statistical estimate, whose range comes from the
fruit's image size.  For a half-hidden fruit that size is wrong and so is the range: on the
simulated canopy those estimates are a median 10–17 cm off.  The right camera usually still
sees *some* of the fruit's surface, and dense stereo measures its depth directly, whatever the
silhouette looks like.  So, for such a detection:

1. the pair's SGBM depth map (rectified left frame, left–right consistency checked, so pixels
   the right camera cannot see are invalid rather than wrong);
2. the detection's fruit pixels (inside its ellipse and the fruit mask, and inside no other left
   detection's ellipse: where two fruit overlap in the image the shared pixels are the front
   one's, ``exclusive_pixels``) with a valid depth — at least ``min_valid_share`` of them and
   ``min_valid_px``;
3. their 3-D points projected on the silhouette cone's axis (the ray through the fruit centre);
   the visible cap of a sphere of radius R lies ≈ 0.71 R in front of its centre at its median
   (a sphere seen face-on: depth Z − R√(1 − ρ²), ρ² uniform on the disc, median ρ² = ½), so the
   centre's range is the median projection plus ``centre_offset`` × R;
4. two checks, since SGBM's rare mismatches are far off: the points' depth spread (1.4826 ×
   MAD) must stay under ``max_spread`` × R (one fruit's visible cap is shallower than that; a wider
   spread mixes a leaf in front or the background through a gap), and the silhouette's size at
   the range found must not exceed ``max_size_ratio`` × the fruit's radius nor fall under
   ``min_size_ratio`` × R (a fitted ellipse of a partly hidden fruit is a little smaller, never
   much: a silhouette too small for its range is a fruit whose pixels SGBM matched to another
   fruit the right camera sees, nearer);
5. σ of that range: the offset's spread (the visible cap may be a side of the fruit:
   ``offset_sigma`` × R), the disparity noise (``disparity_sigma_px`` at that range) and the
   spread of the points' depths over √n, in quadrature; across the ray, the detection's centre σ
   and a floor (``across_sigma`` × R, or opt-in ``across_hidden_gain`` × the hidden share × R
   when that is more).

**Status: on in ``citrusmap map`` and the demo** (since 2026-12-13 20:30; ``--no-dense`` turns it
off; ``PerceptionConfig(dense=True)`` in the library, ``citrusmap detect --dense`` for the CSV);
exclusive pixels and the 0.7 R size floor since 2026-12-14 (per-view dense estimates within 3σ
83 → 93 % on the development canopy seeds; docs/perception.md).
Measured (docs/fusion-log.md, "Dense estimates on by default"): the fused canopy map (`best`) gains
recall and precision (reported seeds 1–4: 0.87 / 0.84 → 0.90 / 0.88; development seeds 21–26,
31–36: 0.831 / 0.844 → 0.853 / 0.860); exp4's map, three leaf-covered fruit, loses accuracy
(RMS 4.3 → 6.3 mm, depth 0.23 → 0.41 %); the demo picked every fruit on five seeds with it. It
was off before because of two demo failures (seed 2 left a fruit, seed 7 had a picked fruit come
back) that no longer happen with the code of now.

The result is an observation with ``method='dense'``: a bearing and a range, like a statistical
one, which fusion takes as such (``fusion.graph``).  Functions here are plain: images and
arrays in, arrays out; the matcher is built by the caller (:func:`depth_for_pair` builds one
for a rig and the fruit's working range).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .estimate import FruitModel, NoiseModel, PointEstimate, detection_cone, project_ideal, ray_covariance
from .observation import Detection
from .rig import Rectification, StereoRig, rectify_images, rectify_points


def disparity_range(fx_baseline: float, min_depth: float, width: float | None = None) -> tuple[int, int]:
    """(minDisparity, numDisparities) for SGBM covering depths [min_depth, ∞) metres.

    The search starts at disparity 0 even though far points may be dropped afterwards: a far
    background forced into a shorter range is matched at a wrong, nearer depth.

    Parameters
    ----------
    fx_baseline : rectified focal length (pixels) × baseline (metres), > 0.
    min_depth : nearest depth searched, metres, > 0.
    width : width of the images SGBM matches, pixels.  When given, numDisparities is capped at
        it rounded up to a multiple of 16: no disparity can exceed the image width, and a
        larger range (a baseline in millimetres asks for ~10⁵) crashes cv2.StereoSGBM.

    Raises
    ------
    ValueError
        If ``fx_baseline`` or ``min_depth`` is not a positive finite number.
    """
    if not (np.isfinite(fx_baseline) and fx_baseline > 0 and np.isfinite(min_depth) and min_depth > 0):
        raise ValueError(f"disparity range needs fx·baseline > 0 and min_depth > 0, "
                         f"got {fx_baseline} px·m and {min_depth} m")
    d_max = int(np.ceil(fx_baseline / min_depth))
    n = int(16 * np.ceil((d_max + 1) / 16))
    if width is not None:
        n = min(n, int(16 * np.ceil(width / 16)))  # SGBM wants a multiple of 16
    return 0, n


def sgbm_matcher(min_disparity: int, num_disparities: int, block_size: int = 5):
    """cv2.StereoSGBM with the settings used for canopies (3-way SGBM, speckle filter, left–right
    check to 1 px)."""
    return cv2.StereoSGBM_create(minDisparity=min_disparity, numDisparities=num_disparities,
                                 blockSize=block_size, P1=8 * 3 * block_size ** 2, P2=32 * 3 * block_size ** 2,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 disp12MaxDiff=1, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def rectified_depth(left_bgr: np.ndarray, right_bgr: np.ndarray, rect: Rectification, matcher,
                    pad: int | None = None, scale: float = 1.0) -> np.ndarray:
    """Rectified-left depth map of a raw stereo pair, metres (NaN where no match).

    The pair is padded on the left by ``pad`` pixels (default: the matcher's disparity range)
    before matching, so that SGBM's invalid band falls on the padding and not on the image.
    With ``scale`` < 1 the rectified pair is resized first (INTER_AREA) and the map has that
    size (pixel (u, v) of the map is rectified pixel (u, v) / ``scale``): SGBM's cost grows with
    pixels × disparities, so half scale is 8× cheaper; the matcher's range must be for that scale.
    """
    pad = matcher.getNumDisparities() if pad is None else pad
    left, right = rectify_images(rect, left_bgr, right_bgr)
    gl = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY) if left.ndim == 3 else left
    gr = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY) if right.ndim == 3 else right
    if scale != 1.0:
        size = (max(8, round(gl.shape[1] * scale)), max(8, round(gl.shape[0] * scale)))
        gl = cv2.resize(gl, size, interpolation=cv2.INTER_AREA)
        gr = cv2.resize(gr, size, interpolation=cv2.INTER_AREA)
    gl = cv2.copyMakeBorder(gl, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0)
    gr = cv2.copyMakeBorder(gr, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0)
    disp = matcher.compute(gl, gr)[:, pad:].astype(np.float32) / 16.0
    # SGBM marks failures with minDisparity - 1; padding columns never match real texture
    ok = disp >= max(matcher.getMinDisparity(), 1)
    depth = np.full(disp.shape, np.nan, np.float32)
    depth[ok] = rect.fx * scale * rect.baseline / disp[ok]
    return depth


@dataclass(frozen=True)
class DenseConfig:
    """Settings of :func:`dense_estimate` (see the module docstring)."""

    min_depth_m: float = 0.25
    min_valid_share: float = 0.2
    min_valid_px: int = 10
    centre_offset: float = 0.71
    offset_sigma: float = 0.4
    across_sigma: float = 0.15  # × R: floor of the σ across the ray (the bearing of a partial fit)
    # × R × the hidden share of the outline: a partial fit's centre is off by about that much
    # (simulated canopy seeds 21–26, 31–36: 176 dense estimates, median lateral error
    # ≈ 0.5 × hidden × R; 0.6 puts 92 % within 3σ, the floor alone 85 %). Off (0.0) by default:
    # it left the fused maps as they were and with it the demo left a fruit on seed 2
    # (docs/fusion-log.md, "Dense estimates on by default")
    across_hidden_gain: float = 0.0
    # a left detection whose stereo range and dense range differ by more than this (metres) loses
    # its observations (a wrong left–right match, or a wrong depth); None: not checked. On
    # development canopy seeds 21–26, all 28 stereo estimates > 5 cm off that had a dense one
    # differed by > 4 cm, against 9 of the 279 within 2 cm of their fruit (25 and 7 at > 6 cm).
    # Off by default: 0.06 raised the maps' precision 1–3 points, but over 16 demo seeds it left a
    # fruit on the tree on three, the default on one (docs/fusion-log.md, "Dense estimates on by default")
    stereo_check_m: float | None = None
    # a matched pair without usable shared edges (its disparity is its two partial fits' centres':
    # 44 of the 49 stereo estimates > 5 cm off on development seeds 21–26) gives way to its left
    # detection's dense estimate, which keeps the right detection (so fusion treats it as a pair).
    # Off by default: the maps gain by it each time it is measured (2026-12-25, with the right-mask
    # estimates: 673 -> 681 of 739 found, 60 -> 50 false over 27 canopy sessions), but the demo
    # picks fewer fruit with it (1021 of 1024 over seeds 1-32 against 1023; docs/fusion-log.md,
    # "Centre pairs give way to dense estimates, on top of the right-mask estimates")
    fallback_to_dense: bool = False
    # a detection's pixels are only those no other left detection's ellipse covers: where two
    # fruit overlap in the image the shared pixels are the front one's, and a fruit behind took
    # its depth (:func:`exclusive_fruit_mask`); False: every fruit pixel inside its ellipse
    exclusive_pixels: bool = True
    disparity_sigma_px: float = 0.5  # at full scale; scaled up with the map's scale
    max_spread: float = 0.5
    # the silhouette's semi-major axis at the dense range, in R: dense estimates within 2 cm of their
    # fruit are ≥ 0.71 (1st percentile; development canopy seeds 21–26, 31–36), while half of those
    # more than 6 cm nearer than their fruit (SGBM matched the fruit's pixels to another fruit the
    # right camera sees) are below 0.7
    min_size_ratio: float = 0.7
    max_size_ratio: float = 1.3
    scale: float = 0.5  # SGBM at half the rectified size: 8× cheaper, σ(disparity) about doubled


def dense_estimate(det: Detection, fruit_mask: np.ndarray, depth: np.ndarray, rect: Rectification,
                   rig: StereoRig, fruit: FruitModel, noise: NoiseModel,
                   config: DenseConfig = DenseConfig(), depth_scale: float = 1.0) -> PointEstimate | None:
    """A left detection's fruit centre (left camera frame) from the dense depth of its pixels.

    Parameters
    ----------
    det : the left detection (raw centroid, axes and angle in raw pixels of the left image).
    fruit_mask : (H, W) uint8 fruit mask of the raw left image (non-zero = fruit).
    depth : rectified-left depth map, metres, NaN where unknown (:func:`rectified_depth`), at
        ``depth_scale`` of the rectified image's size.
    rect, rig : the rig's rectification and the rig.
    fruit, noise : the fruit-size prior (its mean semi-axis is R) and the pixel noise model.

    Returns
    -------
    :class:`~pipeline.estimate.PointEstimate` with ``range_m`` / ``range_sigma_m``, or None when
    too few of the fruit's pixels have a depth.
    """
    disc = detection_disc(fruit_mask.shape, det)
    ys, xs = np.nonzero((disc > 0) & (fruit_mask > 0))
    if len(xs) < config.min_valid_px:
        return None
    uv = rectify_points(rect, np.column_stack([xs, ys]).astype(float), "left")
    ui = np.rint((uv[:, 0] + 0.5) * depth_scale - 0.5).astype(int)
    vi = np.rint((uv[:, 1] + 0.5) * depth_scale - 0.5).astype(int)
    inside = (ui >= 0) & (vi >= 0) & (ui < depth.shape[1]) & (vi < depth.shape[0])
    z = np.full(len(xs), np.nan)
    z[inside] = depth[vi[inside], ui[inside]]
    valid = np.isfinite(z) & (z >= config.min_depth_m)
    n = int(valid.sum())
    if n < config.min_valid_px or n < config.min_valid_share * len(xs):
        return None
    # the pixels' 3-D points, rectified-left → left frame, projected on the cone's axis
    P = rect.P1
    xr = (uv[valid, 0] - P[0, 2]) / P[0, 0]
    yr = (uv[valid, 1] - P[1, 2]) / P[1, 1]
    pts = np.column_stack([xr, yr, np.ones(n)]) * z[valid][:, None]
    pts = pts @ rect.R1  # rows: R1ᵀ · p
    axis = detection_cone(det, rig.left).axis
    along = pts @ axis
    R = float(np.mean(fruit.semi_axes))
    range_m = float(np.median(along)) + config.centre_offset * R
    spread = 1.4826 * float(np.median(np.abs(along - np.median(along))))
    # one fruit's visible cap spans less than its radius in depth; a wider spread mixes surfaces
    # (a leaf in front, the background through a gap): no single depth to trust
    if spread > config.max_spread * R:
        return None
    # the silhouette at that range must not be bigger than a fruit (a far mismatch makes it so);
    # it may be smaller (the fruit is partly hidden)
    f = 0.5 * (rig.left.fx + rig.left.fy)
    implied = float(det.semi_axes[0]) * range_m / f
    if not config.min_size_ratio * R <= implied <= config.max_size_ratio * fruit.equatorial_radius:
        return None
    f_b = rect.fx * rect.baseline
    sd_px = config.disparity_sigma_px / min(1.0, depth_scale)
    range_sigma = math.sqrt((config.offset_sigma * R) ** 2 + (range_m ** 2 / f_b * sd_px) ** 2 + spread ** 2 / n)
    p = axis * range_m
    bearing_sigma = float(noise.centroid_sigma(det))
    hidden = noise.hidden_share(det)
    across = math.hypot(range_m * bearing_sigma / f, max(config.across_sigma, config.across_hidden_gain * hidden) * R)
    cov = ray_covariance(axis, range_sigma, across)
    return PointEstimate(p=p, cov=cov, bearing_px=project_ideal(rig.left, p), bearing_sigma_px=across * f / range_m,
                         range_m=range_m, range_sigma_m=range_sigma)


def detection_disc(shape, det: Detection, value: int = 255) -> np.ndarray:
    """(H, W) uint8 raster of a detection's filled ellipse (raw pixels, sub-pixel centre and
    axes) in an image of ``shape``; ``value`` inside, 0 outside."""
    disc = np.zeros(shape[:2], np.uint8)
    cv2.ellipse(disc, (tuple(float(x) for x in det.raw_centroid), tuple(float(x) for x in 2 * det.semi_axes),
                       float(np.degrees(det.angle))), value, -1)
    return disc


def exclusive_fruit_mask(fruit_mask: np.ndarray, detections) -> np.ndarray:
    """``fruit_mask`` (H, W) uint8 without the pixels that two or more detections' ellipses
    (raw pixels) cover: each detection then keeps the pixels only it explains."""
    count = np.zeros(fruit_mask.shape[:2], np.uint8)
    for det in detections:
        if not (np.all(np.isfinite(det.raw_centroid)) and np.all(np.isfinite(det.semi_axes))):
            continue  # no ellipse to draw
        cv2.add(count, detection_disc(count.shape, det, 1), dst=count)  # saturates: no wrap at 256
    return np.where(count <= 1, fruit_mask, 0).astype(np.uint8)


def depth_for_pair(left_bgr: np.ndarray, right_bgr: np.ndarray, rect: Rectification,
                   config: DenseConfig = DenseConfig()) -> np.ndarray:
    """The pair's rectified-left depth map at ``config.scale``, for fruit ≥ ``config.min_depth_m``."""
    d0, nd = disparity_range(rect.fx * config.scale * rect.baseline, config.min_depth_m,
                             width=rect.image_size[0] * config.scale)
    return rectified_depth(left_bgr, right_bgr, rect, sgbm_matcher(d0, nd), scale=config.scale)
