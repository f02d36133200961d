"""Stereo disparity of a fruit from the silhouette edges both images share.

A fruit partly hidden by leaves is fitted from the part of its outline each camera sees, and
the two cameras, 15 cm apart, see different parts: the two fitted centres then sit off the
fruit's centre by different amounts, and their difference, the disparity, is off by as much.
At 1.2 m one pixel of disparity is about a centimetre of depth, and on simulated canopy views
pairs whose two silhouette sizes disagree by 2–4 px have centre disparities a median 4 px off.

The visible edges themselves do not have this problem. In rectified images a stretch of
silhouette edge seen by both cameras lies on the same rows in both, shifted by the fruit's
disparity. So for each side of the fruit (left limb, right limb) the left image's edge points
are paired with the right image's edge on the same row, and the median of the column
differences is the disparity; its spread (MAD) says whether the edges really are the same.

Row by row the two silhouettes of a sphere do not differ by the centre's disparity exactly:
the limbs are nearer the cameras than the centre (their midpoint sits (1 + r²/(D² − r²)) times
further from the principal point, 0.14 % of the disparity at 1.2 m), and an off-axis fruit's
silhouette is stretched along its radial direction by different amounts in the two cameras (the
farther camera sees it wider: ≈ 1 px at 0.3 m off-axis and 1.2 m). Given a rough centre and the
fruit radius, each paired edge point is corrected by what a sphere there would give on its row
and side, from the two exact silhouette conics (:func:`sphere_row_offsets`); checked against
exact outlines in tests/test_edge_disparity.py. Without the correction both limbs' biases
cancel only when both limbs are seen.

Only the detections' ``boundary`` points are used: the outline points the detector's final
ellipse fit accepted, i.e. silhouette, not occluder edges.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .observation import Detection
from .rig import Rectification, ideal_to_rectified

# the pair rows must lie within this much of each other (rectified pixels)
ROW_MATCH_PX = 1.0
# edge points farther from the fitted centre's row than this share of the semi-minor axis are
# left out: near the top and bottom the edge runs along the rows and a row pairs poorly
ROW_SPAN_FRAC = 0.8


@dataclass(frozen=True)
class EdgeDisparity:
    """Disparity from shared silhouette edges.

    Attributes
    ----------
    disparity_px : median ``u_left − u_right`` over the paired edge points, rectified pixels.
    spread_px : 1.4826 × their median absolute deviation, pixels.
    n_points : paired edge points.
    """

    disparity_px: float
    spread_px: float
    n_points: int


def sphere_conics(near: np.ndarray, radius_m: float, rect: Rectification) -> tuple[np.ndarray, np.ndarray]:
    """The silhouette conics of a sphere in both rectified images, ``x̃ᵀ C x̃ = 0`` on the
    outline, and its centre's column in each: ((2, 3, 3) C, (2,) u), left then right.

    ``near`` (3,) is the sphere's centre in the rectified left frame, metres; each image's dual
    conic is ``P Q* Pᵀ`` of the sphere's dual quadric ``Q*``."""
    from .silhouette import ellipsoid_dual_quadric

    P = np.stack([rect.P1, rect.P2])
    conics = np.linalg.inv(P @ ellipsoid_dual_quadric(near, [radius_m] * 3) @ P.transpose(0, 2, 1))
    centre = P @ np.append(np.asarray(near, float), 1.0)
    return conics, centre[:, 0] / centre[:, 2]


def sphere_row_offsets(conics, rows: np.ndarray, sides: np.ndarray) -> np.ndarray:
    """How far the column difference of a sphere's two silhouettes on each row (on its side:
    −1 the left limb, +1 the right) exceeds that of its centre's two columns, pixels.

    ``conics`` from :func:`sphere_conics`, or a stack of them ((K, 2, 3, 3), (K, 2)); ``rows``
    (N,) rectified rows and ``sides`` (N,) ±1.  Returns (N,) offsets (or (K, N)), NaN on rows the
    predicted silhouettes do not reach."""
    C, u = conics
    a = C[..., 0, 0][..., None]
    b = C[..., 0, 1][..., None] * rows + C[..., 0, 2][..., None]
    c = C[..., 1, 1][..., None] * rows ** 2 + 2.0 * C[..., 1, 2][..., None] * rows + C[..., 2, 2][..., None]
    with np.errstate(invalid="ignore"):
        root = np.sqrt(b * b - a * c)
    # the row's two outline columns are (−b ± root) / a; the left limb is the smaller one
    cols = (-b + sides * np.sign(a) * root) / a
    return (cols[..., 0, :] - cols[..., 1, :]) - (u[..., 0] - u[..., 1])[..., None]


def _sides(pts: np.ndarray, centre: np.ndarray, semi_minor: float) -> tuple[np.ndarray, np.ndarray]:
    """Edge points left and right of ``centre``, away from the top and bottom."""
    near_rows = np.abs(pts[:, 1] - centre[1]) < ROW_SPAN_FRAC * semi_minor
    return pts[near_rows & (pts[:, 0] < centre[0])], pts[near_rows & (pts[:, 0] > centre[0])]


def _median(v: np.ndarray) -> float:
    """Median of a 1-D array (``np.median`` without its overhead on short arrays)."""
    v = np.sort(v)
    n = len(v)
    return 0.5 * float(v[(n - 1) // 2] + v[n // 2])


def _paired_differences(left_pts: np.ndarray, right_pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column differences of left edge points and the right edge on the same rows (interpolated
    between right points, and only where a right point lies within ``ROW_MATCH_PX``), and
    their rows."""
    empty = (np.zeros(0), np.zeros(0))
    if len(left_pts) < 3 or len(right_pts) < 3:
        return empty
    order = np.argsort(right_pts[:, 1], kind="stable")
    rv, ru = right_pts[order, 1], right_pts[order, 0]
    inside = (left_pts[:, 1] >= rv[0]) & (left_pts[:, 1] <= rv[-1])
    lv, lu = left_pts[inside, 1], left_pts[inside, 0]
    if len(lv) == 0:
        return empty
    idx = np.clip(np.searchsorted(rv, lv), 1, len(rv) - 1)
    gap = np.minimum(np.abs(rv[idx] - lv), np.abs(rv[idx - 1] - lv))
    keep = gap <= ROW_MATCH_PX
    return (lu - np.interp(lv, rv, ru))[keep], lv[keep]


@dataclass(frozen=True)
class SharedEdges:
    """The paired edge points of a stereo pair, before any sphere correction.

    Attributes
    ----------
    differences : (N,) column differences ``u_left − u_right`` minus the rectified principal
        points' offset, pixels.
    rows : (N,) their rectified rows.
    sides : (N,) −1 for the left limb, +1 for the right.
    """

    differences: np.ndarray
    rows: np.ndarray
    sides: np.ndarray


def _rectified(det: Detection, rect: Rectification, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """(outline points (N, 2), centre (2,)) of a detection in rectified pixels, one call."""
    pts = np.vstack([np.asarray(det.boundary, float).reshape(-1, 2), np.asarray(det.centroid, float)[None]])
    out = ideal_to_rectified(rect, pts, camera)
    return out[:-1], out[-1]


def shared_edges(det_left: Detection, det_right: Detection, rect: Rectification,
                 min_points: int = 8) -> SharedEdges | None:
    """The left detection's outline points paired with the right detection's edge on the same
    rows and side, or None when fewer than ``min_points`` pair up.

    Both detections' ``boundary`` (N, 2) ideal pixels are used, split into sides by their own
    ``centroid``; points near the top and bottom are left out (``ROW_SPAN_FRAC``)."""
    if len(det_left.boundary) < min_points or len(det_right.boundary) < min_points:
        return None
    left, c_left = _rectified(det_left, rect, "left")
    right, c_right = _rectified(det_right, rect, "right")
    offset = float(rect.P1[0, 2] - rect.P2[0, 2])
    pairs = [_paired_differences(a, b) for a, b in zip(_sides(left, c_left, float(det_left.semi_axes[1])),
                                                         _sides(right, c_right, float(det_right.semi_axes[1])))]
    n_left, n_right = len(pairs[0][0]), len(pairs[1][0])
    if n_left + n_right < min_points:
        return None
    return SharedEdges(np.concatenate([pairs[0][0], pairs[1][0]]) - offset, np.concatenate([pairs[0][1], pairs[1][1]]),
                       np.concatenate([np.full(n_left, -1.0), np.full(n_right, 1.0)]))


def edge_disparity(edges: SharedEdges, rect: Rectification, near: np.ndarray | None = None,
                   radius_m: float = 0.0, min_points: int = 8) -> EdgeDisparity | None:
    """The disparity of :func:`shared_edges`: their median, each corrected first by what a sphere
    of ``radius_m`` at ``near`` ((3,) rectified left frame, metres) would give on its row and side
    (module docstring); ``near`` None: uncorrected. None when fewer than ``min_points`` remain
    (rows the sphere's silhouettes do not reach are dropped)."""
    d = edges.differences
    if near is not None and radius_m > 0.0 and near[2] > radius_m:
        d = d - sphere_row_offsets(sphere_conics(near, radius_m, rect), edges.rows, edges.sides)
        d = d[np.isfinite(d)]
    if len(d) < min_points:
        return None
    median = _median(d)
    return EdgeDisparity(median, 1.4826 * _median(np.abs(d - median)), int(len(d)))


def silhouette_edge_disparity(det_left: Detection, det_right: Detection, rect: Rectification,
                              near: np.ndarray | None = None, radius_m: float = 0.0,
                              min_points: int = 8) -> EdgeDisparity | None:
    """Disparity of a matched pair from the silhouette edges both detections share
    (:func:`shared_edges` then :func:`edge_disparity`).

    Parameters
    ----------
    det_left, det_right : the pair; their ``boundary`` (N, 2) ideal pixels and ``centroid``.
    rect : the rig's rectification (an offset between the rectified principal points is
        allowed for, as in :func:`pipeline.estimate.match_costs`).
    near, radius_m : a rough fruit centre (3,) in the rectified left frame and the fruit
        radius, metres, for the sphere correction (module docstring); None: no correction.
    min_points : fewest paired edge points for an answer.

    Returns
    -------
    :class:`EdgeDisparity`, or None when the two outlines share too little edge.
    """
    edges = shared_edges(det_left, det_right, rect, min_points)
    return None if edges is None else edge_disparity(edges, rect, near, radius_m, min_points)


# --- a left detection against the right image's fruit mask (no right detection needed) --------

@dataclass(frozen=True)
class MaskLimbs:
    """The fruit mask of the right image, rectified, cut into its two kinds of silhouette edge.

    Attributes
    ----------
    left_limb, right_limb : (H, W) bool, rectified right pixels: the first fruit pixel of a run
        along a row (background on its left) and the last (background on its right).
    """

    left_limb: np.ndarray
    right_limb: np.ndarray


def mask_limbs(mask_right: np.ndarray, rect: Rectification) -> MaskLimbs:
    """:class:`MaskLimbs` of the right image's fruit mask (H, W) uint8, raw pixels at the
    calibration's size (nearest-neighbour rectification, so the runs keep whole pixels)."""
    import cv2

    mx, my = rect.maps("right")
    m = cv2.remap(np.ascontiguousarray(mask_right), mx, my, cv2.INTER_NEAREST) > 0
    left_limb, right_limb = m.copy(), m.copy()
    left_limb[:, 1:] &= ~m[:, :-1]
    left_limb[:, 0] = False  # the image's edge is no silhouette
    right_limb[:, :-1] &= ~m[:, 1:]
    right_limb[:, -1] = False
    return MaskLimbs(left_limb, right_limb)


def mask_edge_pairs(det_left: Detection, limbs: MaskLimbs, rect: Rectification, disparity_range: tuple[float, float],
                    radius_m: float = 0.0, *, step_px: float = 0.5, reach_px: float = 1.0, separation_px: float = 3.0):
    """The left detection's silhouette points paired with the right mask's limbs at the disparity
    where most of them find one, searched over ``disparity_range`` (rectified pixels, the
    principal points' offset excluded).

    Each side's outline points (left limb, right limb; away from the top and bottom as in
    :func:`shared_edges`) are shifted by each candidate disparity, and by what a sphere of
    ``radius_m`` on the left centre's ray at that disparity gives on their row and side
    (:func:`sphere_row_offsets`: an off-axis fruit's two silhouettes differ in width, so at one
    shift only one side would pair), and counted where a right limb of the same side lies within
    ``reach_px`` on the same row.  The best candidate must win clearly: ``runner_up`` is the best
    count more than ``separation_px`` away from it.

    Returns (:class:`SharedEdges` of the pairs at the best disparity, uncorrected as those of
    :func:`shared_edges`; the share of the outline points paired there; runner_up / best count),
    or None when nothing pairs.
    """
    lo, hi = disparity_range
    if not hi > lo or len(det_left.boundary) < 8:
        return None
    pts, centre = _rectified(det_left, rect, "left")
    sides = _sides(pts, centre, float(det_left.semi_axes[1]))
    n_pts = sum(len(s) for s in sides)
    if n_pts < 8:
        return None
    offset = float(rect.P1[0, 2] - rect.P2[0, 2])
    h, w = limbs.left_limb.shape
    candidates = np.arange(lo, hi + step_px, step_px)
    shift = _sphere_shifts(sides, centre, candidates, rect, offset, radius_m)
    reach = int(np.ceil(reach_px))
    counts = np.zeros(len(candidates), int)
    found = []
    for side, side_shift, limb in zip(sides, shift, (limbs.left_limb, limbs.right_limb)):
        rows = np.round(side[:, 1]).astype(int)
        ok_rows = (rows >= 0) & (rows < h)
        side, rows, side_shift = side[ok_rows], rows[ok_rows], side_shift[:, ok_rows]
        # (candidates, points): the right column each point would have; a limb within reach
        cols = side[None, :, 0] - offset - candidates[:, None] - side_shift
        hit = np.zeros(cols.shape, bool)
        for dc in range(-reach, reach + 1):
            c = np.round(cols).astype(int) + dc
            inside = (c >= 0) & (c < w)
            hit[inside] |= limb[np.broadcast_to(rows, c.shape)[inside], c[inside]]
        counts += hit.sum(1)
        found.append((side, rows, cols, limb))
    best = int(np.argmax(counts))
    if counts[best] == 0:
        return None
    far = np.abs(candidates - candidates[best]) > separation_px
    runner_up = float(counts[far].max() / counts[best]) if far.any() else 0.0
    # the pairs at the best candidate: each point's nearest limb pixel of its side within reach
    diffs, rows_out, sides_out = [], [], []
    for sign, (side, rows, cols, limb) in zip((-1.0, 1.0), found):
        base = cols[best]
        best_off = np.full(len(side), np.inf)
        for dc in range(-reach - 1, reach + 2):
            c = np.round(base).astype(int) + dc
            inside = (c >= 0) & (c < w)
            on = np.zeros(len(side), bool)
            on[inside] = limb[rows[inside], c[inside]]
            gap = np.where(on, c - base, np.inf)
            closer = np.abs(gap) < np.abs(best_off)
            best_off[closer] = gap[closer]
        ok = np.abs(best_off) <= reach_px + 0.5
        # u_left − u_right − offset of the pairs, the right column that of the limb pixel
        diffs.append(side[ok, 0] - offset - (base[ok] + best_off[ok]))
        rows_out.append(side[ok, 1])
        sides_out.append(np.full(int(ok.sum()), sign))
    edges = SharedEdges(np.concatenate(diffs), np.concatenate(rows_out), np.concatenate(sides_out))
    return edges, float(len(edges.differences) / n_pts), runner_up


def _sphere_shifts(sides, centre, candidates, rect: Rectification, offset: float, radius_m: float,
                   nodes: int = 6) -> list[np.ndarray]:
    """Per side, (candidates, points) of :func:`sphere_row_offsets` for a sphere on the left
    centre's ray at each candidate disparity; computed at ``nodes`` disparities across the range
    (they change slowly with it), all at once, and taken from the nearest.  Zeros without a
    radius."""
    if radius_m <= 0.0:
        return [np.zeros((len(candidates), len(s))) for s in sides]
    at = np.linspace(candidates[0], candidates[-1], nodes)
    nearest = np.abs(candidates[:, None] - at[None]).argmin(1)
    X = rect.Q @ np.vstack([np.full(nodes, centre[0]), np.full(nodes, centre[1]), at + offset, np.ones(nodes)])
    near = (X[:3] / X[3]).T  # (nodes, 3) sphere centres, rectified left frame
    valid = near[:, 2] > radius_m
    # each node's dual quadric, as pipeline.silhouette.ellipsoid_dual_quadric gives it for a sphere
    Q = np.zeros((nodes, 4, 4))
    Q[:, :3, :3] = radius_m ** 2 * np.eye(3) - near[:, :, None] * near[:, None, :]
    Q[:, :3, 3] = Q[:, 3, :3] = -near
    Q[:, 3, 3] = -1.0
    P = np.stack([rect.P1, rect.P2])  # (2, 3, 4)
    with np.errstate(invalid="ignore", divide="ignore"):
        C = np.linalg.inv(np.einsum("cij,kjl,cml->kcim", P, Q, P))  # (nodes, 2, 3, 3) silhouette conics
        x = np.einsum("cij,kj->kci", P, np.hstack([near, np.ones((nodes, 1))]))
        u = x[..., 0] / x[..., 2]  # (nodes, 2) the centre's column in each image
    out = []
    for side, sign in zip(sides, (-1.0, 1.0)):
        with np.errstate(invalid="ignore", divide="ignore"):  # nodes behind the radius: set to 0 below
            shift = sphere_row_offsets((C, u), side[:, 1], np.full(len(side), sign))  # (nodes, points)
        shift[~valid] = 0.0
        out.append(np.nan_to_num(shift, nan=0.0, posinf=0.0, neginf=0.0)[nearest])
    return out
