"""Tracking one known fruit in a stereo pair at camera rate (visual servoing).

While the arm approaches a fruit, the map already says where it is to a centimetre or so; what
the servo loop needs is that one fruit's position in every new pair, fast.  Detecting in the whole
images (:mod:`pipeline.perceive`) costs 45–140 ms a pair on one core, and tracking one fruit as
here 4–14 ms, on the same machines (docs/benchmarks.md).  Only a window around
the fruit's predicted image in each camera is searched, with the fruit-radius range narrowed to
what the predicted distance allows, and the one pair found is triangulated with the same stereo
model (and covariance) as a whole view.

A window keeps the camera model exact: a crop of an image is the same camera with its principal
point shifted by the crop's corner (the distortion is about the principal point), so the detector
undistorts boundary points in the crop as it would in the whole image, and a detection moves back
to whole-image pixels by adding the corner.  The crop's edges are image border to the detector,
so a neighbour cut by them gives no false silhouette.

Positions are in the **left camera's** optical frame (x right, y down, z forward), metres.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .detect import DetectorConfig, detect_fruits
from .estimate import (DEFAULT_FRUIT, DEFAULT_NOISE, FruitModel, MatchGates, NoiseModel, PointEstimate,
                       match_detections, statistical_estimate, stereo_estimate)
from .observation import Detection
from .rig import Camera, StereoRig


@dataclass
class TrackConfig:
    """Settings of :func:`track_fruit`.

    Attributes
    ----------
    window_radii : half-width of each search window in predicted fruit radii (the fruit itself
        plus the prediction's error).
    min_window_px : smallest half-width, pixels.
    radius_range : fruit image radius searched, as factors of the predicted radius.
    gate_radii : a detection is the tracked fruit when its centre lies within this many
        predicted radii of the predicted centre (the nearest such one).
    right_window_radii, right_gate_radii : the same in the right image, around the point on the
        left detection's ray at the predicted range (closer than the prediction).
    only_near : search only the fruit blobs reaching into that gate (faster; the others cannot
        hold the tracked fruit's centre… unless a blob's fruit centre lies outside its pixels).
    detector : detector settings (its radius range is replaced by the narrowed one).
    fruit, noise, gates : the fruit-size prior, pixel noise model and stereo gates, as for
        whole views.
    """

    window_radii: float = 2.5
    min_window_px: int = 24
    radius_range: tuple[float, float] = (0.6, 1.6)
    gate_radii: float = 1.0
    right_window_radii: float = 1.8
    right_gate_radii: float = 0.6
    only_near: bool = True
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    fruit: FruitModel = field(default_factory=lambda: DEFAULT_FRUIT)
    noise: NoiseModel = field(default_factory=lambda: DEFAULT_NOISE)
    gates: MatchGates = field(default_factory=MatchGates)


@dataclass
class TrackResult:
    """The tracked fruit in one stereo pair.

    Attributes
    ----------
    estimate : fruit centre and covariance in the left camera frame (metres, m²), or None when
        the fruit was not found in the left image.
    method : 'stereo' (found in both images, the pair passed the stereo gates), 'statistical'
        (left image only; range from the fruit size) or None.
    left, right : the detections used, in whole-image ideal pixels (None: not found).
    windows : {'left': (x0, y0, x1, y1), 'right': …} windows searched, raw pixels, end-exclusive
        (None: the prediction falls outside that image).
    """

    estimate: PointEstimate | None
    method: str | None
    left: Detection | None
    right: Detection | None
    windows: dict


def fruit_window(camera: Camera, p_cam: np.ndarray, radius_m: float, config: TrackConfig):
    """Search window for a fruit centred at ``p_cam`` (3,) (that camera's frame, metres).

    Returns ((x0, y0, x1, y1) raw pixels, end-exclusive, clipped to the image; predicted centre
    (2,) raw pixels; predicted radius, pixels), or None when the fruit is behind the camera or
    its window misses the image.
    """
    p = np.asarray(p_cam, float).reshape(3)
    if not np.all(np.isfinite(p)) or p[2] <= 1e-3:
        return None
    uv = camera.project(p[None])[0]
    r_px = 0.5 * (camera.fx + camera.fy) * radius_m / float(np.linalg.norm(p))
    half = max(config.min_window_px, int(np.ceil(config.window_radii * r_px)))
    x0, y0 = int(np.floor(uv[0])) - half, int(np.floor(uv[1])) - half
    x1, y1 = x0 + 2 * half + 1, y0 + 2 * half + 1
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(camera.width, x1), min(camera.height, y1)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    return (x0, y0, x1, y1), uv, r_px


def crop_camera(camera: Camera, x0: int, y0: int, x1: int, y1: int) -> Camera:
    """The camera of the crop ``[y0:y1, x0:x1]`` of its images: the principal point shifted."""
    K = np.array(camera.K, float)
    K[0, 2] -= x0
    K[1, 2] -= y0
    return Camera(K=K, D=np.array(camera.D, float), width=x1 - x0, height=y1 - y0)


def _shifted(det: Detection, dx: float, dy: float) -> Detection:
    """A crop's detection in whole-image pixels."""
    d = np.array([dx, dy], float)
    return replace(det, centroid=det.centroid + d, raw_centroid=det.raw_centroid + d,
                   boundary=det.boundary + d if len(det.boundary) else det.boundary)


def _find(image, camera: Camera | None, name: str, p_cam, model, config: TrackConfig):
    """(the tracked fruit's detection in whole-image ideal pixels or None, window or None)."""
    if image is None or camera is None:
        return None, None
    img = np.asarray(image)
    if img.ndim not in (2, 3) or img.shape[0] != camera.height or img.shape[1] != camera.width:
        return None, None
    found = fruit_window(camera, p_cam, config.fruit.equatorial_radius, config)
    if found is None:
        return None, None
    (x0, y0, x1, y1), uv, r_px = found
    lo, hi = config.radius_range
    det_config = replace(config.detector, radius_px=(lo * r_px, hi * r_px), scale=1.0)
    # only the blobs reaching into the gate: neighbours elsewhere in the window are not searched
    gate = config.gate_radii * r_px
    dets = detect_fruits(img[y0:y1, x0:x1], crop_camera(camera, x0, y0, x1, y1), model, det_config, name,
                         near=(uv[0] - x0, uv[1] - y0, gate) if config.only_near else None)
    if not dets:
        return None, (x0, y0, x1, y1)
    dets = [_shifted(d, x0, y0) for d in dets]
    dist = np.array([np.hypot(*(d.raw_centroid - uv)) for d in dets])
    best = int(np.argmin(dist))
    if dist[best] > gate:
        return None, (x0, y0, x1, y1)
    return dets[best], (x0, y0, x1, y1)


def track_fruit(left_bgr, right_bgr, rig: StereoRig, p_left: np.ndarray, model=None,
                config: TrackConfig | None = None) -> TrackResult:
    """Find one fruit near its predicted position in a stereo pair.

    Parameters
    ----------
    left_bgr, right_bgr : (H, W, 3) uint8 raw images of the rig (``right_bgr`` may be None).
    rig : the calibrated rig.
    p_left : (3,) predicted fruit centre in the left camera frame, metres (e.g. the map's fruit
        through the arm's current ``world_T_left``).
    model : detector model (None: the shipped default).
    config : :class:`TrackConfig`.

    Returns
    -------
    :class:`TrackResult`; an unusable image or prediction gives a result with nothing found,
    never an exception.
    """
    config = TrackConfig() if config is None else config
    p_left = np.asarray(p_left, float).reshape(3)
    left, win_l = _find(left_bgr, rig.left, "left", p_left, model, config)
    windows = {"left": win_l, "right": None}
    if left is None:
        return TrackResult(None, None, None, None, windows)
    right = None
    if rig.right is not None and right_bgr is not None:
        # the left detection's ray at the predicted range places the fruit in the right image
        # better than the prediction alone (its error is then only the range's, along the
        # epipolar line): a smaller window there
        ray = rig.left.rays(left.centroid[None])[0]
        p_pred = ray * float(np.linalg.norm(p_left))
        right_config = replace(config, window_radii=config.right_window_radii, gate_radii=config.right_gate_radii)
        p_right = rig.R @ p_pred + np.asarray(rig.T, float).reshape(3)
        right, windows["right"] = _find(right_bgr, rig.right, "right", p_right, model, right_config)
    if right is not None and match_detections([left], [right], rig, "hungarian", config.gates, config.noise,
                                              config.fruit):
        try:
            est = stereo_estimate(left, right, rig, noise=config.noise, fruit=config.fruit)
        except (ValueError, np.linalg.LinAlgError):
            est = None
        if est is not None and np.all(np.isfinite(est.p)) and est.p[2] > 0:
            return TrackResult(est, "stereo", left, right, windows)
    try:
        est = statistical_estimate(left, rig.left, config.fruit, noise=config.noise)
    except (ValueError, ZeroDivisionError, np.linalg.LinAlgError):
        return TrackResult(None, None, left, right, windows)
    if not np.all(np.isfinite(est.p)):
        return TrackResult(None, None, left, right, windows)
    return TrackResult(est, "statistical", left, right, windows)
