"""``citrusmap calibrate``: calibrate a camera or a stereo rig from chessboard images."""
from __future__ import annotations

HELP = "calibrate a camera or stereo rig from chessboard images and write calibration.yaml"
DESCRIPTION = """\
Calibrate one camera (--left only) or a stereo rig (--left and --right) from images of a
chessboard. Left and right images are paired by the number in their names (left01.jpg with
right01.jpg). Prints the RMS reprojection error of every image, of each camera and of the
stereo fit, the parameters with their standard deviations, and the images that were skipped.
If the views do not pin the intrinsics down (board always at about the same pose, or
parameter standard deviations above 5 %), it says so and writes nothing unless --force.
See docs/calibration.md."""


def add_arguments(parser) -> None:
    parser.add_argument("--left", required=True, metavar="GLOB",
                        help="left (or only) camera images, a quoted glob like 'DIR/left*.jpg' or a folder")
    parser.add_argument("--right", metavar="GLOB", help="right camera images; omit for a mono calibration")
    parser.add_argument("--board", default="9x6", metavar="COLSxROWS",
                        help="inner corners of the chessboard (squares minus one in each direction)")
    parser.add_argument("--square", type=float, default=0.025, metavar="M",
                        help="side of one chessboard square, metres")
    parser.add_argument("-o", "--output", default="calibration.yaml", metavar="FILE",
                        help="calibration file to write (OpenCV FileStorage YAML)")
    parser.add_argument("--fix-intrinsics", action="store_true",
                        help="keep each camera's own intrinsics in the stereo fit (CALIB_FIX_INTRINSIC) "
                             "instead of refining them jointly with R, T")
    parser.add_argument("--subpix-window", type=int, default=0, metavar="PX",
                        help="cornerSubPix half window in pixels; 0 picks a third of the square size")
    parser.add_argument("--force", action="store_true",
                        help="write the file even if the degeneracy check fails")


def run(args) -> int:
    import sys

    from pipeline.calibrate import (calibrate, check_result, expand_pattern, parse_board, report,
                                    save_result)

    board = parse_board(args.board)
    left = expand_pattern(args.left)
    right = expand_pattern(args.right) if args.right else None
    result = calibrate(left, right, board, args.square,
                       stereo_mode="fixed" if args.fix_intrinsics else "refine",
                       half_window=args.subpix_window)
    print(report(result))
    if result.issues and not args.force:
        check_result(result)  # raises: the CLI prints it and exits 2, nothing is written
    save_result(result, args.output)
    if result.issues:
        print(f"wrote {args.output} DESPITE the warnings above (--force)", file=sys.stderr)
    else:
        print(f"wrote {args.output}")
    return 0
