"""``citrusmap map``: ingest a session's views into a persistent fruit map (SQLite)."""
from __future__ import annotations

HELP = "fuse a session's views into the fruit map (GTSAM factor graph, SQLite map file)"
DESCRIPTION = (
    "Run perception on each view of SESSION and fuse its fruit observations into the map in DB "
    "(created if absent): data association across views, one ISAM2 update and one store "
    "transaction per view. Views already in the map are skipped, so the command can be run "
    "again and again as more views arrive; a map reopened later continues as if never closed. "
    "--method both uses stereo where a fruit is matched in both images and the statistical "
    "(known fruit size) estimate elsewhere. See docs/fusion.md.")


def add_arguments(parser) -> None:
    import argparse

    from . import add_jobs_argument

    parser.add_argument("session", metavar="SESSION", help="session folder (with session.yaml)")
    parser.add_argument("--db", required=True, metavar="FILE", help="map file (SQLite), created if absent")
    parser.add_argument("--method", default="both", choices=["stereo", "statistical", "both"],
                        help="per-view 3D estimate fed to the graph")
    parser.add_argument("--dense", action=argparse.BooleanOptionalAction, default=True,
                        help="dense-stereo estimates for detections without a stereo match, before the statistical "
                             "ones (pipeline.dense; --no-dense: the statistical estimate alone)")
    parser.add_argument("--mask-edges", action=argparse.BooleanOptionalAction, default=True,
                        help="stereo estimates for left detections without a right match from the right image's fruit "
                             "mask (pipeline.estimate.mask_edge_estimate; --no-mask-edges: dense or statistical alone)")
    parser.add_argument("--views", default=None, metavar="FIRST:LAST",
                        help="only views FIRST..LAST (0-based positions in session.yaml, LAST included; "
                             "either side may be empty)")
    parser.add_argument("--batch", action="store_true",
                        help="after ingesting, re-optimise the whole graph with Levenberg-Marquardt (offline)")
    parser.add_argument("--session-name", default=None, metavar="NAME",
                        help="name of the session inside the map (default: the folder name)")
    parser.add_argument("--model", default=None, metavar="PATH", help="detector model file or name (default: the simulator model for simulated sessions, else the shipped default)")
    add_jobs_argument(parser, "while the map takes them in order (the map is the same for any N)")
    parser.add_argument("--no-cloud", action="store_true",
                        help="skip the dense-stereo canopy cloud (the planner's foliage obstacles) for stereo sessions")
    from .recording import add_recording_arguments

    add_recording_arguments(parser, "each view this run ingests (its images, fruit masks, fitted ellipses, "
                                    "matched pairs and estimates), the map after each view, and the canopy cloud")


def parse_view_range(text: str | None, n: int) -> range:
    """``'FIRST:LAST'`` (inclusive, 0-based, either side optional) → a range over ``n`` views."""
    return view_bounds(text, n)[0]


def view_bounds(text: str | None, n: int) -> tuple[range, int]:
    """(the range :func:`parse_view_range` gives, the LAST asked for): a LAST beyond the session's
    views asks for views still to come, and the range stops at the last there is."""
    from pipeline.errors import CitrusmapError

    if text is None:
        return range(n), n - 1
    parts = text.split(":")
    try:
        if len(parts) == 1:
            first = last = int(parts[0])
        elif len(parts) == 2:
            first = int(parts[0]) if parts[0].strip() else 0
            last = int(parts[1]) if parts[1].strip() else n - 1
        else:
            raise ValueError
    except ValueError:
        raise CitrusmapError(f"--views {text!r}: expected FIRST:LAST with integers, e.g. 0:7") from None
    if first < 0 or first >= n:  # before the order check: '8:' on 8 views is past the end, not reversed
        raise CitrusmapError(f"--views {text!r}: the session has views 0..{n - 1}")
    if last < first:
        raise CitrusmapError(f"--views {text!r}: LAST ({last}) is before FIRST ({first})")
    return range(first, min(last, n - 1) + 1), last


def run(args) -> int:
    from pathlib import Path

    from pipeline.perceive import for_session, map_perception
    from pipeline.errors import CitrusmapError
    from pipeline.segment import model_for_session

    from . import open_session

    session = open_session(args)
    if args.session_name is not None and not args.session_name.strip():
        raise CitrusmapError("--session-name: must not be empty")
    name = args.session_name or Path(args.session).resolve().name
    chosen, asked_last = view_bounds(args.views, len(session.views))
    views = [session.views[i] for i in chosen]
    if asked_last >= len(session.views):  # views still to come: say what is there
        print(f"--views {args.views}: the session has views 0..{len(session.views) - 1} so far; "
              f"taking {chosen.start}..{chosen.stop - 1}")
    perception_method = {"stereo": "stereo", "statistical": "statistical", "both": "best"}[args.method]
    # a detection without a stereo match gets the dense stereo depth of its own pixels where the
    # right image has it, before the statistical estimate (pipeline.dense; off with --no-dense)
    # the recording shows each view's fruit masks; keeping them changes no estimate
    config = for_session(map_perception(perception_method, dense=args.dense, mask_edges=args.mask_edges,
                                        keep_masks=args.rrd is not None), session)
    model = model_for_session(session.root, args.model)
    ingested_ids: list[str] = []
    new_file = not Path(args.db).exists()
    try:
        return _map_views(args, session, name, views, model, config, ingested_ids)
    except BaseException:
        if new_file and not ingested_ids:  # nothing was mapped: leave no empty map file behind
            for suffix in ("", "-wal", "-shm"):
                Path(str(args.db) + suffix).unlink(missing_ok=True)
        raise


def _map_views(args, session, name: str, views, model, config, ingested_ids: list[str]) -> int:
    """Ingest ``views`` into the map file and print what happened; ``ingested_ids`` collects the
    views committed, for the caller to know when one fails."""
    import os
    import sys

    from fusion.mapper import Mapper, MapperConfig, RigMismatchError, for_fruit_size
    from fusion.store import MapStore, MapStoreError
    from pipeline.perceive import perceive_views
    from pipeline.progress import progress

    totals = {"ingested": 0, "skipped": 0, "observations": 0, "new": 0, "matched": 0, "moved": 0,
              "absorbed": 0, "merged": 0, "ignored": 0, "rejected": 0}
    reasons: dict[str, int] = {}
    methods: dict[str, int] = {}  # which estimator made each observation perception gave fusion
    update_s = []
    if os.path.exists(args.db) and not os.access(args.db, os.W_OK):  # before any perception runs
        raise MapStoreError(f"{args.db}: the map file is read-only; `citrusmap map` writes to it")
    from .recording import check_recording_path, open_recording, size_text

    check_recording_path(args)
    view_index = {v.id: k for k, v in enumerate(session.views)}  # the recording's `view` timeline
    with MapStore(args.db) as store, open_recording(args, "map") as log:
        try:
            # the association's radii and the merge distance follow the session's fruit size
            mapper = Mapper(store, session.rig, session=name,
                            config=for_fruit_size(MapperConfig(), session.fruit_mean_semi_axis_m))
        except RigMismatchError:  # the stored observations are re-read through the stored rig
            raise MapStoreError(f"{session.calibration_path}: differs from the calibration the map {store.path} "
                                f"holds for session '{name}'; map it as another session (--session-name) "
                                f"or into a new map file") from None
        cloud_covers = _cloud_coverage(store)
        stored_poses = {v.view_id: v.reported_pose for v in store.views(name)}
        todo = []
        for view in views:
            if store.has_view(name, view.id):
                totals["skipped"] += 1
                _warn_if_pose_changed(view, stored_poses.get(view.id), args.db)
            else:
                todo.append(view)
        perceived = perceive_views(todo, session.rig, model, config, jobs=args.jobs)
        try:
            for view, vr in progress(perceived, desc="map", total=len(todo)):
                observations = vr.observations
                r = mapper.ingest(view, observations)
                if r.skipped:  # another process ingested it meanwhile
                    totals["skipped"] += 1
                    continue
                for o in observations:
                    methods[o.method] = methods.get(o.method, 0) + 1
                    if o.from_right_mask:
                        methods["mask"] = methods.get("mask", 0) + 1
                ingested_ids.append(view.id)
                totals["ingested"] += 1
                totals["observations"] += r.n_observations
                for key in ("new", "matched", "moved", "absorbed", "merged", "ignored", "rejected"):
                    totals[key] += getattr(r, key)
                for code, n in r.reasons.items():
                    reasons[code] = reasons.get(code, 0) + n
                update_s.append(r.update_seconds)
                if log is not None:
                    _log_view(log, view_index[view.id], view, session.rig, config, vr, store)
        except BaseException:
            if ingested_ids:  # they stay: each view was its own transaction
                print(f"{args.db}: view(s) {', '.join(ingested_ids)} were ingested before this and stay "
                      f"in the map; their canopy cloud is added by the next `citrusmap map` of this session",
                      file=sys.stderr)
            raise
        finally:
            perceived.close()  # views perceived ahead of a failure are not fused: their workers stop
        if args.batch:
            mapper.optimize_batch()
        cloud_note = _update_canopy_cloud(store, session, name, cloud_covers, args)
        fruits = store.fruits(include_lost=True)
        n_views = len(store.views())
        if log is not None:
            _log_end(log, store, fruits, ingested_ids)
    by_status = {s: sum(f.status == s for f in fruits) for s in ("confirmed", "tentative", "picked", "lost")}
    mean_ms = 1000 * sum(update_s) / len(update_s) if update_s else 0.0
    print(f"{args.db}: ingested {totals['ingested']} views ({totals['skipped']} already in the map), "
          f"{totals['observations']} observations: {totals['matched']} matched, {totals['new']} new, "
          f"{totals['moved']} moved, {totals['absorbed']} absorbed at picked fruit, {totals['merged']} merged, "
          f"{totals['ignored']} ignored; {totals['rejected']} more rejected before association")
    if totals["skipped"] and not totals["ingested"]:  # what a second run with other settings meets
        print("(views already in the map keep what they were mapped with; to map them again, with "
              "another --method or detector, map into a new file or under another --session-name)")
    if methods:
        print("estimates: " + ", ".join(f"{methods[m]} {m}" for m in ("stereo", "dense", "statistical") if m in methods))
        if methods.get("mask"):
            print(f"of the stereo ones, {methods['mask']} from the right fruit mask (left detections without a right match)")
    if reasons:  # why observations stayed out of the graph (fusion.mapper.REASONS; stored per observation)
        print("left out: " + ", ".join(f"{n} {code}" for code, n in sorted(reasons.items(), key=lambda kv: -kv[1])))
    from planning.planner import ACTIVE_STATUSES, placed_fruits

    from .plan import PLACED_SIGMA_M

    # what `citrusmap plan` reaches for by default (--max-sigma): the active fruit placed within that σ
    placed = len(placed_fruits([f for f in fruits if f.status in ACTIVE_STATUSES], PLACED_SIGMA_M)[0])
    print(f"map: {n_views} views, {len(fruits)} fruits (" + ", ".join(f"{v} {k}" for k, v in by_status.items())
          + f"; {placed} active placed within σ {100 * PLACED_SIGMA_M:g} cm); mean ISAM2 update {mean_ms:.1f} ms"
          + (", batch LM re-optimised" if args.batch else ""))
    if cloud_note:
        print(cloud_note)
    if args.rrd is not None:
        print(f"recording: {args.rrd} ({len(ingested_ids)} views, {size_text(args.rrd)})")
    return 0


def _log_view(log, index: int, view, rig, config, vr, store) -> None:
    """One ingested view in the recording (its images read again: a decode costs a few ms, against
    perception's tens), and the map as it stands after it."""
    from pipeline.perceive import view_images

    from .recording import log_perceived_view

    log_perceived_view(log, index, view, rig, *view_images(view, config), vr)
    log.log_map(store.fruits(include_lost=True))


def _log_end(log, store, fruits, ingested_ids: list[str]) -> None:
    """The recording's last rows: the canopy cloud and the map as the run leaves it (a batch
    re-optimisation moves it; a run that ingests nothing shows it too)."""
    from planning.obstacles import CANOPY_CLOUD_NAME

    cloud = store.get_cloud(CANOPY_CLOUD_NAME)
    if cloud is not None and len(cloud):
        log.log_canopy(cloud)
    log.log_map(fruits)
    log.text(f"ingested {len(ingested_ids)} views: {', '.join(ingested_ids) or 'none'}; map: {len(fruits)} fruits")


def _warn_if_pose_changed(view, stored_pose, db) -> None:
    """A view already in the map is skipped; if the session now gives it another pose, say that the
    map keeps the one it was ingested with (to map the new one, use a new session name or map)."""
    import sys

    import numpy as np

    if stored_pose is None:
        return
    T = np.asarray(view.world_T_left, float)
    dt = float(np.linalg.norm(T[:3, 3] - stored_pose[:3, 3]))
    dr = float(np.linalg.norm(T[:3, :3] - stored_pose[:3, :3]))
    if dt > 1e-6 or dr > 1e-6:
        print(f"{db}: view '{view.id}' is already in the map with another pose ({dt:.3g} m away); the map "
              f"keeps the pose it was ingested with", file=sys.stderr)


def _cloud_coverage(store) -> set[tuple[str, str]]:
    """The (session, view id) pairs the map's canopy cloud is built from, read before ingesting."""
    from planning.obstacles import CANOPY_CLOUD_NAME

    covered = store.cloud_views(CANOPY_CLOUD_NAME)
    if covered is None and CANOPY_CLOUD_NAME in store.cloud_names():
        # a cloud stored before maps kept its views covers what the map holds now; written down
        # at once, so that a view this run ingests and then loses its cloud to is not taken as covered
        covered = {(v.session, v.view_id) for v in store.views()}
        store.set_cloud_views(CANOPY_CLOUD_NAME, covered)
    return covered or set()


def _update_canopy_cloud(store, session, name: str, covered: set[tuple[str, str]], args) -> str | None:
    """Dense-stereo canopy cloud of the session's views in the map that the map's 'canopy' cloud
    does not cover (``covered``: the views just ingested, and any an interrupted run left
    without), merged into it."""
    if args.no_cloud or not session.rig.is_stereo:
        return None
    import time

    import numpy as np

    from planning.obstacles import CANOPY_CLOUD_NAME, canopy_cloud_from_session, clean_cloud

    in_map = {v.view_id for v in store.views(name)}
    old = store.get_cloud(CANOPY_CLOUD_NAME)
    new = [v for v in session.views if v.id in in_map and (name, v.id) not in covered]
    if not new:
        return None
    t0 = time.perf_counter()
    points = canopy_cloud_from_session(session, new)
    if old is not None and len(old):
        # one voxel grid over both keeps the density even where the scans overlap
        points = clean_cloud(np.vstack([np.asarray(old, float), points]), nb_neighbors=1_000_000_000)
    store.put_cloud(CANOPY_CLOUD_NAME, points, views=covered | {(name, v.id) for v in new})
    return (f"canopy cloud '{CANOPY_CLOUD_NAME}': {len(points)} points "
            f"({'merged with the stored cloud, ' if old is not None and len(old) else ''}"
            f"dense stereo over {len(new)} views in {time.perf_counter() - t0:.1f} s)")
