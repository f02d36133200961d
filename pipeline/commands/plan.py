"""``citrusmap plan``: picking order and collision-free paths from a map file."""
from __future__ import annotations

HELP = "plan the picking order and collision-free end-effector paths for the mapped fruit"
DESCRIPTION = (
    "Reads the fruit (not picked, not lost) and the canopy cloud ('canopy', if stored) from the map, "
    "puts a pre-grasp point in front of each fruit on the side the rig saw it from, plans paths "
    "(straight when free, else an OMPL PRM* roadmap / RRT-Connect) and the shortest order (exact DP "
    "for ≤ 12 fruit, fast-tsp beyond), and writes plan.json. Units: metres."
)
#: default ``--max-sigma``: the fruit the map places within this 3-D σ are planned, metres
#: (docs/planning.md, "Which fruit are planned")
PLACED_SIGMA_M = 0.03
#: default ``--roadmap``: PRM* milestones. A roadmap of a fixed size makes the plan a function of
#: the map (the same plan.json on any machine, at any load); 0.5 s grew 930–1340 on the 2-core
#: Intel Xeon of 2026-12-25, and this many took about as long (docs/planning.md)
ROADMAP_MILESTONES = 1000


def _xyz(text: str):
    parts = text.split(",")
    if len(parts) != 3:
        raise ValueError
    return [float(p) for p in parts]


def add_arguments(parser) -> None:
    parser.add_argument("--db", required=True, metavar="FILE", help="map file (SQLite)")
    parser.add_argument("--start", metavar="X,Y,Z", help="robot end-effector start, world metres "
                        "(default: mean camera centre of the views that saw the fruit)")
    parser.add_argument("--drop", metavar="X,Y,Z", help="drop-off point visited after every fruit")
    parser.add_argument("--return-to-start", action="store_true", help="end the plan back at the start")
    parser.add_argument("-o", "--output", required=True, metavar="FILE", help="plan JSON to write")
    parser.add_argument("--compare", action="store_true",
                        help="also print the scan-order (detection order) and greedy nearest-neighbour lengths")
    parser.add_argument("--ee-radius", type=float, default=0.03, help="end-effector sphere radius, m")
    parser.add_argument("--approach-distance", type=float, default=0.08,
                        help="final straight approach length outside the fruit surface, m")
    parser.add_argument("--cloud", default="canopy", help="name of the canopy cloud in the map")
    parser.add_argument("--max-sigma", type=float, default=PLACED_SIGMA_M, metavar="M",
                        help=f"plan only fruit the map places within this 3-D σ, m (default {PLACED_SIGMA_M}; "
                             "the others are listed as skipped; inf plans every active fruit)")
    parser.add_argument("--reach-box", metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                        help="the arm's workspace as a box, world metres: fruit outside it are skipped, "
                             "and no path or pre-grasp point leaves it (default: anywhere)")
    from . import positive_integer, positive_number

    size = parser.add_mutually_exclusive_group()
    size.add_argument("--roadmap", type=positive_integer, default=ROADMAP_MILESTONES, metavar="N",
                      help=f"grow the PRM* roadmap to N milestones, so the same map gives the same plan "
                           f"(default {ROADMAP_MILESTONES})")
    size.add_argument("--roadmap-time", type=positive_number("s"), default=None, metavar="S",
                      help="grow the roadmap for S seconds instead: bounded time on a slow machine, but "
                           "the plan then differs from run to run")
    from .recording import add_recording_arguments

    add_recording_arguments(parser, "the plan: the map's fruit, the canopy obstacles, the legs and the order")


def run(args) -> int:
    from pathlib import Path

    import numpy as np

    from fusion.store import MapStore, MapStoreError
    from planning.obstacles import load_workspace_from_store
    from planning.planner import ACTIVE_STATUSES, PickingPlanner, PlannerConfig, PlanningInputError, placed_fruits

    def point(opt, text):
        if text is None:
            return None
        try:
            return np.array(_xyz(text))
        except ValueError:
            raise PlanningInputError(f"--{opt} {text!r}: expected three comma-separated numbers x,y,z (metres)") \
                from None

    from .recording import check_recording_path, open_recording, size_text

    check_recording_path(args)
    start, drop = point("start", args.start), point("drop", args.drop)
    reach_box = None
    if args.reach_box is not None:
        try:
            corners = [float(x) for x in args.reach_box.split(",")]
        except ValueError:
            corners = []
        if len(corners) != 6:
            raise PlanningInputError(f"--reach-box {args.reach_box!r}: expected six comma-separated numbers "
                                     f"xmin,ymin,zmin,xmax,ymax,zmax (world metres)")
        reach_box = (corners[:3], corners[3:])
    if not Path(args.db).is_file():
        raise MapStoreError(f"{args.db}: map file not found")
    if not Path(args.output).resolve().parent.is_dir():  # before the planning, not after it
        raise PlanningInputError(f"-o {args.output}: folder {Path(args.output).parent} does not exist")
    for name, v in (("ee-radius", args.ee_radius), ("approach-distance", args.approach_distance),
                    ("max-sigma", args.max_sigma)):
        if not v > 0:
            raise PlanningInputError(f"--{name} {v}: must be > 0")
    # the recording's file is made before the planning: one that cannot be made stops the command here
    with open_recording(args, "plan") as log:
        with MapStore(args.db, create=False) as store:
            every = store.fruits(include_picked=True)
            fruits, unplaced = placed_fruits([f for f in every if f.status in ACTIVE_STATUSES], args.max_sigma)
            ws = load_workspace_from_store(store, fruits, ee_radius=args.ee_radius, cloud_name=args.cloud)
            cloud_stored = args.cloud in store.cloud_names()
        n_picked = sum(1 for f in every if f.status == "picked")
        if len(ws.canopy) == 0:
            print(f"{args.db}: {'the stored' if cloud_stored else 'no'} '{args.cloud}' cloud "
                  f"{'is empty' if cloud_stored else 'stored'}; planning with fruit bodies as the only obstacles")
        if start is None:
            seen = [f.seen_from for f in fruits if len(f.seen_from)]
            start = np.vstack(seen).mean(0) if seen else np.zeros(3)
        roadmap = ({"roadmap_milestones": args.roadmap} if args.roadmap_time is None
                   else {"roadmap_time": args.roadmap_time, "roadmap_milestones": None})
        cfg = PlannerConfig(approach_distance=args.approach_distance, return_to_start=args.return_to_start,
                            reach_box=reach_box, **roadmap)
        plan = PickingPlanner(ws, cfg).plan(fruits, start, drop=drop, compare=args.compare)
        plan.skipped += [(f.id, reason) for f, reason in unplaced]
        Path(args.output).write_text(plan.to_json())
        if log is not None:
            _log_plan(log, plan, every, ws.canopy, n_picked, reach_box)
    print(f"{args.output}: {len(plan.order)} fruit in order, {len(plan.skipped)} skipped, "
          f"{n_picked} already picked; total length {plan.total_length:.3f} m "
          f"(travel {plan.travel_length:.3f} m + approaches {plan.approach_length:.3f} m), "
          f"planned in {plan.timings.get('total_s', 0.0):.2f} s")
    for fid, reason in plan.skipped:
        print(f"  skipped {fid}: {reason}")
    if args.compare and plan.comparison:
        c = plan.comparison
        print("order         length_m   vs_planned")
        for name in ("planned", "greedy", "scan_order"):
            print(f"{name:<12}  {c[name]:8.3f}   {100.0 * (c[name] / c['planned'] - 1.0):+6.1f} %")
        print("(lengths over the path-cost matrix incl. approaches; plan.json holds the simplified legs)")
    if args.rrd is not None:
        print(f"recording: {args.rrd} ({size_text(args.rrd)})")
    return 0


def _log_plan(log, plan, fruits, canopy, n_picked: int, reach_box=None) -> None:
    """The plan in the recording, at ``pick`` step ``n_picked``: every map fruit, the canopy points
    the planner avoided, the legs and the order (labels "<rank> <fruit id>" at the fruit), and the
    reach box when there is one."""
    import numpy as np

    log.set_time(pick=n_picked)
    log.log_map(fruits)
    if len(canopy):
        log.log_canopy(canopy)
    at = {f.id: f.position for f in fruits}
    log.log_plan([leg.waypoints for leg in plan.legs], plan.order,
                 np.array([at[i] for i in plan.order], float).reshape(-1, 3), start=plan.start,
                 reach_box=reach_box)
    log.text(f"plan: {len(plan.order)} fruit in order, {len(plan.skipped)} skipped, "
             f"total length {plan.total_length:.3f} m")
