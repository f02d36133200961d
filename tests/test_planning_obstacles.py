"""Workspace collision queries, exclusion of the target, PLY round trip, OMPL paths."""
import numpy as np
import pytest

from fusion.model import MapFruit
from planning.approach import find_approach, target_exclusion
from planning.obstacles import Exclusion, Workspace, densify, read_cloud_ply
from planning.paths import PathPlanner


def _brute_hits(ws, pts, exclude=None):
    out = []
    for p in pts:
        d = np.linalg.norm(ws.canopy - p, axis=1)
        keep = np.ones(len(ws.canopy), bool) if exclude is None else \
            np.linalg.norm(ws.canopy - exclude.centre, axis=1) > exclude.radius
        hit = bool(np.any(d[keep] < ws.ee_radius))
        for fid, c, r in zip(ws.fruit_ids, ws.fruit_centres, ws.fruit_radii):
            if exclude is not None and fid == exclude.fruit_id:
                continue
            hit |= np.linalg.norm(p - c) < r + ws.ee_radius
        out.append(hit)
    return np.array(out)


def test_collision_queries_match_brute_force():
    rng = np.random.default_rng(0)
    ws = Workspace(canopy=rng.uniform(-0.5, 0.5, (3000, 3)), fruit_ids=["A", "B"],
                   fruit_centres=[[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]], fruit_radii=[0.04, 0.05], ee_radius=0.03)
    q = rng.uniform(-0.6, 0.6, (400, 3))
    assert np.array_equal(ws.in_collision(q), _brute_hits(ws, q))
    ex = Exclusion("A", np.zeros(3), 0.12)
    assert np.array_equal(ws.in_collision(q, ex), _brute_hits(ws, q, ex))
    assert [ws.is_free(p) for p in q[:50]] == list(~_brute_hits(ws, q[:50]))


def test_segments_free_batch_equals_single():
    rng = np.random.default_rng(1)
    ws = Workspace(canopy=rng.uniform(-0.5, 0.5, (500, 3)), ee_radius=0.02)
    A, B = rng.uniform(-0.6, 0.6, (40, 3)), rng.uniform(-0.6, 0.6, (40, 3))
    single = [ws.segment_free(a, b) for a, b in zip(A, B)]
    assert list(ws.segments_free(A, B)) == single
    pp = PathPlanner(ws, bounds=(-np.ones(3) * 0.7, np.ones(3) * 0.7))
    assert list(pp.segments_free(A, B)) == single


def test_densify_step():
    w = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.33, 0]], float)
    s = densify(w, 0.005)
    assert np.all(np.linalg.norm(np.diff(s, axis=0), axis=1) <= 0.005 + 1e-12)
    assert np.allclose(s[0], w[0]) and np.allclose(s[-1], w[-1])


def test_ply_round_trip(tmp_path):
    pts = np.random.default_rng(2).uniform(0, 1, (100, 3))
    ws = Workspace(canopy=pts)
    ws.save_ply(tmp_path / "c.ply")
    assert np.allclose(read_cloud_ply(tmp_path / "c.ply"), pts, atol=1e-6)


def test_wall_forces_planned_path_that_is_dense_valid():
    # a wall of points between a and b with a gap at the edge: the straight line is blocked
    g = np.linspace(-0.4, 0.4, 60)
    Y, Z = np.meshgrid(g, g)
    wall = np.c_[np.zeros(Y.size), Y.ravel(), Z.ravel()]
    ws = Workspace(canopy=wall, ee_radius=0.03)
    a, b = np.array([-0.3, 0.0, 0.0]), np.array([0.3, 0.0, 0.0])
    pp = PathPlanner(ws, bounds=(np.array([-0.6, -0.7, -0.7]), np.array([0.6, 0.7, 0.7])))
    assert pp.straight(a, b) is None
    res = pp.rrt_connect(a, b, 1.0)
    assert res is not None and res.method == "rrtconnect"
    assert ws.path_free(res.waypoints, 0.005)
    assert res.length > 0.6
    pp.build_roadmap(0.3)
    r2 = pp.roadmap_path(a, b)
    assert r2 is None or ws.path_free(r2.waypoints, 0.005)


def _fruit(fid, pos, seen):
    return MapFruit(fid, np.asarray(pos, float), np.eye(3) * 1e-5, "confirmed", 1, "v0", "v0",
                    np.asarray(seen, float).reshape(-1, 3), 0.04)


def test_target_and_its_leaves_are_not_obstacles_but_others_are():
    f = _fruit("T", [0, 0, 0], [[1.0, 0, 0]])
    # leaves touching the target fruit on the camera side
    leaves = np.array([[0.06, 0.0, 0.0], [0.05, 0.02, 0.0]])
    ws = Workspace.from_fruits([f], canopy=leaves, ee_radius=0.02)
    app, reason = find_approach(f, ws, approach_distance=0.08)
    assert app is not None, reason
    assert app.direction[0] > 0.9            # on the side the camera saw it from
    assert np.linalg.norm(app.pregrasp) == pytest.approx(0.12)
    assert ws.segment_free(app.pregrasp, app.grasp, exclude=target_exclusion(f, 0.08))
    assert not ws.segment_free(app.pregrasp, app.grasp)   # without the exclusion it collides
    # another fruit on the mean line of sight is an obstacle: the planner uses a single view's side
    f = _fruit("T", [0, 0, 0], [[1.0, 1.0, 0], [1.0, -1.0, 0]])
    other = _fruit("O", [0.11, 0, 0], [[1.0, 0, 0]])
    ws2 = Workspace.from_fruits([f, other], canopy=np.zeros((0, 3)), ee_radius=0.02)
    app2, _ = find_approach(f, ws2, approach_distance=0.08)
    assert app2 is not None
    assert ws2.segment_free(app2.pregrasp, app2.grasp, exclude=target_exclusion(f, 0.08))
    assert np.linalg.norm(np.cross(app2.direction, [1, 0, 0])) > 0.1   # had to go around O


def test_fruit_buried_in_foliage_has_no_approach():
    rng = np.random.default_rng(3)
    u = rng.normal(size=(20000, 3))
    blob = u / np.linalg.norm(u, axis=1, keepdims=True) * rng.uniform(0, 0.35, (20000, 1)) ** (1 / 3) * 0.35 ** (2 / 3)
    f = _fruit("B", [0, 0, 0], [[1.0, 0, 0]])
    ws = Workspace.from_fruits([f], canopy=blob, ee_radius=0.03)
    app, reason = find_approach(f, ws)
    assert app is None and "no collision-free approach" in reason
