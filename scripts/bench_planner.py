#!/usr/bin/env python
"""Planner benchmarks: TSPLIB tours, canopy plans vs scan order / greedy, collision backends.

    .venv/bin/python scripts/bench_planner.py --tsplib ../shared/data/tsplib
    .venv/bin/python scripts/bench_planner.py --canopy 25,50,100
    .venv/bin/python scripts/bench_planner.py --canopy 50 --sim      # the simulator's 'canopy' scenario + SGBM cloud
    .venv/bin/python scripts/bench_planner.py --chain 25,50,100 --reuse  # simulate → citrusmap map → plan
    .venv/bin/python scripts/bench_planner.py --backends

Prints what it measured and on what machine; no figure is hard-coded.
"""
from __future__ import annotations

import argparse
import csv
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


# ----------------------------------------------------------------------------- TSPLIB
def read_tsplib(path: Path):
    """(name, edge_weight_type, (n, 2) coords) of a TSPLIB NODE_COORD file."""
    head, coords, in_coords = {}, [], False
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line == "EOF":
            continue
        if line.startswith("NODE_COORD_SECTION"):
            in_coords = True
            continue
        if in_coords:
            parts = line.split()
            coords.append((float(parts[1]), float(parts[2])))
        elif ":" in line:
            k, v = line.split(":", 1)
            head[k.strip()] = v.strip()
    return head.get("NAME", path.stem), head.get("EDGE_WEIGHT_TYPE", "EUC_2D"), np.array(coords)


def tsplib_matrix(kind: str, xy: np.ndarray) -> np.ndarray:
    """Integer distance matrix with TSPLIB rounding (EUC_2D nint, GEO per TSPLIB)."""
    if kind == "EUC_2D":
        d = np.sqrt(((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1))
        return np.floor(d + 0.5).astype(np.int64)
    if kind == "GEO":
        PI, RRR = 3.141592, 6378.388
        deg = np.trunc(xy)
        rad = PI * (deg + 5.0 * (xy - deg) / 3.0) / 180.0
        lat, lon = rad[:, 0], rad[:, 1]
        q1 = np.cos(lon[:, None] - lon[None, :])
        q2 = np.cos(lat[:, None] - lat[None, :])
        q3 = np.cos(lat[:, None] + lat[None, :])
        d = (RRR * np.arccos(np.clip(0.5 * ((1.0 + q1) * q2 - (1.0 - q1) * q3), -1, 1)) + 1.0).astype(np.int64)
        np.fill_diagonal(d, 0)
        return d
    raise ValueError(f"unsupported EDGE_WEIGHT_TYPE {kind}")


def tour_length(d, tour):
    return int(sum(d[a, b] for a, b in zip(tour, tour[1:] + tour[:1])))


def bench_tsplib(folder: Path, budget: float, max_n: int, solver: str) -> None:
    import fast_tsp

    optima = {}
    if (folder / "optima.csv").is_file():
        with open(folder / "optima.csv") as fh:
            for row in csv.DictReader(fh):
                optima[row["name"]] = int(row["optimal_length"])
    print(f"# TSPLIB closed tours, solver={solver}, budget {budget:g} s/instance")
    print("name,n,length,optimal,gap_pct,seconds")
    for path in sorted(folder.glob("*.tsp"), key=lambda p: len(read_tsplib(p)[2])):
        name, kind, xy = read_tsplib(path)
        if len(xy) > max_n:
            continue
        d = tsplib_matrix(kind, xy)
        t0 = time.perf_counter()
        if solver == "exact" or len(xy) <= 12:
            from planning.order import held_karp
            tour = [0] + held_karp(d.astype(float), closed=True)
        elif solver == "ortools":
            tour = _ortools_tour(d, budget)
        elif solver == "greedy":
            tour = fast_tsp.greedy_nearest_neighbor(d.tolist())
        else:
            tour = fast_tsp.find_tour(d.tolist(), budget)
        dt = time.perf_counter() - t0
        L = tour_length(d, tour)
        opt = optima.get(name)
        gap = "" if opt is None else f"{100.0 * (L - opt) / opt:.2f}"
        print(f"{name},{len(xy)},{L},{'' if opt is None else opt},{gap},{dt:.3f}", flush=True)


def _ortools_tour(d, budget):
    from ortools.constraint_solver import pywrapcp, routing_enums_pb2

    n = len(d)
    mgr = pywrapcp.RoutingIndexManager(n, 1, 0)
    routing = pywrapcp.RoutingModel(mgr)
    # a transit matrix is evaluated in C++ (a Python callback costs most of the time budget)
    if hasattr(routing, "RegisterTransitMatrix"):
        cb = routing.RegisterTransitMatrix(np.asarray(d, dtype=np.int64).tolist())
    else:
        cb = routing.RegisterTransitCallback(lambda i, j: int(d[mgr.IndexToNode(i), mgr.IndexToNode(j)]))
    routing.SetArcCostEvaluatorOfAllVehicles(cb)
    p = pywrapcp.DefaultRoutingSearchParameters()
    p.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    p.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
    p.time_limit.FromMilliseconds(int(budget * 1000))
    sol = routing.SolveWithParameters(p)
    idx, tour = routing.Start(0), []
    while not routing.IsEnd(idx):
        tour.append(mgr.IndexToNode(idx))
        idx = sol.Value(routing.NextVar(idx))
    return tour


# ----------------------------------------------------------------------------- canopies
def synthetic_inputs(n: int, seed: int):
    from planning.synthetic import make_canopy

    sc = make_canopy(n, seed=seed)
    return sc.fruits, sc.canopy, sc.start, "synthetic (planning.synthetic.make_canopy)"


def _simulated(n: int, seed: int, workdir: Path, reuse: bool) -> Path:
    from pipeline.sim import simulate_session

    root = workdir / f"canopy{n}"
    sim_yaml = root / "simulation.yaml"
    if reuse and sim_yaml.is_file():
        import yaml

        meta = yaml.safe_load(sim_yaml.read_text())
        if meta.get("seed") == seed and (meta.get("options") or {}).get("n_fruits") == n:
            return root
    return Path(simulate_session("canopy", seed, root, overwrite=True, n_fruits=n))


def sim_inputs(n: int, seed: int, workdir: Path, reuse: bool = False, carve: bool = True):
    """The simulator's 'canopy' scenario: ground-truth fruit as MapFruits + the SGBM canopy cloud."""
    from fusion.model import MapFruit
    from pipeline.session import load_session, read_ground_truth
    from planning.cloud import canopy_cloud_from_session, remove_fruit_points

    root = _simulated(n, seed, workdir, reuse)
    session = load_session(root)
    gt = read_ground_truth(Path(root) / "ground_truth.csv")
    t0 = time.perf_counter()
    raw_cloud = canopy_cloud_from_session(session, carve=carve)
    t_cloud = time.perf_counter() - t0
    centres = np.array([v.world_T_left[:3, 3] for v in session.views])
    cam = session.rig.left
    fruits = []
    for k, g in enumerate(gt):
        p = np.asarray(g.center, float)
        # sightings: views whose left image contains the fruit centre in front of the camera
        seen = []
        for vi, v in enumerate(session.views):
            T = v.world_T_left
            pc = (p - T[:3, 3]) @ T[:3, :3]
            if pc[2] > 0.1:
                uv = cam.K @ (pc / pc[2])
                if 0 <= uv[0] < cam.width and 0 <= uv[1] < cam.height:
                    seen.append(vi)
        if not seen:
            continue
        radius = float(np.mean(g.semi_axes)) if g.semi_axes is not None else 0.041
        fruits.append(MapFruit(id=str(g.id), position=p, covariance=np.eye(3) * 1e-5, status="confirmed",
                               n_views=len(seen), first_seen=session.views[seen[0]].id,
                               last_seen=session.views[seen[-1]].id, seen_from=centres[seen], radius=radius))
    start = centres.mean(0)
    # fruit are modelled as spheres: their own stereo surface points go (as citrusmap plan does)
    cloud = remove_fruit_points(raw_cloud, [f.position for f in fruits], [f.radius for f in fruits])
    return fruits, cloud, start, (f"simulated ('canopy' scenario, seed {seed}) + SGBM cloud ({len(raw_cloud)} pts "
                                  f"in {t_cloud:.1f} s, carve={carve}; {len(cloud)} after removing fruit points)")


def plan_and_replan(ws, fruits, start):
    """Plan, then replan after picking the first fruit (as a picking robot would).

    Returns (plan, replan or None, plan seconds, replan seconds or NaN, every leg of both valid
    under dense 5 mm checks).
    """
    import dataclasses

    from planning.planner import PickingPlanner, PlannerConfig

    planner = PickingPlanner(ws, PlannerConfig())
    t0 = time.perf_counter()
    plan = planner.plan(fruits, start, compare=True)
    t_plan = time.perf_counter() - t0
    valid = all(ws.path_free(leg.waypoints, 0.005) for leg in plan.legs)
    replan, t_replan = None, float("nan")
    if plan.order:
        picked = plan.order[0]
        rest = [dataclasses.replace(f, status="picked") if f.id == picked else f for f in fruits]
        t0 = time.perf_counter()
        replan = planner.replan_after_pick(plan, picked, rest)
        t_replan = time.perf_counter() - t0
        valid &= all(ws.path_free(leg.waypoints, 0.005) for leg in replan.legs)
    return plan, replan, t_plan, t_replan, valid


def bench_canopy(sizes, seed: int, use_sim: bool, workdir: Path, reuse: bool = False,
                 carve: bool = True) -> list[dict]:
    from planning.obstacles import Workspace

    rows = []
    print("# canopy plans: lengths over the path-cost matrix incl. approaches (m); times in s")
    print("source,n,planned_m,greedy_m,scan_m,gain_vs_scan_pct,gain_vs_greedy_pct,final_m,skipped,"
          "straight_legs,roadmap_legs,plan_s,cost_matrix_s,replan_ms,legs_valid")
    for n in sizes:
        fruits, cloud, start, source = (sim_inputs(n, seed, workdir, reuse, carve) if use_sim else synthetic_inputs(n, seed))
        ws = Workspace(canopy=cloud, ee_radius=0.03)
        plan, p2, t_plan, t_replan, valid = plan_and_replan(ws, fruits, start)
        c = plan.comparison
        row = dict(source=source, n=n, planned=c["planned"], greedy=c["greedy"], scan=c["scan_order"],
                   final=plan.total_length, skipped=len(plan.skipped),
                   straight=sum(l.method == "straight" for l in plan.legs),
                   roadmap=sum(l.method != "straight" for l in plan.legs),
                   plan_s=t_plan, cost_s=plan.timings.get("cost_matrix_s", 0.0), replan_ms=1e3 * t_replan, valid=valid)
        rows.append(row)
        print(f"{source.split(' ')[0]},{n},{c['planned']:.3f},{c['greedy']:.3f},{c['scan_order']:.3f},"
              f"{100 * (1 - c['planned'] / c['scan_order']):.1f},{100 * (1 - c['planned'] / c['greedy']):.1f},"
              f"{plan.total_length:.3f},{len(plan.skipped)},{row['straight']},{row['roadmap']},{t_plan:.2f},"
              f"{row['cost_s']:.2f},{row['replan_ms']:.0f},{valid}", flush=True)
        print(f"#   source: {source}; timings {({k: round(v, 3) for k, v in plan.timings.items()})}")
        for fid, reason in plan.skipped:
            print(f"#   skipped {fid}: {reason}")
        if p2 is not None:
            print(f"#   replan timings {({k: round(v, 3) for k, v in p2.timings.items()})}")
    return rows


def bench_chain(sizes, seed: int, workdir: Path, reuse: bool = False, max_sigma_m: float | None = None) -> None:
    """The real chain: simulate → ``citrusmap map`` (perception, fusion, canopy cloud) → plan from the map."""
    import argparse
    import contextlib
    import io
    import re

    import pipeline.commands.map as map_cmd
    from fusion.store import MapStore
    from planning.obstacles import load_workspace_from_store
    from fusion.synthetic import score_map
    from pipeline.session import load_session
    from pipeline.commands.plan import PLACED_SIGMA_M
    from planning.planner import ACTIVE_STATUSES, placed_fruits

    max_sigma_m = PLACED_SIGMA_M if max_sigma_m is None else max_sigma_m

    print("# real chain: simulate -> citrusmap map -> plan from the map (lengths over the cost matrix incl. approaches)")
    print("n,true_fruit,mapped_active,real_active,not_placed,real_not_placed,map_s,cloud_s,cloud_pts,planned,skipped,planned_m,greedy_m,scan_m,"
          "gain_vs_scan_pct,gain_vs_greedy_pct,final_m,plan_s,replan_ms,legs_valid")
    for n in sizes:
        root = _simulated(n, seed, workdir, reuse)
        db = workdir / f"chain{n}.sqlite"
        db.unlink(missing_ok=True)
        parser = argparse.ArgumentParser()
        map_cmd.add_arguments(parser)  # the command's own defaults, as `citrusmap map SESSION --db DB`
        args = parser.parse_args([str(root), "--db", str(db)])
        out = io.StringIO()
        t0 = time.perf_counter()
        try:
            with contextlib.redirect_stdout(out):
                map_cmd.run(args)
        except Exception as e:   # report and go on with the next size
            print(f"{n},{n},,,,,,,,,,,,,,,,,,  # citrusmap map failed: {type(e).__name__}: {str(e).strip()[:160]}")
            continue
        t_map = time.perf_counter() - t0
        m = re.search(r"'canopy': (\d+) points .* in ([0-9.]+) s\)", out.getvalue())
        with MapStore(db) as store:
            active = [f for f in store.fruits(include_picked=True) if f.status in ACTIVE_STATUSES]
            fruits, unplaced = placed_fruits(active, max_sigma_m)  # as `citrusmap plan` (--max-sigma)
            ws = load_workspace_from_store(store, fruits)
        # which map fruit are real (within 4 cm of a true fruit, one to one)
        real = {active[r].id for r, _ in score_map(active, [g.center for g in load_session(root).ground_truth()])["matched"]}
        start = np.vstack([f.seen_from for f in fruits if len(f.seen_from)]).mean(0)
        plan, _, t_plan, t_replan, valid = plan_and_replan(ws, fruits, start)
        c = plan.comparison or {"planned": 0.0, "greedy": 0.0, "scan_order": 0.0}
        gain = lambda a, b: 100 * (1 - a / b) if b else float("nan")  # noqa: E731
        print(f"{n},{n},{len(active)},{len(real)},{len(unplaced)},{sum(f.id in real for f, _ in unplaced)},{t_map:.1f},{m.group(2) if m else ''},{m.group(1) if m else ''},"
              f"{len(plan.order)},{len(plan.skipped)},{c['planned']:.3f},{c['greedy']:.3f},{c['scan_order']:.3f},"
              f"{gain(c['planned'], c['scan_order']):.1f},{gain(c['planned'], c['greedy']):.1f},"
              f"{plan.total_length:.3f},{t_plan:.2f},{1e3 * t_replan:.0f},{valid}", flush=True)
        for fid, reason in plan.skipped:
            print(f"#   skipped {fid}: {reason}")


# ----------------------------------------------------------------------------- backends
def bench_backends(seed: int = 0, n_queries: int = 200_000) -> None:
    """Batched / single 'any canopy point within r' queries on a synthetic canopy."""
    import open3d as o3d
    import open3d.core as o3c
    from scipy.spatial import cKDTree

    from planning.obstacles import Workspace
    from planning.synthetic import make_canopy

    sc = make_canopy(100, seed=seed)
    pts, r = sc.canopy, 0.03
    rng = np.random.default_rng(seed)
    lo, hi = pts.min(0), pts.max(0)
    q = rng.uniform(lo, hi, (n_queries, 3))
    print(f"# collision backends: {len(pts)} canopy points, {n_queries} queries, r = {r} m")
    print("backend,build_s,batched_us_per_query,single_us_per_query,agrees_with_exact")
    ref_tree = cKDTree(pts)
    ref = np.isfinite(ref_tree.query(q, k=1, distance_upper_bound=r)[0])

    def row(name, build, batch, single, agree):
        b = "" if batch is None else f"{batch * 1e6 / n_queries:.3f}"
        s = "" if single is None else f"{single:.2f}"
        print(f"{name},{build:.3f},{b},{s},{agree}", flush=True)

    # Open3D NearestNeighborSearch (hybrid radius search, k=1)
    t = time.perf_counter(); nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(pts.astype(np.float32)))
    nns.hybrid_index(r); tb = time.perf_counter() - t
    t = time.perf_counter(); _, _, cnt = nns.hybrid_search(o3c.Tensor(q.astype(np.float32)), r, 1)
    tq = time.perf_counter() - t
    row("open3d_nns_hybrid", tb, tq, None, f"{np.mean((cnt.numpy().ravel() > 0) == ref):.5f}")
    # Open3D KDTreeFlann (single queries, as the OMPL callback would make them)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    t = time.perf_counter(); kd = o3d.geometry.KDTreeFlann(pcd); tb = time.perf_counter() - t
    m = 20000
    t = time.perf_counter(); hits = np.array([kd.search_hybrid_vector_3d(p, r, 1)[0] > 0 for p in q[:m]])
    ts = (time.perf_counter() - t) / m * 1e6
    row("open3d_kdtreeflann", tb, None, ts, f"{np.mean(hits == ref[:m]):.5f}")
    # scipy cKDTree (reference)
    t = time.perf_counter(); tree = cKDTree(pts); tb = time.perf_counter() - t
    t = time.perf_counter(); tree.query(q, k=1, distance_upper_bound=r); tq = time.perf_counter() - t
    t = time.perf_counter()
    for p in q[:m]:
        tree.query(p, k=1, distance_upper_bound=r)
    ts = (time.perf_counter() - t) / m * 1e6
    row("scipy_ckdtree", tb, tq, ts, "1.00000")
    # Open3D VoxelGrid occupancy (no radius: conservative only after dilation; shown for speed)
    t = time.perf_counter(); vg = o3d.geometry.VoxelGrid.create_from_point_cloud(pcd, 0.01); tb = time.perf_counter() - t
    t = time.perf_counter(); inc = np.asarray(vg.check_if_included(o3d.utility.Vector3dVector(q))); tq = time.perf_counter() - t
    row("open3d_voxelgrid_occupancy(r=0)", tb, tq, None, f"{np.mean(inc == ref):.5f} (not a radius query)")
    # conservative dilated voxel grid (what the OMPL callback uses), exact answer = grid + exact band
    ws = Workspace(canopy=pts, ee_radius=r)
    t = time.perf_counter(); grid = ws.occupancy_grid(lo, hi, 0.01); tb = time.perf_counter() - t
    t = time.perf_counter()
    ijk = np.clip(np.floor((q - lo) / 0.01).astype(int), 0, np.array(grid.shape) - 1)
    maybe = grid[tuple(ijk.T)]
    tq = time.perf_counter() - t
    row("dilated_voxel_grid(conservative)", tb, tq, None,
        f"{np.mean(maybe == ref):.5f} (never misses: {bool(np.all(maybe[ref]))})")
    # RaycastingScene distance to a mesh of voxel cubes
    t = time.perf_counter()
    cube = o3d.geometry.TriangleMesh.create_box(0.01, 0.01, 0.01)
    V, F = np.asarray(cube.vertices), np.asarray(cube.triangles)
    cen = np.array([vg.get_voxel_center_coordinate(v.grid_index) for v in vg.get_voxels()])
    allV = (cen[:, None, :] - 0.005 + V[None]).reshape(-1, 3)
    allF = (F[None] + 8 * np.arange(len(cen))[:, None, None]).reshape(-1, 3)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh(o3c.Tensor(allV.astype(np.float32)),
                                                    o3c.Tensor(allF.astype(np.int32))))
    tb = time.perf_counter() - t
    t = time.perf_counter(); dr = scene.compute_distance(o3c.Tensor(q.astype(np.float32))).numpy()
    tq = time.perf_counter() - t
    row("open3d_raycasting_distance(voxel mesh)", tb, tq, None, f"{np.mean((dr < r) == ref):.5f} (approximate)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tsplib", type=Path, help="folder of *.tsp files (+ optima.csv)")
    ap.add_argument("--budget", type=float, default=0.5, help="TSP solver time per instance, s")
    ap.add_argument("--max-n", type=int, default=250, help="skip TSPLIB instances larger than this")
    ap.add_argument("--solver", default="fast-tsp", choices=["fast-tsp", "ortools", "greedy", "exact"])
    ap.add_argument("--canopy", help="comma-separated fruit counts, e.g. 25,50,100")
    ap.add_argument("--sim", action="store_true", help="use the simulator's 'canopy' scenario + SGBM cloud")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/bench_planner"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reuse", action="store_true", help="--sim: reuse a session already simulated in --workdir")
    ap.add_argument("--no-carve", action="store_true", help="--sim: skip free-space carving of the cloud")
    ap.add_argument("--backends", action="store_true", help="compare collision-query backends")
    ap.add_argument("--chain", help="comma-separated fruit counts: simulate -> citrusmap map -> plan")
    ap.add_argument("--max-sigma", type=float, default=None,
                    help="--chain: plan fruit placed within this 3-D σ, m (default: citrusmap plan's; inf: all active)")
    args = ap.parse_args(argv)
    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",)
    print(f"# machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load avg {tuple(round(x, 2) for x in load)}, python {platform.python_version()}")
    if args.tsplib:
        bench_tsplib(args.tsplib, args.budget, args.max_n, args.solver)
    if args.canopy:
        bench_canopy([int(s) for s in args.canopy.split(",")], args.seed, args.sim, args.workdir,
                     args.reuse, not args.no_carve)
    if args.chain:
        bench_chain([int(s) for s in args.chain.split(",")], args.seed, args.workdir, args.reuse, args.max_sigma)
    if args.backends:
        bench_backends(args.seed)
    if not (args.tsplib or args.canopy or args.backends or args.chain):
        ap.print_help()
    return 0


if __name__ == "__main__":
    sys.exit(main())
