"""``citrusmap detect``: per-view fruit observations of a session → observations.csv."""
from __future__ import annotations

HELP = "detect fruit in every view of a session and write per-view 3D observations (observations.csv)"
DESCRIPTION = (
    "Detect fruit in every view of SESSION (Fisher-LDA segmentation, ellipse fits), estimate each "
    "fruit's 3D centre by stereo and/or from the known fruit size, and write DIR/observations.csv "
    "(columns view,det,method,u,v,major_px,minor_px,angle_deg,x,y,z,sx,sy,sz,quality; u,v raw "
    "left-image pixels, x,y,z world metres, sx,sy,sz 1-sigma metres). See docs/perception.md.")


def add_arguments(parser) -> None:
    parser.add_argument("session", metavar="SESSION", help="session folder (with session.yaml)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--method", default="both", choices=["stereo", "statistical", "both", "best"],
                        help="3D estimate: stereo, statistical (known fruit size), both (a row each), "
                             "best (stereo where matched, else statistical)")
    parser.add_argument("--statistical-mode", default="spheroid", choices=["spheroid", "cone", "thesis"],
                        help="statistical model: spheroid (both ellipse axes, default), cone (major axis) or the thesis's Z = f·P_o/P_i")
    parser.add_argument("--matching", default="hungarian", choices=["hungarian", "greedy"],
                        help="stereo matching: global Hungarian or the thesis's greedy minimum distance")
    parser.add_argument("--triangulation", default="midpoint", choices=["midpoint", "opencv", "rectified"],
                        help="stereo triangulation")
    parser.add_argument("--stereo-disparity", default="edges", choices=["edges", "centres"],
                        help="stereo disparity: of the silhouette edges both images share (default) or of the two "
                             "fitted centres, as the thesis")
    parser.add_argument("--model", default=None, metavar="PATH",
                        help="detector model file or name (default: the simulator model for simulated sessions, else the shipped default)")
    parser.add_argument("--dense", action="store_true",
                        help="also write a 'dense' row (dense stereo depth of its pixels) for each detection without a stereo match")
    parser.add_argument("--mask-edges", action="store_true",
                        help="also write a 'stereo' row for each left detection without a right match whose outline "
                             "pairs with the right image's fruit mask (pipeline.estimate.mask_edge_estimate)")
    parser.add_argument("--no-verify", action="store_true",
                        help="ignore the detector model's verifier (pipeline/verify.py) and use the detector's own gates")
    parser.add_argument("--overlays", action="store_true",
                        help="also write DIR/overlays/<view>.png (mask and fitted ellipses on the left image)")
    from . import add_jobs_argument

    add_jobs_argument(parser, "in session order (the same rows for any N)")
    from .recording import add_recording_arguments

    add_recording_arguments(parser, "every view: its images, fruit masks, fitted ellipses, matched pairs and "
                                    "estimates, on the view timeline")


def run(args) -> int:
    from pathlib import Path

    from pipeline.detect import DetectorConfig
    from pipeline.observations_io import write_observations
    from pipeline.perceive import PerceptionConfig, for_session, perceive_images, perceive_views, view_images
    from pipeline.progress import progress
    from pipeline.segment import model_for_session

    from . import open_session
    from .recording import check_recording_path, log_perceived_view, open_recording, size_text

    check_recording_path(args)
    session = open_session(args)
    model = model_for_session(session.root, args.model)
    config = PerceptionConfig(method=args.method, statistical_mode=args.statistical_mode,
                              matching=args.matching, triangulation=args.triangulation,
                              stereo_disparity=args.stereo_disparity,
                              keep_masks=bool(args.overlays) or args.rrd is not None,
                              detect_config=DetectorConfig(verify=not args.no_verify), dense=args.dense,
                              mask_edges=args.mask_edges)
    config = for_session(config, session)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.overlays:  # overlays of views a previous run wrote and this session lacks would be stale
        ids = {f"{v.id}.png" for v in session.views}
        for old in sorted((out / "overlays").glob("*.png")):
            if old.name not in ids:
                old.unlink()
    observations = []
    n_det = 0
    with open_recording(args, "detect") as log:
        def perceived():
            """(view, its images or None, its ViewResult) in session order"""
            wants_images = args.overlays or log is not None
            if args.jobs > 1:  # the workers decode the images; they are read again only if drawn
                for view, result in perceive_views(session.views, session.rig, model, config, args.jobs):
                    yield view, view_images(view, config) if wants_images else (None, None), result
                return
            for view in session.views:
                left, right = view_images(view, config)  # decoded once, for perception, the overlay and the recording
                yield view, (left, right), perceive_images(view.id, left, right, session.rig, view.world_T_left,
                                                           model, config)

        for k, (view, (left, right), result) in enumerate(progress(perceived(), desc="detect",
                                                                   total=len(session.views))):
            observations.extend(result.observations)
            n_det += len(result.left_detections)
            if args.overlays:
                from pipeline.overlay import draw_overlay, write_png
                write_png(out / "overlays" / f"{view.id}.png", draw_overlay(left, result, session.rig.left))
            if log is not None:
                log_perceived_view(log, k, view, session.rig, left, right, result)
    path = write_observations(out / "observations.csv", observations)
    print(f"{len(session.views)} views, {n_det} left detections, {len(observations)} observations → {path}")
    if args.rrd is not None:
        print(f"recording: {args.rrd} ({len(session.views)} views, {size_text(args.rrd)})")
    return 0
