"""Overlay PNGs for ``citrusmap detect --overlays``: fruit mask tint and fitted ellipses."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import CitrusmapError


def ellipse_raw_outline(det, camera, n: int = 72) -> np.ndarray:
    """(n, 2) raw-pixel polyline of a detection's ellipse (fitted in ideal pixels)."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    a, b = det.semi_axes
    c, s = np.cos(det.angle), np.sin(det.angle)
    pts = np.column_stack([a * np.cos(t), b * np.sin(t)]) @ np.array([[c, s], [-s, c]]) + det.centroid
    if camera is None or not np.any(camera.D):
        return pts
    return camera.project(camera.rays(pts), distort=True)


def draw_overlay(image_bgr: np.ndarray, result, camera) -> np.ndarray:
    """Left image with the mask tinted, ellipses (green: stereo-matched, yellow: left only) and ids."""
    out = image_bgr.copy()
    if result.left_mask is not None and result.left_mask.shape == out.shape[:2]:
        tint = np.zeros_like(out)
        tint[:, :, 0] = 255
        m = result.left_mask > 0
        out[m] = (0.6 * out[m] + 0.4 * tint[m]).astype(np.uint8)
    matched = {i for i, _ in result.matches}
    for i, det in enumerate(result.left_detections):
        colour = (0, 220, 0) if i in matched else (0, 220, 220)
        poly = np.round(ellipse_raw_outline(det, camera)).astype(np.int32)
        cv2.polylines(out, [poly], True, colour, 1, cv2.LINE_AA)
        u, v = (int(round(x)) for x in det.raw_centroid)
        cv2.drawMarker(out, (u, v), colour, cv2.MARKER_CROSS, 6, 1)
        cv2.putText(out, str(i), (u + 4, v - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    return out


class OverlayWriteError(CitrusmapError):
    """An overlay image could not be written (the message names the file)."""


def write_png(path: Path, image: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise OverlayWriteError(f"{path}: cannot write the overlay image")
    return path
