"""The demo's run, step by step: :class:`DemoRun` and the geometry of its views.

:func:`pipeline.demo.run_demo` drives a :class:`DemoRun` through the scan, the map, the first
plan, the picking loop and the end; the module docstring of :mod:`pipeline.demo` describes the
steps.  Every step writes the run manifest (``run.json``) before the next begins, so a stopped run
continues where it stopped.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np

from .demo import VERIFY_PREFIX, DemoConfig, DemoError, DemoResult, _write_manifest
from .frames import invert_transform, make_transform, transform_points


def _true_fruit_of(map_fruit, scene, gate: float = 0.045) -> str | None:
    """Id of the scene's true fruit at a map fruit (nearest centre within ``gate``), or None."""
    if not scene.fruits:
        return None
    centres = np.array([f.center for f in scene.fruits])
    d = np.linalg.norm(centres - map_fruit.position, axis=1)
    k = int(np.argmin(d))
    return scene.fruits[k].id if d[k] <= gate else None


def reappeared_at_empty_places(fruits, scene, picks, view_index: dict, gate: float = 0.045) -> list[str]:
    """Map fruit that an emptied place gave rise to, judged on the map at the end of a run.

    A map fruit counts when it was first seen in the pick's own view or later, its final position
    lies within ``gate`` of the picked fruit's true centre, and at the end it is neither picked nor
    live at a true fruit (a neighbour's estimate that first landed near the empty place and was
    then placed on that neighbour is not the picked fruit come back; one the arm later found
    empty is).

    Parameters
    ----------
    fruits : map fruit (``fusion.model.MapFruit``) at the end, picked and lost ones included.
    scene : the scene at the end (``pipeline.sim.scene.Scene``).
    picks : [(view id of the view taken after the pick, (3,) true centre of the picked fruit, m)].
    view_index : view id -> its position in the session's view order.
    gate : metres.
    """
    out = []
    for f in fruits:
        if f.status == "picked" or (f.status != "lost" and _true_fruit_of(f, scene, gate) is not None):
            continue
        first = view_index.get(f.first_seen, -1)
        if any(first >= view_index.get(vid, np.inf) and np.linalg.norm(f.position - np.asarray(c)) < gate
               for vid, c in picks):
            out.append(f.id)
    return out


def pick_view_id(step_no: int) -> str:
    """Id of the view taken after pick step ``step_no`` of the emptied place, or of the place the
    arm found no fruit at (``DemoConfig.look_when_empty``)."""
    return f"p{step_no:03d}"


def picked_places(steps) -> list[tuple[str, np.ndarray]]:
    """(view id after the pick, (3,) true centre of the picked fruit) of each pick that found a
    fruit, from a run manifest's steps (one written before 2026-12-18 has only the map fruit's
    position)."""
    return [(pick_view_id(st["step"]), np.array(st.get("true_position", st["position"])))
            for st in steps if st.get("action") == "pick" and st.get("truth_id")]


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


class DemoRun:
    """One demo run's state and steps: the simulated scene, the session, the map, the plan and
    the manifest (``run.json``), which every step updates before the next begins.

    :func:`run_demo` calls, in order: :meth:`simulate_scan`, :meth:`open`, :meth:`map_scan`,
    :meth:`first_plan`, :meth:`pick_until_done`, :meth:`finish`.  The picking loop's steps are
    :meth:`pick`, :meth:`verify` (close views of fruit seen once), :meth:`sweep` (the whole tree
    again) and :meth:`start_last_tries`.
    """

    def __init__(self, out: Path, seed: int, config: DemoConfig, manifest: dict, echo):
        self.out, self.seed, self.config, self.manifest, self.echo = out, seed, config, manifest, echo
        self.phases = _Phases()
        self.continuing = manifest.get("stage") != "start"
        self.session_dir = out / "session"
        self.detections_by_view: dict[str, np.ndarray] = {}
        self.result: DemoResult | None = None

    # ------------------------------------------------------------------ scan and map
    def simulate_scan(self) -> None:
        """Render the scan (unless there is one), then replay the steps already done (a continued
        run): the scene as it is now."""
        from .sim.scenarios import shortfall_warning
        from .sim.writer import scenario_of_session, simulate_session

        config = self.config
        if not (self.session_dir / "session.yaml").is_file():
            if self.session_dir.exists():
                shutil.rmtree(self.session_dir)  # a half-written scan of this run: render it again
            overrides = {k: v for k, v in (("n_fruits", config.n_fruits), ("n_views", config.n_views),
                                           ("scale", config.scale if config.scale != 1 else None),
                                           ("semi_axes", config.fruit_size)) if v is not None}
            self.echo(f"simulating the {config.scenario} scan (seed {self.seed}) into {self.session_dir}")
            with self.phases("simulate scan"):
                simulate_session(config.scenario, self.seed, self.session_dir, **overrides)
        self.spec = scenario_of_session(self.session_dir)
        shortfall = shortfall_warning(self.spec)
        if shortfall:  # a crowded canopy holds fewer fruit than --fruits asked for
            self.echo(f"warning: {shortfall}")
        self.scene = self.spec.scene
        self.n_scan = len(self.spec.view_ids)
        self.truth0 = list(self.spec.ground_truth)
        for step in self.manifest["steps"]:
            if step.get("truth_id"):
                self.scene = self.scene.without([step["truth_id"]])
            moves = {k: np.array(v) for k, v in (step.get("moved") or {}).items()
                     if k in {f.id for f in self.scene.fruits}}
            if moves:
                self.scene = self.scene.with_displacements(moves)
        self.result = DemoResult(self.out, 0.0, len(self.truth0))
        self.result.skipped_views = list(self.manifest.get("skipped_views", []))

    def open(self, store, log) -> None:
        """Attach the map store and the Rerun log; load the session, the detector model and the mapper."""
        from fusion.mapper import Mapper, MapperConfig, for_fruit_size

        from .perceive import for_session, map_perception
        from .segment import model_for_session
        from .session import load_session

        self.store, self.log = store, log
        self.model = model_for_session(self.session_dir, self.config.detector)
        self.session = load_session(self.session_dir)
        self.pconf = for_session(map_perception(self.config.method, keep_masks=True,
                                                dense=self.config.dense, mask_edges=self.config.mask_edges),
                                 self.session)
        # fusion's radii follow the session's fruit size, as in `citrusmap map`
        self.mapper_config = for_fruit_size(MapperConfig(), self.session.fruit_mean_semi_axis_m)
        self.mapper = Mapper(store, self.session.rig, session="demo", config=self.mapper_config)

    def see(self, view, pick_step: int, record: bool = True):
        """Perceive one view, ingest it (once), log it (unless not ``record``).

        A view that fusion cannot take is logged and skipped: the store's transaction leaves the
        map as it was, and the mapper is rebuilt from the store.
        """
        from fusion.mapper import Mapper

        from .perceive import perceive_images

        store, log, result, session = self.store, self.log, self.result, self.session
        left, right = view.load_left(), view.load_right()  # decoded once: perception and the log
        with self.phases("perceive"):
            vr = perceive_images(view.id, left, right, session.rig, view.world_T_left, self.model, self.pconf)
        self.detections_by_view[view.id] = np.array([d.raw_centroid for d in vr.left_detections]).reshape(-1, 2)
        if not store.has_view("demo", view.id) and view.id not in result.skipped_views:
            with self.phases("ingest"):
                try:
                    self.mapper.ingest(view, vr.observations)
                except Exception as exc:  # noqa: BLE001 — one bad view must not end the run
                    result.skipped_views.append(view.id)
                    self.manifest["skipped_views"] = result.skipped_views
                    msg = f"view {view.id}: fusion failed ({type(exc).__name__}: {exc}); view skipped"
                    self.echo(msg)
                    log.text(msg, level="ERROR")
                    self.mapper = Mapper(store, session.rig, session="demo", config=self.mapper_config)
        if not record:
            return vr
        with self.phases("rerun logging"):
            log.set_time(view=[v.id for v in session.views].index(view.id), pick=pick_step)
            log.log_view(view.id, view.world_T_left, session.rig, left, right,
                         left_mask=vr.left_mask, right_mask=vr.right_mask,
                         left_detections=vr.left_detections, right_detections=vr.right_detections,
                         matches=vr.matches, observations=vr.observations)
        return vr

    def render_and_see(self, T_true: np.ndarray, vid: str, rng_pose, view_seed, pick_step: int):
        """Render the current scene from ``T_true`` as view ``vid`` (once), then :meth:`see` it."""
        from .session import load_session
        from .sim.scenarios import perturb_pose
        from .sim.writer import append_view

        spec = self.spec
        if vid not in {v.id for v in self.session.views}:
            T_rep = T_true if spec.pose_sigma is None else perturb_pose(T_true, spec.pose_sigma, rng_pose)
            with self.phases("render"):
                append_view(self.session_dir, self.scene, T_true, view_id=vid, rig=self.session.rig,
                            reported_pose=T_rep, pose_sigma=spec.pose_sigma, seed=view_seed)
                self.session = load_session(self.session_dir)
        return self.see(self.session.view(vid), pick_step)

    def map_scan(self) -> None:
        """Map the scan's views (those already in the map are only logged) and evaluate the map."""
        from .evaluate import evaluate_map, read_truth_views
        from .progress import progress

        store, log, result, truth0 = self.store, self.log, self.result, self.truth0
        if self.continuing:
            self.resume_scan()
        else:
            log.log_truth([t.id for t in truth0], [t.center for t in truth0], [t.semi_axes for t in truth0])
            for view in progress(self.session.views[:self.n_scan], desc="map scan"):
                self.see(view, 0)
                with self.phases("rerun logging"):
                    log.log_map(store.fruits(include_lost=True))
            self.scan_fruits = store.fruits(include_picked=True, include_lost=True)
            # the whole map as the scan left it: a continued run evaluates the scan from it
            from fusion.export import fruit_to_dict

            self.manifest["scan_map"] = [fruit_to_dict(f) for f in self.scan_fruits]
        truth_views = read_truth_views(self.session_dir / "ground_truth_views.csv")
        self.scan_views = scan_views = self.session.views[:self.n_scan]
        # picked fruit count too: a continued run has picked some of the scan's fruit already
        with self.phases("evaluate"):
            ev = evaluate_map(self.scan_fruits, truth0, scan_views, self.session.rig,
                              [r for r in truth_views if r["view"] in {v.id for v in scan_views}],
                              statuses=("confirmed", "tentative", "picked"),
                              detections_by_view={v.id: self.detections_by_view[v.id] for v in scan_views})
            # the fused part of the map alone: tentative fruit are single-view estimates
            ev_confirmed = evaluate_map(self.scan_fruits, truth0, scan_views, self.session.rig, None,
                                        statuses=("confirmed", "picked"))
        sc = ev_confirmed.summary()
        ev.extra["mean depth error, confirmed fruit only"] = (
            f"{sc.get('depth_error_pct', float('nan')):.3f} % over {sc['n_matched']} fruit "
            f"(max {sc.get('depth_error_pct_max', float('nan')):.2f} %)")
        self.ev = ev
        result.summary = ev.summary()
        result.summary["depth_error_pct_confirmed"] = sc.get("depth_error_pct", float("nan"))
        s = result.summary
        self.echo(f"scan mapped: {s['n_map']} fruit in the map for {s['n_truth']} true fruit; mean depth error "
                  f"{s.get('depth_error_pct', float('nan')):.3f} % ({s['depth_error_pct_confirmed']:.3f} % over "
                  f"confirmed fruit)")
        self.manifest["stage"] = "mapped"
        _write_manifest(self.out, self.manifest)

    def resume_scan(self) -> None:
        """A continued run: the map after the scan from the manifest (the store has moved on since)
        and the scan's detections perceived again, not logged (the views are in the map and in the
        earlier recording); this invocation's recording starts from the run's present state."""
        from fusion.export import fruit_from_dict

        from .progress import progress

        self.scan_fruits = [fruit_from_dict(r) for r in self.manifest["scan_map"]]
        for view in progress(self.session.views[:self.n_scan], desc="scan detections"):
            self.see(view, 0, record=False)
        scene, log = self.scene, self.log
        with self.phases("rerun logging"):
            log.set_time(view=len(self.session.views) - 1, pick=len(self.manifest["steps"]))
            log.log_truth([f.id for f in scene.fruits], [f.center for f in scene.fruits],
                          [f.semi_axes for f in scene.fruits])
            log.log_map(self.store.fruits(include_lost=True))

    # ------------------------------------------------------------------ planning
    def first_plan(self):
        """The canopy obstacle cloud (dense stereo, stored in the map) and the first plan."""
        from planning.obstacles import Workspace, canopy_cloud_from_session
        from planning.planner import PickingPlanner, PlannerConfig

        config, store, manifest = self.config, self.store, self.manifest
        canopy = store.get_cloud("canopy")
        if canopy is None:
            self.echo("dense stereo for the canopy obstacle cloud")
            with self.phases("canopy cloud"):
                canopy = canopy_cloud_from_session(self.session, views=[v.id for v in self.scan_views],
                                                   voxel=config.canopy_voxel_m)
            store.put_cloud("canopy", canopy)
        self.log.log_canopy(canopy)
        self.scan_poses = [v.world_T_left for v in self.scan_views]
        self.start = np.mean([T[:3, 3] for T in self.scan_poses], axis=0)
        # a roadmap of a fixed size (not a time budget) makes the plan, and so the run, repeatable
        pconfig = PlannerConfig(roadmap_milestones=config.roadmap_milestones)
        self.planner = PickingPlanner(Workspace.from_fruits([], canopy=canopy, ee_radius=config.ee_radius_m), pconfig)
        self.plan = None
        self.planned_at: dict[str, np.ndarray] = {}  # fruit id -> the position the planner last saw
        # the last tries (DemoConfig.try_unconfirmed): candidates chosen once, each tried once
        picked_or_tried = {st.get("map_id") for st in manifest["steps"]}
        self.trying: set[str] = set(manifest.get("final_tries", [])) - picked_or_tried
        self.order, self.skipped = self.plan_now()
        if not manifest["steps"]:  # a continued run's first plan holds only what is left
            manifest["first_plan_size"] = len(self.order) + len(self.skipped)
        return self.order, self.skipped

    def plan_now(self, at_fruit: str | None = None, picked: bool = False):
        """Plan (first time) or replan after a pick, reusing the planner's leg costs.

        Every ingest moves every fused fruit by fractions of a millimetre; the planner would take
        each as a new obstacle and recompute every approach.  So a fruit's planning position only
        follows the map when it moved by more than ``replan_move_m`` (a branch springing back
        does; re-estimation noise does not).

        Returns (order, skipped): the map ids to pick in order, and the unreachable ones (id →
        reason).
        """
        from planning.planner import PlanningFailure, PlanningInputError

        config, planner, start = self.config, self.planner, self.start
        live = []
        for f in self.store.fruits(include_picked=False, include_lost=True):
            if f.status not in config.plan_statuses and f.id not in self.trying:
                continue  # a tentative fruit (one view) is not reached for until confirmed
            old = self.planned_at.get(f.id)
            if old is None or np.linalg.norm(f.position - old) > config.replan_move_m:
                self.planned_at[f.id] = f.position.copy()
            # a last try is planned like a tentative fruit (the store keeps it lost)
            status = "tentative" if f.id in self.trying else f.status
            live.append(dataclasses.replace(f, position=self.planned_at[f.id], status=status))
        plan = self.plan
        here = start
        if plan is not None and at_fruit in plan.approaches:
            here = plan.approaches[at_fruit].pregrasp  # the robot backs out to the pre-grasp point
        with self.phases("plan"):
            try:
                try:
                    if plan is not None and picked and at_fruit is not None:
                        plan = planner.replan_after_pick(plan, at_fruit, live)
                    else:
                        plan = planner.plan(live, here)
                except PlanningInputError:  # the pre-grasp point is now blocked: back off to start
                    plan = planner.plan(live, start)
            except PlanningFailure as exc:  # a cached leg went stale: plan again from scratch
                self.log.text(f"replanning from scratch ({exc})", level="WARN")
                planner.__init__(planner.ws, planner.config)
                plan = planner.plan(live, start)
        self.plan = plan
        pd = plan_as_dict(plan)
        (self.out / "plan.json").write_text(json.dumps(pd, indent=1))
        order, legs, targets, skipped = _plan_parts(pd, {f.id: f for f in live})
        with self.phases("rerun logging"):
            self.log.log_plan(legs, order, targets, start=np.asarray(pd.get("start", start), float))
        return order, skipped

    # ------------------------------------------------------------------ the picking loop
    def pick_until_done(self) -> None:
        """Pick the plan's fruit one by one; when the plan is done, look again (:meth:`after_plan`).

        A pick that a stopped run began but did not record is redone first, the same way.
        """
        from .progress import progress

        manifest, config, result = self.manifest, self.config, self.result
        # the step limit of the whole run: from the first plan, with the last tries once chosen
        n_initial = max(1, manifest["first_plan_size"])
        self.max_steps = (int(np.ceil(config.max_steps_factor * n_initial)) + 2 + config.max_sweeps
                          + len(manifest.get("final_tries", [])))
        self.step_no = len(manifest["steps"])
        self.sweeps = sum(st.get("action") == "sweep" for st in manifest["steps"])
        self.picked_places: list[np.ndarray] = [c for _, c in picked_places(manifest["steps"])]
        self.verified: set[str] = {i for st in manifest["steps"] for i in st.get("verified", [])}
        # a continued run reports the whole run's picks, not only this invocation's
        picks = [st for st in manifest["steps"] if st.get("action") == "pick"]
        result.picked = [st["map_id"] for st in picks if st.get("truth_id")]
        result.lost = [st["map_id"] for st in picks if not st.get("truth_id")]
        self.bar = progress(total=len(self.order), desc="picking")
        while self.step_no < self.max_steps:
            redo = manifest.pop("pending_pick", None)
            if redo is not None:
                self.pick(int(redo["step"]), redo["map_id"])
            elif self.order:
                self.pick(self.step_no + 1, self.order[0])
            elif not self.after_plan():
                break
        self.bar.close()
        if self.order:
            self.echo(f"stopped after {self.step_no} steps (the limit) with {len(self.order)} fruit still planned")
            result.status = "step limit"

    def after_plan(self) -> bool:
        """The plan is done: close views of fruit seen once, else a sweep of the whole tree, else
        the last tries.  Returns False when there is nothing left to do."""
        pending = self.unverified_tentative()
        if pending:
            self.verify(pending)
            return True
        if "final_tries" in self.manifest:
            return False
        if self.sweeps >= self.config.max_sweeps:
            return self.start_last_tries()
        new = self.sweep()
        if not new and not self.unverified_tentative():
            return self.start_last_tries()  # the sweep found nothing more to pick or to look at
        self.bar.total = (self.bar.total or 0) + len(self.order)
        return True

    def pick(self, step_no: int, fid: str) -> None:
        """Go to map fruit ``fid``: pick it if a fruit is there (remove it from the scene, move its
        neighbours, look at the spot again), else mark it lost (and, with ``look_when_empty``, look
        at the place); then replan."""
        store, log, result, manifest, config = self.store, self.log, self.result, self.manifest, self.config
        self.step_no = step_no
        fruit = {f.id: f for f in store.fruits(include_picked=True, include_lost=True)}[fid]
        truth_id = _true_fruit_of(fruit, self.scene)
        rng = np.random.default_rng([self.seed, 3, step_no])
        # write ahead: a run stopped from here on redoes this pick when continued (the store and
        # the session may already hold its effects; redoing them changes nothing)
        manifest["pending_pick"] = {"step": step_no, "map_id": fid}
        _write_manifest(self.out, manifest)
        record = {"step": step_no, "map_id": fid, "truth_id": truth_id,
                  "position": fruit.position.tolist(), "moved": {}, "action": "pick"}
        if truth_id is None:
            store.set_status(fid, "lost")
            result.lost.append(fid)
            log.set_time(view=len(self.session.views) - 1, pick=step_no)
            log.text(f"step {step_no}: no fruit at {fid}; marked lost", level="WARN")
            if config.look_when_empty:
                # the camera is there: a view of the place (a fruit placed off along its line of
                # sight is seen where it really is), unless the place lies behind every scan view
                # (a phantom placed far off), which gives the view no side to look from
                try:
                    T_true = verification_pose(fruit.position, self.scan_poses, config.view_distance_m)
                except DemoError:
                    log.text(f"step {step_no}: no scan view looks towards {fid}'s place; not looked at")
                else:
                    self.see_place(T_true, step_no, rng)
        else:
            store.mark_picked(fid)
            result.picked.append(fid)
            true_centre = self.scene.fruit(truth_id).center.copy()
            self.scene = self.scene.without([truth_id])
            moves = neighbour_displacements(self.scene, true_centre, config.neighbour_radius_m,
                                            config.displacement_m, rng)
            if moves:
                self.scene = self.scene.with_displacements(moves)
            record["moved"] = {k: v.tolist() for k, v in moves.items()}
            record["true_position"] = true_centre.tolist()
            self.picked_places.append(true_centre)
            # one new view: the emptied spot, from the side the rig saw the fruit from
            self.see_place(verification_pose(true_centre, self.scan_poses, config.view_distance_m), step_no, rng)
            log.text(f"step {step_no}: picked {fid} (true {truth_id}); moved {len(moves)} neighbour(s)")
        if fid in self.trying:
            self.trying.discard(fid)
            record["last_try"] = True
        manifest["steps"].append(record)
        manifest.pop("pending_pick", None)
        _write_manifest(self.out, manifest)
        scene = self.scene
        with self.phases("rerun logging"):
            log.log_map(store.fruits(include_lost=True))
            log.log_truth([f.id for f in scene.fruits], [f.center for f in scene.fruits],
                          [f.semi_axes for f in scene.fruits])
        self.order, self.skipped = self.plan_now(fid, picked=truth_id is not None)
        self.bar.update(1)
        self.bar.total = max(self.bar.total or 0, self.bar.n + len(self.order))

    def see_place(self, T_true: np.ndarray, step_no: int, rng_pose) -> None:
        """The view of pick step ``step_no``'s place from ``T_true`` (id :func:`pick_view_id`, its
        pose error from ``rng_pose``, its render seeded by the step), rendered and seen."""
        self.render_and_see(T_true, pick_view_id(step_no), rng_pose, np.random.default_rng([self.seed, 4, step_no]),
                            step_no)

    def unverified_tentative(self) -> list:
        """Map fruit seen in one view only, not yet looked at from close by.

        Those are the tentative ones, and those fusion gave up on (lost after missed predictions:
        a mostly hidden fruit is missed often), but not the ones the robot found empty.  A fruit
        first seen in a verification view is not looked at again: close views would otherwise
        chase each other's single-view phantoms.
        """
        if not self.config.verify_tentative:
            return []
        found_empty = set(self.result.lost)
        return [f for f in self.store.fruits(include_picked=False, include_lost=True)
                if (f.status == "tentative" or (f.status == "lost" and f.n_views == 1 and f.id not in found_empty))
                and f.id not in self.verified and not f.first_seen.startswith(VERIFY_PREFIX)]

    def verify(self, pending: list) -> None:
        """Close views of the fruit seen in one view only: a fruit seen once is not reached for;
        views aimed at it confirm it (seen in two views) if it is there."""
        config, seed, manifest = self.config, self.seed, self.manifest
        self.step_no += 1
        step_no = self.step_no
        vids, looked_at = [], []
        for k, f in enumerate(pending):
            if f.id in self.verified:
                continue  # near the middle of an earlier verification view
            looked_at.append(f.id)
            T_centre = verification_pose(f.position, self.scan_poses, config.view_distance_m)
            # two views a little apart: a real fruit is seen in both (two views confirm it even
            # when it comes back as a new map fruit), a phantom rarely
            shifts = (np.linspace(-1, 1, config.verify_views) * config.verify_shift_m
                      if config.verify_views > 1 else [0.0])
            for j, dx in enumerate(shifts):
                T_true = T_centre.copy()
                T_true[:3, 3] += T_true[:3, 0] * dx
                vid = f"{VERIFY_PREFIX}{step_no:03d}{k:02d}{j}"
                self.render_and_see(T_true, vid, np.random.default_rng([seed, 7, step_no, k, j]),
                                    np.random.default_rng([seed, 8, step_no, k, j]), step_no)
                vids.append(vid)
            self.verified.add(f.id)
            # the views also look at the other candidates near their middle
            for g in pending:
                if g.id not in self.verified and _near_image_centre(g.position, T_centre, self.session.rig.left):
                    self.verified.add(g.id)
                    looked_at.append(g.id)
        manifest["steps"].append({"step": step_no, "action": "verify", "map_id": None, "truth_id": None,
                                  "position": None, "moved": {}, "views": vids, "verified": looked_at})
        _write_manifest(self.out, manifest)
        self.order, self.skipped = self.plan_now()
        self.log.text(f"step {step_no}: {len(vids)} verification view(s) of tentative fruit; "
                      f"{len(self.order)} fruit to pick")
        self.bar.total = max(self.bar.total or 0, self.bar.n + len(self.order))

    def sweep(self) -> list[str]:
        """Look at the whole tree again (fruit hidden behind picked ones come into view); returns
        the map ids newly planned."""
        config, seed, manifest, spec = self.config, self.seed, self.manifest, self.spec
        self.step_no += 1
        self.sweeps += 1
        step_no = self.step_no
        before = {f.id for f in self.store.fruits(include_picked=False) if f.status in config.plan_statuses}
        poses = sweep_poses([spec.true_poses[i] for i in range(self.n_scan)], config.sweep_views,
                            config.sweep_shift_m * (1 if self.sweeps % 2 else -1))
        vids = [f"s{step_no:03d}{k}" for k in range(len(poses))]
        for k, (T_true, vid) in enumerate(zip(poses, vids)):
            self.render_and_see(T_true, vid, np.random.default_rng([seed, 5, step_no, k]),
                                np.random.default_rng([seed, 6, step_no, k]), step_no)
        manifest["steps"].append({"step": step_no, "action": "sweep", "map_id": None, "truth_id": None,
                                  "position": None, "moved": {}, "views": vids})
        _write_manifest(self.out, manifest)
        self.order, self.skipped = self.plan_now()
        new = [i for i in self.order if i not in before]
        self.log.text(f"step {step_no}: sweep of {len(vids)} views; {len(new)} new fruit to pick")
        return new

    def last_try_candidates(self) -> list:
        """Never confirmed (tentative, or lost by fusion), not found empty, and not overlapping a
        picked fruit (a candidate there is most likely that fruit seen before it was picked).

        A fruit seen in two views stays tentative when fusion confirms by σ
        (``MapperConfig.confirm_sigma_m``) and its σ stays wide, so this does not ask for one view.
        """
        found_empty = set(self.result.lost)
        return [f for f in self.store.fruits(include_picked=False, include_lost=True)
                if f.status in ("tentative", "lost") and f.id not in found_empty
                and not any(np.linalg.norm(f.position - p) < self.config.try_clear_radii * f.radius
                            for p in self.picked_places)]

    def start_last_tries(self) -> bool:
        """Choose the last tries (once per run) and plan them; True when there is any to make."""
        if not self.config.try_unconfirmed:
            return False
        tries = [f.id for f in self.last_try_candidates()]
        self.manifest["final_tries"] = tries
        _write_manifest(self.out, self.manifest)
        if not tries:
            return False
        self.trying.update(tries)
        self.max_steps += len(tries)
        self.order, self.skipped = self.plan_now()
        self.log.text(f"last tries: {len(tries)} candidate(s) seen once and never confirmed")
        return bool(self.order)

    # ------------------------------------------------------------------ the end
    def finish(self) -> list:
        """Fill in the result, write the scene's final truth, log the final map; returns the final
        map fruit.  (:func:`run_demo` marks the manifest done once the report is written.)"""
        store, result, manifest, scene = self.store, self.result, self.manifest, self.scene
        result.unreachable = self.skipped
        result.left_on_tree = [f.id for f in scene.fruits]
        by_id = {f.id: f for f in store.fruits(include_picked=True, include_lost=True)}
        unreachable_truth = {_true_fruit_of(by_id[i], scene) for i in self.skipped if i in by_id}
        result.missed = [i for i in result.left_on_tree if i not in unreachable_truth]
        result.unconfirmed = [f.id for f in store.fruits(include_picked=False) if f.status == "tentative"]
        result.tried = [st["map_id"] for st in manifest["steps"] if st.get("last_try")]
        result.n_views = len(self.session.views)
        from .sim.writer import write_scene_ground_truth

        write_scene_ground_truth(self.session_dir, scene, "ground_truth_after_picking.csv")
        final_fruits = store.fruits(include_picked=True, include_lost=True)
        view_index = {v.id: k for k, v in enumerate(self.session.views)}
        result.reappeared = reappeared_at_empty_places(final_fruits, scene, picked_places(manifest["steps"]),
                                                       view_index)
        self.log.log_map(final_fruits)
        return final_fruits
