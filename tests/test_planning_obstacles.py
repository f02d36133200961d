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



def test_paths_stay_in_the_reach_box():
    """The same wall: a reach box that leaves the gap over its top gives a detour inside the box;
    one that closes every gap gives no path at all, rather than one through the arm's limits."""
    from planning.approach import in_box

    g = np.linspace(-0.4, 0.4, 60)
    Y, Z = np.meshgrid(g, g)
    ws = Workspace(canopy=np.c_[np.zeros(Y.size), Y.ravel(), Z.ravel()], ee_radius=0.03)
    a, b = np.array([-0.3, 0.0, 0.0]), np.array([0.3, 0.0, 0.0])
    bounds = (np.array([-0.6, -0.7, -0.7]), np.array([0.6, 0.7, 0.7]))
    over_the_top = (np.array([-0.6, -0.3, -0.2]), np.array([0.6, 0.3, 0.7]))
    pp = PathPlanner(ws, bounds=bounds, reach_box=over_the_top)
    assert np.allclose(pp.lo, over_the_top[0]) and np.allclose(pp.hi, over_the_top[1])
    res = pp.rrt_connect(a, b, 1.0)
    assert res is not None and ws.path_free(res.waypoints, 0.005)
    assert np.all(in_box(res.waypoints, over_the_top)) and res.waypoints[:, 2].max() > 0.4
    closed = (np.array([-0.6, -0.3, -0.3]), np.array([0.6, 0.3, 0.3]))
    assert PathPlanner(ws, bounds=bounds, reach_box=closed).rrt_connect(a, b, 0.3) is None

@pytest.mark.parametrize("ee_radius", [0.03, 0.09])
def test_occupancy_grid_is_conservative_up_to_its_edges(ee_radius):
    # a free voxel must mean a free position, also next to obstacles just outside the grid's box
    # (the grid once dropped canopy points more than a few cells outside it, which an
    # end-effector wider than the fruit still reached)
    rng = np.random.default_rng(6)
    lo, hi = np.zeros(3), np.full(3, 0.5)
    canopy = rng.uniform(-0.15, 0.65, (3000, 3))
    canopy = canopy[np.any((canopy < lo) | (canopy > hi), axis=1)]
    # on the low-x side only a sparse layer 6.5–9 cm outside the box (the band the grid once dropped)
    canopy = canopy[canopy[:, 0] > 0.0]
    layer = np.column_stack([rng.uniform(-0.09, -0.065, 300), rng.uniform(0, 0.5, (300, 2))])
    ws = Workspace(canopy=np.vstack([canopy, layer]), ee_radius=ee_radius)
    ws.set_fruits(["a"], [np.full(3, 0.25)], [0.04])
    voxel = 0.01
    grid = ws.occupancy_grid(lo, hi, voxel, inflate=0.0)
    pts = rng.uniform(lo, hi - 1e-9, (20000, 3))
    free_in_grid = ~grid[tuple(np.floor((pts - lo) / voxel).astype(int).T)]
    hit = ws.in_collision(pts[free_in_grid])
    assert free_in_grid.any() and not hit.any()


def test_validity_checker_answers_as_the_occupancy_grid():
    # the OMPL callback reads the grid from bytes with Python floats; it must answer exactly as
    # indexing the numpy grid with numpy arithmetic does (the callback's form before)
    rng = np.random.default_rng(4)
    wall = rng.uniform(-0.3, 0.3, (400, 3))
    ws = Workspace(canopy=wall, ee_radius=0.03)
    lo, hi = np.array([-0.5, -0.4, -0.6]), np.array([0.5, 0.45, 0.6])
    pp = PathPlanner(ws, bounds=(lo, hi))
    valid = pp._make_validity_checker()
    grid, glo, v = pp.grid, pp.lo.copy(), pp.voxel
    assert 0.05 < grid.mean() < 0.95  # both answers occur

    def before(state):
        i, j, k = (int((state[a] - glo[a]) / v) for a in range(3))
        if not (0 <= i < grid.shape[0] and 0 <= j < grid.shape[1] and 0 <= k < grid.shape[2]):
            return False
        return not grid[i, j, k]

    states = rng.uniform(lo - 0.05, hi + 0.05, (20000, 3))
    states[:50] = glo + v * rng.integers(0, 40, (50, 3))  # exactly on voxel boundaries
    assert [valid(list(s)) for s in states] == [bool(before(s)) for s in states]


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


def _spaced_fruit(n_side=4, spacing=0.1, radius=0.04):
    g = np.arange(n_side) * spacing
    centres = np.array([[x, y, z] for x in g for y in g for z in g[:2]], float)
    return [f"F{i:02d}" for i in range(len(centres))], centres, np.full(len(centres), radius)


def test_fruit_hits_with_exclusions_match_brute_force_and_follow_changes():
    """One tree of all fruit serves every exclusion (the k nearest kept fruit decide), and the
    kept trees follow the fruit bodies and the exclusion asked for."""
    rng = np.random.default_rng(2)
    ids, centres, radii = _spaced_fruit()
    ws = Workspace(canopy=rng.uniform(-0.1, 0.4, (2000, 3)), fruit_ids=ids, fruit_centres=centres,
                   fruit_radii=radii, ee_radius=0.03)
    q = rng.uniform(-0.05, 0.35, (1500, 3))

    def brute_fruit(exclude_ids):
        d = np.linalg.norm(q[:, None] - ws.fruit_centres[None], axis=2)
        kept = np.array([fid not in exclude_ids for fid in ws.fruit_ids])
        return np.any((d < ws.fruit_radii + ws.ee_radius) & kept, axis=1)

    for target in ("F05", "F12"):
        i = ids.index(target)
        ex = Exclusion(target, centres[i], 0.12, also_ids=(ids[i + 1],))
        assert np.array_equal(ws.fruit_hits(q, ex), brute_fruit({target, ids[i + 1]}))
        assert np.array_equal(ws.fruit_hits(q, target), brute_fruit({target}))
        outside = np.linalg.norm(ws.canopy - ex.centre, axis=1) > ex.radius
        canopy_hit = np.any(np.linalg.norm(q[:, None] - ws.canopy[outside][None], axis=2) < ws.ee_radius, axis=1)
        assert np.array_equal(ws.in_collision(q, ex), canopy_hit | brute_fruit({target, ids[i + 1]}))
    assert np.array_equal(ws.fruit_hits(q), brute_fruit(set()))
    ws.set_fruits(ids, centres + [0.02, 0.0, 0.0], radii)   # moved: the tree must follow
    assert np.array_equal(ws.fruit_hits(q), brute_fruit(set()))
    ws.remove_fruit("F00")
    assert np.array_equal(ws.fruit_hits(q), brute_fruit(set()))
    assert not ws.fruit_hits(q, Exclusion("F01", centres[1], 0.1, also_ids=tuple(ws.fruit_ids))).any()


def test_segments_free_finds_the_same_blocked_segments_as_every_sample():
    """The coarse-then-fine query answers as a query of every sample would, with fruit bodies
    and an exclusion too."""
    rng = np.random.default_rng(3)
    ids, centres, radii = _spaced_fruit()
    ws = Workspace(canopy=rng.uniform(-0.2, 0.5, (1500, 3)), fruit_ids=ids, fruit_centres=centres,
                   fruit_radii=radii, ee_radius=0.02)
    A = rng.uniform(-0.3, 0.6, (300, 3))
    B = np.vstack([rng.uniform(-0.3, 0.6, (150, 3)), A[150:] + rng.normal(0, 0.03, (150, 3))])
    ex = Exclusion("F05", centres[5], 0.12)
    for exclude in (None, ex):
        every = np.array([ws.segment_free(a, b, exclude=exclude) for a, b in zip(A, B)])
        assert 0 < every.sum() < len(every)
        assert np.array_equal(ws.segments_free(A, B, exclude=exclude), every)
    pp = PathPlanner(ws, bounds=(-np.ones(3) * 0.7, np.ones(3) * 0.7))
    assert np.array_equal(pp.segments_free(A, B), np.array([ws.segment_free(a, b) for a, b in zip(A, B)]))


def test_approach_search_stops_early_with_the_exhaustive_choice():
    """find_approach stops at the first stand-off factor that holds a candidate of the top score;
    that is the candidate a search of every candidate (factor-major order, first of the best
    score) picks, including when it must settle for a tight one or finds none."""
    from planning.approach import Approach, candidate_directions
    from planning.synthetic import make_canopy

    def exhaustive(fruit, ws, approach_distance=0.08, step=0.005, factors=(1.0, 1.5, 2.0, 3.0),
                   retreat=0.25, clearance=0.03, towards=None):
        p, r = np.asarray(fruit.position, float), float(fruit.radius)
        excl = target_exclusion(fruit, approach_distance, ws)
        dirs = np.array(candidate_directions(fruit, fallback_towards=towards))
        cand = np.tile(dirs, (len(factors), 1))
        pre = p + cand * (r + approach_distance * np.repeat(np.asarray(factors), len(dirs)))[:, None]
        ok = np.flatnonzero(~ws.in_collision(pre))
        usable = ok[ws.segments_free(pre[ok], np.broadcast_to(p, (len(ok), 3)), step, excl)]
        if not len(usable):
            return None
        score = (ws.segments_free(pre[usable], pre[usable] + cand[usable] * retreat, step).astype(int)
                 + ws.has_clearance(pre[usable], clearance).astype(int))
        k = usable[int(np.argmax(score))]
        return Approach(fruit.id, pre[k], p, cand[k]), int(score.max())

    sc = make_canopy(30, seed=1)
    outcomes = set()
    for ee in (0.03, 0.07):
        ws = Workspace.from_fruits(sc.fruits, canopy=sc.canopy, ee_radius=ee)
        for f in sc.fruits:
            got, reason = find_approach(f, ws, fallback_towards=sc.start)
            ref = exhaustive(f, ws, towards=sc.start)
            assert (got is None) == (ref is None), f.id
            if got is None:
                outcomes.add("none")
                continue
            np.testing.assert_array_equal(got.pregrasp, ref[0].pregrasp)
            assert reason == ("ok" if ref[1] == 2 else "ok (tight: no free retreat or little room)")
            outcomes.add(reason)
    assert {"ok", "none"} <= outcomes


def test_rrt_connect_to_or_from_an_occupied_point_is_refused_quietly(capfd):
    # an end inside the conservative grid's obstacles has no RRT path; OMPL must not be asked (it
    # printed "Motion planning start tree could not be initialized!", or for the goal "Unable to
    # sample any valid states for goal tree" after waiting out the whole time limit)
    g = np.linspace(-0.4, 0.4, 60)
    Y, Z = np.meshgrid(g, g)
    ws = Workspace(canopy=np.c_[np.zeros(Y.size), Y.ravel(), Z.ravel()], ee_radius=0.03)
    pp = PathPlanner(ws, bounds=(np.array([-0.6, -0.7, -0.7]), np.array([0.6, 0.7, 0.7])))
    inside, free = np.array([0.0, 0.0, 0.0]), np.array([0.3, 0.0, 0.0])
    assert not pp.state_valid(inside) and pp.state_valid(free)
    assert pp.rrt_connect(inside, free, 0.2) is None
    assert pp.rrt_connect(free, inside, 2.0) is None   # OMPL waited out these 2 s
    err = capfd.readouterr().err
    assert "start tree" not in err and "goal tree" not in err
    assert pp.rrt_connect(np.array([-0.3, 0.0, 0.0]), free, 1.0) is not None
    # the same for a single query on the roadmap (PathPlanner.roadmap_path, and so plan())
    pp.build_roadmap(max_milestones=200)
    assert pp.roadmap_path(inside, free, 1.0) is None and pp.roadmap_path(free, inside, 1.0) is None
    out, err = capfd.readouterr()
    assert "valid initial states" not in out + err and "valid goal states" not in out + err
