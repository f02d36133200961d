"""``citrusmap simulate``: render a scenario into a session folder with ground truth."""
from __future__ import annotations

# the limits only: the rest of the simulator (NumPy, OpenCV) is imported in run()
from ..sim import MAX_FRUITS, MAX_VIEWS, SCALE_RANGE, check_numbers
from . import fruit_size

HELP = "render a simulated scenario (thesis experiments or a canopy) into a session folder"
DESCRIPTION = (
    "Render a simulated scene through the thesis's stereo rig (or a mono variant) and write a "
    "complete session folder: session.yaml, calibration.yaml, left/, right/, ground_truth.csv, plus "
    "ground_truth_poses.csv (true poses) and ground_truth_views.csv (per-view visibility). "
    "Scenarios: exp1 (block at 25 distances 0.3-1.5 m), exp2 (4 fruits, 6 views backing away), "
    "exp3 (1 fruit, 5 robot viewpoints, poses off by 3 mm / 0.1 deg), exp4 (3 fruits partly hidden "
    "by leaves), canopy (30+ fruits, lateral scan), canopy-mono (no right images). "
    "hand-eye is not a session: a chessboard seen from 15 flange stations (--views), with "
    "left/, flange_poses.csv, calibration.yaml and the true mounting, for citrusmap calibrate-hand-eye. "
    "The same scenario and seed always give the same files.")

SCENARIO_NAMES = ("exp1", "exp2", "exp3", "exp4", "canopy", "canopy-mono", "hand-eye")


def add_arguments(parser) -> None:
    parser.add_argument("--scenario", default="canopy", choices=SCENARIO_NAMES, help="what to simulate")
    parser.add_argument("--seed", type=int, default=0, help="random seed; same seed, same session")
    parser.add_argument("--out", default=None, help="output session folder (default: out/sim-SCENARIO-SEED)")
    parser.add_argument("--fruits", type=int, default=None,
                        help=f"number of fruits, 1-{MAX_FRUITS} (canopy scenarios)")
    parser.add_argument("--views", type=int, default=None,
                        help=f"number of views, 1-{MAX_VIEWS} (exp1: at most 25; default per scenario)")
    parser.add_argument("--format", choices=("png", "jpg"), default="png", help="image file format")
    parser.add_argument("--scale", type=float, default=None,
                        help=f"image scale, {SCALE_RANGE[0]:g}-{SCALE_RANGE[1]:g}, e.g. 0.5 for 320x240 "
                             f"(the calibration is scaled to match)")
    parser.add_argument("--fruit-size", default=None, metavar="A,C", type=fruit_size,
                        help="the fruit's mean semi-axes in metres, equatorial A and polar C (default: the "
                             "thesis's 0.0445,0.0375); written to session.yaml's 'fruit' key, which perception reads")
    parser.add_argument("--overwrite", action="store_true",
                        help="write into a non-empty folder, replacing a previous simulated session there")


def run(args) -> int:
    import sys
    import time
    from pathlib import Path

    from ..sim import SimulationError, build_scenario, describe, shortfall_warning, write_scenario

    check_numbers(args.seed, args.fruits, args.views, args.scale, SimulationError)
    if args.fruits is not None and not args.scenario.startswith("canopy"):
        raise SimulationError(f"--fruits {args.fruits}: only the canopy scenarios take a number of fruits")
    out = Path(args.out) if args.out else Path("out") / f"sim-{args.scenario}-{args.seed}"
    t0 = time.perf_counter()
    if args.scenario == "hand-eye":
        return _hand_eye(args, out, t0)
    spec = build_scenario(args.scenario, args.seed, n_fruits=args.fruits, n_views=args.views,
                          image_format=args.format, scale=args.scale, semi_axes=args.fruit_size)
    print(describe(spec))
    shortfall = shortfall_warning(spec)
    if shortfall:  # the session holds fewer fruit than asked for: say so where it cannot be missed
        print(f"warning: {shortfall}", file=sys.stderr)
    root = write_scenario(spec, out, overwrite=args.overwrite)
    print(f"wrote {root} in {time.perf_counter() - t0:.1f} s")
    return 0


def _hand_eye(args, out, t0) -> int:
    """A simulated hand–eye capture (:func:`pipeline.sim.board.simulate_hand_eye_capture`)."""
    import time

    from ..rig import thesis_rig
    from ..sim import SimulationError, scaled_rig
    from ..sim.board import TRUTH_FILE, simulate_hand_eye_capture

    for flag, given in (("--fruit-size", args.fruit_size is not None), ("--format jpg", args.format != "png")):
        if given:
            raise SimulationError(f"{flag}: the hand-eye scenario takes none (a chessboard, PNG images)")
    rig = thesis_rig() if args.scale is None else scaled_rig(thesis_rig(), args.scale)
    capture = simulate_hand_eye_capture(out, rig, n_stations=args.views or 15, seed=args.seed,
                                        overwrite=args.overwrite)
    print(f"wrote {len(capture.images)} stations, {capture.poses_csv.name}, {capture.calibration.name} and "
          f"{TRUTH_FILE} to {out} in {time.perf_counter() - t0:.1f} s; next: citrusmap calibrate-hand-eye "
          f"--calibration {capture.calibration} --images '{out / 'left'}' --poses {capture.poses_csv} --square 0.03")
    return 0
