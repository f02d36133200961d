"""Collision-free end-effector paths in ℝ³ with OMPL 2.x.

* A straight segment is used whenever it is free (checked densely, ≤ ``step`` m).
* Single queries: RRT-Connect, then OMPL's PathSimplifier.
* Many queries (a cost matrix): one PRM* roadmap grown once and reused — the endpoints are
  linked to their nearest roadmap vertices and all-pairs costs come from Dijkstra over the
  roadmap graph (scipy.sparse.csgraph); single PRM* queries reuse it via ``clearQuery``.
* Every returned path is validated densely at ≤ ``step`` metres against the exact obstacle
  model before it is returned.

OMPL checks motions at a coarse resolution ``h`` (``ompl_resolution``) against obstacles
inflated by ``h/2``: every point of a motion lies within ``h/2`` of a checked state, so a
motion OMPL accepts is free for the true end-effector radius.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .obstacles import Workspace, any_hit_per_segment, densify, polyline_length


_SEEDED = False


@dataclass
class PathResult:
    """A validated path: ``waypoints`` (K, 3) metres, ``length`` metres, ``method`` used."""

    waypoints: np.ndarray
    length: float
    method: str  # 'straight' | 'roadmap' | 'rrtconnect' | 'prmstar'


class PathPlanner:
    """Plans end-effector paths through a :class:`Workspace`.

    Parameters
    ----------
    workspace : obstacles.
    bounds : (lo, hi) (3,) arrays of the state space box; default workspace bounds + 0.3 m.
    reach_box : (lo, hi) (3,) corners of the arm's workspace, world metres, or None; the state
        space is cut to it, so no path leaves it (a straight leg between two points in it stays
        in it too: the box is convex).
    step : dense validation step, metres (≤ 0.005).
    ompl_resolution : OMPL motion-check spacing, metres (obstacles inflated by half of it).
    seed : OMPL RNG seed (planning is then repeatable).
    """

    def __init__(self, workspace: Workspace, bounds=None, step: float = 0.005,
                 ompl_resolution: float = 0.02, seed: int = 1, extra_points=None,
                 margin: float = 0.4, reach_box=None):
        from ompl import base as ob
        from ompl import util as ou

        ou.setLogLevel(ou.LOG_ERROR)
        global _SEEDED
        if not _SEEDED:   # OMPL accepts one global seed per process, before any sampling
            ou.RNG.setSeed(int(seed))
            _SEEDED = True
        self.ws = workspace
        self.step = float(step)
        self.inflate = 0.5 * float(ompl_resolution)
        if bounds is None:
            # The robot works in front of the canopy: a box around the endpoints and fruit
            # (not the whole crown) keeps the roadmap dense where the queries are.
            pts = [workspace.fruit_centres]
            if extra_points is not None:
                pts.append(np.asarray(extra_points, float).reshape(-1, 3))
            pts = np.vstack(pts)
            if len(pts) == 0:
                lo, hi = workspace.bounds(0.3)
            else:
                lo, hi = pts.min(0) - margin, pts.max(0) + margin
        else:
            lo, hi = (np.asarray(b, float) for b in bounds)
        if reach_box is not None:  # every state OMPL samples or checks lies where the arm reaches
            lo = np.maximum(lo, np.asarray(reach_box[0], float))
            hi = np.minimum(hi, np.asarray(reach_box[1], float))
        self.lo, self.hi = lo, hi
        # OMPL's validity callback is a Python call per state: answer it from a conservative
        # occupancy grid (one array lookup) rather than a tree search.
        self.voxel = 0.5 * float(ompl_resolution)
        self.grid = workspace.occupancy_grid(lo, hi, self.voxel, inflate=self.inflate)
        self._shape = self.grid.shape
        self.space = ob.RealVectorStateSpace(3)
        b = ob.RealVectorBounds(3)
        for i in range(3):
            b.setLow(i, float(lo[i]))
            b.setHigh(i, float(hi[i]))
        self.space.setBounds(b)
        self.si = ob.SpaceInformation(self.space)
        self._calls = [0]
        self.si.setStateValidityChecker(self._make_validity_checker())
        self.si.setStateValidityCheckingResolution(float(ompl_resolution) / self.space.getMaximumExtent())
        self.si.setup()
        self._roadmap = None      # (vertices (V,3), csr graph, planner)

    # ----------------------------------------------------------------- OMPL glue
    def _make_validity_checker(self):
        """Plain callable for OMPL.  It captures only plain values, never ``self``: a bound
        method would form a reference cycle through C++ (SpaceInformation) that Python cannot
        collect, keeping the Open3D index alive past interpreter exit."""
        # OMPL calls this some 10⁵ times per roadmap: Python floats and a bytes lookup cost half
        # what numpy scalars and array indexing do, for the same answers
        occupied = np.ascontiguousarray(self.grid, dtype=bool).tobytes()  # C order: (i·ny + j)·nz + k
        lo0, lo1, lo2 = (float(x) for x in self.lo)
        v = float(self.voxel)
        nx, ny, nz = (int(n) for n in self.grid.shape)
        counter = self._calls

        def valid(state) -> bool:
            counter[0] += 1
            i = int((state[0] - lo0) / v)
            j = int((state[1] - lo1) / v)
            k = int((state[2] - lo2) / v)
            if not (0 <= i < nx and 0 <= j < ny and 0 <= k < nz):
                return False
            return not occupied[(i * ny + j) * nz + k]

        return valid

    def state_valid(self, p) -> bool:
        """What OMPL's validity callback answers for position ``p`` (3,) (conservative grid)."""
        p = np.asarray(p, float)
        if not self._in_bounds(p):
            return False
        ijk = np.floor((p - self.lo) / self.voxel).astype(int)
        if np.any(ijk < 0) or np.any(ijk >= self._shape):
            return False
        return not bool(self.grid[tuple(ijk)])

    @property
    def validity_calls(self) -> int:
        return int(self._calls[0])

    def _state(self, p):
        s = self.space.allocState()
        s[0], s[1], s[2] = float(p[0]), float(p[1]), float(p[2])
        return s

    def _in_bounds(self, p) -> bool:
        return bool(np.all(p >= self.lo) and np.all(p <= self.hi))

    def _solve(self, planner, a, b, time_limit: float):
        from ompl import base as ob

        pdef = ob.ProblemDefinition(self.si)
        pdef.setStartAndGoalStates(self._state(a), self._state(b))
        obj = ob.PathLengthOptimizationObjective(self.si)
        obj.setCostThreshold(ob.Cost(np.inf))  # first solution is enough; we simplify after
        pdef.setOptimizationObjective(obj)
        planner.setProblemDefinition(pdef)
        status = planner.solve(float(time_limit))
        if not pdef.hasExactSolution():
            return None, str(status)
        path = pdef.getSolutionPath()
        return path, str(status)

    def _to_array(self, path) -> np.ndarray:
        return np.array([[path.getState(i)[j] for j in range(3)] for i in range(path.getStateCount())])

    def simplify(self, waypoints: np.ndarray) -> np.ndarray:
        """Shorten a free polyline with OMPL's PathSimplifier (result re-validated by the caller).

        ``simplifyMax`` runs until the path stops improving rather than for a time budget, so a
        seeded run gives the same legs however loaded the machine is.
        """
        from ompl import geometric as og

        w = np.asarray(waypoints, float)
        if len(w) <= 2:
            return w
        path = og.PathGeometric(self.si)
        for p in w:
            path.append(self._state(p))
        og.PathSimplifier(self.si).simplifyMax(path)
        out = self._to_array(path)
        out[0], out[-1] = w[0], w[-1]
        return out

    # ----------------------------------------------------------------- validation
    def validate(self, waypoints, exclude=None) -> bool:
        """Dense check (≤ ``step`` m) of a polyline against the exact obstacle model."""
        return self.ws.path_free(waypoints, step=self.step, exclude=exclude)

    def segments_free(self, starts, ends) -> np.ndarray:
        """(S,) bool: straight segments free under dense sampling (≤ ``step`` m), exact.

        Samples in grid-free voxels are free for sure (the grid is conservative); only the
        samples near obstacles go to the exact query.
        """
        A = np.asarray(starts, float).reshape(-1, 3)
        B = np.asarray(ends, float).reshape(-1, 3)
        if len(A) == 0:
            return np.zeros(0, bool)
        n = np.maximum(1, np.ceil(np.linalg.norm(B - A, axis=1) / self.step).astype(int))
        seg = np.repeat(np.arange(len(A)), n + 1)
        first = np.concatenate([[0], np.cumsum(n + 1)[:-1]])
        t = (np.arange(len(seg)) - first[seg]) / n[seg]
        samples = A[seg] + t[:, None] * (B[seg] - A[seg])
        ijk = np.floor((samples - self.lo) / self.voxel).astype(int)
        inside = np.all((ijk >= 0) & (ijk < self._shape), axis=1)
        maybe = ~inside
        maybe[inside] = self.grid[tuple(ijk[inside].T)]
        return ~any_hit_per_segment(samples, seg, first, maybe, self.ws.in_collision, len(A))

    def straight(self, a, b) -> PathResult | None:
        a, b = np.asarray(a, float), np.asarray(b, float)
        if self.ws.segment_free(a, b, step=self.step):
            return PathResult(np.vstack([a, b]), float(np.linalg.norm(b - a)), "straight")
        return None

    def _finish(self, w, method, simplify=True) -> PathResult | None:
        if simplify:
            ws = self.simplify(w)
            # OMPL repairs a path its conservative checker rejects (e.g. a tight end point),
            # which can lengthen it: keep the simplified path only when it is shorter
            if polyline_length(ws) <= polyline_length(w) and self.validate(ws):
                w = ws
        if not self.validate(w):
            return None
        return PathResult(w, polyline_length(w), method)

    # ----------------------------------------------------------------- single queries
    def rrt_connect(self, a, b, time_limit: float = 0.5) -> PathResult | None:
        """RRT-Connect + simplification; None if no validated path within ``time_limit`` s."""
        from ompl import geometric as og

        a, b = np.asarray(a, float), np.asarray(b, float)
        if not (self._in_bounds(a) and self._in_bounds(b)):
            return None
        planner = og.RRTConnect(self.si)
        planner.setRange(0.15)
        planner.setup()
        # An end in an occupied voxel of the conservative grid (a tight approach point) has no
        # RRT path.  OMPL would find that out in solve(), print an error, and for the goal wait
        # out the whole time limit.  Checked here instead, after the planner is built, and
        # leaving OMPL's seed sequence as solve() would (it returns before drawing anything
        # for a bad start; for a bad goal it has first allocated its state sampler, which
        # takes the next seed), so every later path is the same as without the checks.
        if not self.state_valid(a):
            return None
        if not self.state_valid(b):
            self.si.allocStateSampler()
            return None
        path, _ = self._solve(planner, a, b, time_limit)
        if path is None:
            return None
        return self._finish(self._to_array(path), "rrtconnect")

    def plan(self, a, b, time_limit: float = 0.5) -> PathResult | None:
        """Straight segment if free, else the roadmap (if built), else RRT-Connect."""
        res = self.straight(a, b)
        if res is not None:
            return res
        if self._roadmap is not None:
            res = self.roadmap_path(a, b)
            if res is not None:
                return res
        return self.rrt_connect(a, b, time_limit)

    # ----------------------------------------------------------------- roadmap
    def build_roadmap(self, time_limit: float = 0.5, max_milestones: int | None = None) -> int:
        """Grow a PRM* roadmap for ``time_limit`` s; returns its vertex count.

        ``max_milestones``: grow to this many milestones instead (``time_limit`` is then only a
        safety cap), so the roadmap and the costs from it do not depend on the machine's load.
        """
        from ompl import base as ob
        from ompl import geometric as og
        from scipy.sparse import csr_matrix

        planner = og.PRMstar(self.si)
        # PRM* defers its setup (and crashes in growRoadmap) without a problem definition
        planner.setProblemDefinition(ob.ProblemDefinition(self.si))
        planner.setup()
        if max_milestones is None:
            planner.growRoadmap(float(time_limit))
        else:
            enough = ob.PlannerTerminationCondition(lambda: planner.milestoneCount() >= int(max_milestones))
            planner.growRoadmapPtc(ob.plannerOrTerminationCondition(
                enough, ob.timedPlannerTerminationCondition(max(float(time_limit), 60.0))))
        pd = ob.PlannerData(self.si)
        planner.getPlannerData(pd)
        nv = pd.numVertices()
        # one binding call per vertex and per edge list (these loops ran once per coordinate and edge)
        states = [pd.getVertex(i).getState() for i in range(nv)]
        verts = np.array([(s[0], s[1], s[2]) for s in states], float).reshape(-1, 3)
        rows, cols = [], []
        for i in range(nv):
            out = pd.getEdges(i)
            rows.extend([i] * len(out))
            cols.extend(out)
        rows, cols = np.array(rows, int), np.array(cols, int)
        w = np.linalg.norm(verts[rows] - verts[cols], axis=1) if len(rows) else np.zeros(0)
        graph = csr_matrix((w, (rows, cols)), shape=(nv, nv))
        graph = graph.maximum(graph.T)
        self._roadmap = (verts, graph, planner)
        return nv

    def _link(self, points: np.ndarray, k: int = 10, max_dist: float = 0.6):
        """Edges from each point to up to ``k`` nearest roadmap vertices with free straight links."""
        from scipy.spatial import cKDTree

        verts = self._roadmap[0]
        if len(verts) == 0:
            return [[] for _ in points]
        d, idx = cKDTree(verts).query(points, k=min(k, len(verts)), distance_upper_bound=max_dist)
        d, idx = np.atleast_2d(d), np.atleast_2d(idx)
        pi, kj = np.nonzero(idx < len(verts))
        vj = idx[pi, kj]
        ok = self.segments_free(points[pi], verts[vj])
        lonely = np.setdiff1d(np.arange(len(points)), pi[ok])
        if len(lonely) and k < 60:
            # a point in a pocket of leaves: look further for a vertex it can see
            extra = self._link(points[lonely], k=60, max_dist=max_dist)
        links = [[] for _ in points]
        for i, j, dj in zip(pi[ok], vj[ok], d[pi, kj][ok]):
            links[i].append((int(j), float(dj)))
        if len(lonely) and k < 60:
            for i, lk in zip(lonely, extra):
                links[i] = lk
        return links

    def roadmap_costs(self, points: np.ndarray, direct=None):
        """Shortest roadmap distances between all endpoint pairs.

        Returns
        -------
        dist : (P, P) metres (inf when not connected through the roadmap).
        pred : predecessor matrix over the augmented graph (for :meth:`roadmap_waypoints`).

        ``direct`` : optional (i, j, length) triples of free straight endpoint links to add.
        """
        from scipy.sparse import bmat, csr_matrix
        from scipy.sparse.csgraph import dijkstra

        verts, graph, _ = self._roadmap
        points = np.asarray(points, float).reshape(-1, 3)
        P, V = len(points), len(verts)
        links = self._link(points)
        rows, cols, w = [], [], []
        for i, lk in enumerate(links):
            for j, dj in lk:
                rows.append(i)
                cols.append(j)
                w.append(dj)
        link = csr_matrix((w, (rows, cols)), shape=(P, V))
        if direct is not None and len(direct):
            dd = np.asarray(direct, float).reshape(-1, 3)
            pp = csr_matrix((dd[:, 2], (dd[:, 0].astype(int), dd[:, 1].astype(int))), shape=(P, P))
            pp = pp.maximum(pp.T)
        else:
            pp = csr_matrix((P, P))
        aug = bmat([[pp, link], [link.T, graph]], format="csr")
        dist, pred = dijkstra(aug, directed=False, indices=np.arange(P), return_predecessors=True)
        self._aug_points = points
        return dist[:, :P], pred

    def roadmap_waypoints(self, pred, i: int, j: int) -> np.ndarray | None:
        """Polyline of the roadmap route from endpoint ``i`` to endpoint ``j`` (after roadmap_costs)."""
        verts = self._roadmap[0]
        P = len(self._aug_points)
        node, chain = j, []
        while node != i:
            if node < 0:
                return None
            chain.append(node)
            node = pred[i, node]
        chain.append(i)
        chain.reverse()
        return np.array([self._aug_points[n] if n < P else verts[n - P] for n in chain])

    def roadmap_path(self, a, b, time_limit: float = 0.2) -> PathResult | None:
        """Single query on the reused PRM* roadmap (``clearQuery`` keeps the graph)."""
        if self._roadmap is None:
            return None
        a, b = np.asarray(a, float), np.asarray(b, float)
        # as in rrt_connect: an occupied end has no path, and PRM* would print an error for it
        # (for the goal after waiting out the whole time limit)
        if not (self.state_valid(a) and self.state_valid(b)):
            return None
        planner = self._roadmap[2]
        planner.clearQuery()
        path, _ = self._solve(planner, a, b, time_limit)
        if path is None:
            return None
        return self._finish(self._to_array(path), "prmstar")

    def finish_roadmap_leg(self, waypoints) -> PathResult | None:
        """Simplify + validate a route taken from :meth:`roadmap_costs`."""
        return self._finish(np.asarray(waypoints, float), "roadmap")


def dense_samples(waypoints, step: float = 0.005) -> np.ndarray:
    """Samples every ≤ ``step`` m along a path (what validation checks)."""
    return densify(waypoints, step)
