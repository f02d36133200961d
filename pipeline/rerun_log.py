"""The one place that talks to Rerun: what the rig saw, what it found, the map and the plan.

Everything else in citrusmap returns plain data; :class:`RerunLog` turns that data into a
Rerun recording (a ``.rrd`` file by default, optionally also a spawned viewer or a web
viewer).  Each :class:`RerunLog` owns its own :class:`rerun.RecordingStream`, so several can
run side by side (tests do).

Entity tree (world frame: the simulator's, z up; metres)::

    world                               ViewCoordinates (right-handed, z up), AnnotationContext
    world/rig/<view>                    Transform3D world_T_left of the view
    world/rig/<view>/left               Pinhole (K, image size, RDF optical frame)
    world/rig/<view>/left/image         EncodedImage (JPEG) of the recorded (raw) image
    world/rig/<view>/left/mask          SegmentationImage, 1 = fruit pixels
    world/rig/<view>/left/ellipses      LineStrips2D of the fitted ellipses (raw pixels), labels
    world/rig/<view>/right…             the same for the right camera, Transform3D left_T_right
    world/rig/<view>/observations       Points3D of the view's fruit estimates (left frame)
    world/rig/<view>/matches            LineStrips3D: rays from both optical centres to each
                                        stereo-matched fruit (a matched pair)
    world/map/fruits                    Ellipsoids3D of the fused 3σ covariance, colour = status,
                                        label = fruit id (every fruit that is not picked)
    world/map/outlines                  wireframe spheres of each fruit's radius, same colours
    world/map/picked                    Points3D where picked fruit were
    world/truth/fruits                  wireframe ellipsoids of the true fruit (when known)
    world/canopy                        Points3D of the canopy obstacle cloud
    world/plan/path                     LineStrips3D of the planned legs
    world/plan/order                    Points3D at the targets, labelled "<rank> <fruit id>"
    log                                 TextLog of events

Timelines: ``view`` (sequence of ingested views) and ``pick`` (picking steps; 0 for the
initial scan).  Both are set on every row, so scrubbing either shows the map grow (views)
and shrink (picks).  The map, truth and plan are logged whole at every step, so fruit that
are gone disappear.  Images of the previous view are cleared when a new view is logged, so
the 3D view shows the current camera image only; scrubbing back shows the old ones.
"""
from __future__ import annotations

import errno
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb


#: RGBA colours by fruit status.
STATUS_COLORS = {
    "tentative": (255, 210, 40, 255),
    "confirmed": (40, 200, 70, 255),
    "picked": (150, 150, 150, 255),
    "lost": (220, 40, 40, 255),
}
TRUTH_COLOR = (255, 255, 255, 255)
PLAN_COLOR = (60, 140, 255, 255)
MASK_CLASS_FRUIT = 1
#: Colours cycled over stereo-matched pairs so a pair shares one colour in both images.
PAIR_PALETTE = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48),
                (145, 30, 180), (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212)]
UNMATCHED_COLOR = (255, 255, 255)
#: a left detection no right one matched whose outline paired with the right fruit mask
#: (``PerceptionConfig.mask_edges``: a stereo estimate without a right detection)
MASK_PAIRED_COLOR = (0, 0, 0)
CHI2_3DOF_3SIGMA = 14.156  # χ²₃ quantile of 0.9973 (the 1-D 3σ probability)


def covariance_ellipsoid(cov: np.ndarray, n_sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes and orientation of the n-σ ellipsoid of a 3×3 covariance.

    Parameters
    ----------
    cov : (3, 3) covariance, m².
    n_sigma : scale of each principal axis (3 = the per-axis 3σ extent).

    Returns
    -------
    half_sizes : (3,) metres, along the principal axes.
    quat_xyzw : (4,) rotation taking the ellipsoid's axes to the world (Rerun's x, y, z, w order).
    """
    cov = 0.5 * (np.asarray(cov, float) + np.asarray(cov, float).T)
    eigval, eigvec = np.linalg.eigh(cov)
    if np.linalg.det(eigvec) < 0:  # a proper rotation, not a reflection
        eigvec[:, 0] = -eigvec[:, 0]
    half = n_sigma * np.sqrt(np.clip(eigval, 0.0, None))
    from .frames import matrix_to_quaternion
    w, x, y, z = matrix_to_quaternion(eigvec)
    return half, np.array([x, y, z, w])


def ellipse_polyline(center, semi_axes, angle, n: int = 48) -> np.ndarray:
    """(n+1, 2) closed polyline of an ellipse (pixels; angle of the major axis, radians)."""
    t = np.linspace(0.0, 2.0 * np.pi, n + 1)
    a, b = float(semi_axes[0]), float(semi_axes[1])
    c, s = np.cos(angle), np.sin(angle)
    x, y = a * np.cos(t), b * np.sin(t)
    return np.column_stack([center[0] + c * x - s * y, center[1] + s * x + c * y])


def ideal_to_raw(camera, uv_ideal: np.ndarray) -> np.ndarray:
    """Map ideal (undistorted) pixels of ``camera`` to raw pixels (with its distortion)."""
    rays = camera.rays(uv_ideal)
    return camera.project(rays / rays[:, 2:3], distort=True)


def _jpeg(image_bgr: np.ndarray, quality: int) -> rr.EncodedImage:
    ok, buf = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")


def _get(obj, name, default=None):
    """Attribute or dict key (plan objects may be dataclasses or plain dicts)."""
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


class RerunLog:
    """A Rerun recording of one citrusmap run.

    Parameters
    ----------
    path : ``.rrd`` file to write (None: no file; then ``spawn`` or ``serve_web`` should be set).
    application_id : Rerun application id (groups recordings in the viewer).
    recording_id : fixed id (e.g. derived from the run's seed) or None for a random one.
    spawn : also start a native viewer and stream to it.
    serve_web : also serve the recording over gRPC and the web viewer (port ``web_port``).
    jpeg_quality : JPEG quality of logged images (0–100).
    world_up : 'z' (simulator) or '-y' (a camera-aligned world).
    """

    def __init__(self, path: str | Path | None = "demo.rrd", *, application_id: str = "citrusmap",
                 recording_id: str | None = None, spawn: bool = False, serve_web: bool = False,
                 jpeg_quality: int = 80, world_up: str = "z", grpc_port: int = 9876,
                 web_port: int = 9090):
        self.path = None if path is None else Path(path)
        self.jpeg_quality = jpeg_quality
        self.stream = rr.RecordingStream(application_id, recording_id=recording_id)
        self.messages: list[str] = []  # what the caller may want to print (viewer URLs etc.)
        sinks = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.path)))
        if spawn:
            try:
                rr.spawn(port=grpc_port, connect=False, recording=self.stream)
                sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{grpc_port}/proxy"))
            except Exception as exc:  # no viewer binary / no display: keep the file
                self.messages.append(f"could not spawn the Rerun viewer ({exc}); the .rrd file is still written")
        if serve_web:
            sinks.append(rr.GrpcServerSink(port=grpc_port + 1 if spawn else grpc_port))
        if sinks:
            try:
                self.stream.set_sinks(*sinks)
            except RuntimeError as exc:  # Rerun reports a file it cannot create as a RuntimeError
                if self.path is None:
                    raise
                raise OSError(errno.EIO, f"cannot create the recording ({exc})", str(self.path)) from None
        if serve_web:
            url = f"rerun+http://127.0.0.1:{grpc_port + 1 if spawn else grpc_port}/proxy"
            try:
                rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=url)
                self.messages.append(f"web viewer: http://127.0.0.1:{web_port}/?url={url}")
            except Exception as exc:
                self.messages.append(f"web viewer not available ({exc}); gRPC server at {url}")
        self._view_index = 0
        self._pick_step = 0
        self._last_view: str | None = None
        self._views: list[str] = []
        self._has_right: set[str] = set()
        self._setup(world_up)

    # ------------------------------------------------------------------ basics
    def _setup(self, world_up: str) -> None:
        coords = {"z": rr.ViewCoordinates.RIGHT_HAND_Z_UP, "-y": rr.ViewCoordinates.RDF}[world_up]
        self.stream.log("world", coords, static=True)
        self.stream.log("world", rr.AnnotationContext([
            (0, "background", (0, 0, 0, 0)),
            (MASK_CLASS_FRUIT, "fruit", (255, 120, 0, 140)),
        ]), static=True)
        self.set_time(0, 0)

    def set_time(self, view: int | None = None, pick: int | None = None) -> None:
        """Set the ``view`` and/or ``pick`` sequence for what is logged next."""
        if view is not None:
            self._view_index = int(view)
        if pick is not None:
            self._pick_step = int(pick)
        self.stream.set_time("view", sequence=self._view_index)
        self.stream.set_time("pick", sequence=self._pick_step)

    def text(self, message: str, level: str = "INFO") -> None:
        """A line in the ``log`` entity (events such as 'picked F0003')."""
        self.stream.log("log", rr.TextLog(message, level=level))

    # ------------------------------------------------------------------ views
    def log_view(self, view_id: str, world_T_left: np.ndarray, rig, left_image: np.ndarray,
                 right_image: np.ndarray | None = None, *, left_mask: np.ndarray | None = None,
                 right_mask: np.ndarray | None = None, left_detections: Sequence = (),
                 right_detections: Sequence = (), matches: Sequence[tuple[int, int]] = (),
                 observations: Sequence = ()) -> None:
        """Log one view: pose, cameras, images, masks, fitted ellipses and estimates.

        Parameters
        ----------
        view_id : the view's id (an entity path part).
        world_T_left : (4, 4) pose of the left camera, metres.
        rig : :class:`pipeline.rig.StereoRig` (K, image size, ``left_T_right``).
        left_image, right_image : (H, W, 3) uint8 BGR raw images (right None: monocular).
        left_mask, right_mask : (H, W) bool/uint8 fruit masks (raw pixels), or None.
        left_detections, right_detections : :class:`pipeline.observation.Detection` lists
            (ideal-pixel ellipses; drawn distorted onto the raw image).
        matches : (left index, right index) stereo pairs.
        observations : :class:`pipeline.observation.Observation` list (``p_left``, ``method``).
        """
        base = f"world/rig/{rr.escape_entity_path_part(str(view_id))}"
        self._clear_previous_images()
        self.stream.log(base, rr.Transform3D(translation=world_T_left[:3, 3], mat3x3=world_T_left[:3, :3]))
        pair_of_left = {int(i): k for k, (i, _) in enumerate(matches)}
        pair_of_right = {int(j): k for k, (_, j) in enumerate(matches)}
        by_mask = {o.det_id for o in observations if o.from_right_mask}
        self._log_camera(f"{base}/left", rig.left, left_image, left_mask, left_detections, pair_of_left, by_mask)
        if right_image is not None and rig.right is not None:
            left_T_right = rig.left_T_right
            self.stream.log(f"{base}/right", rr.Transform3D(translation=left_T_right[:3, 3],
                                                            mat3x3=left_T_right[:3, :3]))
            self._log_camera(f"{base}/right", rig.right, right_image, right_mask, right_detections, pair_of_right)
            self._has_right.add(base)
        self._log_observations(base, rig, observations)
        self._views.append(base)
        self._last_view = base

    def _log_camera(self, path, camera, image, mask, detections, pair_of, by_mask=frozenset()) -> None:
        self.stream.log(path, rr.Pinhole(image_from_camera=camera.K, resolution=[camera.width, camera.height],
                                         camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.25))
        self.stream.log(f"{path}/image", _jpeg(image, self.jpeg_quality))
        if mask is not None:
            seg = (np.asarray(mask) > 0).astype(np.uint8) * MASK_CLASS_FRUIT
            self.stream.log(f"{path}/mask", rr.SegmentationImage(seg, opacity=0.45, draw_order=1.0))
        strips, colors, labels = [], [], []
        for i, det in enumerate(detections):
            poly = ellipse_polyline(det.centroid, det.semi_axes, det.angle)
            strips.append(ideal_to_raw(camera, poly))
            k = pair_of.get(i)
            if k is not None:
                colors.append(PAIR_PALETTE[k % len(PAIR_PALETTE)])
                labels.append(f"d{i}·m{k}")
            else:
                colors.append(MASK_PAIRED_COLOR if i in by_mask else UNMATCHED_COLOR)
                labels.append(f"d{i}·mask" if i in by_mask else f"d{i}")
        self.stream.log(f"{path}/ellipses", rr.LineStrips2D(strips, colors=colors or None, labels=labels or None,
                                                            radii=1.0, draw_order=2.0))

    def _log_observations(self, base, rig, observations) -> None:
        if not observations:
            self.stream.log(f"{base}/observations", rr.Points3D(np.zeros((0, 3))))
            return
        pts = np.array([o.p_left for o in observations], float)
        labels = [f"{'mask' if o.from_right_mask else o.method[:4]} d{o.det_id}" for o in observations]
        colors = [(255, 140, 0) if o.method == "stereo" else (255, 80, 200) for o in observations]
        self.stream.log(f"{base}/observations", rr.Points3D(pts, radii=0.006, colors=colors, labels=labels))
        right_centre = rig.left_T_right[:3, 3] if rig.right is not None else None
        rays = []
        for o in observations:
            if o.method == "stereo" and o.right is not None and right_centre is not None:
                rays.append(np.array([np.zeros(3), o.p_left, right_centre]))
        self.stream.log(f"{base}/matches", rr.LineStrips3D(rays, radii=0.001, colors=(255, 140, 0)))

    def _clear_previous_images(self) -> None:
        if self._last_view is None:
            return
        cams = ["left"] + (["right"] if self._last_view in self._has_right else [])
        for cam in cams:
            for leaf in ("image", "mask", "ellipses"):
                self.stream.log(f"{self._last_view}/{cam}/{leaf}", rr.Clear(recursive=False))

    # ------------------------------------------------------------------ map
    def log_map(self, fruits: Sequence) -> None:
        """Log the whole map (``fusion.model.MapFruit`` list); fruit not in it disappear.

        Fruit that are not picked go to ``world/map/fruits`` as 3σ ellipsoids; picked ones to
        ``world/map/picked`` as grey points.
        """
        live = [f for f in fruits if f.status != "picked"]
        picked = [f for f in fruits if f.status == "picked"]
        centers = np.array([f.position for f in live], float).reshape(-1, 3)
        halves, quats = [], []
        for f in live:
            h, q = covariance_ellipsoid(f.covariance, 3.0)
            halves.append(np.maximum(h, 1e-4))  # a degenerate covariance still shows
            quats.append(rr.Quaternion(xyzw=q))
        colors = [STATUS_COLORS.get(f.status, (255, 255, 255, 255)) for f in live]
        labels = [f.id for f in live]
        self.stream.log("world/map/fruits", rr.Ellipsoids3D(
            centers=centers, half_sizes=np.array(halves).reshape(-1, 3), quaternions=quats or None,
            colors=colors or None, labels=labels or None, fill_mode=rr.components.FillMode.Solid))
        self.stream.log("world/map/outlines", rr.Ellipsoids3D(
            centers=centers, radii=[float(f.radius) for f in live] or None, colors=colors or None,
            line_radii=0.0008, fill_mode=rr.components.FillMode.MajorWireframe))
        self.stream.log("world/map/picked", rr.Points3D(
            np.array([f.position for f in picked], float).reshape(-1, 3), radii=0.01,
            colors=STATUS_COLORS["picked"], labels=[f.id for f in picked] or None))

    def log_truth(self, ids: Sequence[str], centers: np.ndarray, semi_axes: np.ndarray | None = None) -> None:
        """Log the true fruit (evaluation only): (N,) ids, (N,3) centres, (N,3) semi-axes (m)."""
        centers = np.asarray(centers, float).reshape(-1, 3)
        if semi_axes is None:
            semi_axes = np.full_like(centers, 0.041)
        self.stream.log("world/truth/fruits", rr.Ellipsoids3D(
            centers=centers, half_sizes=np.asarray(semi_axes, float).reshape(-1, 3), colors=TRUTH_COLOR,
            labels=list(ids) or None, show_labels=False, line_radii=0.0005,
            fill_mode=rr.components.FillMode.MajorWireframe))

    def log_canopy(self, points: np.ndarray, colors: np.ndarray | None = None, max_points: int = 60000,
                   seed: int = 0) -> None:
        """Log the canopy obstacle cloud (N,3) metres, subsampled to ``max_points``."""
        points = np.asarray(points, float).reshape(-1, 3)
        keep = None
        if len(points) > max_points:
            keep = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
            points = points[keep]
        if colors is not None:
            colors = np.asarray(colors)
            if colors.dtype != np.uint8:
                colors = (np.clip(colors, 0, 1) * 255).astype(np.uint8)
            colors = colors[keep] if keep is not None else colors
        else:
            colors = (70, 150, 60)
        self.stream.log("world/canopy", rr.Points3D(points, colors=colors, radii=0.003))

    def log_plan(self, legs: Sequence[np.ndarray], order: Sequence[str], targets: np.ndarray,
                 start: np.ndarray | None = None, reach_box=None) -> None:
        """Log a picking plan.

        Parameters
        ----------
        legs : list of (K, 3) waypoint arrays (metres), in picking order.
        order : fruit ids in picking order.
        targets : (N, 3) the fruit (or approach) points in that order.
        start : (3,) the end-effector's start, or None.
        reach_box : ((3,), (3,)) low and high corners of the arm's workspace, or None.
        """
        if reach_box is not None:
            lo, hi = (np.asarray(c, float).reshape(3) for c in reach_box)
            self.stream.log("world/plan/reach_box", rr.Boxes3D(centers=[(lo + hi) / 2], half_sizes=[(hi - lo) / 2],
                                                               colors=(200, 200, 200), labels=["reach box"],
                                                               radii=0.002))
        strips = [np.asarray(l, float).reshape(-1, 3) for l in legs if len(l) >= 2]
        self.stream.log("world/plan/path", rr.LineStrips3D(strips, colors=PLAN_COLOR, radii=0.002))
        targets = np.asarray(targets, float).reshape(-1, 3)
        self.stream.log("world/plan/order", rr.Points3D(
            targets, radii=0.008, colors=PLAN_COLOR,
            labels=[f"{k + 1} {fid}" for k, fid in enumerate(order)] or None))
        if start is not None:
            self.stream.log("world/plan/start", rr.Points3D(np.asarray(start, float).reshape(1, 3), radii=0.015,
                                                           colors=(255, 255, 255), labels=["start"]))

    # ------------------------------------------------------------------ end
    def blueprint(self) -> rrb.Blueprint:
        """A tidy default layout: the 3D world beside the current view's two images."""
        last = self._last_view or "world/rig"
        cams = [rrb.Spatial2DView(origin=f"{last}/left", name="left")]
        if last in self._has_right:
            cams.append(rrb.Spatial2DView(origin=f"{last}/right", name="right"))
        return rrb.Blueprint(rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="map"),
            rrb.Vertical(*cams, rrb.TextLogView(origin="log", name="events")),
            column_shares=[3, 2]))

    def close(self) -> Path | None:
        """Send the layout, flush and close the file; returns the ``.rrd`` path."""
        try:
            self.stream.send_blueprint(self.blueprint())
        except Exception:  # a layout is a nicety; never lose the recording over it
            pass
        self.stream.flush()
        self.stream.disconnect()
        return self.path

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_INDEX_COLUMNS = ("rerun.controls.RowId", "log_time", "log_tick", "view", "pick")


def read_rows(path: str | Path, prefix: str = "/world") -> dict[str, list[tuple]]:
    """Read an ``.rrd`` back with Rerun's own reader (``rerun.chunk.RrdReader``).

    Returns
    -------
    {entity: [(view, pick, row id, {component: value})]} for the entities under ``prefix``,
    each list in timeline order (``view``, then ``pick``, then logging order; -1 where a row
    has no time on that timeline).
    """
    from rerun.chunk import RrdReader

    out: dict[str, list[tuple]] = {}
    for chunk in RrdReader(str(path)).stream():
        e = chunk.entity_path
        if not e.startswith(prefix):
            continue
        b = chunk.to_record_batch()
        names = [n for n in b.schema.names if n not in _INDEX_COLUMNS and not n.startswith("rerun.controls")]
        views = b.column("view").to_pylist() if "view" in b.schema.names else [-1] * b.num_rows
        picks = b.column("pick").to_pylist() if "pick" in b.schema.names else [-1] * b.num_rows
        rids = b.column("rerun.controls.RowId").to_pylist()  # time-ordered, breaks ties
        cols = {n: b.column(n).to_pylist() for n in names}
        for k in range(b.num_rows):
            comps = {n: cols[n][k] for n in names if cols[n][k] is not None}
            out.setdefault(e, []).append((views[k] if views[k] is not None else -1,
                                          picks[k] if picks[k] is not None else -1, rids[k], comps))
    for rows in out.values():
        rows.sort(key=lambda r: (r[0], r[1], r[2]))
    return out


def read_recording_summary(path: str | Path) -> dict:
    """What an ``.rrd`` holds, from :func:`read_rows`.

    Returns
    -------
    dict with ``entities`` (set of entity paths), ``rows`` ({entity: {component: rows with a
    value}}), and ``last`` ({entity: {component: value of the latest row: highest ``view``,
    then ``pick``, then logging order}}).  Used by tests and by the demo's report.
    """
    rows: dict[str, dict[str, int]] = {}
    last: dict[str, dict] = {}
    for entity, entity_rows in read_rows(path, prefix="").items():
        counts = rows.setdefault(entity, {})
        latest = last.setdefault(entity, {})
        for _view, _pick, _rid, comps in entity_rows:  # already in timeline order
            for name, value in comps.items():
                counts[name] = counts.get(name, 0) + 1
                latest[name] = value
    return {"entities": {e for e, c in rows.items() if c}, "rows": rows, "last": last}
