"""Exact image silhouettes of ellipsoids (for tests, benchmarks and analytic checks).

The outline of an ellipsoid seen by a pinhole camera is the conic whose dual is
``C* = P Q* Pᵀ`` (Q* the ellipsoid's dual quadric, P = K [R | t]); no rendering involved.
"""
from __future__ import annotations

import numpy as np

from .ellipse import conic_to_ellipse, ramanujan_perimeter
from .observation import Detection


def ellipsoid_dual_quadric(centre, semi_axes, rotation=None) -> np.ndarray:
    """4×4 dual quadric of an ellipsoid with (3,) centre, (3,) semi-axes and 3×3 rotation
    (columns: the axes in the frame of ``centre``)."""
    R = np.eye(3) if rotation is None else np.asarray(rotation, float)
    H = np.eye(4)
    H[:3, :3] = R
    H[:3, 3] = np.asarray(centre, float)
    return H @ np.diag([*(np.asarray(semi_axes, float) ** 2), -1.0]) @ H.T


def silhouette_ellipse(K, centre_cam, semi_axes, rotation=None):
    """Centre (2,), semi-axes (2,) and angle of an ellipsoid's outline, ideal pixels of K.

    ``centre_cam`` and ``rotation`` are in the camera frame.
    """
    P = np.asarray(K, float) @ np.hstack([np.eye(3), np.zeros((3, 1))])
    Cstar = P @ ellipsoid_dual_quadric(centre_cam, semi_axes, rotation) @ P.T
    ellipse = conic_to_ellipse(np.linalg.inv(Cstar))
    if ellipse is None:
        raise ValueError("the ellipsoid's outline is not an ellipse (is it in front of the camera?)")
    return ellipse


def ellipsoid_detection(camera, centre_cam, semi_axes, rotation=None, name: str = "left",
                        residual: float = 0.0) -> Detection:
    """A perfect :class:`Detection` of an ellipsoid (camera frame) seen by ``camera``."""
    c, axes, angle = silhouette_ellipse(camera.K, centre_cam, semi_axes, rotation)
    raw = camera.project(camera.rays(c.reshape(1, 2)))[0] if np.any(camera.D) else c.copy()
    return Detection(centroid=c, semi_axes=axes, angle=float(angle),
                     perimeter=ramanujan_perimeter(axes[0], axes[1]), area=float(np.pi * axes[0] * axes[1]),
                     quality=1.0, visible_fraction=1.0, fit_residual=residual, raw_centroid=raw,
                     camera=name)
