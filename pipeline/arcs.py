"""Fruit outlines from blob contours: sequential extraction of circular arcs, then ellipse fits.

A blob of fruit-coloured pixels may be one whole fruit, a fruit with a leaf biting into it, two
or three touching or overlapping fruit, or a fruit cut by the image border.  In every case the
parts of the blob's outline that are fruit silhouette are arcs of (near-)circles, while the
rest (leaf edges across a fruit, the notch between two fruit, the image border) is not.  So we
find the arcs, not the blobs:

1. **Hypotheses**: for every contour point ``i`` and a few arc spans ``k`` the circle through
   points ``i − k, i, i + k`` (vectorised closed form), then refined by an algebraic
   least-squares circle fit (Kåsa) on the points within a loose tolerance of it — batched
   normal equations, no Python loop over hypotheses.
2. **Plausibility**: radius inside the expected fruit-radius range; the disc mostly covered by
   fruit pixels (sampled on rings); the arc's interior on the blob side.
3. **Sequential selection**: take the hypothesis with the most inliers among points not yet
   explained, accept it when its arc covers enough of its circle, mark its inliers as
   explained, suppress hypotheses centred inside it, repeat.  Two touching fruit give two arcs
   and stay two; a fruit seen twice along its outline gives one.
4. **Refinement**: Fitzgibbon's direct ellipse fit (``cv2.fitEllipseDirect``) on the accepted
   arc's points in *ideal* pixels when the arc spans enough of the outline to pin an ellipse,
   else the circle.

Everything is in pixels; the caller maps contour points to ideal pixels for the final fit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels

# Mean spacing of 8-connected contour points along a smooth curve (steps of 1 and √2 px).
CONTOUR_SPACING_PX = 1.12


@dataclass
class Arc:
    """One accepted circle and the contour points that support it.

    Attributes
    ----------
    centre : (2,) circle centre, contour pixels.
    radius : pixels.
    inliers : (M,) int indices into the contour.
    coverage : share of the circle's circumference supported by inliers, in [0, 1].
    fill : share of disc samples that are fruit pixels, in [0, 1].
    """

    centre: np.ndarray
    radius: float
    inliers: np.ndarray
    coverage: float
    fill: float


def circles_through(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray):
    """Circles through point triples.

    Parameters
    ----------
    p1, p2, p3 : (H, 2) points.

    Returns
    -------
    centres (H, 2), radii (H,); NaN where the points are collinear.
    """
    p1, p2, p3 = (np.asarray(p, float) for p in (p1, p2, p3))
    return kernels.circles_through(p1[:, 0].copy(), p1[:, 1].copy(), p2[:, 0].copy(), p2[:, 1].copy(),
                                   p3[:, 0].copy(), p3[:, 1].copy())


def circle_features(points: np.ndarray):
    """(mean (2,), (M, 9) features) of points (M, 2) for :func:`refine_circles`; a caller fitting
    the same points twice builds them once."""
    # centred coordinates keep the normal equations well conditioned (pixel coordinates in the
    # hundreds square to sums that nearly cancel).  The mean as np.mean computes it (the sum
    # over axis 0, then the division by the count) without its per-call overhead
    mean = np.add.reduce(points, axis=0) / len(points) if len(points) else np.zeros(2)
    x, y = points[:, 0] - mean[0], points[:, 1] - mean[1]
    z = x * x + y * y
    # columns filled in place: np.column_stack costs more than the arithmetic on short contours
    feats = np.empty((len(x), 9))
    feats[:, 0], feats[:, 1], feats[:, 2] = x * x, x * y, x
    feats[:, 3], feats[:, 4], feats[:, 5] = y * y, y, 1.0
    feats[:, 6], feats[:, 7], feats[:, 8] = x * z, y * z, z
    return mean, feats


def refine_circles(points: np.ndarray, weights: np.ndarray, features=None):
    """Kåsa least-squares circles, one per row of ``weights``.

    Minimises Σ w (x² + y² + D x + E y + F)² for each hypothesis at once.

    Parameters
    ----------
    points : (M, 2).
    weights : (H, M) non-negative (0/1 inlier masks).
    features : :func:`circle_features` of ``points`` when already built, else None.

    Returns
    -------
    centres (H, 2), radii (H,); NaN where fewer than 3 points or degenerate.
    """
    mean, feats = circle_features(points) if features is None else features
    # the sums by NumPy's matrix product (BLAS), the solve compiled: the solve's loop keeps the
    # array code's operation order, the product's summation order is BLAS's own
    s = np.asarray(weights, float) @ feats  # (H, 9): Σx², Σxy, Σx, Σy², Σy, n, Σxz, Σyz, Σz
    return kernels.solve_circles(s, float(mean[0]), float(mean[1]))


def _ring_samples(n_angles: int = 12, rings=(0.35, 0.65, 0.88)) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n_angles, endpoint=False)
    return np.concatenate([np.column_stack([r * np.cos(t + 0.5 * j), r * np.sin(t + 0.5 * j)])
                           for j, r in enumerate(rings)])


_RING = _ring_samples()
_RING_X, _RING_Y = _RING[:, 0].copy(), _RING[:, 1].copy()


def disc_fill(mask: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Share of sample points inside each disc that fall on non-zero ``mask`` pixels (H,).

    Samples off the image are unknown, not background: they are left out of the share."""
    return kernels.disc_fill(mask, np.ascontiguousarray(centres, float), np.asarray(radii, float), _RING_X, _RING_Y)


def extract_arcs(contour: np.ndarray, usable: np.ndarray, mask: np.ndarray,
                 radius_range: tuple[float, float], *, min_coverage: float = 0.3,
                 min_fill: float = 0.55, tol_frac: float = 0.05, tol_min_px: float = 1.2,
                 spans=(0.25, 0.5), step: int = 4, max_fruits: int = 12) -> list[Arc]:
    """Find the circles whose arcs make up a blob's outline.

    Parameters
    ----------
    contour : (M, 2) float, ordered closed contour of one blob, pixels.
    usable : (M,) bool, False for points that cannot be fruit silhouette (image border).
    mask : (H, W) uint8, fruit pixels of the whole image (for the disc-fill test).
    radius_range : (min, max) plausible fruit radius, pixels.
    min_coverage : least share of a circle's circumference its arc must cover.
    min_fill : least share of disc samples on fruit pixels.
    tol_frac, tol_min_px : inlier tolerance = max(tol_min_px, tol_frac · r), pixels.
    spans : arc half-spans for the 3-point hypotheses, as fractions of the blob's size
        (the square root of its area over π).
    step : hypotheses start at every ``step``-th contour point.
    max_fruits : at most this many arcs per blob.

    Returns
    -------
    list of :class:`Arc`, best first.
    """
    r_lo, r_hi = radius_range
    if len(contour) < 12 or np.count_nonzero(usable) < 8:
        return []
    full, full_usable = contour, usable
    # hypotheses and scores on a thinned contour (cost grows with points × hypotheses);
    # the accepted arcs collect their inliers from the full contour at the end
    thin = max(1, len(contour) // 160)
    contour, usable = contour[::thin], usable[::thin]
    spacing = CONTOUR_SPACING_PX * thin
    centres, radii, fill, chosen = kernels.arc_circles(
        np.ascontiguousarray(contour, float), np.ascontiguousarray(usable), mask, float(r_lo), float(r_hi),
        spacing, np.asarray(spans, float), max(1, step // thin), tol_min_px, tol_frac, min_fill, min_coverage,
        max_fruits, _RING_X, _RING_Y)
    chosen = [int(h) for h in chosen]
    # a circle accepted early may turn out to sit inside a bigger one accepted later
    chosen = [h for h in chosen if not any(
        radii[g] > radii[h] and np.hypot(*(centres[h] - centres[g])) < 0.9 * radii[g] for g in chosen)]
    arcs: list[Arc] = []
    if chosen:
        c, r = centres[chosen], radii[chosen]
        full32 = full.astype(np.float32)
        full_inl = kernels.inlier_matrix(full32[:, 0].copy(), full32[:, 1].copy(), np.ascontiguousarray(full_usable),
                                         c, r, tol_min_px, tol_frac, 1.0)
        full_expected = 2 * np.pi * r / CONTOUR_SPACING_PX
        for j, h in enumerate(chosen):
            members = np.flatnonzero(full_inl[j])
            arcs.append(Arc(c[j], float(r[j]), members, float(min(1.0, len(members) / full_expected[j])),
                            float(fill[h])))
    return arcs
