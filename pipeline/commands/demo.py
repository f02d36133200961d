"""``citrusmap demo``: the whole loop in simulation, logged to Rerun, with an evaluation report."""
from __future__ import annotations

from . import fruit_size

HELP = "simulate a canopy, map it, plan, pick fruit by fruit and re-map; writes a Rerun log and a report"
DESCRIPTION = (
    "On embedded defaults: simulate a stereo scan of a canopy (OUT/session), fuse the map "
    "(OUT/map.sqlite), plan the picking (OUT/plan.json), then pick the plan's next fruit, re-render "
    "the scene without it (neighbours displaced 1-3 cm), ingest the new view and replan until every "
    "fruit is picked or unreachable. Writes OUT/demo.rrd (open with 'rerun OUT/demo.rrd') and "
    "OUT/report.md. A second run into the same folder continues that run (recording into "
    "OUT/demo-2.rrd and so on, next to the first recording); a run with another seed or configuration is "
    "refused unless --fresh, which deletes only the demo's own outputs and only in a folder that "
    "holds a demo run (OUT/run.json) or nothing.")


def add_arguments(parser) -> None:
    from ..demo import DEFAULT_SEED
    from ..sim import MAX_FRUITS, MAX_VIEWS, SCALE_RANGE

    parser.add_argument("--out", default="out", help="output folder")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="simulator seed (0 or more)")
    parser.add_argument("--fruits", type=int, default=None,
                        help=f"number of fruit, 1-{MAX_FRUITS} (default: the scenario's)")
    parser.add_argument("--views", type=int, default=None,
                        help=f"number of scan views, 1-{MAX_VIEWS} (default: the scenario's)")
    parser.add_argument("--scale", type=float, default=1.0,
                        help=f"image scale of the simulated rig, {SCALE_RANGE[0]:g}-{SCALE_RANGE[1]:g} (1 = 640x480)")
    parser.add_argument("--fruit-size", type=fruit_size, default=None, metavar="A,C",
                        help="the simulated fruit's mean semi-axes in metres, equatorial A and polar C, e.g. "
                             "0.030,0.027 for mandarins (default: the thesis's 0.0445,0.0375)")
    parser.add_argument("--spawn", action="store_true", help="also open the Rerun viewer and stream to it")
    parser.add_argument("--serve-web", action="store_true", help="also serve the Rerun web viewer")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--fresh", action="store_true",
                       help="delete this demo's outputs in --out first (only if --out holds a demo run)")
    group.add_argument("--continue", dest="cont", action="store_true",
                       help="continue the run in --out (refuse if there is none)")


def run(args) -> int:
    from ..demo import DemoConfig, DemoError, run_demo
    from ..sim import check_numbers

    # before anything is written: a rejected run must leave no manifest to block the next one
    check_numbers(args.seed, args.fruits, args.views, args.scale, DemoError)
    config = DemoConfig(n_fruits=args.fruits, n_views=args.views, scale=args.scale, fruit_size=args.fruit_size)
    mode = "fresh" if args.fresh else "continue" if args.cont else "auto"
    result = run_demo(args.out, args.seed, config, mode=mode, spawn=args.spawn, serve_web=args.serve_web)
    return 0 if result.status in ("done", "already complete") else 1
