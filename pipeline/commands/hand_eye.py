"""``citrusmap calibrate-hand-eye``: where the left camera sits on the robot's flange."""
from __future__ import annotations

from . import number_list, positive_number

HELP = "find the left camera's mounting on the tool flange (tool_T_left) from chessboard images and flange poses"
DESCRIPTION = """\
Hand-eye calibration of a camera on a robot arm. Hold a chessboard still, move the arm through
15-25 stations that turn the camera about different axes (tilt it left, right, up, down and roll
it), and at each take a left image and log the flange pose world_T_tool the robot reports. The
i-th image (in file-name order, numbers by value) goes with the i-th row of the poses CSV
(header view,tx,ty,tz,qw,qx,qy,qz; metres, unit quaternion w x y z). Prints the closed-form
answers of OpenCV's five methods, the refined one with its 1-sigma (jackknife over stations),
the reprojection error of every station and how far its flange pose had to be corrected (a
station far beyond --flange-sigma had a bad reading), and writes tool_T_left for
'citrusmap make-session --hand-eye FILE'. If the stations do not pin the mounting down, it says
so and writes nothing unless --force. See docs/calibration.md."""


#: pipeline.hand_eye.METHODS' names, spelt out so that --help does not load OpenCV
METHOD_NAMES = ("tsai", "park", "horaud", "andreff", "daniilidis")


def add_arguments(parser) -> None:
    parser.add_argument("--calibration", required=True, metavar="FILE",
                        help="the rig's calibration (its left camera's intrinsics are used)")
    parser.add_argument("--images", required=True, metavar="GLOB",
                        help="left camera images of the board, a quoted glob like 'he/left*.png' or a folder")
    parser.add_argument("--poses", required=True, metavar="CSV",
                        help="the flange pose of each image: header view,tx,ty,tz,qw,qx,qy,qz[,stamp]")
    parser.add_argument("--board", default="9x6", metavar="COLSxROWS",
                        help="inner corners of the chessboard (squares minus one in each direction)")
    parser.add_argument("--square", type=positive_number("metres"), default=0.025, metavar="M",
                        help="side of one square, metres")
    parser.add_argument("--method", default="auto", choices=("auto", *METHOD_NAMES),
                        help="closed form to refine; auto: the one that reprojects the corners best")
    parser.add_argument("--flange-sigma", type=number_list(2, "M,DEG"), default="0.0005,0.05", metavar="M,DEG",
                        help="the robot's repeatability of a flange pose, 1-sigma per axis: metres, degrees")
    parser.add_argument("--corner-sigma", type=positive_number("pixels"), default=None, metavar="PX",
                        help="1-sigma of a chessboard corner, pixels (default: estimated from the corners' "
                             "scatter about each station's board pose)")
    parser.add_argument("--no-refine", action="store_true",
                        help="keep the closed-form answer (no least-squares refinement on the corners)")
    parser.add_argument("-o", "--output", default="hand_eye.yaml", metavar="FILE",
                        help="file to write (OpenCV YAML with tool_T_left)")
    parser.add_argument("--subpix-window", type=int, default=0, metavar="PX",
                        help="cornerSubPix half window in pixels; 0 picks a third of the square size")
    parser.add_argument("--force", action="store_true", help="write the file even if the stations are degenerate")


def report(result) -> str:
    """The printout of a :class:`pipeline.hand_eye.HandEyeResult`."""
    import numpy as np

    from pipeline.frames import rotation_angle
    from pipeline.hand_eye import tool_T_left_numbers

    lines = [f"{len(result.stations)} stations; closed forms (RMS reprojection with the flange poses as "
             f"reported, flange residual in σ): " +
             ", ".join(f"{k} {v:.3f} px {result.closed_form_flange_rms[k]:.2f}σ"
                       for k, v in result.closed_form_rms_px.items()),
             "  station                                   reprojection   flange correction"]
    for name, rms, (dt, dr) in zip(result.stations, result.station_rms_px, result.flange_correction):
        lines.append(f"  {name:40s} {rms:7.3f} px    {1e3 * dt:6.2f} mm {np.degrees(dr):6.3f}°")
    for name, reason in result.skipped:
        lines.append(f"  skipped {name}: {reason}")
    T = result.tool_T_left
    angle = float(np.degrees(rotation_angle(T)))
    lines.append(f"{result.method}: RMS {result.rms_px:.3f} px; camera at {np.round(T[:3, 3], 4).tolist()} m "
                 f"in the flange frame, turned {angle:.2f}°")
    if np.all(np.isfinite(result.sigma_t)):
        lines.append("  1-σ: translation " + " ".join(f"{1e3 * s:.2f}" for s in result.sigma_t) + " mm, rotation " +
                     " ".join(f"{np.degrees(s):.3f}" for s in result.sigma_r) + "° (camera x y z)")
    lines.append(f"  --tool-T-left {tool_T_left_numbers(T)}")
    if result.refined:
        lines.append(f"  corner σ {result.corner_sigma_px:.3f} px")
    for outlier in result.outliers:
        lines.append(f"WARNING: {outlier}")
    for issue in result.issues:
        lines.append(f"WARNING: {issue}")
    return "\n".join(lines)


def run(args) -> int:
    import math

    from pipeline.calibrate import expand_pattern, parse_board
    from pipeline.hand_eye import HandEyeError, calibrate_hand_eye, save_hand_eye
    from pipeline.poses_io import read_poses_csv
    from pipeline.rig import load_calibration

    flange_t, flange_deg = args.flange_sigma
    if not (flange_t > 0 and flange_deg > 0):
        raise HandEyeError(f"--flange-sigma {flange_t:g},{flange_deg:g}: expected two positive numbers M,DEG")
    if flange_t > 0.05 or flange_deg > 10:  # a robot that repeats its poses worse is no harvester's
        raise HandEyeError(f"--flange-sigma {flange_t:g},{flange_deg:g}: at most 0.05 m and 10 degrees "
                           f"(metres and degrees: 0.5 mm is 0.0005)")
    board = parse_board(args.board)
    rig = load_calibration(args.calibration)
    images = expand_pattern(args.images)
    poses = read_poses_csv(args.poses)
    result = calibrate_hand_eye(images, poses, rig.left, board, args.square, method=args.method,
                                refine=not args.no_refine, half_window=args.subpix_window,
                                flange_sigma=(flange_t, math.radians(flange_deg)), corner_sigma_px=args.corner_sigma)
    print(report(result))
    if result.issues and not args.force:
        raise HandEyeError("the stations do not determine the mounting (above); nothing written "
                           "(--force writes it anyway)")
    save_hand_eye(result, args.output, calibration=args.calibration,
                  flange_sigma=(flange_t, math.radians(flange_deg)))
    print(f"wrote {args.output}; next: citrusmap make-session SESSION --hand-eye {args.output} ...")
    return 0
