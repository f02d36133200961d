"""``citrusmap make-session``: a session folder from a rig's images, its calibration and a poses CSV."""
from __future__ import annotations

from . import fruit_size, number_list

HELP = "make a session folder from a rig's images, its calibration file and a CSV of poses"
DESCRIPTION = (
    "Pair the i-th left image, the i-th right image and the i-th row of the poses CSV (images in "
    "file-name order, numbers by value), check every image against the calibration, copy the images "
    "into SESSION/left and SESSION/right (images already inside SESSION stay where they are) and "
    "write SESSION/calibration.yaml and SESSION/session.yaml (docs/session-format.md). The poses CSV "
    "has the header view,tx,ty,tz,qw,qx,qy,qz (optionally stamp): the left camera's pose world_T_left "
    "in metres and a unit quaternion w x y z, or with --tool-T-left or --hand-eye the tool flange's "
    "pose as the robot reports it. Nothing is written when an input is wrong.")


def add_arguments(parser) -> None:
    parser.add_argument("session", metavar="SESSION", help="session folder to write (created if absent)")
    parser.add_argument("--calibration", required=True, metavar="FILE",
                        help="the rig's calibration (OpenCV YAML, as citrusmap calibrate writes it)")
    parser.add_argument("--left", required=True, metavar="GLOB",
                        help="left camera images, a quoted glob like 'cap/left*.png' or a folder")
    parser.add_argument("--right", metavar="GLOB", help="right camera images (omit for a monocular session)")
    parser.add_argument("--poses", required=True, metavar="CSV",
                        help="one pose a view: header view,tx,ty,tz,qw,qx,qy,qz[,stamp], metres, unit quaternion")
    parser.add_argument("--pose-sigma", type=number_list(2, "T,R (metres, radians)"), metavar="T,R",
                        help="the poses' 1-σ, metres and radians per axis (default: taken as exact)")
    mount = parser.add_mutually_exclusive_group()
    mount.add_argument("--tool-T-left", type=number_list(7, "TX,TY,TZ,QW,QX,QY,QZ"), metavar="TX,TY,TZ,QW,QX,QY,QZ",
                       help="the left camera in the tool-flange frame (hand-eye calibration): the poses are "
                            "then the flange's, world_T_tool, and world_T_left = world_T_tool · tool_T_left")
    mount.add_argument("--hand-eye", metavar="FILE",
                       help="the same mounting read from the file citrusmap calibrate-hand-eye wrote")
    parser.add_argument("--fruit-size", type=fruit_size, metavar="A,C",
                        help="the fruit's mean semi-axes in metres, equatorial A and polar C, for the session's "
                             "'fruit' key (default: left out, the thesis's 0.0445,0.0375 assumed)")
    parser.add_argument("--working-distance", type=number_list(2, "NEAR,FAR (metres)"), metavar="NEAR,FAR",
                        help="the camera-to-fruit distances, for the session's 'working_distance' key "
                             "(default: left out, 0.25-1.6 m assumed)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing session.yaml")


def run(args) -> int:
    from pathlib import Path

    import numpy as np

    from pipeline.assemble import assemble_session
    from pipeline.calibrate import expand_pattern
    from pipeline.frames import make_transform, quaternion_to_matrix
    from pipeline.poses_io import QUATERNION_TOLERANCE, read_poses_csv
    from pipeline.session import FruitPrior, PoseSigma, SessionError

    left = expand_pattern(args.left)
    right = None if args.right is None else expand_pattern(args.right)
    poses = read_poses_csv(args.poses)
    sigma = None
    if args.pose_sigma is not None:
        t, r = args.pose_sigma
        if t < 0 or r < 0:
            raise SessionError(f"--pose-sigma {t:g},{r:g}: must be ≥ 0")
        sigma = PoseSigma(t, r)
    tool_T_left = None
    if args.hand_eye is not None:
        from pipeline.hand_eye import load_hand_eye

        tool_T_left = load_hand_eye(args.hand_eye)
    if args.tool_T_left is not None:
        q = np.array(args.tool_T_left[3:])
        if abs(np.linalg.norm(q) - 1.0) > QUATERNION_TOLERANCE:
            raise SessionError(f"--tool-T-left: quaternion {q.tolist()} is not unit length (w x y z order)")
        tool_T_left = make_transform(quaternion_to_matrix(q / np.linalg.norm(q)), args.tool_T_left[:3])
    fruit = None
    if args.fruit_size is not None:
        a, c = args.fruit_size
        fruit = FruitPrior((a, a, c))
    session = assemble_session(args.session, args.calibration, left, poses, right, pose_sigma=sigma,
                               tool_T_left=tool_T_left, fruit=fruit, working_distance=args.working_distance,
                               overwrite=args.overwrite)
    kind = "stereo" if right is not None else "monocular"
    root = Path(args.session)
    print(f"{root / 'session.yaml'}: {len(session.views)} {kind} views, images in {root}; "
          f"next: citrusmap map {root} --db map.sqlite")
    return 0
