"""Fruit inside clumps from their specular highlights (the 'arcs' detector's last pass).

Where fruit of one colour touch, the boundary between them lies inside the colour mask and the
blob's outline does not show it (docs/detection.md, "Where the misses are").  A sunlit fruit's
glossy peel shows one specular highlight, though, and under one sun the highlight sits at nearly
the same place on every fruit of an image, relative to its centre and in units of its radius
(Blinn–Phong: the point whose normal halves the sun and view directions).  So:

1. **Spots**: near-white pixels (HSV value ≥ ``min_value``, saturation ≤ ``max_saturation``)
   inside the fruit mask, whose holes the clean-up filled; one connected spot per highlight.
2. **The image's highlight offset**: ``(spot − centre) / radius`` over the detections that hold
   exactly one spot and fit well; its median, when at least two agree.
3. **Spots no detection explains** (no detection's centre lies within half its radius of where
   the spot puts a fruit of that radius) seed a fruit: over the radius range, the circle
   centred at ``spot − offset · r`` that the blob's outline supports best, grown into an
   ellipse as every arc is (``pipeline.outlines._contour_detections``).  Fruit that touch hang at
   about one distance, so the circle is at most ``max_size_ratio`` × the largest fruit detected
   in that blob, and the grown fruit may not hold the centre of a fruit whose own highlight is
   explained (else a clump's hull, the outline's best-supported circle, comes back).
4. **Clump ellipses**: a detection that explains no spot but holds two or more seeded fruit
   was one ellipse over them, and is dropped.  So is one that holds two or more spots that no
   other detection explains, at least 0.8 of its radius apart (``clump_min_spots``,
   ``clump_min_spread``; each fruit shows one, and a leaf may cut one in two close pieces), once
   a fruit is seeded inside it.  Its spots count as loose even when its centre happens to fit
   one of them, and the other fruit detected in its blob set the seeds' size (half the distance
   to the nearest other spot when there are none).
5. **Fruit only their highlight shows**: a loose spot whose seed finds too little outline (a
   fruit in the middle of a clump has none of its own) still places a fruit, of the median
   radius detected in its blob, at ``spot − offset · r``, when that disc lies mostly in the mask
   and no detection's centre is within one radius.  It has no boundary, ``visible_fraction`` 0
   and a low quality (``spot_only_quality``): its centre is inferred and its size is its
   neighbours', so stereo matching leaves it out (``pipeline.perceive.estimate_view``) and
   fusion does not start a fruit from it alone on a stereo rig.

Everything is in processing pixels; detections are reported as the detector reports them.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class HighlightConfig:
    """Settings of the detector's highlight pass (``pipeline.outlines._highlight_pass``; see the
    module docstring)."""

    min_value: int = 235
    max_saturation: int = 90
    min_px: int = 3
    offset_min_quality: float = 0.6
    offset_min_fruit: int = 2
    max_offset: float = 0.8  # a spot farther out than this × r is not that fruit's highlight
    explain_frac: float = 0.5
    min_coverage: float = 0.2
    min_quality: float = 0.35  # of the grown ellipse, as the left-over pass asks (0.2: docs/detection.md)
    radius_steps: int = 48
    max_size_ratio: float = 1.3  # × the largest radius detected in the same blob
    max_overlap: float = 0.8  # a seeded fruit may not hold another lit fruit's centre within this × r
    # a loose spot whose fruit shows no outline to fit (step 5 of the module docstring): None: off
    spot_only_min_fill: float | None = 0.4  # share of its disc inside the fruit mask
    spot_only_quality: float = 0.3  # its quality: below what starts a fruit on its own downstream
    spot_only_min_separation: float = 1.0  # no detection's centre within this × its radius
    # a detection that holds this many spots within 0.8 of its ellipse lies over as many fruit, one
    # highlight each: its spots are loose, and it gives way to the fruit they seed (None: off)
    clump_min_spots: int | None = 2
    clump_min_spread: float = 0.8  # … at least this × its radius apart (not one highlight cut by a leaf)


def highlight_spots(image: np.ndarray, mask: np.ndarray, config: HighlightConfig) -> np.ndarray:
    """(K, 2) centroids of the specular highlights inside fruit blobs, processing pixels.

    A highlight pixel is near-white: HSV value max(B, G, R) ≥ ``min_value`` and saturation
    255 · (max − min) / max ≤ ``max_saturation`` (OpenCV's 8-bit HSV, without converting the
    whole image); a spot is a connected set of at least ``min_px`` of them.

    Parameters
    ----------
    image : (H, W, 3) uint8 BGR processing image.
    mask : (H, W) uint8 cleaned fruit mask (holes filled), same size.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        return np.zeros((0, 2))
    b, g, r = cv2.split(image)
    brightest = cv2.max(cv2.max(b, g), r)
    bright = cv2.findNonZero(cv2.bitwise_and(cv2.inRange(brightest, config.min_value, 255), mask))
    if bright is None:
        return np.zeros((0, 2))
    xs, ys = bright.reshape(-1, 2).T  # (N, 1, 2) in OpenCV 4, (N, 2) in 5
    hi = brightest[ys, xs].astype(np.int32)
    lo = cv2.min(cv2.min(b, g), r)[ys, xs].astype(np.int32)
    white = 255 * (hi - lo) <= config.max_saturation * hi
    spot = np.zeros(mask.shape, np.uint8)
    spot[ys[white], xs[white]] = 255
    n, labels = cv2.connectedComponents(spot, connectivity=8)
    if n <= 1:
        return np.zeros((0, 2))
    ys, xs = ys[white], xs[white]
    lab = labels[ys, xs]
    count = np.bincount(lab, minlength=n)[1:]
    with np.errstate(invalid="ignore", divide="ignore"):
        centres = np.column_stack([np.bincount(lab, xs, n)[1:], np.bincount(lab, ys, n)[1:]]) / count[:, None]
    return centres[count >= config.min_px]


def highlight_offset(spots: np.ndarray, fruit: list[tuple[np.ndarray, float, float]],
                     config: HighlightConfig) -> np.ndarray | None:
    """The image's highlight offset (2,) in fruit radii, or None when too few fruit show one.

    ``fruit``: (centre (2,), radius, quality) of the detections, processing pixels.
    """
    offsets = []
    for c, r, q in fruit:
        if q < config.offset_min_quality or r <= 0:
            continue
        d = np.hypot(spots[:, 0] - c[0], spots[:, 1] - c[1])
        inside = np.flatnonzero(d < config.max_offset * r)
        if len(inside) == 1:
            offsets.append((spots[inside[0]] - c) / r)
    if len(offsets) < config.offset_min_fruit:
        return None
    return np.median(np.array(offsets), axis=0)


def explained(spots: np.ndarray, offset: np.ndarray, centres: np.ndarray, radii: np.ndarray,
              frac: float) -> np.ndarray:
    """(K, N) bool: whether fruit n (centre (N, 2), radius (N,)) is the one that highlight k
    (``spots`` (K, 2)) belongs to: its centre lies within ``frac`` of its radius of where the
    image's ``offset`` puts the centre of a fruit of that radius lit there."""
    centres = np.asarray(centres, float).reshape(-1, 2)
    radii = np.asarray(radii, float).reshape(-1)
    px = spots[:, None, 0] - offset[0] * radii[None, :] - centres[None, :, 0]
    py = spots[:, None, 1] - offset[1] * radii[None, :] - centres[None, :, 1]
    return np.hypot(px, py) < frac * radii[None, :]


def seed_circle(spot: np.ndarray, offset: np.ndarray, pts: np.ndarray, usable: np.ndarray,
                radius_range: tuple[float, float], config: HighlightConfig):
    """(centre (2,), radius, inlier indices, coverage) of the circle through ``spot − offset · r``
    that the outline ``pts`` (M, 2) supports best, or None below ``min_coverage``."""
    from .arcs import CONTOUR_SPACING_PX

    r = np.linspace(radius_range[0], radius_range[1], config.radius_steps)
    cx = spot[0] - offset[0] * r
    cy = spot[1] - offset[1] * r
    d = np.abs(np.hypot(pts[None, :, 0] - cx[:, None], pts[None, :, 1] - cy[:, None]) - r[:, None])
    tol = np.maximum(1.2, 0.05 * r)
    inl = (d <= tol[:, None]) & usable[None, :]
    coverage = np.minimum(1.0, inl.sum(1) * CONTOUR_SPACING_PX / (2 * np.pi * r))
    best = int(np.argmax(coverage))
    if coverage[best] < config.min_coverage:
        return None
    return np.array([cx[best], cy[best]]), float(r[best]), np.flatnonzero(inl[best]), float(coverage[best])
