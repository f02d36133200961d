"""The thesis's exp1 target, a rectangular block of known size: corners and position per view.

Corners are found on the *undistorted* outline of the block's blob: a 4-gon from
``cv2.approxPolyDP`` gives the sides, each side's boundary points get a least-squares line
(``cv2.fitLine``), and adjacent lines are intersected, which puts the corners at sub-pixel
accuracy.  Positions:

* statistical, ``thesis``: Z = (fx+fy)/2 · P_o/P_i along the ray through the quadrilateral's
  centre (P_o = 2·(88+74) mm = 324 mm);
* statistical, ``pnp`` (improved): the pose of a known 88 × 74 mm rectangle from its four
  corners (``cv2.solvePnP`` with ``SOLVEPNP_IPPE``), i.e. the known size used fully;
* stereo: the four corners triangulated, their mean.
"""
from __future__ import annotations

import cv2
import numpy as np

from .estimate import block_statistical, order_corners, triangulate_pixels

EDGE_OFFSET_PX = 0.25


def block_mask(image_bgr: np.ndarray, model=None) -> np.ndarray:
    """(H, W) uint8 mask of the block: the fruit model when given, else a saturated-orange rule."""
    if model is not None:
        from .segment import segment
        m = segment(image_bgr, model)
    else:
        hsv = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV)
        h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
        m = (((h <= 22) | (h >= 172)) & (s >= 110) & (v >= 40)).astype(np.uint8) * 255
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    return m


def front_face_mask(image_bgr: np.ndarray, mask: np.ndarray, tolerance: float = 0.10) -> np.ndarray:
    """The part of the block mask shaded like the front face: side faces the other camera sees
    are lit differently, and their outline would move the corners.  The front face is the
    largest face, so its brightness is the mask's median; keep pixels within ``tolerance``."""
    grey = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY).astype(float)
    sel = mask > 0
    if not sel.any():
        return mask
    med = float(np.median(grey[sel]))
    face = (sel & (np.abs(grey - med) <= tolerance * max(med, 1.0))).astype(np.uint8) * 255
    face = cv2.morphologyEx(face, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    return cv2.morphologyEx(face, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))


def _line_intersection(l1, l2):
    (vx1, vy1, x1, y1), (vx2, vy2, x2, y2) = l1, l2
    A = np.array([[vx1, -vx2], [vy1, -vy2]])
    t = np.linalg.solve(A, [x2 - x1, y2 - y1])
    return np.array([x1 + t[0] * vx1, y1 + t[0] * vy1])


def block_corners(image_bgr: np.ndarray, camera, model=None, min_area: float = 200.0) -> np.ndarray | None:
    """(4, 2) block corners in ideal pixels (top-left, top-right, bottom-right, bottom-left), or
    None when no block is found or it touches the image border."""
    mask = front_face_mask(image_bgr, block_mask(image_bgr, model))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    c = max(contours, key=cv2.contourArea)
    if cv2.contourArea(c) < min_area:
        return None
    raw = c.reshape(-1, 2).astype(float)
    H, W = mask.shape
    if raw[:, 0].min() <= 1 or raw[:, 1].min() <= 1 or raw[:, 0].max() >= W - 2 or raw[:, 1].max() >= H - 2:
        return None  # cut by the image border: the corners are not all visible
    pts = camera.undistort_pixels(raw) if np.any(camera.D) else raw
    hull = cv2.convexHull(pts.astype(np.float32))
    peri = cv2.arcLength(hull, True)
    quad = None
    for eps in (0.02, 0.03, 0.05, 0.08):
        approx = cv2.approxPolyDP(hull, eps * peri, True)
        if len(approx) == 4:
            quad = approx.reshape(4, 2).astype(float)
            break
    if quad is None:
        quad = cv2.boxPoints(cv2.minAreaRect(pts.astype(np.float32))).astype(float)
    quad = order_corners(quad)
    # refine: a line through the boundary points of each side, away from the corners
    lines = []
    for k in range(4):
        a, b = quad[k], quad[(k + 1) % 4]
        d = b - a
        L = np.linalg.norm(d)
        t = ((pts - a) @ d) / L ** 2
        dist = np.abs((pts - a) @ np.array([-d[1], d[0]]) / L)
        sel = (t > 0.12) & (t < 0.88) & (dist < max(2.0, 0.04 * L))
        if np.count_nonzero(sel) < 5:
            return quad
        lines.append(cv2.fitLine(pts[sel].astype(np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01).ravel())
    # the blob's boundary pixels sit inside the true outline: move the lines outwards by the
    # offset measured on simulated exp1 (0.25 px: mean signed depth error −0.1 % thesis, +0.25 %
    # PnP, vs −0.75 % / −0.38 % with 0.5 px and +0.56 % / +0.89 % with none)
    centre = quad.mean(axis=0)
    shifted = []
    for vx, vy, x, y in lines:
        n = np.array([-vy, vx])
        if (np.array([x, y]) - centre) @ n < 0:
            n = -n
        shifted.append((vx, vy, x + EDGE_OFFSET_PX * n[0], y + EDGE_OFFSET_PX * n[1]))
    try:
        corners = np.array([_line_intersection(shifted[(k - 1) % 4], shifted[k]) for k in range(4)])
    except np.linalg.LinAlgError:
        return quad
    return order_corners(corners)


def block_pnp(corners_ideal: np.ndarray, camera, width: float = 0.088, height: float = 0.074) -> np.ndarray:
    """(4, 3) block corners in the camera frame from the pose of a known rectangle (IPPE)."""
    w, h = width / 2, height / 2
    obj = np.array([[-w, -h, 0], [w, -h, 0], [w, h, 0], [-w, h, 0]], float)
    ok, rvec, tvec = cv2.solvePnP(obj, np.asarray(corners_ideal, float).reshape(4, 1, 2), camera.K, None,
                                  flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ValueError("solvePnP failed on the block corners")
    R, _ = cv2.Rodrigues(rvec)
    return obj @ R.T + tvec.ravel()


def block_estimates(left_bgr, right_bgr, rig, model=None, perimeter: float = 0.324) -> dict:
    """Block centre estimates in the left frame: keys 'thesis', 'pnp', 'stereo' (absent when not found),
    and the corners: 'corners_stereo' (4,3), 'corners_pnp' (4,3)."""
    out = {}
    cl = block_corners(left_bgr, rig.left, model)
    if cl is None:
        return out
    out["thesis"] = block_statistical(cl, rig.left, perimeter)
    try:
        out["corners_pnp"] = block_pnp(cl, rig.left)
        out["pnp"] = out["corners_pnp"].mean(axis=0)
    except (ValueError, cv2.error):
        pass
    if right_bgr is not None and rig.right is not None:
        cr = block_corners(right_bgr, rig.right, model)
        if cr is not None:
            X = triangulate_pixels(cl, cr, rig)
            out["corners_stereo"] = X
            out["stereo"] = X.mean(axis=0)
    return out
