"""Synthetic canopy for planner tests and benchmarks (no images: points and map fruits only).

A crown ellipsoid (z up) filled with leaves (clusters of points); fruit in the outer shell on
the side the rig works from; the rig scans along a serpentine of view positions at a fixed
stand-off.  Every fruit lists the camera centres that saw it, and the foliage on those lines
of sight is cleared (a seen fruit has a free line of sight — the MAGALI/CITRUS principle).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion.model import MapFruit


@dataclass
class SyntheticCanopy:
    fruits: list            # MapFruit, ids in detection (scan) order of first sighting
    canopy: np.ndarray      # (N, 3) leaf points, metres
    view_centres: np.ndarray  # (V, 3) camera centres in scan order
    start: np.ndarray       # (3,) robot start position
    crown_centre: np.ndarray
    crown_axes: np.ndarray


def _in_ellipsoid(p, c, axes):
    return np.sum(((p - c) / axes) ** 2, axis=-1)


def _seg_dist(points, a, b):
    """Distance of points (N,3) to segment a-b."""
    ab = b - a
    t = np.clip(((points - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def make_canopy(n_fruits: int = 50, seed: int = 0, n_leaves: int = 2500, pts_per_leaf: int = 12,
                crown_centre=(0.0, 0.0, 1.6), crown_axes=(0.9, 0.9, 0.8), standoff: float = 0.9,
                los_clear_radius: float = 0.07, fruit_radius: float = 0.041) -> SyntheticCanopy:
    """Random canopy with ``n_fruits`` fruit on the +x side of the crown.

    The rig's views sit on a serpentine over azimuth −75°…75° (columns) and three heights,
    ``standoff`` metres outside the crown surface.
    """
    rng = np.random.default_rng(seed)
    c = np.asarray(crown_centre, float)
    axes = np.asarray(crown_axes, float)

    # views: serpentine over columns of azimuth, rows of height (scan order)
    az_cols = np.radians(np.linspace(-75, 75, 7))
    heights = np.array([-0.45, 0.0, 0.45])
    views = []
    for j, az in enumerate(az_cols):
        rows = heights if j % 2 == 0 else heights[::-1]
        for h in rows:
            d = np.array([np.cos(az), np.sin(az), 0.0])
            views.append(c + d * (axes[0] + standoff) + np.array([0, 0, h]))
    views = np.array(views)

    # fruits: outer shell (normalised radius 0.8–0.97), visible side, no overlaps
    centres = []
    while len(centres) < n_fruits:
        az = rng.uniform(np.radians(-70), np.radians(70))
        el = rng.uniform(np.radians(-40), np.radians(45))
        s = rng.uniform(0.80, 0.95)
        p = c + axes * s * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        if all(np.linalg.norm(p - q) > 2.6 * fruit_radius for q in centres):
            centres.append(p)
    centres = np.array(centres)

    # leaves: clusters of points spread through the crown, denser toward the surface
    u = rng.normal(size=(n_leaves, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    s = rng.uniform(0.35, 1.0, (n_leaves, 1)) ** 0.5
    leaf_c = c + u * s * axes
    normals = rng.normal(size=(n_leaves, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    offs = rng.normal(scale=0.018, size=(n_leaves, pts_per_leaf, 3))
    offs -= (offs @ normals[:, :, None]) * normals[:, None, :]   # flat leaves
    canopy = (leaf_c[:, None, :] + offs).reshape(-1, 3)

    # which views saw which fruit: within 60° of the view axis (towards the crown centre)
    seen = []
    for p in centres:
        ok = []
        for vi, v in enumerate(views):
            axis = (c - v) / np.linalg.norm(c - v)
            ray = (p - v) / np.linalg.norm(p - v)
            # a view sees a fruit if it is in the field of view and on the near side of the crown
            if ray @ axis > np.cos(np.radians(30)) and np.linalg.norm(p - v) < np.linalg.norm(c - v):
                ok.append(vi)
        if not ok:
            ok = [int(np.argmin(np.linalg.norm(views - p, axis=1)))]
        seen.append(ok)

    # clear leaves that would touch fruit bodies or block the lines of sight of the sightings
    keep = np.ones(len(canopy), bool)
    for p, vis in zip(centres, seen):
        keep &= np.linalg.norm(canopy - p, axis=1) > fruit_radius + 0.005
        for vi in vis:
            keep &= _seg_dist(canopy, p, views[vi]) > los_clear_radius
    canopy = canopy[keep]

    first = np.array([min(v) for v in seen])
    order = np.lexsort((rng.permutation(n_fruits), first))   # tie-break inside a view: random
    fruits = []
    for rank, i in enumerate(order):
        vis = seen[i]
        fruits.append(MapFruit(
            id=f"F{rank:04d}", position=centres[i].copy(), covariance=np.eye(3) * 0.005 ** 2,
            status="confirmed", n_views=len(vis), first_seen=f"v{min(vis):03d}",
            last_seen=f"v{max(vis):03d}", seen_from=views[vis].copy(), radius=fruit_radius))
    start = c + np.array([axes[0] + standoff, 0.0, -0.6])
    return SyntheticCanopy(fruits=fruits, canopy=canopy, view_centres=views, start=start,
                           crown_centre=c, crown_axes=axes)
