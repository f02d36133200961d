"""Workspace model: canopy point cloud + mapped fruit bodies, and collision queries.

The end-effector is a sphere of radius ``ee_radius`` (metres).  A position ``p`` is in
collision when a canopy point lies within ``ee_radius`` of ``p`` or when the sphere overlaps
a fruit body (sphere of the fruit's radius).  A query may *exclude* the target fruit: its body
and the canopy points within ``exclude_radius`` of its centre are then ignored (the gripper
pushes the leaves touching the fruit aside on its final approach).

Collision backend (measured, see docs/planning.md): batched queries use Open3D's
``open3d.core.nns.NearestNeighborSearch`` hybrid (radius, k=1) search; single-point queries
from the OMPL validity callback use ``open3d.geometry.KDTreeFlann``.  Both are exact.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import CitrusmapError


class WorkspaceError(CitrusmapError):
    """A canopy cloud or workspace file that cannot be used."""


@dataclass
class Exclusion:
    """Ignore one target fruit: its body (by id) and canopy points within ``radius`` of ``centre``.

    ``also_ids``: further fruit bodies to ignore (map fruit overlapping the target's body).
    """

    fruit_id: str
    centre: np.ndarray
    radius: float
    also_ids: tuple = ()


@dataclass
class Workspace:
    """Obstacles for an end-effector sphere.

    Attributes
    ----------
    canopy : (N, 3) canopy points, world frame, metres (leaves, branches; may include fruit
        surfaces seen by dense stereo).
    fruit_ids : list of M fruit ids whose bodies are obstacles.
    fruit_centres : (M, 3) fruit centres, metres.
    fruit_radii : (M,) fruit body radii, metres.
    ee_radius : end-effector sphere radius, metres.
    version : incremented on every obstacle change (used by the planner's cost cache).
    """

    canopy: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    fruit_ids: list = field(default_factory=list)
    fruit_centres: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    fruit_radii: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ee_radius: float = 0.03
    version: int = 0

    def __post_init__(self):
        self.canopy = np.asarray(self.canopy, dtype=float).reshape(-1, 3)
        self.fruit_centres = np.asarray(self.fruit_centres, dtype=float).reshape(-1, 3)
        self.fruit_radii = np.asarray(self.fruit_radii, dtype=float).reshape(-1)
        self.fruit_ids = list(self.fruit_ids)
        if not (len(self.fruit_ids) == len(self.fruit_centres) == len(self.fruit_radii)):
            raise WorkspaceError("fruit_ids, fruit_centres and fruit_radii differ in length")
        if not np.all(np.isfinite(self.canopy)):
            raise WorkspaceError("canopy cloud holds non-finite points")
        # last-built search structures, keyed by what they were built from (see _fruit_tree,
        # _exclusion_shell)
        self._fruit_tree_memo: tuple = (None, None)
        self._shell_memo: tuple = (None, None)
        self._build_index()

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_fruits(cls, fruits, canopy=None, ee_radius: float = 0.03) -> "Workspace":
        """Workspace from MapFruit-like objects (``id``, ``position``, ``radius``) and a cloud."""
        fruits = list(fruits)
        return cls(canopy=np.zeros((0, 3)) if canopy is None else canopy,
                   fruit_ids=[f.id for f in fruits],
                   fruit_centres=np.array([f.position for f in fruits], float).reshape(-1, 3),
                   fruit_radii=np.array([f.radius for f in fruits], float),
                   ee_radius=ee_radius)

    def _build_index(self) -> None:
        import open3d as o3d
        import open3d.core as o3c

        self._nns = None
        self._kdflann = None
        # float32 search: a 1 µm margin keeps round-off on the conservative (collision) side
        self._search_radius = float(self.ee_radius) + 1e-6
        if len(self.canopy):
            pts = self.canopy.astype(np.float32)
            self._nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(pts))
            self._nns.hybrid_index(self._search_radius)
            self._kdflann = o3d.geometry.KDTreeFlann(
                o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.canopy)))

    def set_fruits(self, fruit_ids, centres, radii) -> None:
        """Replace the fruit bodies (cheap: the canopy index is kept)."""
        self.fruit_ids = list(fruit_ids)
        self.fruit_centres = np.asarray(centres, float).reshape(-1, 3)
        self.fruit_radii = np.asarray(radii, float).reshape(-1)
        self.version += 1

    def remove_fruit(self, fruit_id: str) -> None:
        """Drop one fruit body (e.g. after it was picked)."""
        keep = [i for i, fid in enumerate(self.fruit_ids) if fid != fruit_id]
        self.set_fruits([self.fruit_ids[i] for i in keep], self.fruit_centres[keep], self.fruit_radii[keep])

    def set_canopy(self, canopy: np.ndarray) -> None:
        """Replace the canopy cloud and rebuild its index."""
        self.canopy = np.asarray(canopy, float).reshape(-1, 3)
        self._build_index()
        self.version += 1

    def remove_canopy_near(self, centres, radii, margin: float = 0.015) -> int:
        """Drop canopy points within ``radius + margin`` of the given fruit centres; returns how many.

        Fruit are obstacles as spheres: their own dense-stereo surface points would only block
        their approach and crowd their neighbours' (see :func:`planning.cloud.remove_fruit_points`).
        """
        from .cloud import remove_fruit_points

        if len(self.canopy) == 0 or len(np.asarray(centres).reshape(-1, 3)) == 0:
            return 0
        kept = remove_fruit_points(self.canopy, centres, radii, margin)
        removed = len(self.canopy) - len(kept)
        if removed:
            self.set_canopy(kept)
        return removed

    # ----------------------------------------------------------------- queries
    def bounds(self, margin: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) axis-aligned box around canopy and fruits, grown by ``margin`` metres."""
        pts = np.vstack([self.canopy, self.fruit_centres])
        if len(pts) == 0:
            return -np.ones(3), np.ones(3)
        return pts.min(0) - margin, pts.max(0) + margin

    def canopy_hits(self, points: np.ndarray, exclude: Exclusion | None = None) -> np.ndarray:
        """(N,) bool: a canopy point lies within ``ee_radius`` of each of ``points`` (N, 3)."""
        points = np.asarray(points, float).reshape(-1, 3)
        if self._nns is None or len(points) == 0:
            return np.zeros(len(points), bool)
        import open3d.core as o3c

        if exclude is None:
            _, _, counts = self._nns.hybrid_search(o3c.Tensor(points.astype(np.float32)),
                                                   self._search_radius, 1)
            return counts.numpy().reshape(-1) > 0
        # With an exclusion the nearest point may be an ignored one: only the queries that
        # can reach the exclusion ball need more than the nearest neighbour.
        near = np.linalg.norm(points - exclude.centre, axis=1) < exclude.radius + self.ee_radius
        hits = np.zeros(len(points), bool)
        far = ~near
        if far.any():
            _, _, counts = self._nns.hybrid_search(o3c.Tensor(points[far].astype(np.float32)),
                                                   self._search_radius, 1)
            hits[far] = counts.numpy().reshape(-1) > 0
        if near.any():
            # the obstacles that matter to the near queries: canopy points outside the ignored
            # ball but within reach of it (a thin shell; searched exactly with one small tree)
            shell = self._exclusion_shell(exclude)
            if shell is not None:
                d, _ = shell.query(points[near], k=1, distance_upper_bound=self._search_radius)
                hits[near] = np.isfinite(d)
        return hits

    def _exclusion_shell(self, exclude: Exclusion):
        """cKDTree of the canopy points outside ``exclude``'s ball but within reach of it (None if
        there are none). Kept for the next call: one fruit's approach checks query it in turn."""
        key = (self.version, id(self.canopy), float(self.ee_radius), float(exclude.radius),
               np.asarray(exclude.centre, float).tobytes())
        if self._shell_memo[0] != key:
            from scipy.spatial import cKDTree

            dc = np.linalg.norm(self.canopy - exclude.centre, axis=1)
            shell = self.canopy[(dc > exclude.radius) & (dc < exclude.radius + 2.0 * self.ee_radius + 1e-6)]
            self._shell_memo = (key, cKDTree(shell) if len(shell) else None)
        return self._shell_memo[1]

    def _fruit_tree(self):
        """cKDTree of all fruit centres, rebuilt when the fruit bodies change."""
        key = (self.version, id(self.fruit_centres), len(self.fruit_centres))
        if self._fruit_tree_memo[0] != key:
            from scipy.spatial import cKDTree

            self._fruit_tree_memo = (key, cKDTree(self.fruit_centres))
        return self._fruit_tree_memo[1]

    def fruit_hits(self, points: np.ndarray, exclude: Exclusion | str | None = None) -> np.ndarray:
        """(N,) bool: the end-effector sphere at each point overlaps a (non-excluded) fruit body."""
        points = np.asarray(points, float).reshape(-1, 3)
        if len(self.fruit_centres) == 0 or len(points) == 0:
            return np.zeros(len(points), bool)
        centres, radii = self.fruit_centres, self.fruit_radii
        if isinstance(exclude, Exclusion):
            excl_ids = {exclude.fruit_id, *exclude.also_ids}
        else:
            excl_ids = set() if exclude is None else {exclude}
        excluded = np.array([fid in excl_ids for fid in self.fruit_ids], bool) if excl_ids \
            else np.zeros(len(centres), bool)
        n_kept = len(centres) - int(excluded.sum())
        if n_kept == 0:
            return np.zeros(len(points), bool)
        # Fruit bodies do not overlap, so no more than a handful can be within reach of a
        # point: the k nearest non-excluded centres decide exactly.  They are among the
        # k + (number excluded) nearest of all centres, so one tree of every fruit serves.
        k = min(n_kept, 8)
        kq = min(len(centres), k + len(centres) - n_kept)
        reach = float(radii[~excluded].max() + self.ee_radius)
        d, idx = self._fruit_tree().query(points, k=kq, distance_upper_bound=reach)
        d, idx = d.reshape(len(points), kq), idx.reshape(len(points), kq)
        valid = idx < len(centres)
        safe = np.minimum(idx, len(centres) - 1)
        valid &= ~excluded[safe]
        valid &= np.cumsum(valid, axis=1) <= k   # the k nearest non-excluded ones
        r = np.where(valid, radii[safe], 0.0)
        return np.any(valid & (d < r + self.ee_radius), axis=1)

    def in_collision(self, points: np.ndarray, exclude: Exclusion | None = None) -> np.ndarray:
        """(N,) bool: the end-effector sphere centred at each point (N, 3) touches an obstacle."""
        points = np.asarray(points, float).reshape(-1, 3)
        return self.fruit_hits(points, exclude) | self.canopy_hits(points, exclude)

    def has_clearance(self, points: np.ndarray, margin: float) -> np.ndarray:
        """(N,) bool: the end-effector sphere grown by ``margin`` m at each point (N, 3) is free.

        For a few candidate points (exact; fruit bodies and canopy, no exclusion).
        """
        points = np.asarray(points, float).reshape(-1, 3)
        ok = np.ones(len(points), bool)
        reach = self.ee_radius + margin
        for i, p in enumerate(points):
            if len(self.fruit_centres):
                d2 = np.sum((self.fruit_centres - p) ** 2, axis=1)
                if np.any(d2 < (self.fruit_radii + reach) ** 2):
                    ok[i] = False
                    continue
            if self._kdflann is not None and self._kdflann.search_hybrid_vector_3d(p, reach, 1)[0]:
                ok[i] = False
        return ok

    def is_free(self, point, inflate: float = 0.0) -> bool:
        """Single-point query (for the OMPL validity callback), obstacles grown by ``inflate`` m."""
        p = np.asarray(point, float)
        reach = self.ee_radius + inflate
        if len(self.fruit_centres):
            d2 = np.sum((self.fruit_centres - p) ** 2, axis=1)
            if np.any(d2 < (self.fruit_radii + reach) ** 2):
                return False
        if self._kdflann is not None:
            k, _, _ = self._kdflann.search_hybrid_vector_3d(p, reach, 1)
            if k:
                return False
        return True

    def occupancy_grid(self, lo, hi, voxel: float, inflate: float = 0.0):
        """Conservative occupancy grid for fast single-point checks.

        A voxel is marked occupied when any point inside it could be within
        ``ee_radius + inflate`` of a canopy point or overlap a fruit body, so a free voxel
        guarantees a free position.

        Returns
        -------
        grid : (nx, ny, nz) bool, True = occupied; index = floor((p - lo) / voxel).
        """
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        shape = np.maximum(1, np.ceil((hi - lo) / voxel).astype(int))
        # p in voxel X, obstacle point q in voxel Y: |p - q| >= |cX - cY| - 2 * half_diag
        slack = np.sqrt(3.0) * voxel
        reach_max = self.ee_radius + inflate + max([0.0, *self.fruit_radii])
        k_max = int(np.ceil((reach_max + slack) / voxel))
        # padding: an obstacle up to k_max cells outside the grid still reaches into it, and its
        # stamp, up to k_max cells further out, must not wrap; anything further out cannot reach
        pad = 2 * k_max + 1
        padded = np.zeros(shape + 2 * pad, bool)

        def stamp(centres, reach):
            if len(centres) == 0:
                return
            k = int(np.ceil((reach + slack) / voxel))
            o = np.arange(-k, k + 1)
            offs = np.stack(np.meshgrid(o, o, o, indexing="ij"), -1).reshape(-1, 3)
            offs = offs[np.linalg.norm(offs, axis=1) * voxel < reach + slack]
            cells = np.floor((centres - lo) / voxel).astype(int) + pad
            ok = np.all((cells >= k) & (cells < padded.shape - np.int64(k)), axis=1)
            flat = np.unique(np.ravel_multi_index(tuple(cells[ok].T), padded.shape))
            flat_offs = np.ravel_multi_index(tuple((offs + pad).T), padded.shape) - np.ravel_multi_index(
                (pad, pad, pad), padded.shape)
            for chunk in np.array_split(flat, max(1, len(flat) * len(flat_offs) // 4_000_000)):
                padded.flat[(chunk[:, None] + flat_offs[None]).ravel()] = True

        stamp(self.canopy, self.ee_radius + inflate)
        for c, r in zip(self.fruit_centres, self.fruit_radii):
            stamp(c[None], r + self.ee_radius + inflate)
        return padded[pad:-pad, pad:-pad, pad:-pad].copy()

    def segment_free(self, a, b, step: float = 0.005, exclude: Exclusion | None = None) -> bool:
        """True if the straight segment a→b is free, sampled every ≤ ``step`` metres (ends included)."""
        return not self.in_collision(densify([np.asarray(a, float), np.asarray(b, float)], step),
                                     exclude).any()

    def segments_free(self, starts: np.ndarray, ends: np.ndarray, step: float = 0.005,
                      exclude: Exclusion | None = None) -> np.ndarray:
        """(S,) bool: each straight segment starts[s] → ends[s] (S, 3) is free, sampled ≤ ``step`` m.

        All samples go into one batched query (the cost matrix checks thousands of segments);
        ``exclude`` applies to every segment.
        """
        A = np.asarray(starts, float).reshape(-1, 3)
        B = np.asarray(ends, float).reshape(-1, 3)
        if len(A) == 0:
            return np.zeros(0, bool)
        n = np.maximum(1, np.ceil(np.linalg.norm(B - A, axis=1) / step).astype(int))
        seg = np.repeat(np.arange(len(A)), n + 1)
        first = np.concatenate([[0], np.cumsum(n + 1)[:-1]])
        t = (np.arange(len(seg)) - first[seg]) / n[seg]
        samples = A[seg] + t[:, None] * (B[seg] - A[seg])
        return ~any_hit_per_segment(samples, seg, first, np.ones(len(samples), bool),
                                    lambda pts: self.in_collision(pts, exclude), len(A))

    def path_free(self, waypoints: np.ndarray, step: float = 0.005, exclude: Exclusion | None = None) -> bool:
        """True if the polyline (K, 3) is free under dense sampling at ≤ ``step`` metres."""
        return not self.in_collision(densify(waypoints, step), exclude).any()

    # ----------------------------------------------------------------- files
    def save_ply(self, path: str | Path) -> None:
        """Write the canopy cloud as PLY (fruit bodies live in the map, not here)."""
        write_cloud_ply(path, self.canopy)


def any_hit_per_segment(samples, seg, first, candidate, in_collision, n_segments: int,
                        coarse: int = 8) -> np.ndarray:
    """Which segments have a sample in collision, querying as few samples as it can.

    Two passes over the exact query: every ``coarse``-th sample of each segment first, then the
    other samples of only the segments still free. Most blocked segments are found in the first
    pass, and the answer is the one a query of every candidate sample gives (a segment is blocked
    when any of its samples is).

    Parameters
    ----------
    samples : (N, 3) points along the segments, segment by segment, metres.
    seg : (N,) int, the segment of each sample; ``first`` : (S,) index of each segment's first.
    candidate : (N,) bool, the samples that need the exact query (the others are free).
    in_collision : callable, (K, 3) points -> (K,) bool.
    n_segments : S.

    Returns
    -------
    (S,) bool, True for a blocked segment.
    """
    bad = np.zeros(n_segments, bool)
    on_coarse = (np.arange(len(seg)) - first[seg]) % coarse == 0

    def query(which):
        if which.any():
            np.logical_or.at(bad, seg[which], in_collision(samples[which]))

    query(candidate & on_coarse)
    query(candidate & ~on_coarse & ~bad[seg])
    return bad


def densify(waypoints, step: float) -> np.ndarray:
    """Sample a polyline (K, 3) so that consecutive samples are ≤ ``step`` metres apart."""
    w = np.asarray(waypoints, float).reshape(-1, 3)
    if len(w) < 2:
        return w.copy()
    out = [w[:1]]
    for a, b in zip(w[:-1], w[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        t = np.arange(1, n + 1)[:, None] / n
        out.append(a + t * (b - a))
    return np.vstack(out)


def polyline_length(waypoints) -> float:
    """Length of a polyline (K, 3), metres."""
    w = np.asarray(waypoints, float).reshape(-1, 3)
    return float(np.linalg.norm(np.diff(w, axis=0), axis=1).sum()) if len(w) > 1 else 0.0


def write_cloud_ply(path: str | Path, points: np.ndarray) -> None:
    """Write (N, 3) points as a PLY point cloud."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float).reshape(-1, 3)))
    if not o3d.io.write_point_cloud(str(path), pcd):
        raise WorkspaceError(f"could not write point cloud {path}")


def read_cloud_ply(path: str | Path) -> np.ndarray:
    """Read a PLY point cloud as (N, 3) float metres."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise WorkspaceError(f"point cloud file {path} not found")
    pcd = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pcd.points, float)
    if len(pts) == 0 and path.stat().st_size > 200:
        raise WorkspaceError(f"point cloud file {path} holds no readable points")
    return pts


def clean_cloud(points: np.ndarray, voxel: float = 0.01, nb_neighbors: int = 20,
                std_ratio: float = 2.0) -> np.ndarray:
    """Voxel down-sample and drop statistical outliers (Open3D); (N, 3) → (M, 3)."""
    import open3d as o3d

    pts = np.asarray(points, float).reshape(-1, 3)
    if len(pts) == 0:
        return pts
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(voxel)
    if len(pcd.points) > nb_neighbors:
        pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    return np.asarray(pcd.points, float)


CANOPY_CLOUD_NAME = "canopy"


def load_workspace_from_store(store, fruits, ee_radius: float = 0.03,
                              cloud_name: str = CANOPY_CLOUD_NAME, fruit_margin: float = 0.015) -> Workspace:
    """Workspace from a map store: its canopy cloud (if stored) + the given fruits as bodies.

    Cloud points within ``radius + fruit_margin`` of any mapped fruit that is on the tree or
    was picked are dropped (:func:`planning.cloud.remove_fruit_points`): on-tree fruit are
    obstacles as spheres already, and a picked fruit's surface points are stale.
    """
    canopy = None
    try:
        canopy = store.get_cloud(cloud_name)
    except KeyError:
        canopy = None
    if canopy is None:
        canopy = np.zeros((0, 3))
    elif fruit_margin is not None:
        from .cloud import remove_fruit_points

        known = [f for f in store.fruits(include_picked=True) if f.status != "lost"] + list(fruits)
        canopy = remove_fruit_points(np.asarray(canopy, float).reshape(-1, 3), [f.position for f in known],
                                     [f.radius for f in known], margin=fruit_margin)
    return Workspace.from_fruits(fruits, canopy=np.asarray(canopy, float).reshape(-1, 3), ee_radius=ee_radius)


def canopy_cloud_from_session(session, views=None, **options) -> np.ndarray:
    """Canopy point cloud (N, 3) from dense stereo over a session, world metres.

    See :func:`planning.cloud.canopy_cloud_from_session` (SGBM over the planner's depth range,
    fused over views, free-space carving, outlier removal).
    """
    from .cloud import canopy_cloud_from_session as _cloud

    return _cloud(session, views, **options)
