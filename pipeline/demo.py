"""The whole loop in simulation: scan a canopy, fuse the map, plan, pick fruit by fruit, re-map.

:func:`run_demo` is what ``citrusmap demo`` runs.  Steps:

1. simulate a stereo scan of a canopy into ``OUT/session`` (``pipeline.sim``);
2. perceive every view and ingest it into the map ``OUT/map.sqlite`` (``fusion.Mapper``);
3. build the canopy obstacle cloud (dense stereo) and plan the picking order and paths
   (``planning``), written to ``OUT/plan.json``;
4. picking loop: take the plan's next fruit, mark it picked in the map, remove it from the
   simulated scene and move its neighbours 1–3 cm (branches spring back), render a view of
   the spot from the side the rig saw it from, append that view to the session, perceive and
   ingest it, replan — until no planned fruit is left; then two views aimed at each map fruit
   seen in one view only (confirmed if it is really there, then picked), and a sweep of a few
   views over the whole tree (fruit hidden behind picked ones come into sight); picking goes
   on while a sweep brings new fruit (at most ``max_sweeps``); last, one approach to each map
   fruit seen in one view only that nothing confirmed (``try_unconfirmed``);
5. ``OUT/report.md``: the map's evaluation after the scan (thesis-style tables), the picking
   loop's record (true fruit left on the tree that were never confirmed are reported as
   failures), the recording's size and the wall time per phase.

The simulator, the displacements and the views are seeded, and the planner's roadmap has a
fixed size instead of a time budget; the picking order of more than 18 fruit comes from
fast-tsp's time-budgeted, randomly seeded search, so on a loaded machine two runs of one seed
can part (docs/demo.md).  A view that fusion cannot take is logged and skipped (the store's
transaction keeps the map intact).

Everything is logged to ``OUT/demo.rrd`` (:mod:`pipeline.rerun_log`).  ``OUT/run.json`` is the
run manifest (seed, configuration, steps done): a second run into the same folder continues
the same run or refuses a different one, so two runs are never mixed.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CitrusmapError
from .frames import invert_transform, make_transform, transform_points

MANIFEST = "run.json"
MANIFEST_VERSION = 1
#: What the demo writes into its folder (``--fresh`` removes exactly these).
OUTPUTS = ("session", "map.sqlite", "map.sqlite-wal", "map.sqlite-shm", "plan.json", "demo.rrd", "report.md",
           MANIFEST, "report-error-vs-distance.png", "report-estimated-vs-actual.png", "report-top-view.png")
DEFAULT_SEED = 7
VERIFY_PREFIX = "c"  # view ids of the close views that verify tentative fruit (scan: v…, picks: p…, sweeps: s…)


class DemoError(CitrusmapError):
    """The output folder holds another run, or a step of the demo cannot go on."""


@dataclass
class DemoConfig:
    """The demo's embedded defaults (all SI units).

    scenario : simulator scenario of the scan.
    n_fruits, n_views : scenario size (None: the scenario's default).
    scale : image scale of the simulated rig (1 = 640×480).
    method : perception method (see ``pipeline.perceive.METHODS``).
    dense : dense-stereo estimates for left detections without a stereo match
        (``PerceptionConfig.dense``, :mod:`pipeline.dense`); off: with it, seeds 2 and 7 each
        failed once (a fruit left, a picked fruit back in the map; docs/demo.md).
    neighbour_radius_m : fruit within this distance of a picked one move when it is picked …
    displacement_m : … by a random offset of this length range (metres).
    view_distance_m : distance of the verification viewpoint from the picked fruit (None: that of
        the nearest scan view).
    ee_radius_m : end-effector radius for the planner.
    max_sweeps, sweep_views, sweep_shift_m : when no planned fruit is left, up to ``max_sweeps``
        sweeps of ``sweep_views`` views each (scan viewpoints moved ``sweep_shift_m`` sideways)
        look at the whole tree again; picking goes on while a sweep brings new fruit.
    verify_tentative, verify_views, verify_shift_m : when the plan is done, look at each map fruit
        seen in one view only (tentative, or lost by fusion after missed predictions) from close
        by: ``verify_views`` views aimed at it, ``verify_shift_m`` to either side, so a real fruit
        gets confirmed and picked.
    try_unconfirmed : before leaving the tree, the arm tries once each map fruit that was seen in
        one view only and that the close views could not confirm (not one the robot found empty,
        and not within a fruit's width of a picked one).  An approach costs seconds; a fruit left
        on the tree costs the fruit (one mostly hidden behind leaves is seen well once, if ever).
    roadmap_milestones : size of the planner's roadmap; a fixed size rather than a time budget
        keeps a seed's run the same on a loaded machine.
    replan_move_m : the planner sees a fruit's new fused position only once it moved this far.
    detector : detector model name or path (None: the model trained on the simulator's renders).
    max_steps_factor : safety stop after this many steps per initial map fruit.
    jpeg_quality : quality of the images in the recording.
    """

    scenario: str = "canopy"
    n_fruits: int | None = None
    n_views: int | None = None
    scale: float = 1.0
    method: str = "best"  # stereo where a fruit is matched in both images, else statistical (as `citrusmap map`)
    dense: bool = False  # … or first the dense stereo depth of its pixels (pipeline.dense)
    neighbour_radius_m: float = 0.15
    displacement_m: tuple[float, float] = (0.01, 0.03)
    view_distance_m: float | None = None
    ee_radius_m: float = 0.03
    max_steps_factor: float = 4.0
    jpeg_quality: int = 75
    canopy_voxel_m: float = 0.01
    detector: str | None = None  # detector model name or path (None: the simulator's model)
    replan_move_m: float = 0.005  # a fruit moving less than this keeps its planned approach
    plan_statuses: tuple[str, ...] = ("confirmed",)  # which map fruit the robot reaches for
    max_sweeps: int = 2  # whole-tree sweeps when the plan is done (fruit hidden before come into view)
    sweep_views: int = 6  # views per sweep, spread over the scan
    sweep_shift_m: float = 0.12  # sweep viewpoints sit this far beside the scan's (alternating sides)
    verify_tentative: bool = True  # close views of each tentative fruit when the plan is done
    verify_views: int = 2  # close views per tentative fruit …
    verify_shift_m: float = 0.03  # … this far to either side of the one centred on it
    try_unconfirmed: bool = True  # before leaving, one approach to each candidate nothing confirmed
    roadmap_milestones: int | None = 500  # planner roadmap size (None: PlannerConfig's time budget)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["displacement_m"] = list(self.displacement_m)
        d["plan_statuses"] = list(self.plan_statuses)
        return d


@dataclass
class DemoResult:
    """What :func:`run_demo` did (figures are measured, not targets)."""

    out_dir: Path
    seconds: float
    n_true: int
    picked: list[str] = field(default_factory=list)          # map ids picked (real fruit)
    lost: list[str] = field(default_factory=list)            # map ids with no fruit there
    unreachable: dict = field(default_factory=dict)          # map id -> reason
    reappeared: list[str] = field(default_factory=list)      # map fruit that came back where one was picked
    unconfirmed: list[str] = field(default_factory=list)     # tentative map fruit never reached for
    tried: list[str] = field(default_factory=list)           # unconfirmed candidates the arm tried at the end
    skipped_views: list[str] = field(default_factory=list)   # views fusion could not take
    n_views: int = 0                                         # views in the session at the end
    phase_seconds: dict = field(default_factory=dict)        # wall time per phase
    left_on_tree: list[str] = field(default_factory=list)    # true fruit never picked
    missed: list[str] = field(default_factory=list)          # … of them, not reported unreachable
    summary: dict = field(default_factory=dict)              # evaluation after the scan
    rrd_bytes: int = 0
    status: str = "done"


# --------------------------------------------------------------------------- manifest
def _manifest(seed: int, config: DemoConfig) -> dict:
    return {"format": f"citrusmap-demo/{MANIFEST_VERSION}", "seed": int(seed), "config": config.as_dict(),
            "status": "running", "stage": "start", "steps": []}


def _write_manifest(out: Path, m: dict) -> None:
    tmp = out / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(m, indent=1))
    tmp.replace(out / MANIFEST)  # atomic: a killed run leaves the old or the new manifest


def prepare_output(out: Path, seed: int, config: DemoConfig, mode: str = "auto") -> dict:
    """Decide what to do with ``out`` and return the manifest to work with.

    ``mode``: 'auto' continues a matching run and refuses a different one; 'fresh' deletes the
    demo's outputs in ``out`` first; 'continue' requires a run to continue.

    Raises
    ------
    DemoError
        When ``out`` holds another run (different seed or configuration), files of an unknown
        run, or nothing to continue.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DemoError(f"{out}: exists and is not a folder")
    path = out / MANIFEST
    if mode == "fresh":
        for name in OUTPUTS:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    wanted = _manifest(seed, config)
    if path.is_file():
        try:
            have = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise DemoError(f"{path}: unreadable run manifest ({exc}); delete {out} or pass --fresh") from None
        differs = [k for k in ("format", "seed", "config") if have.get(k) != wanted[k]]
        if differs:
            detail = "; ".join(f"{k}: folder has {have.get(k)!r}, asked for {wanted[k]!r}" for k in differs
                               if k != "config")
            if "config" in differs:
                keys = sorted(k for k in wanted["config"] if (have.get("config") or {}).get(k) != wanted["config"][k])
                detail = (detail + "; " if detail else "") + f"configuration differs in {', '.join(keys)}"
            raise DemoError(f"{out}: holds another demo run ({detail}); pass --fresh to replace it, "
                            f"or choose another --out")
        return have
    if mode == "continue":
        raise DemoError(f"{path}: no run to continue; run without --continue to start one")
    leftovers = [name for name in OUTPUTS if (out / name).exists()]
    if leftovers:
        raise DemoError(f"{out}: holds demo outputs ({', '.join(leftovers)}) but no {MANIFEST}, so they may "
                        f"belong to another run; pass --fresh to replace them, or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    _write_manifest(out, wanted)
    return wanted


# --------------------------------------------------------------------------- helpers
def _true_fruit_of(map_fruit, scene, gate: float = 0.045) -> str | None:
    """Id of the scene's true fruit at a map fruit (nearest centre within ``gate``), or None."""
    if not scene.fruits:
        return None
    centres = np.array([f.center for f in scene.fruits])
    d = np.linalg.norm(centres - map_fruit.position, axis=1)
    k = int(np.argmin(d))
    return scene.fruits[k].id if d[k] <= gate else None


def neighbour_displacements(scene, picked_center: np.ndarray, radius: float, lengths: tuple[float, float],
                            rng: np.random.Generator) -> dict:
    """Random offsets (metres) of the fruit within ``radius`` of a picked fruit: {id: (3,)}."""
    out = {}
    for f in scene.fruits:
        if np.linalg.norm(f.center - picked_center) <= radius:
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            out[f.id] = d * rng.uniform(*lengths)
    return out


def verification_pose(fruit_position: np.ndarray, scan_poses: list[np.ndarray], distance: float | None = None
                      ) -> np.ndarray:
    """``world_T_left`` of a view centred on ``fruit_position``.

    Takes the orientation of the scan pose that had the fruit nearest to its optical axis (the
    side the rig saw it from, whose line of sight is free) and moves the camera along its own
    image plane so that the fruit is on the optical axis, at that view's depth (or
    ``distance``).
    """
    best, best_off = None, np.inf
    for T in scan_poses:
        p = transform_points(invert_transform(T), fruit_position)
        if p[2] <= 0:
            continue
        off = np.hypot(p[0], p[1]) / p[2]
        if off < best_off:
            best, best_off, depth = T, off, p[2]
    if best is None:
        raise DemoError("no scan view looks towards the fruit")
    R = best[:3, :3]
    z = distance if distance is not None else depth
    return make_transform(R, fruit_position - R[:, 2] * z)


def _near_image_centre(point_world: np.ndarray, world_T_left: np.ndarray, camera, share: float = 0.3) -> bool:
    """The point projects within ``share`` of the image size of the principal point."""
    p = transform_points(invert_transform(world_T_left), point_world)
    if p[2] <= 0:
        return False
    du, dv = camera.project(p, distort=False)[0] - (camera.cx, camera.cy)
    return abs(du) < share * camera.width and abs(dv) < share * camera.height


def plan_as_dict(plan) -> dict:
    """A plan object or dict as plain JSON-able data (keys: order, legs, skipped, total_length …)."""
    if isinstance(plan, dict):
        d = plan
    elif hasattr(plan, "to_json"):
        return json.loads(plan.to_json())
    elif hasattr(plan, "to_dict"):
        d = plan.to_dict()
    else:
        d = dataclasses.asdict(plan)

    def plain(v):
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, dict):
            return {str(k): plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, (np.floating, np.integer)):
            return v.item()
        return v
    return plain(d)


def _plan_parts(pd: dict, fruits_by_id: dict):
    """(order ids, legs as (K,3) arrays, target points, skipped {id: reason}) from a plan dict."""
    order = [str(x) for x in pd.get("order", [])]
    legs = []
    for leg in pd.get("legs", []):
        wp = leg.get("waypoints") if isinstance(leg, dict) else leg
        if wp is not None and len(wp) >= 2:
            legs.append(np.asarray(wp, float).reshape(-1, 3))
    targets = np.array([fruits_by_id[i].position for i in order if i in fruits_by_id]).reshape(-1, 3)
    skipped = pd.get("skipped") or {}
    if isinstance(skipped, list):
        skipped = {str(s.get("id", s.get("fruit"))) if isinstance(s, dict) else str(s):
                   (s.get("reason", "") if isinstance(s, dict) else "") for s in skipped}
    return order, legs, targets, {str(k): str(v) for k, v in skipped.items()}


def sweep_poses(scan_poses: list[np.ndarray], n_views: int, shift_m: float) -> list[np.ndarray]:
    """``n_views`` poses spread over the scan, each moved ``shift_m`` along its own image x axis.

    A sweep looks at the whole tree again after picking: fruit that were hidden behind picked
    ones are in sight now, and the shifted viewpoints see gaps between leaves the scan did not.
    """
    idx = np.unique(np.round(np.linspace(0, len(scan_poses) - 1, max(1, n_views))).astype(int))
    out = []
    for i in idx:
        T = np.array(scan_poses[i], float)
        T[:3, 3] = T[:3, 3] + T[:3, 0] * shift_m
        out.append(T)
    return out


class _Phases:
    """Wall-clock seconds per phase of the run (``with phases("render"): ...``)."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    def __call__(self, name: str):
        phases = self

        class _Timer:
            def __enter__(self):
                self.t = time.perf_counter()

            def __exit__(self, *exc):
                phases.seconds[name] = phases.seconds.get(name, 0.0) + time.perf_counter() - self.t
        return _Timer()


# --------------------------------------------------------------------------- the run
def run_demo(out_dir: str | Path = "out", seed: int = DEFAULT_SEED, config: DemoConfig | None = None, *,
             mode: str = "auto", spawn: bool = False, serve_web: bool = False, echo=print) -> DemoResult:
    """Run (or continue) the demo into ``out_dir``; see the module docstring.

    Parameters
    ----------
    out_dir : output folder.
    seed : simulator seed (also seeds the neighbour displacements and the picking views).
    config : :class:`DemoConfig` (defaults when None).
    mode : 'auto', 'fresh' or 'continue' (see :func:`prepare_output`).
    spawn, serve_web : also stream to a native viewer / serve the web viewer.
    echo : where progress lines go.
    """
    from fusion.mapper import Mapper
    from fusion.store import MapStore
    from planning.obstacles import Workspace, canopy_cloud_from_session
    from planning.planner import PickingPlanner, PlannerConfig, PlanningFailure, PlanningInputError

    from .evaluate import evaluate_map, read_truth_views
    from .perceive import PerceptionConfig, perceive_images
    from .progress import progress
    from .rerun_log import RerunLog
    from .session import load_session
    from .sim.scenarios import perturb_pose
    from .sim.writer import append_view, scenario_of_session, simulate_session, write_scene_ground_truth

    t0 = time.perf_counter()
    phases = _Phases()
    config = config or DemoConfig()
    out = Path(out_dir)
    manifest = prepare_output(out, seed, config, mode)
    if manifest.get("status") == "done":
        echo(f"{out}: this demo run (seed {seed}) is already complete; see {out / 'report.md'} "
             f"(pass --fresh to run it again)")
        return DemoResult(out, 0.0, 0, status="already complete")
    continuing = manifest.get("stage") != "start"
    session_dir = out / "session"
    overrides = {k: v for k, v in (("n_fruits", config.n_fruits), ("n_views", config.n_views),
                                   ("scale", config.scale if config.scale != 1 else None)) if v is not None}

    # 1. simulate the scan
    if not (session_dir / "session.yaml").is_file():
        if session_dir.exists():
            shutil.rmtree(session_dir)  # a half-written scan of this run: render it again
        echo(f"simulating the {config.scenario} scan (seed {seed}) into {session_dir}")
        with phases("simulate scan"):
            simulate_session(config.scenario, seed, session_dir, **overrides)
    spec = scenario_of_session(session_dir)
    scene = spec.scene
    n_scan = len(spec.view_ids)
    truth0 = list(spec.ground_truth)
    # replay the picking steps already done (continue): the scene as it is now
    for step in manifest["steps"]:
        if step.get("truth_id"):
            scene = scene.without([step["truth_id"]])
        moves = {k: np.array(v) for k, v in (step.get("moved") or {}).items() if k in {f.id for f in scene.fruits}}
        if moves:
            scene = scene.with_displacements(moves)

    log = RerunLog(out / "demo.rrd", recording_id=f"citrusmap-demo-{seed}", spawn=spawn, serve_web=serve_web,
                   jpeg_quality=config.jpeg_quality)
    for msg in log.messages:
        echo(msg)
    pconf = PerceptionConfig(method=config.method, keep_masks=True, dense=config.dense)
    from .segment import model_for_session
    model = model_for_session(session_dir, config.detector)
    result = DemoResult(out, 0.0, len(truth0))
    result.skipped_views = list(manifest.get("skipped_views", []))
    detections_by_view: dict[str, np.ndarray] = {}
    try:
        with MapStore(out / "map.sqlite") as store:
            session = load_session(session_dir)
            fusion = {"mapper": Mapper(store, session.rig, session="demo")}

            def see(view, pick_step):
                """Perceive one view, ingest it (once), log it.

                A view that fusion cannot take is logged and skipped: the store's transaction
                leaves the map as it was, and the mapper is rebuilt from the store.
                """
                left, right = view.load_left(), view.load_right()  # decoded once: perception and the log
                with phases("perceive"):
                    vr = perceive_images(view.id, left, right, session.rig, view.world_T_left, model, pconf)
                detections_by_view[view.id] = np.array([d.raw_centroid for d in vr.left_detections]).reshape(-1, 2)
                if not store.has_view("demo", view.id) and view.id not in result.skipped_views:
                    with phases("ingest"):
                        try:
                            fusion["mapper"].ingest(view, vr.observations)
                        except Exception as exc:  # noqa: BLE001 — one bad view must not end the run
                            result.skipped_views.append(view.id)
                            manifest["skipped_views"] = result.skipped_views
                            msg = f"view {view.id}: fusion failed ({type(exc).__name__}: {exc}); view skipped"
                            echo(msg)
                            log.text(msg, level="ERROR")
                            fusion["mapper"] = Mapper(store, session.rig, session="demo")
                with phases("rerun logging"):
                    log.set_time(view=[v.id for v in session.views].index(view.id), pick=pick_step)
                    log.log_view(view.id, view.world_T_left, session.rig, left, right,
                                 left_mask=vr.left_mask, right_mask=vr.right_mask,
                                 left_detections=vr.left_detections, right_detections=vr.right_detections,
                                 matches=vr.matches, observations=vr.observations)
                return vr

            def render_and_see(T_true, vid, rng_pose, view_seed, pick_step):
                """Render the current scene from ``T_true`` as view ``vid`` (once), then :func:`see` it."""
                nonlocal session
                if vid not in {v.id for v in session.views}:
                    T_rep = T_true if spec.pose_sigma is None else perturb_pose(T_true, spec.pose_sigma, rng_pose)
                    with phases("render"):
                        append_view(session_dir, scene, T_true, view_id=vid, rig=session.rig, reported_pose=T_rep,
                                    pose_sigma=spec.pose_sigma, seed=view_seed)
                        session = load_session(session_dir)
                return see(session.view(vid), pick_step)

            # 2. map the scan (views already in the map are only logged)
            log.log_truth([t.id for t in truth0], [t.center for t in truth0], [t.semi_axes for t in truth0])
            for view in progress(session.views[:n_scan], desc="map scan"):
                see(view, 0)
                with phases("rerun logging"):
                    log.log_map(store.fruits(include_lost=True))
            scan_fruits = store.fruits(include_picked=True, include_lost=True)
            if not continuing:
                manifest["scan_map"] = [{"id": f.id, "status": f.status} for f in scan_fruits]
            truth_views = read_truth_views(session_dir / "ground_truth_views.csv")
            scan_views = session.views[:n_scan]
            # picked fruit count too: a continued run has picked some of the scan's fruit already
            with phases("evaluate"):
                ev = evaluate_map(scan_fruits, truth0, scan_views, session.rig,
                                  [r for r in truth_views if r["view"] in {v.id for v in scan_views}],
                                  statuses=("confirmed", "tentative", "picked"),
                                  detections_by_view={v.id: detections_by_view[v.id] for v in scan_views})
                # the fused part of the map alone: tentative fruit are single-view estimates
                ev_confirmed = evaluate_map(scan_fruits, truth0, scan_views, session.rig, None,
                                            statuses=("confirmed", "picked"))
            sc = ev_confirmed.summary()
            ev.extra["mean depth error, confirmed fruit only"] = (
                f"{sc.get('depth_error_pct', float('nan')):.3f} % over {sc['n_matched']} fruit "
                f"(max {sc.get('depth_error_pct_max', float('nan')):.2f} %)")
            result.summary = ev.summary()
            result.summary["depth_error_pct_confirmed"] = sc.get("depth_error_pct", float("nan"))
            s = result.summary
            echo(f"scan mapped: {s['n_map']} fruit in the map for {s['n_truth']} true fruit; mean depth error "
                 f"{s.get('depth_error_pct', float('nan')):.3f} % ({s['depth_error_pct_confirmed']:.3f} % over "
                 f"confirmed fruit)")
            manifest["stage"] = "mapped"
            _write_manifest(out, manifest)

            # 3. canopy obstacles and the first plan
            canopy = store.get_cloud("canopy")
            if canopy is None:
                echo("dense stereo for the canopy obstacle cloud")
                with phases("canopy cloud"):
                    canopy = canopy_cloud_from_session(session, views=[v.id for v in scan_views],
                                                       voxel=config.canopy_voxel_m)
                store.put_cloud("canopy", canopy)
            log.log_canopy(canopy)
            scan_poses = [v.world_T_left for v in scan_views]
            start = np.mean([T[:3, 3] for T in scan_poses], axis=0)

            # a roadmap of a fixed size (not a time budget) makes the plan, and so the run, repeatable
            pconfig = PlannerConfig(roadmap_milestones=config.roadmap_milestones)
            planner = PickingPlanner(Workspace.from_fruits([], canopy=canopy, ee_radius=config.ee_radius_m), pconfig)
            current = {"plan": None}

            planned_at: dict[str, np.ndarray] = {}  # fruit id -> the position the planner last saw
            # the last tries (DemoConfig.try_unconfirmed): candidates chosen once, each tried once
            picked_or_tried = {st.get("map_id") for st in manifest["steps"]}
            trying: set[str] = set(manifest.get("final_tries", [])) - picked_or_tried

            def plan_now(at_fruit: str | None = None, picked: bool = False):
                """Plan (first time) or replan after a pick, reusing the planner's leg costs.

                Every ingest moves every fused fruit by fractions of a millimetre; the planner
                would take each as a new obstacle and recompute every approach.  So a fruit's
                planning position only follows the map when it moved by more than
                ``replan_move_m`` (a branch springing back does; re-estimation noise does not).
                """
                live = []
                for f in store.fruits(include_picked=False, include_lost=True):
                    if f.status not in config.plan_statuses and f.id not in trying:
                        continue  # a tentative fruit (one view) is not reached for until confirmed
                    old = planned_at.get(f.id)
                    if old is None or np.linalg.norm(f.position - old) > config.replan_move_m:
                        planned_at[f.id] = f.position.copy()
                    # a last try is planned like a tentative fruit (the store keeps it lost)
                    status = "tentative" if f.id in trying else f.status
                    live.append(dataclasses.replace(f, position=planned_at[f.id], status=status))
                plan = current["plan"]
                here = start
                if plan is not None and at_fruit in plan.approaches:
                    here = plan.approaches[at_fruit].pregrasp  # the robot backs out to the pre-grasp point
                with phases("plan"):
                    try:
                        try:
                            if plan is not None and picked and at_fruit is not None:
                                plan = planner.replan_after_pick(plan, at_fruit, live)
                            else:
                                plan = planner.plan(live, here)
                        except PlanningInputError:  # the pre-grasp point is now blocked: back off to start
                            plan = planner.plan(live, start)
                    except PlanningFailure as exc:  # a cached leg went stale: plan again from scratch
                        log.text(f"replanning from scratch ({exc})", level="WARN")
                        planner.__init__(planner.ws, planner.config)
                        plan = planner.plan(live, start)
                current["plan"] = plan
                pd = plan_as_dict(plan)
                (out / "plan.json").write_text(json.dumps(pd, indent=1))
                order, legs, targets, skipped = _plan_parts(pd, {f.id: f for f in live})
                with phases("rerun logging"):
                    log.log_plan(legs, order, targets, start=np.asarray(pd.get("start", start), float))
                return order, skipped

            order, skipped = plan_now()
            echo(f"plan: {len(order)} fruit in order, {len(skipped)} unreachable")

            # 4. picking loop: one new view per pick; a sweep of the whole tree when the plan is done
            n_initial = max(1, len(order) + len(skipped))
            max_steps = int(np.ceil(config.max_steps_factor * n_initial)) + 2 + config.max_sweeps
            step_no = len(manifest["steps"])
            sweeps = sum(st.get("action") == "sweep" for st in manifest["steps"])
            picked_places: list[np.ndarray] = [np.array(st["position"]) for st in manifest["steps"]
                                               if st.get("truth_id")]
            bar = progress(total=len(order), desc="picking")
            verified: set[str] = {i for st in manifest["steps"] for i in st.get("verified", [])}
            # a continued run reports the whole run's picks, not only this invocation's
            result.picked = [st["map_id"] for st in manifest["steps"] if st.get("action") == "pick" and st.get("truth_id")]
            result.lost = [st["map_id"] for st in manifest["steps"] if st.get("action") == "pick" and not st.get("truth_id")]

            def unverified_tentative():
                # fruit seen in one view only: tentative ones, and those fusion gave up on (lost
                # after missed predictions: a mostly hidden fruit is missed often), but not the ones
                # the robot found empty.  A fruit first seen in a verification view is not looked at
                # again: close views would otherwise chase each other's single-view phantoms.
                if not config.verify_tentative:
                    return []
                found_empty = set(result.lost)
                return [f for f in store.fruits(include_picked=False, include_lost=True)
                        if (f.status == "tentative" or (f.status == "lost" and f.n_views == 1
                                                        and f.id not in found_empty))
                        and f.id not in verified and not f.first_seen.startswith(VERIFY_PREFIX)]

            def last_try_candidates():
                # seen once, never confirmed, not found empty, and not overlapping a picked fruit
                # (a candidate there is most likely that fruit seen before it was picked)
                found_empty = set(result.lost)
                return [f for f in store.fruits(include_picked=False, include_lost=True)
                        if f.status in ("tentative", "lost") and f.n_views == 1 and f.id not in found_empty
                        and not any(np.linalg.norm(f.position - p) < 2 * f.radius for p in picked_places)]

            def start_last_tries() -> bool:
                """Choose the last tries (once per run); True when there is any to make."""
                nonlocal order, skipped, max_steps
                if not config.try_unconfirmed:
                    return False
                tries = [f.id for f in last_try_candidates()]
                manifest["final_tries"] = tries
                _write_manifest(out, manifest)
                if not tries:
                    return False
                trying.update(tries)
                max_steps += len(tries)
                order, skipped = plan_now()
                log.text(f"last tries: {len(tries)} candidate(s) seen once and never confirmed")
                return bool(order)

            while step_no < max_steps:
                # a pick a stopped run began but did not record is done first, the same way
                redo = manifest.pop("pending_pick", None)
                if redo is not None:
                    step_no, fid = int(redo["step"]), redo["map_id"]
                else:
                    pending = unverified_tentative() if not order else []
                    if pending:
                        # a fruit seen in one view only is not reached for; views aimed at it confirm
                        # it (seen in two views) if it is there
                        step_no += 1
                        vids, looked_at = [], []
                        for k, f in enumerate(pending):
                            if f.id in verified:
                                continue  # near the middle of an earlier verification view
                            looked_at.append(f.id)
                            T_centre = verification_pose(f.position, scan_poses, config.view_distance_m)
                            # two views a little apart: a real fruit is seen in both (two views confirm
                            # it even when it comes back as a new map fruit), a phantom rarely
                            for j, dx in enumerate(np.linspace(-1, 1, config.verify_views) * config.verify_shift_m
                                                   if config.verify_views > 1 else [0.0]):
                                T_true = T_centre.copy()
                                T_true[:3, 3] += T_true[:3, 0] * dx
                                vid = f"{VERIFY_PREFIX}{step_no:03d}{k:02d}{j}"
                                render_and_see(T_true, vid, np.random.default_rng([seed, 7, step_no, k, j]),
                                               np.random.default_rng([seed, 8, step_no, k, j]), step_no)
                                vids.append(vid)
                            verified.add(f.id)
                            # the views also look at the other candidates near their middle
                            for g in pending:
                                if g.id not in verified and _near_image_centre(g.position, T_centre, session.rig.left):
                                    verified.add(g.id)
                                    looked_at.append(g.id)
                        record = {"step": step_no, "action": "verify", "map_id": None, "truth_id": None,
                                  "position": None, "moved": {}, "views": vids, "verified": looked_at}
                        manifest["steps"].append(record)
                        _write_manifest(out, manifest)
                        order, skipped = plan_now()
                        log.text(f"step {step_no}: {len(vids)} verification view(s) of tentative fruit; "
                                 f"{len(order)} fruit to pick")
                        bar.total = max(bar.total or 0, bar.n + len(order))
                        continue
                    if not order and "final_tries" not in manifest and sweeps >= config.max_sweeps:
                        if start_last_tries():
                            continue
                    if not order:
                        if sweeps >= config.max_sweeps or "final_tries" in manifest:
                            break
                        # the plan is done: look at the whole tree again for fruit not yet in the map
                        step_no += 1
                        sweeps += 1
                        before = {f.id for f in store.fruits(include_picked=False) if f.status in config.plan_statuses}
                        poses = sweep_poses([spec.true_poses[i] for i in range(n_scan)], config.sweep_views,
                                            config.sweep_shift_m * (1 if sweeps % 2 else -1))
                        vids = [f"s{step_no:03d}{k}" for k in range(len(poses))]
                        for k, (T_true, vid) in enumerate(zip(poses, vids)):
                            render_and_see(T_true, vid, np.random.default_rng([seed, 5, step_no, k]),
                                           np.random.default_rng([seed, 6, step_no, k]), step_no)
                        record = {"step": step_no, "action": "sweep", "map_id": None, "truth_id": None,
                                  "position": None, "moved": {}, "views": vids}
                        manifest["steps"].append(record)
                        _write_manifest(out, manifest)
                        order, skipped = plan_now()
                        new = [i for i in order if i not in before]
                        log.text(f"step {step_no}: sweep of {len(vids)} views; {len(new)} new fruit to pick")
                        if not new and not unverified_tentative():
                            if start_last_tries():
                                continue
                            break  # the sweep found nothing more to pick or to look at
                        bar.total = (bar.total or 0) + len(order)
                        continue
                    step_no += 1
                    fid = order[0]
                fruit = {f.id: f for f in store.fruits(include_picked=True, include_lost=True)}[fid]
                truth_id = _true_fruit_of(fruit, scene)
                rng = np.random.default_rng([seed, 3, step_no])
                # write ahead: a run stopped from here on redoes this pick when continued (the store
                # and the session may already hold its effects; redoing them changes nothing)
                manifest["pending_pick"] = {"step": step_no, "map_id": fid}
                _write_manifest(out, manifest)
                record = {"step": step_no, "map_id": fid, "truth_id": truth_id,
                          "position": fruit.position.tolist(), "moved": {}, "action": "pick"}
                if truth_id is None:
                    store.set_status(fid, "lost")
                    result.lost.append(fid)
                    log.set_time(view=len(session.views) - 1, pick=step_no)
                    log.text(f"step {step_no}: no fruit at {fid}; marked lost", level="WARN")
                else:
                    store.mark_picked(fid)
                    result.picked.append(fid)
                    true_centre = scene.fruit(truth_id).center.copy()
                    scene = scene.without([truth_id])
                    moves = neighbour_displacements(scene, true_centre, config.neighbour_radius_m,
                                                    config.displacement_m, rng)
                    if moves:
                        scene = scene.with_displacements(moves)
                    record["moved"] = {k: v.tolist() for k, v in moves.items()}
                    picked_places.append(true_centre)
                    # one new view: the emptied spot, from the side the rig saw the fruit from
                    T_true = verification_pose(true_centre, scan_poses, config.view_distance_m)
                    before = {f.id for f in store.fruits(include_picked=True, include_lost=True)}
                    render_and_see(T_true, f"p{step_no:03d}", rng, np.random.default_rng([seed, 4, step_no]), step_no)
                    log.text(f"step {step_no}: picked {fid} (true {truth_id}); moved {len(moves)} neighbour(s)")
                    # a new fruit where one was picked means the picked one came back
                    for f in store.fruits(include_picked=False):
                        if f.id not in before and _true_fruit_of(f, scene) is None and any(
                                np.linalg.norm(f.position - p) < 0.045 for p in picked_places):
                            result.reappeared.append(f.id)
                if fid in trying:
                    trying.discard(fid)
                    record["last_try"] = True
                manifest["steps"].append(record)
                manifest.pop("pending_pick", None)
                _write_manifest(out, manifest)
                with phases("rerun logging"):
                    log.log_map(store.fruits(include_lost=True))
                    log.log_truth([f.id for f in scene.fruits], [f.center for f in scene.fruits],
                                  [f.semi_axes for f in scene.fruits])
                order, skipped = plan_now(fid, picked=truth_id is not None)
                bar.update(1)
                bar.total = max(bar.total or 0, bar.n + len(order))
            bar.close()
            if order:
                echo(f"stopped after {step_no} steps (the limit) with {len(order)} fruit still planned")
                result.status = "step limit"
            result.unreachable = skipped
            result.left_on_tree = [f.id for f in scene.fruits]
            by_id = {f.id: f for f in store.fruits(include_picked=True, include_lost=True)}
            unreachable_truth = {_true_fruit_of(by_id[i], scene) for i in skipped if i in by_id}
            result.missed = [i for i in result.left_on_tree if i not in unreachable_truth]
            result.unconfirmed = [f.id for f in store.fruits(include_picked=False) if f.status == "tentative"]
            result.tried = [st["map_id"] for st in manifest["steps"] if st.get("last_try")]
            result.n_views = len(session.views)
            write_scene_ground_truth(session_dir, scene, "ground_truth_after_picking.csv")
            final_fruits = store.fruits(include_picked=True, include_lost=True)
            log.log_map(final_fruits)
            manifest["status"] = "done"
            manifest["stage"] = "done"
            _write_manifest(out, manifest)
    finally:
        log.close()
    result.rrd_bytes = (out / "demo.rrd").stat().st_size if (out / "demo.rrd").exists() else 0
    with phases("report"):
        result.seconds = time.perf_counter() - t0
        result.phase_seconds = phases.seconds
        write_demo_report(out, result, ev, truth0, scan_fruits, manifest, config, seed, final_fruits, continuing)
    result.seconds = time.perf_counter() - t0
    echo(f"done in {result.seconds:.0f} s: picked {len(result.picked)}, unreachable {len(result.unreachable)}, "
         f"lost {len(result.lost)}, left on the tree {len(result.left_on_tree)}; recording "
         f"{result.rrd_bytes / 1e6:.1f} MB; report {out / 'report.md'}")
    return result


def write_demo_report(out: Path, result: DemoResult, ev, truth0, scan_fruits, manifest, config, seed,
                      final_fruits, continuing: bool) -> Path:
    """``OUT/report.md`` (+ the report's PNGs): scan evaluation, picking record, sizes, time."""
    from .evaluate import report_markdown, write_plots

    plots = write_plots(ev, out, prefix="report-", truth=truth0,
                        fruits=[f for f in scan_fruits if f.status in ("confirmed", "tentative", "picked")])
    n_sweeps = sum(st.get("action") == "sweep" for st in manifest["steps"])
    n_verify = sum(st.get("action") == "verify" for st in manifest["steps"])
    tries = [st for st in manifest["steps"] if st.get("last_try")]
    lines = [f"# citrusmap demo report (seed {seed})", "",
             f"Scenario `{config.scenario}`; wall time **{result.seconds:.0f} s**"
             + (" (this invocation; the run was continued)" if continuing else "")
             + f"; {result.n_views} stereo views; recording `demo.rrd` **{result.rrd_bytes / 1e6:.2f} MB**.", "",
             "## Picking loop", "",
             "| quantity | value |", "|---|---|",
             f"| true fruit on the tree | {result.n_true} |",
             f"| steps | {len(manifest['steps'])} (of which {n_sweeps} whole-tree sweeps, {n_verify} "
             f"verification steps of tentative fruit) |",
             f"| picked (a real fruit was there) | {len(result.picked)} |",
             f"| map fruit with no fruit there (marked lost) | {len(result.lost)} |",
             f"| last tries of candidates seen once, never confirmed (a fruit was there / empty) | "
             f"{len(tries)} ({sum(bool(st.get('truth_id')) for st in tries)} / "
             f"{sum(not st.get('truth_id') for st in tries)}) |",
             f"| reported unreachable (map fruit) | {len(result.unreachable)} |",
             f"| tentative map fruit left (seen in one view only, not confirmed by a close view) | "
             f"{len(result.unconfirmed)} |",
             f"| true fruit left on the tree | {len(result.left_on_tree)} |",
             f"| … of which reported unreachable | {len(result.left_on_tree) - len(result.missed)} |",
             f"| … **never confirmed in the map (failures)** | {len(result.missed)} |",
             f"| picked fruit that reappeared in the map | {len(result.reappeared)} |",
             f"| views fusion could not take (skipped) | {len(result.skipped_views)} |",
             f"| map fruit still live at the end | {sum(f.status in ('confirmed', 'tentative') for f in final_fruits)} |",
             ""]
    if result.unreachable:
        lines += ["Unreachable: " + ", ".join(f"{k} ({v})" for k, v in sorted(result.unreachable.items())), ""]
    if result.missed:
        lines += ["True fruit never confirmed in the map, so never reached for (failures): "
                  + ", ".join(result.missed), ""]
    if result.skipped_views:
        lines += ["Views skipped because fusion failed on them: " + ", ".join(result.skipped_views), ""]
    if result.phase_seconds:
        lines += ["Wall time by phase (s): " + ", ".join(f"{k} {v:.1f}" for k, v in result.phase_seconds.items()),
                  ""]
    lines += ["| step | action | map fruit | true fruit | neighbours moved |", "|---|---|---|---|---|"]
    for st in manifest["steps"]:
        if st.get("action") == "sweep":
            lines.append(f"| {st['step']} | sweep | {len(st.get('views') or [])} views | | |")
            continue
        if st.get("action") == "verify":
            lines.append(f"| {st['step']} | verify | {', '.join(st.get('verified') or [])} "
                         f"({len(st.get('views') or [])} close views) | | |")
            continue
        action = st.get("action", "pick") + (" (last try)" if st.get("last_try") else "")
        lines.append(f"| {st['step']} | {action} | {st['map_id']} | "
                     f"{st['truth_id'] or '— (nothing there: marked lost)'} | "
                     f"{len(st.get('moved') or {})} |")
    body = report_markdown(ev, title="Map after the scan (before picking)", plots=plots)
    lines += ["", body.replace("# Map after the scan", "## Map after the scan", 1)]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
