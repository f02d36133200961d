"""One view → fruit observations: detect in both images, match, estimate, express in the world.

:func:`perceive_view` is the whole per-view pipeline (images are loaded from the view);
:func:`perceive_views` runs it over many views, in worker processes if asked;
:func:`perceive_images` does the same on arrays already in memory; :func:`estimate_view`
is the detection-to-observation part alone (pure math, no images), which tests drive with
analytic detections.

Methods
-------
* ``statistical``: one observation per left detection from the known fruit size.
* ``stereo``: one observation per matched left/right pair (unmatched fruit give none).
* ``both``: both of the above (two rows per matched fruit; fusion picks).
* ``best``: stereo where a match exists, statistical for the rest (one per left detection).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from .estimate import (DEFAULT_FRUIT, DEFAULT_NOISE, FruitModel, MatchGates, NoiseModel, PointEstimate, STEREO_DISPARITIES,
                       detection_cone, match_detections, rectified_rig, statistical_estimate, stereo_estimate)
from .frames import rotate_covariance, transform_points
from .observation import Detection, Observation
from .rig import StereoRig

log = logging.getLogger(__name__)

METHODS = ("stereo", "statistical", "both", "best")


@dataclass
class PerceptionConfig:
    """Choices of the per-view pipeline (defaults are the measured best; see docs/perception.md).

    method : one of ``METHODS``.
    statistical_mode : 'spheroid' (default), 'cone' or 'thesis' (see :mod:`pipeline.estimate`).
    matching : 'hungarian' (default: normalised row, size and size-prior disparity residuals)
        or 'greedy' (the thesis's: row distance in pixels, each left detection in turn).
    triangulation : 'midpoint' (default, Bouguet), 'opencv' or 'rectified'.
    stereo_centre : 'cone' (default: silhouette-cone axes) or 'centroid' (ellipse centres).
    stereo_disparity : 'edges' (default: the disparity of the silhouette edges both images
        share when they agree, else the centres', :mod:`pipeline.edge_disparity`) or 'centres'
        (always the two centres' disparity, as the thesis).
    fruit, noise, gates : size prior, pixel noise model, matcher gates.
    detect_config : passed to :func:`pipeline.detect.detect_fruits` unchanged.
    keep_masks : also return the segmentation masks (for overlays and the logger).
    dense : on a stereo rig, a left detection with no stereo observation also gets one from the
        dense stereo depth of its own pixels, ``method='dense'`` (:mod:`pipeline.dense`), when
        enough of them have a depth; with ``method='best'`` it takes the statistical one's place.
        Off here by default (plain perception); ``citrusmap map`` and the demo turn it on (their
        ``--no-dense`` / ``DemoConfig.dense`` turn it off), ``citrusmap detect --dense`` writes
        such rows. Costs ≈ 80 ms a pair (half-scale SGBM; docs/benchmarks.md).
    dense_config : :class:`pipeline.dense.DenseConfig`.
    mask_edges : on a stereo rig, a left detection that no right detection matched may still get
        a stereo observation: its silhouette points paired with the right image's fruit mask on
        the same rows (:func:`pipeline.estimate.mask_edge_estimate`), for the fruit a leaf hides
        from the right camera more than from the left.  With ``method='best'`` it takes the
        statistical one's place.  Off in the library and ``citrusmap detect`` (``--mask-edges``),
        on in ``citrusmap map`` and the demo (``--no-mask-edges``), as ``dense`` is: docs/fusion-log.md,
        "Left-only fruit against the right mask", has what it gains.
    mask_edge_config : :class:`pipeline.estimate.MaskEdgeConfig`.
    max_size_ratio : a detection with a measured range (stereo, or dense) whose silhouette is
        more than this many times wider than the largest fruit of the size prior at that range
        loses all its observations: it is a clump of fruit under one ellipse, not one fruit
        (simulated canopy: of the estimates within 2 cm of a fruit 99 % are below 1.16 and none
        above 1.3; thesis scenes stay below 1.07). None: no check.
    """

    method: str = "both"
    statistical_mode: str = "spheroid"
    matching: str = "hungarian"
    triangulation: str = "midpoint"
    stereo_centre: str = "cone"
    stereo_disparity: str = "edges"
    fruit: FruitModel = field(default_factory=lambda: DEFAULT_FRUIT)
    noise: NoiseModel = field(default_factory=lambda: DEFAULT_NOISE)
    gates: MatchGates = field(default_factory=MatchGates)
    detect_config: Any = None
    keep_masks: bool = False
    dense: bool = False
    dense_config: Any = None
    max_size_ratio: float | None = None
    mask_edges: bool = False
    mask_edge_config: Any = None

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.stereo_disparity not in STEREO_DISPARITIES:
            raise ValueError(f"stereo_disparity must be one of {STEREO_DISPARITIES}, got {self.stereo_disparity!r}")


def with_fruit_prior(config: PerceptionConfig, prior) -> PerceptionConfig:
    """``config`` for the fruit of a session's ``fruit`` key (:class:`pipeline.session.FruitPrior`).

    The fruit size enters perception in two places, and both follow it: the size prior
    (``config.fruit``: the single-camera range, the matcher's size check, the dense and clump
    checks) and the detector's radius range (``DetectorConfig.fruit_radius_m``: smallest to
    largest semi-axis).  A size spread the prior leaves out keeps ``config.fruit``'s.
    ``prior`` None returns ``config`` itself.
    """
    import dataclasses

    from .detect import DetectorConfig

    if prior is None:
        return config
    axes = tuple(float(x) for x in prior.semi_axes)
    sigma = config.fruit.size_sigma if prior.size_sigma is None else float(prior.size_sigma)
    detect = config.detect_config if config.detect_config is not None else DetectorConfig()
    detect = dataclasses.replace(detect, fruit_radius_m=(min(axes), max(axes)))
    return dataclasses.replace(config, fruit=FruitModel(semi_axes=axes, size_sigma=sigma), detect_config=detect)


def with_working_distance(config: PerceptionConfig, working_distance) -> PerceptionConfig:
    """``config`` for fruit at a session's ``working_distance`` (near, far), metres.

    The distance bounds what perception looks for in two places, and both follow it: the
    detector's radius range (``DetectorConfig.distance_m``: the smallest fruit at ``far`` to the
    largest at ``near``; by default 0.25–1.6 m, so fruit beyond 1.6 m are dropped as too small)
    and the dense stereo's disparity search (``DenseConfig.min_depth_m`` = ``near``).
    ``working_distance`` None returns ``config`` itself.
    """
    import dataclasses

    from .dense import DenseConfig
    from .detect import DetectorConfig

    if working_distance is None:
        return config
    near, far = (float(x) for x in working_distance)
    detect = config.detect_config if config.detect_config is not None else DetectorConfig()
    dense = config.dense_config if config.dense_config is not None else DenseConfig()
    return dataclasses.replace(config, detect_config=dataclasses.replace(detect, distance_m=(near, far)),
                               dense_config=dataclasses.replace(dense, min_depth_m=near))


def map_perception(method: str = "best", *, dense: bool = True, mask_edges: bool = True,
                   **fields) -> PerceptionConfig:
    """The perception of ``citrusmap map`` and the demo, in one place so that the map, the demo,
    the benchmarks and the evaluation scripts perceive alike: ``method`` with the dense estimates
    and the right-mask estimates on (docs/fusion-log.md has what each gains; ``--no-dense`` /
    ``--no-mask-edges`` give ``dense`` / ``mask_edges`` False).  ``fields`` are further
    :class:`PerceptionConfig` fields, e.g. ``keep_masks=True``."""
    return PerceptionConfig(method=method, dense=dense, mask_edges=mask_edges, **fields)


def for_session(config: PerceptionConfig, session) -> PerceptionConfig:
    """``config`` with what a session's extension keys say of its fruit: their size
    (:func:`with_fruit_prior`) and their distance from the camera (:func:`with_working_distance`)."""
    return with_working_distance(with_fruit_prior(config, session.fruit), session.working_distance)


@dataclass
class ViewResult:
    """What perception made of one view.

    Attributes
    ----------
    view_id : the view.
    observations : fruit estimates (see :class:`~pipeline.observation.Observation`).
    left_detections, right_detections : all detections of each image (ideal pixels).
    left_mask, right_mask : (H, W) uint8 fruit masks (255 fruit) or None when not kept.
    matches : (i_left, j_right) index pairs into the detection lists.
    """

    view_id: str
    observations: list[Observation]
    left_detections: list[Detection]
    right_detections: list[Detection]
    left_mask: np.ndarray | None = None
    right_mask: np.ndarray | None = None
    matches: list[tuple[int, int]] = field(default_factory=list)


def _observation(view_id: str, det_id: int, method: str, left: Detection, right: Detection | None,
                 est: PointEstimate, world_T_left: np.ndarray) -> Observation:
    return Observation(
        view_id=view_id, det_id=det_id, method=method, left=left, right=right,
        p_left=np.asarray(est.p, float), cov_left=np.asarray(est.cov, float),
        p_world=transform_points(world_T_left, est.p), cov_world=rotate_covariance(world_T_left, est.cov),
        bearing_px=np.asarray(est.bearing_px, float), bearing_sigma_px=float(est.bearing_sigma_px),
        quality=float(left.quality), stereo_px=est.stereo_px, stereo_sigma_px=est.stereo_sigma_px,
        stereo_rho=est.stereo_rho,
        range_m=est.range_m, range_sigma_m=est.range_sigma_m)


def _valid(est: PointEstimate) -> bool:
    return bool(np.all(np.isfinite(est.p)) and np.all(np.isfinite(est.cov)) and est.p[2] > 0)


def estimate_view(view_id: str, left: list[Detection], right: list[Detection] | None, rig: StereoRig,
                  world_T_left: np.ndarray, config: PerceptionConfig = PerceptionConfig()
                  ) -> tuple[list[Observation], list[tuple[int, int]]]:
    """Observations and stereo matches from one view's detections.

    Detections whose geometry is degenerate (no real silhouette cone, point behind the
    camera) are skipped, never raised.
    """
    matches: list[tuple[int, int]] = []
    stereo_by_left: dict[int, Observation] = {}
    want_stereo = config.method in ("stereo", "both", "best")
    if want_stereo and right and left and rig.right is not None:
        # the thesis's greedy matcher uses its own cost (row distance in pixels, no size prior)
        noise = None if config.matching == "greedy" else config.noise
        # a fruit inferred from its highlight alone has no outline of its own (visible share 0;
        # pipeline.highlights): its size is its neighbours', so the matcher's size cue says
        # nothing of it, and paired with another fruit it gives any range (one such pair was
        # 24 m off). Such fruit get single-camera estimates only.
        li = [i for i, d in enumerate(left) if d.visible_fraction > 0]
        ri = [j for j, d in enumerate(right) if d.visible_fraction > 0]
        matches = [(li[a], ri[b]) for a, b in match_detections(
            [left[i] for i in li], [right[j] for j in ri], rig, config.matching, config.gates, noise, config.fruit)]
        for i, j in matches:
            try:
                est = stereo_estimate(left[i], right[j], rig, config.triangulation, config.stereo_centre, config.noise,
                                      config.stereo_disparity, config.fruit)
            except (ValueError, np.linalg.LinAlgError) as exc:
                log.debug("view %s: stereo estimate of detection %d failed: %s", view_id, i, exc)
                continue
            if _valid(est):
                stereo_by_left[i] = _observation(view_id, i, "stereo", left[i], right[j], est, world_T_left)
    stats: dict[int, Observation] = {}
    want_stat = config.method in ("statistical", "both", "best")
    for i, det in enumerate(left if want_stat else []):
        if config.method == "best" and i in stereo_by_left:
            continue
        try:
            est = statistical_estimate(det, rig.left, config.fruit, config.statistical_mode, config.noise)
        except (ValueError, ZeroDivisionError, np.linalg.LinAlgError) as exc:
            log.debug("view %s: statistical estimate of detection %d failed: %s", view_id, i, exc)
            continue
        if _valid(est):
            stats[i] = _observation(view_id, i, "statistical", det, None, est, world_T_left)
    out: list[Observation] = []
    for i in range(len(left)):
        if i in stereo_by_left:
            out.append(stereo_by_left[i])
        if i in stats:
            out.append(stats[i])
    return out, matches


def _detect(image_bgr, camera, model, config: PerceptionConfig, camera_name: str, want_mask: bool):
    """Detections (and the cleaned mask when asked) of one image; bad images give ([], None)."""
    from .detect import detect_fruits
    if image_bgr is None:
        return [], None
    if want_mask:
        dets, mask = detect_fruits(image_bgr, camera, model, config.detect_config, camera_name, return_mask=True)
        return list(dets), mask
    return list(detect_fruits(image_bgr, camera, model, config.detect_config, camera_name)), None


def perceive_images(view_id: str, left_bgr: np.ndarray, right_bgr: np.ndarray | None, rig: StereoRig,
                    world_T_left: np.ndarray, model=None, config: PerceptionConfig = PerceptionConfig()
                    ) -> ViewResult:
    """Detect in both images (BGR uint8, raw pixels), match, estimate."""
    stereo_pair = right_bgr is not None and rig.right is not None and config.method != "statistical"
    want_dense = config.dense and stereo_pair and config.method in ("both", "best")
    left, lmask = _detect(left_bgr, rig.left, model, config, "left", config.keep_masks or want_dense)
    right, rmask = [], None
    if stereo_pair:
        right, rmask = _detect(right_bgr, rig.right, model, config, "right", config.keep_masks or config.mask_edges)
    obs, matches = estimate_view(view_id, left, right, rig, world_T_left, config)
    if config.mask_edges and rmask is not None and config.method in ("stereo", "both", "best"):
        obs = _with_mask_edges(view_id, obs, left, rmask, rig, world_T_left, config)
    if want_dense and lmask is not None:
        obs = _with_dense(view_id, obs, left, lmask, left_bgr, right_bgr, rig, world_T_left, config)
    if config.max_size_ratio is not None:
        obs = _without_oversized(obs, rig, config.fruit, config.max_size_ratio)
    return ViewResult(view_id, obs, left, right, lmask if config.keep_masks else None,
                      rmask if config.keep_masks else None, matches)


def _with_mask_edges(view_id, obs, left, rmask, rig, world_T_left, config) -> list[Observation]:
    """``obs`` with a stereo observation from the right image's fruit mask for each left
    detection that has no stereo one (:func:`pipeline.estimate.mask_edge_estimate`), unless it
    lands within a fruit radius of another stereo estimate of the view; with method 'best' it
    replaces that detection's statistical one."""
    from .edge_disparity import mask_limbs
    from .estimate import MaskEdgeConfig, mask_edge_estimate

    stereo = {o.det_id for o in obs if o.method == "stereo"}
    # a fruit only its highlight shows has no outline of its own to pair (see estimate_view)
    todo = [i for i, d in enumerate(left) if i not in stereo and d.visible_fraction > 0]
    rect = rectified_rig(rig)
    if not todo or rmask.shape[::-1] != tuple(rect.image_size):  # a scaled detector's mask: not paired
        return obs
    limbs = mask_limbs(rmask, rect)
    mconf = config.mask_edge_config or MaskEdgeConfig()
    # the known-size range the search starts from: the view's statistical estimate where it has one
    known = {o.det_id: float(np.linalg.norm(o.p_left)) for o in obs if o.method == "statistical"}
    new: dict[int, Observation] = {}
    for i in todo:
        try:
            if i not in known:
                stat = statistical_estimate(left[i], rig.left, config.fruit, config.statistical_mode, config.noise)
                known[i] = float(np.linalg.norm(stat.p))
            est = mask_edge_estimate(left[i], limbs, rig, known[i], config.noise, config.fruit, mconf)
        except (ValueError, ZeroDivisionError, np.linalg.LinAlgError) as exc:
            log.debug("view %s: mask-edge estimate of detection %d failed: %s", view_id, i, exc)
            continue
        if est is not None and _valid(est):
            new[i] = _observation(view_id, i, "stereo", left[i], None, est, world_T_left)
    # one fruit cut in two by a leaf gives two left detections, and both pair with the same right
    # limbs: an estimate within a fruit radius of a stereo one of this view (a matched pair's, or a
    # better detection's) is a piece of that fruit, not another one
    placed = [o.p_left for o in obs if o.method == "stereo"]
    for i in sorted(new, key=lambda i: -left[i].quality):
        if placed and np.min(np.linalg.norm(np.array(placed) - new[i].p_left, axis=1)) < config.fruit.equatorial_radius:
            log.debug("view %s: mask-edge estimate of detection %d dropped: another fruit's place", view_id, i)
            del new[i]
        else:
            placed.append(new[i].p_left)
    out = []
    for o in obs:
        if o.det_id in new and o.method == "statistical":
            out.append(new.pop(o.det_id))
            if config.method == "best":
                continue
        out.append(o)
    return out + [new[i] for i in sorted(new)]


def _without_oversized(obs: list[Observation], rig: StereoRig, fruit: FruitModel, max_ratio: float
                       ) -> list[Observation]:
    """``obs`` without the detections whose silhouette is too big for their measured range.

    The measured range is the stereo observation's (else the dense one's); the silhouette's size
    is the wider half-angle of its cone, against asin(R / range) for the prior's equatorial R,
    compared as tangents (the ratio of image radii on the optical axis).
    """
    measured = {}
    for o in obs:
        if o.method in ("stereo", "dense") and (o.det_id not in measured or o.method == "stereo"):
            measured[o.det_id] = o
    drop = set()
    for i, o in measured.items():
        rng = float(np.linalg.norm(o.p_left))
        if rng <= fruit.equatorial_radius:
            continue
        alpha = float(np.max(detection_cone(o.left, rig.left).half_angles))
        expected = math.asin(fruit.equatorial_radius / rng)
        if math.tan(alpha) / math.tan(expected) > max_ratio:
            drop.add(i)
    return [o for o in obs if o.det_id not in drop]


def _with_dense(view_id, obs, left, lmask, left_bgr, right_bgr, rig, world_T_left, config) -> list[Observation]:
    """``obs`` plus a dense-stereo observation for each left detection with no stereo one (in
    detection order; with method 'best' it replaces that detection's statistical one).

    With ``DenseConfig.fallback_to_dense``, a stereo observation whose disparity is its centres'
    (no usable shared edges, hence no ``stereo_rho``) is replaced by the dense one, which keeps
    the right detection.

    With ``DenseConfig.stereo_check_m``, a detection whose stereo range and dense range differ by
    more than that loses all its observations: one of the two is a wrong left–right match or a
    wrong depth, and the detection cannot tell which (docs/fusion-log.md, "Dense estimates on by
    default").
    """
    from .dense import DenseConfig, dense_estimate, depth_for_pair, exclusive_fruit_mask

    dconf = config.dense_config or DenseConfig()
    check = dconf.stereo_check_m is not None
    stereo = {o.det_id: o for o in obs if o.method == "stereo"}
    # a pair whose disparity is its centres' (no usable shared edges) carries no column correlation
    fallback = {i for i, o in stereo.items() if dconf.fallback_to_dense and o.stereo_rho is None}
    todo = [i for i in range(len(left)) if check or i not in stereo or i in fallback]
    if not todo:
        return obs
    rect = rectified_rig(rig)  # cached per rig
    try:
        depth = depth_for_pair(left_bgr, right_bgr, rect, dconf)
    except cv2.error as exc:  # images SGBM cannot take (types or sizes that differ): no dense estimates
        log.debug("view %s: no dense depth: %s", view_id, exc)
        return obs
    dense, conflict, replaced = {}, set(), {}
    own = exclusive_fruit_mask(lmask, left) if dconf.exclusive_pixels else lmask
    for i in todo:
        try:
            est = dense_estimate(left[i], own, depth, rect, rig, config.fruit, config.noise, dconf, dconf.scale)
        except (ValueError, np.linalg.LinAlgError) as exc:
            log.debug("view %s: dense estimate of detection %d failed: %s", view_id, i, exc)
            continue
        if est is None or not _valid(est):
            continue
        if i in fallback:
            replaced[i] = _observation(view_id, i, "dense", left[i], stereo[i].right, est, world_T_left)
            continue
        if i in stereo:  # only checked against
            gap = abs(float(np.linalg.norm(stereo[i].p_left)) - est.range_m)
            if gap > dconf.stereo_check_m:
                conflict.add(i)
                log.debug("view %s: detection %d left out: stereo and dense ranges differ by %.3f m", view_id, i, gap)
            continue
        dense[i] = _observation(view_id, i, "dense", left[i], None, est, world_T_left)
    out = []
    for o in obs:
        if o.det_id in conflict:
            continue
        if o.method == "stereo" and o.det_id in replaced:
            out.append(replaced[o.det_id])
            continue
        d = dense.pop(o.det_id, None) if o.method == "statistical" else None
        if d is None or config.method != "best":
            out.append(o)
        if d is not None:
            out.append(d)
    return out + [dense[i] for i in sorted(dense)]  # detections with no other observation


def perceive_view(view, rig: StereoRig, model=None, config: PerceptionConfig = PerceptionConfig()) -> ViewResult:
    """The whole per-view pipeline for a :class:`~pipeline.session.View` (images loaded here)."""
    left, right = view_images(view, config)
    return perceive_images(view.id, left, right, rig, view.world_T_left, model, config)


def view_images(view, config: PerceptionConfig = PerceptionConfig()):
    """(left, right) images of ``view`` as ``config`` needs them: right None for the statistical
    method, which uses none."""
    return view.load_left(), view.load_right() if config.method != "statistical" else None


def perceive_views(views, rig: StereoRig, model=None, config: PerceptionConfig = PerceptionConfig(),
                   jobs: int = 1):
    """:func:`perceive_view` of each of ``views``, yielded as ``(view, ViewResult)`` in their order.

    With ``jobs`` > 1 the views are perceived in that many worker processes
    (:func:`pipeline.workers.ordered_map`: at most ``2 · jobs`` views ahead of the caller, each
    held result a few hundred kB), so that a caller fusing the views one by one, in order, waits
    less.  The results are the same as with ``jobs`` = 1: perception of a view depends on that
    view alone.  No more workers start than there are views.  An error in a worker is raised here,
    in order, as the caller reaches that view.
    """
    views = list(views)
    if min(jobs, len(views)) <= 1:
        for view in views:
            yield view, perceive_view(view, rig, model, config)
        return
    from .workers import ordered_map

    jobs = min(jobs, len(views))
    results = ordered_map(_perceive_in_worker, views, jobs, _hold_for_worker, (rig, model, config),
                          preload=("pipeline.perceive",))
    try:
        yield from zip(views, results)
    finally:
        results.close()


#: a worker process's rig, model and config (:func:`perceive_views`), sent once at its start
_WORKER: dict = {}


def _hold_for_worker(rig, model, config) -> None:
    _WORKER.update(rig=rig, model=model, config=config)


def _perceive_in_worker(view) -> ViewResult:
    return perceive_view(view, _WORKER["rig"], _WORKER["model"], _WORKER["config"])
