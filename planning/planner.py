"""Picking plan: approach points, leg paths, a near-optimal order, and fast replanning.

``plan_picking`` is the one-shot entry point; :class:`PickingPlanner` keeps a cost cache so
that ``replan`` after a pick or a map change reuses every still-valid cost-matrix entry.

Cache rules
-----------
* A leg's key is the pair of its endpoint positions (rounded to 0.1 mm): the cost between two
  points depends only on the points and the obstacles, so the row of a picked fruit's
  pre-grasp point is reused when the robot starts from there.
* A fruit that moves gets a new pre-grasp point → new keys; its old entries simply go unused.
* Obstacles that appear (a new or moved fruit body, or canopy points passed to
  :meth:`PickingPlanner.obstacles_changed`) invalidate the cached legs passing within reach of
  them; removed obstacles (a picked fruit) leave every cached leg valid.
* Every leg of a returned plan is re-validated densely (≤ ``step`` m) against the current
  obstacles before the plan is returned.
"""
from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import CitrusmapError

from .approach import Approach, find_approach, in_box
from .obstacles import Workspace, polyline_length
from .order import drop_order, greedy_order, path_cost, solve_order

ACTIVE_STATUSES = ("tentative", "confirmed")
#: the start and drop-off must lie within this of the box around canopy and fruit, metres: the
#: planner's voxel grid spans all of them, and a point far off (a typo, millimetres for metres)
#: would make it huge; an arm reaches a metre or two
MAX_OFFSET_M = 5.0


def placed_fruits(fruits, max_sigma_m: float) -> tuple[list, list]:
    """Split active map fruits into those placed within ``max_sigma_m`` (reported 3-D σ,
    :attr:`fusion.model.MapFruit.sigma_3d`) and the rest, as ``(placed, [(fruit, reason)])``.

    A fruit the map places only to 10–30 cm (a single-camera range of a half-seen fruit) cannot
    be reached for: the arm would approach a spot that far from it.  On the simulated canopy such
    fruit are mostly phantoms (docs/fusion-log.md, "Confirmed by σ").
    """
    placed, unplaced = [], []
    for f in fruits:
        s = f.sigma_3d
        if s <= max_sigma_m:
            placed.append(f)
        else:
            unplaced.append((f, f"not placed: σ {100 * s:.1f} cm > {100 * max_sigma_m:.1f} cm "
                                f"(look at it again, or raise --max-sigma)"))
    return placed, unplaced


@dataclass
class PlannerConfig:
    """Planner settings (metres, seconds)."""

    approach_distance: float = 0.08   # final straight approach length outside the fruit surface
    step: float = 0.005               # dense validation step
    ompl_resolution: float = 0.02     # OMPL motion-check spacing (obstacles inflated by half)
    roadmap_time: float = 0.5         # PRM* roadmap growth for the cost matrix
    roadmap_milestones: int | None = None  # grow the roadmap to this many milestones instead (repeatable under load)
    rrt_time: float = 0.5             # RRT-Connect fallback per leg
    tsp_time: float = 0.2             # fast-tsp budget (n > 12)
    replan_tsp_time: float = 0.05     # fast-tsp budget when replanning (warm cache, goal ≤ 200 ms)
    return_to_start: bool = False
    simplify: bool = True
    fruit_cloud_margin: float | None = 0.015  # drop canopy points within radius + this of a fruit (None: keep)
    seed: int = 1
    # where the end effector can go, ((xmin, ymin, zmin), (xmax, ymax, zmax)) world metres: the
    # arm's workspace as a box, like MoveIt's workspace_parameters. None: anywhere
    reach_box: tuple | None = None


@dataclass
class Leg:
    """One travel leg between two plan nodes ('start', a fruit id, or 'drop')."""

    start: str
    end: str
    waypoints: np.ndarray   # (K, 3) metres
    length: float           # metres
    method: str             # straight | roadmap | rrtconnect | prmstar | cached:<method>


@dataclass
class Plan:
    """A picking plan.

    ``legs[i]`` ends at the pre-grasp point of ``order[i]`` (or at the drop-off / start);
    each fruit adds its straight approach in and out (``2 · approach length``).
    """

    order: list = field(default_factory=list)
    approaches: dict = field(default_factory=dict)     # id -> Approach
    legs: list = field(default_factory=list)
    skipped: list = field(default_factory=list)         # [(id, reason)]
    start: np.ndarray = field(default_factory=lambda: np.zeros(3))
    drop: np.ndarray | None = None
    return_to_start: bool = False
    timings: dict = field(default_factory=dict)
    comparison: dict = field(default_factory=dict)      # order name -> total length (cost matrix)

    @property
    def leg_lengths(self) -> list[float]:
        return [leg.length for leg in self.legs]

    @property
    def travel_length(self) -> float:
        return float(sum(self.leg_lengths))

    @property
    def approach_length(self) -> float:
        return float(sum(2.0 * self.approaches[i].length for i in self.order))

    @property
    def total_length(self) -> float:
        return self.travel_length + self.approach_length

    def to_json(self) -> str:
        def vec(v):
            return None if v is None else [float(x) for x in np.asarray(v).reshape(-1)]

        doc = {
            "units": "metres",
            "order": list(self.order),
            "start": vec(self.start),
            "drop": vec(self.drop),
            "return_to_start": bool(self.return_to_start),
            "approaches": {i: {"pregrasp": vec(a.pregrasp), "grasp": vec(a.grasp), "direction": vec(a.direction),
                               "length": a.length} for i, a in self.approaches.items()},
            "legs": [{"from": l.start, "to": l.end, "length": l.length, "method": l.method,
                      "waypoints": np.asarray(l.waypoints, float).round(6).tolist()} for l in self.legs],
            "leg_lengths": self.leg_lengths,
            "travel_length": self.travel_length,
            "approach_length": self.approach_length,
            "total_length": self.total_length,
            "skipped": [{"id": i, "reason": r} for i, r in self.skipped],
            "timings": self.timings,
            "comparison": self.comparison,
        }
        return json.dumps(doc, indent=1)

    @classmethod
    def from_json(cls, text: str) -> "Plan":
        d = json.loads(text)
        arr = lambda v: None if v is None else np.asarray(v, float)  # noqa: E731
        return cls(
            order=list(d["order"]),
            approaches={i: Approach(i, arr(a["pregrasp"]), arr(a["grasp"]), arr(a["direction"]))
                        for i, a in d["approaches"].items()},
            legs=[Leg(l["from"], l["to"], arr(l["waypoints"]).reshape(-1, 3), float(l["length"]), l["method"])
                  for l in d["legs"]],
            skipped=[(s["id"], s["reason"]) for s in d["skipped"]],
            start=arr(d["start"]), drop=arr(d["drop"]), return_to_start=bool(d["return_to_start"]),
            timings=dict(d.get("timings", {})), comparison=dict(d.get("comparison", {})))


def _key(p) -> tuple:
    return tuple(np.round(np.asarray(p, float) * 1e4).astype(np.int64).tolist())


def _natural(s: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(s))]


def scan_order_ids(fruits) -> list[str]:
    """Detection (scan) order: by the view that first saw the fruit, then by id."""
    return [f.id for f in sorted(fruits, key=lambda f: (_natural(f.first_seen), _natural(f.id)))]


@dataclass
class _Entry:
    cost: float
    waypoints: np.ndarray | None   # raw route (straight: 2 points); None when unreachable
    method: str
    finished: bool = False          # simplified + validated


class _Polylines:
    """Many polylines' segments in flat arrays, for the distance from a point to each polyline.

    One body against every cached leg is then a few array operations instead of a Python call
    per leg. Each segment's distance comes from the same operations, in the same order, as in
    the per-leg loop this replaced, so the answers are bitwise the same
    (``tests/test_planning_planner.py`` checks them against that loop's formula).
    """

    def __init__(self, lines):
        # a polyline of one point is a segment from it to itself
        lines = [np.asarray(w, float).reshape(-1, 3) for w in lines]
        lines = [w if len(w) >= 2 else np.vstack([w, w]) for w in lines]
        self.n = len(lines)
        if not lines:
            return
        self.a = np.vstack([w[:-1] for w in lines])
        self.ab = np.vstack([w[1:] for w in lines]) - self.a
        self.ab2 = np.maximum(np.einsum("ij,ij->i", self.ab, self.ab), 1e-12)
        self.starts = np.cumsum([0] + [len(w) - 1 for w in lines[:-1]])

    def distances(self, c: np.ndarray) -> np.ndarray:
        """(n,) smallest distance from point c (3,) to each polyline."""
        if self.n == 0:
            return np.zeros(0)
        t = np.clip(np.einsum("ij,ij->i", c - self.a, self.ab) / self.ab2, 0, 1)
        return np.minimum.reduceat(np.linalg.norm(self.a + t[:, None] * self.ab - c, axis=1), self.starts)

    def near_any(self, bodies, margin: float, extra: float = 0.0) -> np.ndarray:
        """(n,) bool: the polyline passes within ``radius + margin + extra`` (summed in that order)
        of a body [(centre (3,), radius)]."""
        near = np.zeros(self.n, bool)
        for c, r in bodies:
            if near.all():
                break
            near |= self.distances(np.asarray(c, float)) < r + margin + extra
        return near


class PickingPlanner:
    """Plans and replans picking over one workspace, caching leg costs between calls."""

    def __init__(self, workspace: Workspace, config: PlannerConfig | None = None):
        self.ws = workspace
        self.config = config or PlannerConfig()
        self._cache: dict[tuple, _Entry] = {}
        self._paths = None            # PathPlanner, valid while obstacles were only removed
        self._paths_extent = None
        self._fruit_state: dict = {}  # id -> (centre, radius) of the bodies the cache was built with
        self._approach_cache: dict = {}

    # ------------------------------------------------------------ obstacle bookkeeping
    def _sync_fruit_bodies(self, fruits) -> list[tuple[np.ndarray, float]]:
        """Make the workspace's fruit bodies match ``fruits``; return the bodies that appeared."""
        new_state = {f.id: (np.asarray(f.position, float), float(f.radius)) for f in fruits}
        appeared = []
        for fid, (c, r) in new_state.items():
            old = self._fruit_state.get(fid)
            if old is None or np.linalg.norm(old[0] - c) > 1e-6 or abs(old[1] - r) > 1e-9:
                appeared.append((c, r))
        ws_state = {fid: (c, r) for fid, c, r in zip(self.ws.fruit_ids, self.ws.fruit_centres, self.ws.fruit_radii)}
        same = set(ws_state) == set(new_state) and all(
            np.linalg.norm(ws_state[i][0] - new_state[i][0]) < 1e-9 and abs(ws_state[i][1] - new_state[i][1]) < 1e-12
            for i in new_state)
        if not same:
            ids = list(new_state)
            self.ws.set_fruits(ids, [new_state[i][0] for i in ids], [new_state[i][1] for i in ids])
        first = not self._fruit_state
        if self.config.fruit_cloud_margin is not None:
            # a fruit's own stereo points are covered by its sphere: drop them (only ever drops,
            # so the legs already cached stay valid)
            bodies = [new_state[i] for i in new_state] if first else appeared
            if bodies:
                self.ws.remove_canopy_near([c for c, _ in bodies], [r for _, r in bodies],
                                           self.config.fruit_cloud_margin)
        if first:
            appeared = []   # first call: nothing cached yet
        self._fruit_state = new_state
        if appeared:
            self.obstacles_appeared(appeared)
        return appeared

    def obstacles_appeared(self, bodies) -> None:
        """Invalidate cached legs and approaches near new obstacles [(centre (3,), radius)]."""
        if not bodies:
            return
        reach = self.ws.ee_radius + 1e-3
        legs = [k for k, e in self._cache.items() if e.waypoints is not None]
        near = _Polylines([self._cache[k].waypoints for k in legs]).near_any(bodies, reach)
        for k, hit in zip(legs, near):
            if hit:
                del self._cache[k]
        # unreachable entries may become reachable elsewhere; new bodies do not change that,
        # but the roadmap and its grid no longer match the obstacles
        self._paths = None
        fids = [fid for fid, hit in self._approach_cache.items() if hit[1] is not None]
        near = _Polylines([np.vstack([self._approach_cache[fid][1].pregrasp, self._approach_cache[fid][1].grasp])
                           for fid in fids]).near_any(bodies, reach, 0.05)
        for fid, hit in zip(fids, near):
            if hit:
                del self._approach_cache[fid]

    def obstacles_changed(self, canopy_points: np.ndarray | None = None) -> None:
        """Canopy update: with the new points (N, 3) only nearby legs are dropped; without, all."""
        if canopy_points is None:
            self._cache.clear()
            self._approach_cache.clear()
            self._paths = None
            return
        pts = np.asarray(canopy_points, float).reshape(-1, 3)
        self.obstacles_appeared([(p, 0.0) for p in pts])

    # ------------------------------------------------------------ pieces
    def _approach(self, fruit, start):
        key = (_key(fruit.position), float(fruit.radius), self.config.approach_distance)
        hit = self._approach_cache.get(fruit.id)
        if hit is not None and hit[0] == key:
            return hit[1], hit[2]
        app, reason = find_approach(fruit, self.ws, self.config.approach_distance, self.config.step,
                                    fallback_towards=start, reach_box=self._reach_box())
        self._approach_cache[fruit.id] = (key, app, reason)
        return app, reason

    def _reach_box(self):
        """``config.reach_box`` as two (3,) arrays, or None; PlanningInputError naming it when bad."""
        box = self.config.reach_box
        if box is None:
            return None
        try:
            lo, hi = (np.asarray(c, float).reshape(3) for c in box)
        except (TypeError, ValueError):
            raise PlanningInputError(f"reach box {box!r}: expected two corners (xmin, ymin, zmin), "
                                     f"(xmax, ymax, zmax) in world metres") from None
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise PlanningInputError(f"reach box {lo.tolist()}–{hi.tolist()}: needs finite corners with "
                                     f"min < max on every axis (world metres)")
        return lo, hi

    def _path_planner(self, points):
        from .paths import PathPlanner

        pts = np.asarray(points, float).reshape(-1, 3)
        if self._paths is not None:
            lo, hi = self._paths_extent
            if np.all(pts >= lo) and np.all(pts <= hi):
                return self._paths
        self._paths = PathPlanner(self.ws, step=self.config.step, ompl_resolution=self.config.ompl_resolution,
                                  seed=self.config.seed, extra_points=pts, reach_box=self._reach_box())
        self._paths_extent = (self._paths.lo, self._paths.hi)
        return self._paths

    def _fill_costs(self, points: np.ndarray, timings: dict) -> np.ndarray:
        """Symmetric (P, P) cost matrix over ``points``; fills the cache for missing pairs."""
        P = len(points)
        keys = [_key(p) for p in points]
        C = np.zeros((P, P))
        missing = []
        for i in range(P):
            for j in range(i + 1, P):
                e = self._cache.get((keys[i], keys[j]))
                if e is None:
                    missing.append((i, j))
                else:
                    C[i, j] = C[j, i] = e.cost
        timings["cached_pairs"] = P * (P - 1) // 2 - len(missing)
        if not missing:
            return C
        t0 = time.perf_counter()
        pp = self._path_planner(points)
        timings["grid_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        I = np.array([m[0] for m in missing])
        J = np.array([m[1] for m in missing])
        free = pp.segments_free(points[I], points[J])
        timings["straight_s"] = time.perf_counter() - t0
        for i, j, ok in zip(I, J, free):
            if ok:
                w = np.vstack([points[i], points[j]])
                e = _Entry(float(np.linalg.norm(points[j] - points[i])), w, "straight", finished=True)
                self._cache[(keys[i], keys[j])] = e
                self._cache[(keys[j], keys[i])] = _Entry(e.cost, w[::-1].copy(), "straight", True)
                C[i, j] = C[j, i] = e.cost
        blocked = [(i, j) for i, j, ok in zip(I, J, free) if not ok]
        timings["blocked_pairs"] = len(blocked)
        if blocked:
            t0 = time.perf_counter()
            if pp._roadmap is None:
                pp.build_roadmap(self.config.roadmap_time, self.config.roadmap_milestones)
            direct = [(i, j, C[i, j]) for i in range(P) for j in range(i + 1, P)
                      if self._cache.get((keys[i], keys[j])) is not None
                      and self._cache[(keys[i], keys[j])].method == "straight"]
            dist, pred = pp.roadmap_costs(points, direct=direct)
            timings["roadmap_s"] = time.perf_counter() - t0
            for i, j in blocked:
                if np.isfinite(dist[i, j]):
                    w = pp.roadmap_waypoints(pred, i, j)
                    e = _Entry(float(dist[i, j]), w, "roadmap")
                else:
                    w, e = None, _Entry(np.inf, None, "unreachable")
                self._cache[(keys[i], keys[j])] = e
                self._cache[(keys[j], keys[i])] = _Entry(e.cost, None if w is None else w[::-1].copy(), e.method)
                C[i, j] = C[j, i] = e.cost
        return C

    def _rescue_unreachable(self, points: np.ndarray, C: np.ndarray, hubs: list[int], dirs) -> int:
        """RRT-Connect from each hub (start, drop-off) to the points the roadmap left unconnected.

        A pre-grasp point tight among leaves is not a valid state for OMPL's inflated obstacles:
        RRT-Connect then aims at the first roomy point straight out along the approach direction
        (``dirs[k]``) and the straight piece back in is appended.  A rescued point k gets the costs
        through the hub, C[j, k] = C[j, h] + C[h, k], with the joined routes (valid, if not
        shortest) cached: the roadmap could not link k elsewhere.  Failures are cached too.
        Updates ``C`` in place; returns the number of points rescued.
        """
        keys = [_key(p) for p in points]
        rescued = 0
        for h in hubs:
            lost = [k for k in range(1, len(points)) if k not in hubs and not np.isfinite(C[h, k])
                    and not getattr(self._cache.get((keys[h], keys[k])), "finished", False)]
            if not lost:
                continue
            pp = self._path_planner(points)
            for k in lost:
                res = self._rrt_with_escape(pp, points[h], points[k], dirs[k])
                if res is None:
                    self._cache[(keys[h], keys[k])] = _Entry(np.inf, None, "unreachable", finished=True)
                    self._cache[(keys[k], keys[h])] = _Entry(np.inf, None, "unreachable", finished=True)
                    continue
                rescued += 1
                self._cache[(keys[h], keys[k])] = _Entry(res.length, res.waypoints, res.method, True)
                self._cache[(keys[k], keys[h])] = _Entry(res.length, res.waypoints[::-1].copy(), res.method, True)
                C[h, k] = C[k, h] = res.length
                for j in range(len(points)):
                    if j in (h, k) or np.isfinite(C[j, k]) or not np.isfinite(C[j, h]):
                        continue
                    jh = self._cache.get((keys[j], keys[h]))
                    if jh is None or jh.waypoints is None:
                        continue
                    w = np.vstack([jh.waypoints, res.waypoints[1:]])
                    cost = float(C[j, h] + res.length)
                    self._cache[(keys[j], keys[k])] = _Entry(cost, w, "via:" + jh.method)
                    self._cache[(keys[k], keys[j])] = _Entry(cost, w[::-1].copy(), "via:" + jh.method)
                    C[j, k] = C[k, j] = cost
        return rescued

    def _rrt_with_escape(self, pp, a, b, direction):
        """RRT-Connect a → b; if b is too tight for OMPL, to a roomy point straight out from b."""
        if pp.state_valid(b) or direction is None:
            return pp.rrt_connect(a, b, self.config.rrt_time)
        for t in np.arange(0.01, 0.301, 0.01):
            q = b + np.asarray(direction, float) * t
            if not self.ws.segment_free(b, q, step=self.config.step):
                return None
            if pp.state_valid(q):
                res = pp.rrt_connect(a, q, self.config.rrt_time)
                if res is None:
                    return None
                w = np.vstack([res.waypoints, b])
                return type(res)(w, polyline_length(w), res.method)
        return None

    def _finish_leg(self, a_key, b_key, a, b) -> _Entry | None:
        """Simplified, densely validated route for a chosen leg (cached both ways)."""
        e = self._cache.get((a_key, b_key))
        if e is None or e.waypoints is None:
            return None
        if e.finished and self.ws.path_free(e.waypoints, self.config.step):
            return e
        res = None
        pp = self._path_planner(np.vstack([a, b]))
        if e.method == "straight":
            res = pp.straight(a, b)
        else:
            if self.config.simplify:
                res = pp.finish_roadmap_leg(e.waypoints)
            elif pp.validate(e.waypoints):
                res = pp.finish_roadmap_leg(e.waypoints)
            if res is None:
                res = pp.rrt_connect(a, b, self.config.rrt_time)
        if res is None:
            return None
        fin = _Entry(res.length, res.waypoints, res.method, finished=True)
        self._cache[(a_key, b_key)] = fin
        self._cache[(b_key, a_key)] = _Entry(res.length, res.waypoints[::-1].copy(), res.method, True)
        return fin

    # ------------------------------------------------------------ main entry
    def plan(self, fruits, start, drop=None, return_to_start: bool | None = None,
             compare: bool = False, tsp_time: float | None = None, rescue: bool = True) -> Plan:
        """Plan picking of the active fruits (status tentative/confirmed) from ``start`` (3,).

        ``rescue``: try RRT-Connect for fruit the roadmap did not connect to the start (slow;
        replanning skips it — rescued fruit keep their costs through the old start).
        """
        cfg = self.config
        ret = cfg.return_to_start if return_to_start is None else bool(return_to_start)
        t_all = time.perf_counter()
        timings: dict = {}
        fruits = list(fruits)
        active = [f for f in fruits if getattr(f, "status", "confirmed") in ACTIVE_STATUSES]
        start = np.asarray(start, float).reshape(3)
        drop = None if drop is None else np.asarray(drop, float).reshape(3)
        plan = Plan(start=start, drop=drop, return_to_start=ret, timings=timings)
        # every mapped fruit that is still on the tree is an obstacle for the others
        self._sync_fruit_bodies(active)

        box = self._reach_box()
        lo, hi = self.ws.bounds(0.0)
        for name, p in (("start", start), ("drop", drop)):
            if p is None:
                continue
            if not np.all(np.isfinite(p)):
                raise PlanningInputError(f"{name} position {p.tolist()} is not finite")
            off = float(np.linalg.norm(np.maximum(lo - p, 0.0) + np.maximum(p - hi, 0.0)))
            if off > MAX_OFFSET_M:
                raise PlanningInputError(f"{name} position {p.tolist()} is {off:.3g} m from the fruit and canopy "
                                         f"(box {np.round(lo, 3).tolist()}–{np.round(hi, 3).tolist()}); "
                                         f"expected within {MAX_OFFSET_M:g} m (world metres)")
            if self.ws.in_collision(p[None])[0]:
                raise PlanningInputError(f"{name} position {p.tolist()} is inside an obstacle")
            if box is not None and not in_box(p, box)[0]:
                raise PlanningInputError(f"{name} position {p.tolist()} is outside the reach box "
                                         f"{box[0].tolist()}–{box[1].tolist()} (world metres)")

        t0 = time.perf_counter()
        approaches, candidates = {}, []
        for f in active:
            if box is not None and not in_box(f.position, box)[0]:
                plan.skipped.append((f.id, "outside the reach box"))
                continue
            app, reason = self._approach(f, start)
            if app is None:
                plan.skipped.append((f.id, reason))
            else:
                approaches[f.id] = app
                candidates.append(f)
        timings["approach_s"] = time.perf_counter() - t0

        names = ["start"] + [f.id for f in candidates] + (["drop"] if drop is not None else [])
        points = np.array([start] + [approaches[f.id].pregrasp for f in candidates]
                          + ([drop] if drop is not None else [])).reshape(-1, 3)
        t0 = time.perf_counter()
        C = self._fill_costs(points, timings) if len(points) > 1 else np.zeros((1, 1))
        timings["cost_matrix_s"] = time.perf_counter() - t0

        n = len(candidates)
        if n:
            t0 = time.perf_counter()
            dirs = [None] + [approaches[f.id].direction for f in candidates] + ([None] if drop is not None else [])
            timings["rescued"] = (self._rescue_unreachable(points, C, [0] + ([n + 1] if drop is not None else []), dirs)
                                  if rescue else 0)
            timings["rescue_s"] = time.perf_counter() - t0
        # fruit the start (and drop-off) cannot reach are skipped

        drop_idx = n + 1 if drop is not None else None
        reachable = [k for k in range(1, n + 1) if np.isfinite(C[0, k]) and
                     (drop_idx is None or np.isfinite(C[drop_idx, k]))]
        for k in range(1, n + 1):
            if k not in reachable:
                plan.skipped.append((names[k], "no collision-free path from the start"
                                     + (" / drop-off" if drop is not None else "")))
        idx = [0] + reachable + ([drop_idx] if drop_idx is not None else [])
        sub = C[np.ix_(idx, idx)]
        m = len(reachable)

        t0 = time.perf_counter()
        if drop is None:
            budget = cfg.tsp_time if tsp_time is None else tsp_time
            sub_order = solve_order(sub, closed=ret, time_budget=budget) if m else []
        else:
            sub_order = drop_order(sub, m + 1, range(1, m + 1), closed=ret)
        timings["order_s"] = time.perf_counter() - t0
        order_nodes = [idx[k] for k in sub_order]

        if compare and m:
            plan.comparison = self._compare(sub, sub_order, names, idx, candidates, approaches, drop is not None, ret)

        # legs: start → f1 (→ drop → f2 ...) (→ start)
        t0 = time.perf_counter()
        seq = [0]
        for k in order_nodes:
            seq.append(k)
            if drop_idx is not None:
                seq.append(drop_idx)
        if ret and len(seq) > 1:
            seq.append(0)
        keys = [_key(p) for p in points]
        for a, b in zip(seq[:-1], seq[1:]):
            e = self._finish_leg(keys[a], keys[b], points[a], points[b])
            if e is None:
                raise PlanningFailure(f"no validated path for leg {names[a]} → {names[b]}")
            plan.legs.append(Leg(names[a], names[b], e.waypoints, float(e.cost), e.method))
        plan.order = [names[k] for k in order_nodes]
        plan.approaches = {i: approaches[i] for i in plan.order}
        timings["legs_s"] = time.perf_counter() - t0
        timings["total_s"] = time.perf_counter() - t_all
        return plan

    def _compare(self, sub, sub_order, names, idx, candidates, approaches, with_drop, closed) -> dict:
        """Cost-matrix lengths (with approaches) of the planned, scan and greedy orders."""
        m = len(sub) - 1 - (1 if with_drop else 0)
        appr = sum(2.0 * approaches[names[idx[k]]].length for k in range(1, m + 1))
        pos = {names[idx[k]]: k for k in range(1, m + 1)}
        scan = [pos[i] for i in scan_order_ids(candidates) if i in pos]
        greedy = greedy_order(sub[: m + 1, : m + 1])

        def length(order):
            if not with_drop:
                return path_cost(sub, order, closed) + appr
            d = m + 1
            seq = [0]
            for k in order:
                seq += [k, d]
            if closed:
                seq.append(0)
            return float(sum(sub[a, b] for a, b in zip(seq[:-1], seq[1:]))) + appr

        return {"planned": length(sub_order), "scan_order": length(scan), "greedy": length(greedy)}

    def replan_after_pick(self, plan: Plan, picked_id: str, fruits, drop=None) -> Plan:
        """Plan the rest from the picked fruit's pre-grasp point (the robot backs out to it)."""
        start = plan.approaches[picked_id].pregrasp if picked_id in plan.approaches else plan.start
        rest = [f for f in fruits if f.id != picked_id]
        return self.plan(rest, start, drop=plan.drop if drop is None else drop, return_to_start=plan.return_to_start,
                         tsp_time=self.config.replan_tsp_time, rescue=False)


class PlanningInputError(CitrusmapError):
    """A start or drop-off position the planner cannot use."""


class PlanningFailure(RuntimeError):
    """A chosen leg could not be turned into a validated path (should not happen)."""


def plan_picking(fruits, workspace: Workspace, start, drop=None, config: PlannerConfig | None = None,
                 compare: bool = False) -> Plan:
    """Plan the picking of ``fruits`` (MapFruit; picked/lost ones are ignored) from ``start``.

    Parameters
    ----------
    fruits : iterable of fusion.model.MapFruit.
    workspace : obstacles (canopy cloud; fruit bodies are set from ``fruits``).
    start : (3,) robot end-effector position, metres.
    drop : optional (3,) drop-off point visited after every fruit.
    config : PlannerConfig.
    """
    return PickingPlanner(workspace, config).plan(fruits, start, drop=drop, compare=compare)
