"""Ellipse geometry in image pixels: the thesis's conic fit, Fitzgibbon's direct fit, and the
distances and coverage the detector scores its fits by.

Plain functions on NumPy arrays.  Points are (N, 2) pixel coordinates (x right, y down); an
ellipse is its centre (2,), semi-axes (2,) major first, and the angle of its major axis in
radians, in [−π/2, π/2).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

ANGLE_BINS = 36  # 10° bins of the ellipse parameter for the visible-boundary fraction


def ramanujan_perimeter(a: float, b: float) -> float:
    """Perimeter of an ellipse with semi-axes a, b (Ramanujan's second approximation)."""
    h = ((a - b) / (a + b)) ** 2 if a + b > 0 else 0.0
    return float(np.pi * (a + b) * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h))))


def conic_to_ellipse(conic):
    """Centre, semi-axes and angle of the ellipse ``ax² + bxy + cy² + 2dx + 2fy + g = 0``.

    Parameters
    ----------
    conic : (6,) coefficients ``(a, b, c, d, f, g)``, or the symmetric (3, 3) conic matrix
        ``[[a, b/2, d], [b/2, c, f], [d, f, g]]`` (any scale, either sign).

    Returns
    -------
    (centre (2,), semi-axes (2,) major first, angle of the major axis in [−π/2, π/2)), or None
    when the conic is not a real ellipse.
    """
    C = np.asarray(conic, float)
    if C.shape != (3, 3):
        a, b, c, d, f, g = C.ravel()
        C = np.array([[a, b / 2, d], [b / 2, c, f], [d, f, g]])
    C = (C + C.T) / 2
    A2, v = C[:2, :2], C[:2, 2]
    det = np.linalg.det(A2)
    if not np.isfinite(det) or det <= 0:
        return None
    centre = -np.linalg.solve(A2, v)
    f0 = C[2, 2] + v @ centre  # value of the form at the centre
    if f0 == 0:
        return None
    evals, evecs = np.linalg.eigh(A2 / -f0)
    if np.any(evals <= 0):
        return None
    axes = 1.0 / np.sqrt(evals)  # ascending eigenvalues → descending axes
    return centre, axes, wrap_angle(float(np.arctan2(evecs[1, 0], evecs[0, 0])))


def fit_conic_thesis(points: np.ndarray):
    """The thesis's least-squares conic fit through the pseudo-inverse.

    Solves ``[x², xy, y², 2x, 2y] · (a, b, c, d, f)ᵀ = 1`` (i.e. g = −1) in coordinates centred
    on the points' mean (so that the origin lies inside the ellipse), then shifts back.

    Parameters
    ----------
    points : (N, 2) boundary points, N ≥ 5.

    Returns
    -------
    (centre, semi_axes, angle) or None if the points do not give an ellipse.
    """
    p = np.asarray(points, float).reshape(-1, 2)
    if len(p) < 5:
        return None
    mean = p.mean(0)
    x, y = (p - mean).T
    A = np.column_stack([x * x, x * y, y * y, 2 * x, 2 * y])
    a, b, c, d, f = np.linalg.pinv(A) @ np.ones(len(p))
    res = conic_to_ellipse([a, b, c, d, f, -1.0])
    if res is None:
        return None
    centre, axes, angle = res
    return centre + mean, axes, angle


def fit_ellipse_direct(points: np.ndarray):
    """Fitzgibbon's direct least-squares ellipse fit (``cv2.fitEllipseDirect``).

    Returns (centre (2,), semi-axes (2,) major first, angle of major axis, radians) or None.
    """
    p = np.asarray(points, np.float32).reshape(-1, 1, 2)
    if len(p) < 5:
        return None
    try:
        (cx, cy), (w, h), ang = cv2.fitEllipseDirect(p)
    except cv2.error:
        return None
    if not (math.isfinite(cx + cy + w + h + ang) and w > 0 and h > 0):
        return None
    ang = math.radians(ang)
    if w >= h:
        axes, angle = np.array([w / 2, h / 2]), ang
    else:
        axes, angle = np.array([h / 2, w / 2]), ang + math.pi / 2
    return np.array([cx, cy]), axes, wrap_angle(angle)


def wrap_angle(a: float) -> float:
    """Angle of an axis (period π) into [−π/2, π/2)."""
    return float((a + math.pi / 2) % math.pi - math.pi / 2)


def ellipse_distance(points: np.ndarray, centre, axes, angle) -> np.ndarray:
    """Approximate signed distance of points to an ellipse, pixels (> 0 outside).

    Uses the radial approximation ``(ρ − 1) · r(θ)`` where ρ is the normalised radius; exact
    for circles, within a few per cent for the near-circular shapes of fruit.
    """
    return frame_distance(*ellipse_frame(points, centre, angle), axes)


def ellipse_frame(points, centre, angle) -> tuple[np.ndarray, np.ndarray]:
    """(u, v): points (N, 2) relative to ``centre``, rotated so that u runs along the major axis.

    Split out so that a caller testing one shape with both :func:`ellipse_distance` and
    :func:`angular_coverage` rotates its points once (:func:`frame_distance`,
    :func:`frame_coverage` take the result).
    """
    p = np.asarray(points, float).reshape(-1, 2)
    return frame_of_columns(p[:, 0], p[:, 1], centre, angle)


def frame_of_columns(x: np.ndarray, y: np.ndarray, centre, angle) -> tuple[np.ndarray, np.ndarray]:
    """:func:`ellipse_frame` of points given as x and y columns (N,) (contiguous columns, made
    once by a caller rotating the same points for several shapes, cost less per rotation)."""
    px, py = x - centre[0], y - centre[1]
    c, s = np.cos(angle), np.sin(angle)
    return px * c + py * s, -px * s + py * c


def inside_ellipse(points: np.ndarray, centre, axes, angle, frac: float) -> np.ndarray:
    """(N,) bool: points (N, 2) inside the ellipse (centre, semi-axes, angle) shrunk by ``frac``."""
    u, v = frame_of_columns(points[:, 0], points[:, 1], centre, angle)
    return (u / axes[0]) ** 2 + (v / axes[1]) ** 2 < frac ** 2


def frame_distance(u: np.ndarray, v: np.ndarray, axes) -> np.ndarray:
    """:func:`ellipse_distance` of points given in the ellipse's frame (:func:`ellipse_frame`)."""
    rho = np.sqrt((u / axes[0]) ** 2 + (v / axes[1]) ** 2)
    dist = np.hypot(u, v)
    r_on = np.divide(dist, rho, out=np.full_like(dist, axes[1]), where=rho > 1e-9)
    return (rho - 1.0) * r_on


def angular_coverage(points, centre, axes, angle) -> float:
    """Share of 10° bins of the ellipse parameter that contain at least one point."""
    if len(points) == 0:
        return 0.0
    return frame_coverage(*ellipse_frame(points, centre, angle), axes)


def frame_coverage(u: np.ndarray, v: np.ndarray, axes) -> float:
    """:func:`angular_coverage` of points given in the ellipse's frame (:func:`ellipse_frame`)."""
    if len(u) == 0:
        return 0.0
    t = np.arctan2(v / axes[1], u / axes[0])
    bins = np.floor((t + np.pi) / (2 * np.pi) * ANGLE_BINS).astype(int) % ANGLE_BINS
    return float(np.count_nonzero(np.bincount(bins, minlength=ANGLE_BINS)) / ANGLE_BINS)
