"""``citrusmap simulate``: render a scenario into a session folder with ground truth."""
from __future__ import annotations

HELP = "render a simulated scenario (thesis experiments or a canopy) into a session folder"
DESCRIPTION = (
    "Render a simulated scene through the thesis's stereo rig (or a mono variant) and write a "
    "complete session folder: session.yaml, calibration.yaml, left/, right/, ground_truth.csv, plus "
    "ground_truth_poses.csv (true poses) and ground_truth_views.csv (per-view visibility). "
    "Scenarios: exp1 (block at 25 distances 0.3-1.5 m), exp2 (4 fruits, 6 views backing away), "
    "exp3 (1 fruit, 5 robot viewpoints, poses off by 3 mm / 0.1 deg), exp4 (3 fruits partly hidden "
    "by leaves), canopy (30+ fruits, lateral scan), canopy-mono (no right images). "
    "The same scenario and seed always give the same files.")

SCENARIO_NAMES = ("exp1", "exp2", "exp3", "exp4", "canopy", "canopy-mono")
# Upper bounds (also `citrusmap demo`'s), or a typo runs for hours before printing anything.
# Placing the canopy's fruit grows about quadratically (500 fruit: 9 s, 1000: 68 s, here); the
# canopy stretches 10 cm per view and every view is rendered (200 views: about 6 s each).
MAX_FRUITS = 500
MAX_VIEWS = 200
SCALE_RANGE = (0.05, 4.0)  # below: a few pixels per fruit; above: 2560x1920 images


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
    parser.add_argument("--overwrite", action="store_true",
                        help="write into a non-empty folder, replacing a previous simulated session there")


def check_numbers(seed, fruits, views, scale, error, names=("--seed", "--fruits", "--views", "--scale")) -> None:
    """Raise ``error`` naming (by ``names``) the first number out of its range (None: not given).

    Shared with ``citrusmap demo`` (its flags) and :func:`pipeline.demo.check_config` (the
    ``DemoConfig`` fields of library callers), whose scan is a simulated session.
    """
    import math
    import numbers

    def integer(value):
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)

    if not integer(seed) or seed < 0:
        raise error(f"{names[0]} {seed!r}: must be a non-negative integer")
    for name, value, most in ((names[1], fruits, MAX_FRUITS), (names[2], views, MAX_VIEWS)):
        if value is not None and (not integer(value) or value < 1):
            raise error(f"{name} {value!r}: must be a positive integer")
        if value is not None and value > most:
            raise error(f"{name} {value!r}: must be at most {most}")
    lo, hi = SCALE_RANGE
    if scale is not None and not (isinstance(scale, numbers.Real) and math.isfinite(scale) and lo <= scale <= hi):
        raise error(f"{names[3]} {scale!r}: must be between {lo:g} and {hi:g}")


def run(args) -> int:
    import time
    from pathlib import Path

    from ..sim import SimulationError, build_scenario, describe, write_scenario

    check_numbers(args.seed, args.fruits, args.views, args.scale, SimulationError)
    if args.fruits is not None and not args.scenario.startswith("canopy"):
        raise SimulationError(f"--fruits {args.fruits}: only the canopy scenarios take a number of fruits")
    out = Path(args.out) if args.out else Path("out") / f"sim-{args.scenario}-{args.seed}"
    t0 = time.perf_counter()
    spec = build_scenario(args.scenario, args.seed, n_fruits=args.fruits, n_views=args.views,
                          image_format=args.format, scale=args.scale)
    print(describe(spec))
    root = write_scenario(spec, out, overwrite=args.overwrite)
    print(f"wrote {root} in {time.perf_counter() - t0:.1f} s")
    return 0
