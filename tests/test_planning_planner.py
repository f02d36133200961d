"""Picking plans on synthetic canopies: validity, length vs scan order, picked/empty/unreachable."""
import dataclasses

import numpy as np
import pytest

from fusion.model import MapFruit
from planning.obstacles import Workspace
from planning.planner import Plan, PickingPlanner, PlannerConfig, plan_picking, scan_order_ids
from planning.synthetic import make_canopy


@pytest.fixture(scope="module")
def canopy50():
    return make_canopy(50, seed=0)


@pytest.fixture(scope="module")
def planned50(canopy50):
    ws = Workspace(canopy=canopy50.canopy, ee_radius=0.03)
    planner = PickingPlanner(ws, PlannerConfig(tsp_time=0.2))
    plan = planner.plan(canopy50.fruits, canopy50.start, compare=True)
    return planner, ws, plan


def _others_ok(ws, plan):
    """Dense check (5 mm) of every leg with every fruit body and the canopy as obstacles."""
    return all(ws.path_free(leg.waypoints, 0.005) for leg in plan.legs)


def test_50_fruit_plan_valid_and_shorter_than_scan_order(canopy50, planned50):
    planner, ws, plan = planned50
    assert sorted(plan.order + [i for i, _ in plan.skipped]) == sorted(f.id for f in canopy50.fruits)
    assert len(plan.order) >= 45
    assert _others_ok(ws, plan)
    # legs connect: each leg starts where the previous ended
    pts = [plan.start] + [plan.approaches[i].pregrasp for i in plan.order]
    for leg, a, b in zip(plan.legs, pts[:-1], pts[1:]):
        assert np.allclose(leg.waypoints[0], a) and np.allclose(leg.waypoints[-1], b)
    c = plan.comparison
    assert c["planned"] <= 0.75 * c["scan_order"]
    assert c["planned"] <= c["greedy"] + 1e-9
    assert plan.total_length <= c["planned"] + 1e-6   # simplification only shortens
    # final approaches are free when the target (and its leaves) are excluded
    from planning.approach import target_exclusion
    byid = {f.id: f for f in canopy50.fruits}
    for i in plan.order:
        a = plan.approaches[i]
        assert ws.segment_free(a.pregrasp, a.grasp, exclude=target_exclusion(byid[i], planner.config.approach_distance))


def test_replan_after_pick_reuses_cache_and_skips_picked(canopy50, planned50):
    planner, ws, plan = planned50
    picked = plan.order[0]
    fruits = [dataclasses.replace(f, status="picked") if f.id == picked else f for f in canopy50.fruits]
    p2 = planner.replan_after_pick(plan, picked, fruits)
    assert picked not in p2.order and len(p2.order) == len(plan.order) - 1
    assert p2.timings["cached_pairs"] > 0 and p2.timings.get("blocked_pairs", 0) == 0
    assert np.allclose(p2.start, plan.approaches[picked].pregrasp)
    assert _others_ok(ws, p2)


def test_moved_fruit_invalidates_nearby_legs(canopy50):
    ws = Workspace(canopy=canopy50.canopy, ee_radius=0.03)
    fr = canopy50.fruits[:15]
    planner = PickingPlanner(ws)
    p1 = planner.plan(fr, canopy50.start)
    # move one fruit onto the middle of a straight leg: that leg must not be reused
    leg = next(l for l in p1.legs if l.method == "straight" and l.length > 0.3)
    mid = 0.5 * (leg.waypoints[0] + leg.waypoints[-1])
    moved_id = next(i for i in p1.order if i not in (leg.start, leg.end))
    fr2 = [dataclasses.replace(f, position=mid + np.array([0, 0, 0.0])) if f.id == moved_id else f for f in fr]
    p2 = planner.plan(fr2, canopy50.start)
    assert _others_ok(ws, p2)


def test_picked_fruit_never_visited(canopy50):
    fr = [dataclasses.replace(f, status="picked") if k % 3 == 0 else f for k, f in enumerate(canopy50.fruits[:12])]
    ws = Workspace(canopy=canopy50.canopy, ee_radius=0.03)
    plan = plan_picking(fr, ws, canopy50.start)
    picked = {f.id for f in fr if f.status == "picked"}
    assert not picked & set(plan.order)
    assert not picked & {l.end for l in plan.legs}
    assert len(plan.order) + len(plan.skipped) == 8


def test_empty_map_gives_empty_valid_plan(tmp_path):
    plan = plan_picking([], Workspace(), start=[0, 0, 0])
    assert plan.order == [] and plan.legs == [] and plan.total_length == 0.0 and plan.skipped == []
    back = Plan.from_json(plan.to_json())
    assert back.order == [] and back.total_length == 0.0


def test_fruit_inside_obstacle_is_skipped_with_reason(canopy50):
    rng = np.random.default_rng(4)
    buried = np.array([1.2, 0.0, 2.6])
    u = rng.normal(size=(15000, 3))
    blob = buried + u / np.linalg.norm(u, axis=1, keepdims=True) * 0.3 * rng.uniform(0, 1, (15000, 1)) ** (1 / 3)
    fr = list(canopy50.fruits[:8]) + [MapFruit("BURIED", buried, np.eye(3) * 1e-5, "confirmed", 1, "v000", "v000",
                                                 np.array([[2.5, 0.0, 2.6]]), 0.041)]
    ws = Workspace(canopy=np.vstack([canopy50.canopy, blob]), ee_radius=0.03)
    plan = plan_picking(fr, ws, canopy50.start)
    reasons = dict(plan.skipped)
    assert "BURIED" in reasons and "no collision-free approach" in reasons["BURIED"]
    assert "BURIED" not in plan.order and len(plan.order) == 8


def test_return_to_start_and_drop_options(canopy50):
    fr = canopy50.fruits[:8]
    ws = Workspace(canopy=canopy50.canopy, ee_radius=0.03)
    closed = plan_picking(fr, ws, canopy50.start, config=PlannerConfig(return_to_start=True))
    assert closed.legs[-1].end == "start" and np.allclose(closed.legs[-1].waypoints[-1], canopy50.start)
    drop = canopy50.start + np.array([0.3, 0.3, 0.0])
    dp = plan_picking(fr, ws, canopy50.start, drop=drop)
    assert [l.end for l in dp.legs][1::2] == ["drop"] * len(dp.order)
    assert all(ws.path_free(l.waypoints, 0.005) for l in dp.legs)


def test_json_round_trip(planned50):
    _, _, plan = planned50
    back = Plan.from_json(plan.to_json())
    assert back.order == plan.order
    assert back.total_length == pytest.approx(plan.total_length)
    assert np.allclose(back.legs[3].waypoints, plan.legs[3].waypoints, atol=1e-6)


def test_scan_order_uses_first_seen_then_id():
    mk = lambda i, v: MapFruit(i, np.zeros(3), np.eye(3), "confirmed", 1, v, v)  # noqa: E731
    fr = [mk("F10", "v2"), mk("F2", "v10"), mk("F1", "v2"), mk("F3", "v1")]
    assert scan_order_ids(fr) == ["F3", "F1", "F10", "F2"]


def test_approach_prefers_a_line_of_sight_that_leads_out_of_the_leaves():
    """A pre-grasp point in a pocket (free, but walled in) loses to one with a free retreat."""
    from planning.approach import find_approach

    fruit = MapFruit(id="f", position=np.zeros(3), covariance=np.eye(3) * 1e-6, status="confirmed", n_views=2,
                     first_seen="v0", last_seen="v1", seen_from=np.array([[0.0, 1.0, 0.0], [0.707, 0.707, 0.0]]),
                     radius=0.041)
    g = np.linspace(-0.1, 0.1, 41)
    wall = np.array([[x, 0.2, z] for x in g for z in g])   # leaves 0.2 m in front, across the +y view
    ws = Workspace(canopy=wall, ee_radius=0.03)
    app, reason = find_approach(fruit, ws, 0.08)
    assert reason == "ok"
    assert ws.segment_free(app.pregrasp, app.pregrasp + 0.25 * app.direction)
    assert app.direction[0] > 0.6           # the 45° line of sight, not the mean or the blocked +y one
    # without the preference the first free candidate (the mean line of sight) is taken
    app0, _ = find_approach(fruit, ws, 0.08, retreat=0.0, clearance=0.0)
    assert not ws.segment_free(app0.pregrasp, app0.pregrasp + 0.25 * app0.direction)


def test_overlapping_map_fruit_do_not_block_each_other():
    """One fruit mapped twice 3.5 cm apart (bodies overlap): both stay reachable, other bodies still block."""
    def fruit(fid, p):
        return MapFruit(id=fid, position=np.asarray(p, float), covariance=np.eye(3) * 1e-6, status="confirmed",
                        n_views=2, first_seen="v0", last_seen="v1", seen_from=np.array([[0.0, -1.0, 1.0]]),
                        radius=0.04)

    twins = [fruit("a", [0.0, 0.0, 1.0]), fruit("b", [0.035, 0.0, 1.0])]
    ws = Workspace.from_fruits(twins)
    plan = PickingPlanner(ws, PlannerConfig()).plan(twins, np.array([0.0, -0.8, 1.0]))
    assert sorted(plan.order) == ["a", "b"] and not plan.skipped
    # a fruit in the way that does not overlap the target still blocks its line of sight
    from planning.approach import target_exclusion

    blocker = fruit("c", [0.0, -0.09, 1.0])
    ws3 = Workspace.from_fruits(twins + [blocker])
    assert target_exclusion(twins[0], 0.08, ws3).also_ids == ("b",)


def test_planner_drops_fruit_surface_points_from_the_cloud():
    rng = np.random.default_rng(2)
    centre = np.array([0.0, 0.0, 1.0])
    u = rng.normal(size=(300, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    leaves = np.array([[x, 0.15, z] for x in np.linspace(-0.3, 0.3, 13) for z in np.linspace(0.7, 1.3, 13)])
    cloud = np.vstack([centre + 0.046 * u, leaves])     # the fruit's own stereo surface + leaves behind it
    f = MapFruit(id="a", position=centre, covariance=np.eye(3) * 1e-6, status="confirmed", n_views=1,
                 first_seen="v0", last_seen="v0", seen_from=np.array([[0.0, -1.0, 1.0]]), radius=0.042)
    ws = Workspace(canopy=cloud, ee_radius=0.03)
    plan = PickingPlanner(ws, PlannerConfig()).plan([f], np.array([0.0, -0.6, 1.0]))
    assert plan.order == ["a"]
    assert len(ws.canopy) == len(leaves)              # surface points gone, leaves kept
    ws_keep = Workspace(canopy=cloud, ee_radius=0.03)
    PickingPlanner(ws_keep, PlannerConfig(fruit_cloud_margin=None)).plan([f], np.array([0.0, -0.6, 1.0]))
    assert len(ws_keep.canopy) == len(cloud)


def _old_segment_point_distance(w, c):
    """The per-leg formula obstacles_appeared used before it batched the legs (the reference)."""
    a, b = w[:-1], w[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", c - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - c, axis=1)))


def test_batched_leg_distances_are_bitwise_the_per_leg_ones():
    from planning.planner import _Polylines

    rng = np.random.default_rng(3)
    # legs of 2-7 waypoints, one degenerate (a repeated point), bodies near and far
    lines = [rng.uniform(-0.5, 0.5, (rng.integers(2, 8), 3)) for _ in range(300)]
    lines[7][1] = lines[7][0]
    bodies = [(rng.uniform(-0.6, 0.6, 3), float(rng.uniform(0.0, 0.06))) for _ in range(40)]
    poly = _Polylines(lines)
    for c, r in bodies:
        got = poly.distances(c)
        want = np.array([_old_segment_point_distance(w, c) for w in lines])
        assert np.array_equal(got, want)
    reach = 0.031
    for extra in (0.0, 0.05):
        old = np.array([any(_old_segment_point_distance(w, c) < r + reach + extra for c, r in bodies) for w in lines])
        assert np.array_equal(poly.near_any(bodies, reach, extra), old)
        assert 0 < old.sum() < len(lines)  # both outcomes occur
    assert _Polylines([]).near_any(bodies, reach).shape == (0,)


def test_a_reach_box_keeps_the_plan_inside_it(canopy50):
    """The arm's workspace as a box: fruit outside it are skipped with that reason, and every
    pre-grasp point, approach and leg of the plan stays inside it; a start outside it, or a box
    that is not one, is refused with an error naming it."""
    from planning.approach import in_box
    from planning.planner import PlanningInputError

    fr = canopy50.fruits[:12]
    ws = Workspace(canopy=canopy50.canopy, ee_radius=0.03)
    box = (np.array([0.0, -2.0, 0.95]), np.array([2.0, 1.0, 1.8]))  # cuts off the fruit above z = 1.8
    outside = {f.id for f in fr if not in_box(f.position, box)[0]}
    assert len(outside) == 5
    plan = plan_picking(fr, ws, canopy50.start, config=PlannerConfig(reach_box=box))
    reasons = dict(plan.skipped)
    assert {i for i, r in reasons.items() if r == "outside the reach box"} == outside
    assert not outside & set(plan.order) and len(plan.order) >= 5
    for leg in plan.legs:
        assert np.all(in_box(leg.waypoints, box)), leg
    assert all(in_box(plan.approaches[i].pregrasp, box)[0] for i in plan.order)
    assert _others_ok(ws, plan)
    # without the box the same fruit are planned
    free = plan_picking(fr, ws, canopy50.start)
    assert outside <= set(free.order)
    with pytest.raises(PlanningInputError, match="start position .* is outside the reach box"):
        plan_picking(fr, ws, canopy50.start + [0.0, 0.0, 1.0], config=PlannerConfig(reach_box=box))
    with pytest.raises(PlanningInputError, match="reach box .* min < max"):
        plan_picking(fr, ws, canopy50.start, config=PlannerConfig(reach_box=(box[1], box[0])))
