"""Canopy point cloud from dense stereo, fused over views in the world frame and cleaned.

Per view: rectify the pair, cv2.StereoSGBM disparity over the depth range the planner cares
about (``pipeline.dense``, which perception also uses for fruit without a stereo match),
triangulate in the rectified-left frame, map into the world.  Fused over views with an Open3D
voxel grid, then two clean-ups:

* **free-space carving** (the MAGALI/CITRUS principle applied to every pixel: what a camera saw
  through is empty): a fused point is dropped when other views looked *through* it — their
  depth maps hold something clearly farther at the pixel where the point projects — more often
  than they confirmed it.  This removes SGBM streaks and speckles floating in front of the
  canopy, which otherwise block the lines of sight the approaches use.
* Open3D statistical outlier removal.

Points on the mapped fruit are removed later, when the planner knows the fruit
(:func:`remove_fruit_points`): fruit are modelled as spheres, and their own stereo surface
points would otherwise block their approach and crowd their neighbours'.
"""
from __future__ import annotations

import numpy as np

from pipeline.dense import disparity_range, rectified_depth, sgbm_matcher

from .obstacles import WorkspaceError, clean_cloud


def depth_to_world(depth: np.ndarray, rect, world_T_left: np.ndarray) -> np.ndarray:
    """(N, 3) world points of the valid pixels of a rectified-left depth map (H, W)."""
    v, u = np.nonzero(np.isfinite(depth))
    z = depth[v, u].astype(float)
    pts_rect = np.column_stack([(u - rect.cx_left) * z / rect.fx, (v - rect.cy) * z / rect.fy, z])
    # X_rect = R1 · X_left  →  X_left = R1ᵀ X_rect (row vectors: x_rect @ R1)
    pts_left = pts_rect @ rect.R1
    return pts_left @ world_T_left[:3, :3].T + world_T_left[:3, 3]


def free_space_votes(points: np.ndarray, depths, poses, rect, window: int = 5,
                     tolerance: float = 0.03, disparity_sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Count, per point, the views that saw through it and the views that confirmed it.

    A view *sees through* point P when P projects inside its rectified-left image, in front of
    the camera, and the nearest depth it measured within a ``window``×``window`` neighbourhood of
    that pixel is farther than P by more than ``tolerance + 3 σ_z`` (σ_z = z²/(f·B) ·
    ``disparity_sigma``): the line of sight through P was free.  Taking the nearest depth in a
    window keeps points at leaf edges from being carved by the gap next to them.  It *confirms* P
    when a measured depth in the window lies within that band.  Pixels without a match abstain.

    Parameters
    ----------
    points : (N, 3) world points, metres.
    depths : list of (H, W) rectified-left depth maps, metres (NaN = no match).
    poses : list of 4×4 world_T_left, one per depth map.
    rect : pipeline.rig.Rectification of the rig.

    Returns
    -------
    (see_through (N,) int, confirm (N,) int)
    """
    import cv2

    pts = np.asarray(points, float).reshape(-1, 3)
    see_through = np.zeros(len(pts), int)
    confirm = np.zeros(len(pts), int)
    kernel = np.ones((window, window), np.uint8)
    fb = rect.fx * rect.baseline
    for depth, T in zip(depths, poses):
        near = np.where(np.isfinite(depth), depth, np.float32(1e6)).astype(np.float32)
        far = np.where(np.isfinite(depth), depth, np.float32(-1e6)).astype(np.float32)
        near = cv2.erode(near, kernel)     # nearest measured depth in the window
        far = cv2.dilate(far, kernel)      # farthest measured depth in the window
        pl = (pts - T[:3, 3]) @ T[:3, :3]  # world → left camera
        pr = pl @ rect.R1.T                # left → rectified left
        z = pr[:, 2]
        front = z > 0.05
        u = np.full(len(pts), -1)
        v = np.full(len(pts), -1)
        u[front] = np.round(rect.fx * pr[front, 0] / z[front] + rect.cx_left).astype(int)
        v[front] = np.round(rect.fy * pr[front, 1] / z[front] + rect.cy).astype(int)
        h, w = depth.shape
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.flatnonzero(inside)
        zn, zf, zp = near[v[idx], u[idx]], far[v[idx], u[idx]], z[idx]
        band = tolerance + 3.0 * zp ** 2 / fb * disparity_sigma
        measured = zn < 1e5
        see_through[idx] += (measured & (zn > zp + band)).astype(int)
        confirm[idx] += (measured & (zn <= zp + band) & (zf >= zp - band)).astype(int)
    return see_through, confirm


#: The canopy cloud's default depth range, metres: a canopy scanned from about a metre (the
#: simulator's canopy scenario); a session's working_distance widens it (cloud_depth_range).
CLOUD_DEPTH_M = (0.5, 2.5)


def cloud_depth_range(working_distance=None) -> tuple[float, float]:
    """The depth range the canopy cloud searches for a session's ``working_distance`` (near, far)
    of its fruit, metres: :data:`CLOUD_DEPTH_M`, widened to reach the nearest fruit and half a
    metre behind the farthest (the leaves they hang in). None: :data:`CLOUD_DEPTH_M`."""
    lo, hi = CLOUD_DEPTH_M
    if working_distance is None:
        return lo, hi
    near, far = (float(x) for x in working_distance)
    return min(lo, near), max(hi, far + 0.5)


def canopy_cloud_from_session(session, views=None, voxel: float = 0.01, min_depth: float | None = None,
                              max_depth: float | None = None, block_size: int = 5, carve: bool = True,
                              progress_desc: str = "dense stereo") -> np.ndarray:
    """Canopy point cloud from dense stereo over a session's rectified pairs, world frame.

    Parameters
    ----------
    session : pipeline.session.Session (stereo rig required).
    views : iterable of view ids or View objects; default all views.
    voxel : Open3D voxel size of the fused cloud, metres.
    min_depth, max_depth : depth range searched by SGBM and kept, metres; None: that of
        :func:`cloud_depth_range` for the session's ``working_distance``.
    block_size : SGBM block size, pixels.
    carve : drop points that more views saw through than confirmed (:func:`free_space_votes`).

    Returns
    -------
    (N, 3) float array, metres (fruit surfaces included: see :func:`remove_fruit_points`).
    """
    from pipeline import rig as rigmod
    from pipeline.progress import progress

    rig = session.rig
    if not rig.is_stereo:
        raise WorkspaceError(f"session {session.root}: dense stereo needs a stereo rig (no right camera)")
    default_min, default_max = cloud_depth_range(getattr(session, "working_distance", None))
    min_depth = default_min if min_depth is None else min_depth
    max_depth = default_max if max_depth is None else max_depth
    if not 0 < min_depth < max_depth:
        raise WorkspaceError(f"dense stereo depth range ({min_depth}, {max_depth}) m is empty")
    if views is None:
        chosen = list(session.views)
    else:
        by_id = {v.id: v for v in session.views}
        try:
            chosen = [by_id[v] if isinstance(v, str) else v for v in views]
        except KeyError as e:
            raise WorkspaceError(f"session {session.root}: no view {e.args[0]!r}") from None
    rect = rigmod.rectify(rig)
    d_min, n_disp = disparity_range(rect.fx * rect.baseline, min_depth, width=rect.image_size[0])
    matcher = sgbm_matcher(d_min, n_disp, block_size)
    depths, poses, clouds = [], [], []
    for view in progress(chosen, desc=progress_desc):
        depth = rectified_depth(view.load_left(), view.load_right(), rect, matcher, pad=d_min + n_disp)
        depth[(depth < min_depth) | (depth > max_depth)] = np.nan
        depths.append(depth)
        poses.append(np.asarray(view.world_T_left, float))
        # per-view voxel down-sampling keeps the fusion cheap
        clouds.append(clean_cloud(depth_to_world(depth, rect, poses[-1]), voxel=voxel,
                                  nb_neighbors=1_000_000_000))
    if not clouds:
        return np.zeros((0, 3))
    fused = clean_cloud(np.vstack(clouds), voxel=voxel, nb_neighbors=1_000_000_000)
    if carve and len(depths) > 1:
        see_through, confirm = free_space_votes(fused, depths, poses, rect)
        fused = fused[~((see_through >= 2) & (see_through > confirm))]
    return clean_cloud(fused, voxel=voxel)


def remove_fruit_points(cloud: np.ndarray, centres: np.ndarray, radii: np.ndarray,
                        margin: float = 0.015) -> np.ndarray:
    """Drop cloud points within ``radius + margin`` of a fruit centre (fruit are spheres already).

    Parameters
    ----------
    cloud : (N, 3) points, metres.
    centres : (M, 3) fruit centres, metres.
    radii : (M,) fruit radii, metres.
    margin : stereo noise and the fruit's flattening beyond the sphere radius, metres.
    """
    pts = np.asarray(cloud, float).reshape(-1, 3)
    centres = np.asarray(centres, float).reshape(-1, 3)
    if len(pts) == 0 or len(centres) == 0:
        return pts
    from scipy.spatial import cKDTree

    radii = np.asarray(radii, float).reshape(-1)
    reach = float(radii.max() + margin)
    d, k = cKDTree(centres).query(pts, k=min(4, len(centres)), distance_upper_bound=reach)
    d, k = d.reshape(len(pts), -1), k.reshape(len(pts), -1)
    valid = k < len(centres)
    r = np.where(valid, radii[np.minimum(k, len(centres) - 1)], 0.0)
    return pts[~np.any(valid & (d < r + margin), axis=1)]
