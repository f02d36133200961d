"""Per-view 3D fruit estimates from detections: statistical (known fruit size) and stereo.

Everything here is plain math on numpy arrays and :class:`~pipeline.observation.Detection`
geometry, which is in **ideal** pixels (undistorted, camera matrix K).

Statistical estimate
--------------------
* ``mode='thesis'``: the thesis's equations exactly, ``Z = (fx+fy)/2 · P_o / P_i`` with
  ``P_o`` the known mean fruit perimeter and ``P_i`` the fitted ellipse's (Ramanujan)
  perimeter in pixels, and ``X = Z · K⁻¹x / ‖K⁻¹x‖`` (the point at distance Z along the unit
  ray through the ellipse centre).
* ``mode='cone'`` (default): the fitted image ellipse is back-projected to its silhouette
  cone (``Kᵀ C K``).  A sphere of radius r at distance d has a *circular* silhouette cone of
  half-angle ``α = asin(r/d)`` whose axis passes through the sphere's centre, wherever it
  sits in the image, so ``centre = r / sin(α) · axis``: no on-axis approximation and the
  centre, not the surface.  The fruit is an oblate spheroid (a = b = 44.5 mm, c = 37.5 mm);
  whatever its orientation its silhouette's *major* half-angle is subtended by the equatorial
  radius a (the minor one varies between c and a with orientation), so r = a with the major
  half-angle.

Stereo estimate
---------------
Detections of both cameras are mapped to rectified pixels, matched (Hungarian with gating,
or the thesis's greedy minimum distance) on row distance, positive disparity and size
consistency, and triangulated (midpoint as Bouguet's ``stereo_triangulation``, or
``cv2.triangulatePoints``).  By default the silhouette-cone axes are triangulated (they
pass through a sphere's centre), not the ellipse centres (which off-axis are not the
projection of the centre).

Covariances are first-order: statistical range σ from the fruit-size spread and the
half-angle's pixel σ, bearing σ from the centroid σ; stereo from (u_left, u_right, v) σ
through the rectified model ``Z = f·B/d``.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from .observation import Detection
from .ellipse import ramanujan_perimeter
from .rig import Camera, Rectification, StereoRig, ideal_to_rectified, rectify


# --------------------------------------------------------------------------- fruit model
@dataclass
class FruitModel:
    """What is known about the fruit's size (metres).

    Attributes
    ----------
    semi_axes : (a, b, c) semi-axes of the spheroid, metres; a = b equatorial.
    size_sigma : 1-σ spread of the equatorial semi-axis between fruits, metres.
    perimeter : ``P_o`` of the thesis's formula, metres (the side-view silhouette's
        perimeter by default).
    """

    semi_axes: tuple[float, float, float] = (0.0445, 0.0445, 0.0375)
    size_sigma: float = 0.0015
    perimeter: float | None = None

    @property
    def equatorial_radius(self) -> float:
        return float(max(self.semi_axes[0], self.semi_axes[1]))

    @property
    def mean_perimeter(self) -> float:
        if self.perimeter is not None:
            return float(self.perimeter)
        return ramanujan_perimeter(self.equatorial_radius, float(self.semi_axes[2]))


@dataclass
class NoiseModel:
    """Pixel uncertainty (1-σ, pixels) of a detection's centre and size from what the detector reports.

    ``σ_centre = √(base² + (residual_gain · res)²) + occlusion_gain · semi_major · (1 − visible)^occlusion_power · (max(res, 0.25 px) / 0.5 px)^residual_power``

    with ``res`` the fit residual, and the same form with the ``axis_*`` parameters for the
    size (the major half-angle as f·Δα pixels, which the statistical range uses).  Fits of
    partly hidden fruit fail more often the less of the outline is visible *and* the worse
    the outline fits, hence the occlusion term's two factors.  Defaults are calibrated on
    simulated views by ``scripts/calibrate_noise.py`` against the detector ``fit='arcs'``:
    quantile regression of |error| (cone axis vs the true centre's projection; half-angle vs
    the true silhouette's) at τ = 0.683, so σ is the conditional 68th percentile.  The
    remaining heavy tail (wrong fits) is left to fusion's robust (Huber) kernel rather than
    folded into σ.  ``base_px`` is a floor (exact detections have no residual).  A stereo pair
    adds :meth:`pair_sigma` to its disparity, and (``fallback_gain``, on by default) a term for a
    disparity that comes from the centres, not from shared edges.  Held-out seeds:
    71–75 % of centre and size errors within 1σ, 96 % within 3σ (per coordinate); exp4's
    leaf-covered fruit are the worst (centre / size 83 % / 77 % within 3σ); docs/perception.md has the table.
    """

    base_px: float = 0.10  # fit: 0.05; raised for exp3's large, fully visible fruit (rows off by up to 0.9 px)
    residual_gain: float = 0.36
    occlusion_gain: float = 0.54
    occlusion_power: float = 2.15
    residual_power: float = 1.0
    axis_base_px: float = 0.05
    axis_residual_gain: float = 0.20
    axis_occlusion_gain: float = 0.59
    axis_occlusion_power: float = 1.95
    axis_residual_power: float = 0.75
    row_base_px: float = 0.2  # rectification / calibration error in the row direction
    pair_gain: float = 0.5  # stereo: disparity σ grows by this × the left/right size disagreement
    # a pair whose shared edges are missing or disagree falls back to the centres' disparity; on
    # simulated canopy seeds 31–36 that is 18 % of the pairs, mostly partial fits of the same fruit,
    # and their centres' disparity is off by 8–14 px (median), beyond its σ (41 % / 70 % within
    # 1σ / 3σ). fallback_gain > 0 adds (in quadrature) fallback_gain × the mean semi-major axis ×
    # the hidden share of the less visible outline; 1.0 gives 72 % / 95 % there (dev seeds 21–26:
    # 84 % / 99 %). On by default since 2026-12-25: the demo picked 1022 of 1024 fruit on seeds
    # 1–32 with it against 1021 without, and found 160 places empty against 201 (docs/fusion-log.md,
    # "Honest σ for centre pairs on by default"); 0.0 is the behaviour before
    fallback_gain: float = 1.0
    # a stereo pair's disparity from its shared silhouette edges (pipeline.edge_disparity) is
    # used when their column differences agree within edge_max_spread_px (1.4826 MAD); its σ
    # is hypot(edge_base_px, edge_spread_gain × spread). Calibrated on simulated canopy seeds
    # 31–36 (68 % / 96 % of disparity errors within 1σ / 3σ; docs/perception.md)
    edge_max_spread_px: float = 1.5
    edge_base_px: float = 0.2
    edge_spread_gain: float = 0.3

    RESIDUAL_REF_PX = 0.5
    RESIDUAL_FLOOR_PX = 0.25  # the occlusion term never vanishes (an exact outline with half of it hidden)

    @staticmethod
    def hidden_share(det: Detection) -> float:
        """1 − the detection's visible fraction, clipped to [0, 1] (a non-finite one: all hidden)."""
        vis = float(det.visible_fraction)
        return 1.0 - (min(1.0, max(0.0, vis)) if math.isfinite(vis) else 0.0)

    @staticmethod
    def _terms(det: Detection) -> tuple[float, float, float]:
        res = float(det.fit_residual)
        res = max(0.0, res) if math.isfinite(res) else 1.0
        return NoiseModel.hidden_share(det), res, float(det.semi_axes[0])

    def _sigma(self, det: Detection, base, gain, occ, power, rpower) -> float:
        hidden, res, major = self._terms(det)
        return (math.sqrt(base ** 2 + (gain * res) ** 2)
                + occ * major * hidden ** power * (max(res, self.RESIDUAL_FLOOR_PX) / self.RESIDUAL_REF_PX) ** rpower)

    def centroid_sigma(self, det: Detection) -> float:
        return self._sigma(det, self.base_px, self.residual_gain, self.occlusion_gain, self.occlusion_power,
                           self.residual_power)

    def axis_sigma(self, det: Detection) -> float:
        return self._sigma(det, self.axis_base_px, self.axis_residual_gain, self.axis_occlusion_gain,
                           self.axis_occlusion_power, self.axis_residual_power)

    def fallback_sigma(self, det_left: Detection, det_right: Detection) -> float:
        """Extra disparity σ (pixels) of a pair whose disparity comes from its two centres, not
        from shared edges: ``fallback_gain`` × mean semi-major axis × (1 − the smaller visible
        fraction)."""
        hidden = max(self.hidden_share(det_left), self.hidden_share(det_right))
        return self.fallback_gain * 0.5 * float(det_left.semi_axes[0] + det_right.semi_axes[0]) * hidden

    def pair_sigma(self, size_disagreement_px: float) -> float:
        """Extra disparity σ (pixels) of a stereo pair whose two silhouettes disagree in size.

        One sphere seen from both cameras has (nearly) the same silhouette size; when the two
        fitted sizes differ, at least one fit is wrong and its centre is off by about as much
        (leaves hide a different part of the fruit in each image).  The disagreement is an
        error the single-image σ cannot see; on simulated canopy views the median disparity
        error is 0.2 px below 1 px of disagreement and 8.6 px at 4–8 px.
        """
        return self.pair_gain * max(0.0, float(size_disagreement_px))


DEFAULT_FRUIT = FruitModel()
DEFAULT_NOISE = NoiseModel()


# --------------------------------------------------------------------------- conics
def ellipse_to_conic(centroid, semi_axes, angle) -> np.ndarray:
    """3×3 symmetric conic matrix C (xᵀCx = 0 on the ellipse) of an ellipse in pixels."""
    cx, cy = float(centroid[0]), float(centroid[1])
    a, b = float(semi_axes[0]), float(semi_axes[1])
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s], [s, c]])
    A2 = R @ np.diag([1.0 / a ** 2, 1.0 / b ** 2]) @ R.T
    t = np.array([cx, cy])
    C = np.zeros((3, 3))
    C[:2, :2] = A2
    C[:2, 2] = C[2, :2] = -A2 @ t
    C[2, 2] = t @ A2 @ t - 1.0
    return C


@dataclass
class SilhouetteCone:
    """The cone of viewing rays tangent to a fruit, in the camera frame.

    axis : (3,) unit principal axis (z > 0).
    half_angles : (2,) major, minor half-angles, radians.
    """

    axis: np.ndarray
    half_angles: np.ndarray


def silhouette_cone(centroid, semi_axes, angle, K: np.ndarray) -> SilhouetteCone:
    """Back-project an image ellipse (ideal pixels of K) to its silhouette cone.

    The cone ``xᵀ (Kᵀ C K) x = 0`` of a right circular cone with axis a and half-angle α is
    proportional to ``cos²α I − a aᵀ``: one negative eigenvalue −sin²α along the axis, two
    positive cos²α across it, so ``tan²α_i = −λ_axis / λ_i``.
    """
    C = ellipse_to_conic(centroid, semi_axes, angle)
    Cn = K.T @ C @ K
    Cn = (Cn + Cn.T) / 2
    w, V = np.linalg.eigh(Cn)
    if np.sum(w > 0) == 1:
        w, V = -w[::-1], V[:, ::-1]
    # now w ascending: w[0] < 0 is the axis, w[1] ≤ w[2] positive across
    axis = V[:, 0]
    if axis[2] < 0:
        axis = -axis
    tan2 = -w[0] / w[1:]
    halves = np.arctan(np.sqrt(np.maximum(tan2, 0.0)))
    return SilhouetteCone(axis=axis / np.linalg.norm(axis), half_angles=np.sort(halves)[::-1])


def detection_cone(det: Detection, camera: Camera) -> SilhouetteCone:
    """Silhouette cone of a detection (memoised on its geometry and K: matching, both estimators
    and the size prior all need it)."""
    return _cone_of(float(det.centroid[0]), float(det.centroid[1]), float(det.semi_axes[0]),
                    float(det.semi_axes[1]), float(det.angle), camera.K.tobytes())


@functools.lru_cache(maxsize=4096)
def _cone_of(u: float, v: float, a: float, b: float, angle: float, K_bytes: bytes) -> SilhouetteCone:
    K = np.frombuffer(K_bytes, dtype=float).reshape(3, 3)
    return silhouette_cone(np.array([u, v]), np.array([a, b]), angle, K)


def ray_through(camera: Camera, uv_ideal) -> np.ndarray:
    """Unit ray (3,) through one ideal pixel."""
    return camera.rays(np.asarray(uv_ideal, float).reshape(1, 2))[0]


def project_ideal(camera: Camera, p_cam) -> np.ndarray:
    """Ideal pixel (2,) of one camera-frame point."""
    p = camera.K @ np.asarray(p_cam, float)
    return p[:2] / p[2]


def ray_covariance(ray: np.ndarray, range_sigma: float, across_sigma: float) -> np.ndarray:
    """3×3 covariance: ``range_sigma`` along the unit ``ray``, ``across_sigma`` across it (m)."""
    u = np.asarray(ray, float) / np.linalg.norm(ray)
    P = np.outer(u, u)
    return range_sigma ** 2 * P + across_sigma ** 2 * (np.eye(3) - P)


# --------------------------------------------------------------------------- statistical
@dataclass
class PointEstimate:
    """A 3D estimate in one camera's frame.

    p : (3,) metres.  cov : (3, 3) m².  bearing_px : (2,) ideal pixel of p.
    bearing_sigma_px : 1-σ of ``bearing_px``.  range_m / range_sigma_m : distance from the
    optical centre and its 1-σ (statistical only).  stereo_px / stereo_sigma_px : rectified
    (u_left, u_right, v) and 1-σ (stereo only).  stereo_rho : correlation of the u_left and
    u_right errors (None: independent; an edge-disparity estimate's right column is its left
    column minus the disparity, so the two share the left column's error).
    """

    p: np.ndarray
    cov: np.ndarray
    bearing_px: np.ndarray
    bearing_sigma_px: float
    range_m: float | None = None
    range_sigma_m: float | None = None
    stereo_px: np.ndarray | None = None
    stereo_sigma_px: np.ndarray | None = None
    stereo_rho: float | None = None


STATISTICAL_MODES = ("spheroid", "cone", "thesis")

_BETA = np.radians(np.linspace(3.0, 90.0, 24))  # polar axis to viewing ray
_BETA_PRIOR = np.sin(_BETA)  # uniform orientation on the sphere
_D_STEPS = np.linspace(-0.16, 0.16, 65)  # 0.5 % steps of the distance; the posterior σ is ≈ 3 %


def spheroid_range(sin_major: float, sin_minor: float, fruit: FruitModel) -> tuple[float, float]:
    """Posterior mean and σ of the distance to a spheroid from its two silhouette half-angles.

    Unknowns: distance d, equatorial radius a ~ N(a₀, σ), polar radius c ~ N(c₀, σ) and the
    angle β between the polar axis and the ray (orientation uniform on the sphere).  The
    silhouette's major half-angle is subtended by a (``a = d·sin α_maj``), the minor one by
    ``r(β) = √(a² cos²β + c² sin²β) = d·sin α_min``; so each (d, β) fixes a and c, and the
    posterior of d is ``∑_β N(a) N(c) |∂(a, c)/∂(s_maj, s_min)| sin β`` on a grid.  Using both
    axes averages the two fruit-size errors where the view shows the polar axis side-on.
    """
    a0, c0 = fruit.equatorial_radius, float(fruit.semi_axes[2])
    sa = sc = fruit.size_sigma
    s1, s2 = float(sin_major), float(min(sin_minor, sin_major))
    d = (a0 / s1) * (1.0 + _D_STEPS)[:, None]  # (nd, 1)
    a = d * s1
    r = d * s2
    cb2, sb2 = np.cos(_BETA)[None, :] ** 2, np.sin(_BETA)[None, :] ** 2
    c2 = (r ** 2 - a ** 2 * cb2) / sb2
    c = np.sqrt(np.maximum(c2, 1e-12))
    # density of (s_maj, s_min) given (d, β): p(a) p(c) / |∂(s1, s2)/∂(a, c)| = p(a) p(c) d² r / (c sin²β)
    logw = -0.5 * ((a - a0) / sa) ** 2 - 0.5 * ((c - c0) / sc) ** 2 + np.log(d ** 2 * r / (c * sb2)) \
        + np.log(_BETA_PRIOR)[None, :]
    logw = np.where(c2 > 0, logw, -np.inf)
    w = np.exp(logw - np.max(logw))
    pd = w.sum(axis=1)
    if not np.isfinite(pd).all() or pd.sum() <= 0:
        return a0 / s1, (a0 / s1) * sa / a0
    pd /= pd.sum()
    dd = d[:, 0]
    mean = float(pd @ dd)
    sd = float(np.sqrt(pd @ (dd - mean) ** 2))
    return mean, sd


def statistical_estimate(det: Detection, camera: Camera, fruit: FruitModel = DEFAULT_FRUIT,
                         mode: str = "spheroid", noise: NoiseModel = DEFAULT_NOISE) -> PointEstimate:
    """Fruit position in the camera frame from one detection and the known fruit size.

    Parameters
    ----------
    det : detection in ideal pixels of ``camera``.
    camera : the camera (only K is used).
    fruit : the fruit's size prior.
    mode : 'cone' (default; centre from the silhouette cone) or 'thesis' (the thesis's
        Z = (fx+fy)/2 · P_o/P_i, X = Z · ray).
    noise : pixel noise model for the covariance.

    Returns
    -------
    PointEstimate with ``range_m``/``range_sigma_m`` set.
    """
    sigma_c = noise.centroid_sigma(det)
    sigma_axis = noise.axis_sigma(det)
    f = 0.5 * (camera.fx + camera.fy)
    rel_size = fruit.size_sigma / fruit.equatorial_radius
    if mode == "thesis":
        ray = ray_through(camera, det.centroid)
        P_i = float(det.perimeter)
        Z = f * fruit.mean_perimeter / P_i
        p = Z * ray
        # P_i grows with both semi-axes: σ_P ≈ π·√2·σ_axis
        rel_px = math.pi * math.sqrt(2.0) * sigma_axis / P_i
        range_m = Z
        bearing_px = np.asarray(det.centroid, float)
    elif mode in ("cone", "spheroid"):
        cone = detection_cone(det, camera)
        alpha = float(cone.half_angles[0])
        if mode == "cone":
            range_m = fruit.equatorial_radius / math.sin(alpha)
        else:
            range_m, range_sd = spheroid_range(math.sin(alpha), math.sin(float(cone.half_angles[1])), fruit)
            rel_size = range_sd / range_m
        ray = cone.axis
        p = range_m * ray
        # d = r / sin α  ⇒  σ_d/d = cot α · σ_α, σ_α ≈ σ_axis / f
        rel_px = (1.0 / math.tan(alpha)) * sigma_axis / f
        bearing_px = project_ideal(camera, ray)
    else:
        raise ValueError(f"statistical mode must be one of {STATISTICAL_MODES}, got {mode!r}")
    range_sigma = range_m * math.sqrt(rel_size ** 2 + rel_px ** 2)
    across_sigma = range_m * sigma_c / f
    cov = ray_covariance(ray, range_sigma, across_sigma)
    return PointEstimate(p=p, cov=cov, bearing_px=bearing_px, bearing_sigma_px=sigma_c,
                         range_m=float(range_m), range_sigma_m=float(range_sigma))


# --------------------------------------------------------------------------- rectification
_RECT_CACHE: dict[int, tuple[StereoRig, Rectification]] = {}


def rectified_rig(rig: StereoRig) -> Rectification:
    """:func:`pipeline.rig.rectify` of ``rig``, cached per rig object (views share one rig)."""
    hit = _RECT_CACHE.get(id(rig))
    if hit is not None and hit[0] is rig:
        return hit[1]
    if rig.right is None:
        raise ValueError("stereo needs a rig with a right camera")
    rect = rectify(rig)
    _RECT_CACHE[id(rig)] = (rig, rect)
    return rect


def rays_to_rectified(rays: np.ndarray, R: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Rectified pixels (N,2) of camera-frame ray directions (N,3)."""
    d = np.asarray(rays, float).reshape(-1, 3) @ R.T
    uvw = d @ P[:, :3].T
    return uvw[:, :2] / uvw[:, 2:3]


# --------------------------------------------------------------------------- matching
@dataclass
class MatchGates:
    """Gates of the stereo matcher (a pair failing any gate cannot match).

    row_px : hard cap on |v_left − v_right|, rectified pixels.
    sigmas : gate on each normalised residual (row, disparity vs the size prior, size ratio).
    min_disparity_px / max_disparity_px : disparity window (max None: from min_range_m).
    size_ratio : hard cap on the ratio of the semi-major axes (after focal-length scaling).
    min_range_m : nearest plausible fruit; sets the max disparity when that is None.
    use_size_prior : gate and score the disparity against the one each left detection's
        statistical range (known fruit size) predicts; this is what keeps fruit on the same
        rows of a canopy apart.
    """

    row_px: float = 8.0
    sigmas: float = 3.5
    min_disparity_px: float = 0.5
    max_disparity_px: float | None = None
    size_ratio: float = 1.35
    min_range_m: float = 0.15
    use_size_prior: bool = True


def match_costs(left_rect: np.ndarray, right_rect: np.ndarray, left_major: np.ndarray,
                right_major: np.ndarray, rect: Rectification, gates: MatchGates = MatchGates(),
                left_sigma=None, right_sigma=None, row_base_px: float = 0.2,
                expected_disparity=None, expected_disparity_sigma=None) -> np.ndarray:
    """Cost matrix (N_left, N_right): the sum of squared normalised residuals; ``inf`` where a
    pair fails a gate.

    Residuals: row difference over its σ (centroid σ of both plus ``row_base_px``); the
    semi-major axes' log ratio over its σ; and, when ``expected_disparity`` (N_left,) is given,
    the disparity minus the expected one over ``expected_disparity_sigma``.  Without σ's
    (``left_sigma`` None) the row residual is in pixels, as in the thesis.
    """
    L = np.asarray(left_rect, float).reshape(-1, 2)
    R = np.asarray(right_rect, float).reshape(-1, 2)
    if len(L) == 0 or len(R) == 0:
        return np.full((len(L), len(R)), np.inf)
    lm = np.maximum(np.asarray(left_major, float), 1e-6)
    rm = np.maximum(np.asarray(right_major, float), 1e-6)
    max_d = gates.max_disparity_px
    if max_d is None:
        max_d = rect.fx * rect.baseline / gates.min_range_m
    # the two rectified principal points may differ (cx1 − cx2 offset of P2)
    offset = float(rect.P1[0, 2] - rect.P2[0, 2])
    disparity = L[:, None, 0] - R[None, :, 0] - offset
    row = np.abs(L[:, None, 1] - R[None, :, 1])
    log_ratio = np.abs(np.log(lm[:, None] / rm[None, :]))
    ok = (row <= gates.row_px) & (disparity >= gates.min_disparity_px) & (disparity <= max_d) \
        & (log_ratio <= math.log(gates.size_ratio))
    if left_sigma is None:
        return np.where(ok, row + 4.0 * log_ratio / math.log(gates.size_ratio), np.inf)
    sl = np.asarray(left_sigma, float)[:, None]
    sr = np.asarray(right_sigma, float)[None, :]
    r_row = row / np.sqrt(sl ** 2 + sr ** 2 + row_base_px ** 2)
    r_size = log_ratio / (np.sqrt((sl / lm[:, None]) ** 2 + (sr / rm[None, :]) ** 2) + 0.03)
    cost = r_row ** 2 + r_size ** 2
    ok &= (r_row <= gates.sigmas) & (r_size <= gates.sigmas)
    if expected_disparity is not None:
        ed = np.asarray(expected_disparity, float)[:, None]
        es = np.asarray(expected_disparity_sigma, float)[:, None]
        r_disp = (disparity - ed) / es
        cost = cost + r_disp ** 2
        ok &= np.abs(r_disp) <= gates.sigmas
    return np.where(ok, cost, np.inf)


def match_hungarian(cost: np.ndarray) -> list[tuple[int, int]]:
    """Globally optimal one-to-one matching of a gated cost matrix (``inf`` = forbidden):
    the most pairs, and among those the least total cost."""
    if cost.size == 0:
        return []
    finite = np.isfinite(cost)
    if not finite.any():
        return []
    # forbid with a cost larger than any feasible total, then drop forbidden pairs
    big = (np.nanmax(np.where(finite, cost, 0.0)) + 1.0) * (min(cost.shape) + 1)
    rows, cols = linear_sum_assignment(np.where(finite, cost, big))
    return [(int(i), int(j)) for i, j in zip(rows, cols) if finite[i, j]]


def match_greedy(cost: np.ndarray) -> list[tuple[int, int]]:
    """The thesis's matching: for each left detection in order, the free right detection at
    minimum (epipolar) distance."""
    taken: set[int] = set()
    out = []
    for i in range(cost.shape[0]):
        order = np.argsort(cost[i])
        for j in order:
            if not np.isfinite(cost[i, j]):
                break
            if int(j) not in taken:
                taken.add(int(j))
                out.append((i, int(j)))
                break
    return out


def expected_disparity(det: Detection, camera: Camera, rect: Rectification, fruit: FruitModel,
                       noise: NoiseModel) -> tuple[float, float]:
    """Disparity (rectified px) and its σ predicted by a left detection's statistical range."""
    est = statistical_estimate(det, camera, fruit, "cone", noise)
    z = float((rect.R1 @ est.p)[2])
    d = rect.fx * rect.baseline / z
    rel = est.range_sigma_m / est.range_m
    return d, d * rel + 0.5


def match_detections(left: list[Detection], right: list[Detection], rig: StereoRig,
                     method: str = "hungarian", gates: MatchGates = MatchGates(),
                     noise: NoiseModel | None = DEFAULT_NOISE, fruit: FruitModel = DEFAULT_FRUIT
                     ) -> list[tuple[int, int]]:
    """Match left and right detections; returns (i_left, j_right) pairs sorted by i.

    With ``noise`` None the cost is the thesis's (row distance in pixels plus a size term)
    and the size prior is not used.
    """
    if not left or not right:
        return []
    rect = rectified_rig(rig)
    Lr = ideal_to_rectified(rect, np.array([d.centroid for d in left]).reshape(-1, 2), "left")
    Rr = ideal_to_rectified(rect, np.array([d.centroid for d in right]).reshape(-1, 2), "right")
    # compare sizes in rectified pixels (focal lengths may differ between the cameras)
    kl = rect.fx / (0.5 * (rig.left.fx + rig.left.fy))
    kr = rect.fx / (0.5 * (rig.right.fx + rig.right.fy))
    lm = np.array([d.semi_axes[0] for d in left]) * kl
    rm = np.array([d.semi_axes[0] for d in right]) * kr
    if noise is None:
        cost = match_costs(Lr, Rr, lm, rm, rect, gates)
    else:
        ls = np.array([noise.centroid_sigma(d) for d in left]) * kl
        rs = np.array([noise.centroid_sigma(d) for d in right]) * kr
        ed = es = None
        if gates.use_size_prior:
            pred = []
            for d in left:
                try:
                    pred.append(expected_disparity(d, rig.left, rect, fruit, noise))
                except (ValueError, ZeroDivisionError, np.linalg.LinAlgError):
                    pred.append((np.nan, np.inf))
            ed, es = np.array(pred).T
            ed = np.where(np.isfinite(ed), ed, 0.0)
        cost = match_costs(Lr, Rr, lm, rm, rect, gates, ls, rs, noise.row_base_px, ed, es)
    if method == "hungarian":
        pairs = match_hungarian(cost)
    elif method == "greedy":
        pairs = match_greedy(cost)
    else:
        raise ValueError(f"matching method must be 'hungarian' or 'greedy', got {method!r}")
    return sorted(pairs)


# --------------------------------------------------------------------------- triangulation
def triangulate_midpoint(ray_left: np.ndarray, ray_right_in_left: np.ndarray,
                         right_centre_in_left: np.ndarray) -> np.ndarray:
    """Midpoint of the shortest segment between two rays (Bouguet's stereo_triangulation).

    Rays: left from the origin along ``ray_left``; right from ``right_centre_in_left`` along
    ``ray_right_in_left`` (both in the left frame).  Returns (3,) metres.
    """
    a, b, c = np.asarray(ray_left, float), np.asarray(ray_right_in_left, float), np.asarray(right_centre_in_left, float)
    # normal equations of min ‖s·a − (c + t·b)‖ over (s, t)
    aa, bb, ab = a @ a, b @ b, a @ b
    ac, bc = a @ c, b @ c
    den = aa * bb - ab * ab
    if abs(den) < 1e-15:  # parallel rays: no depth
        raise ValueError("parallel rays cannot be triangulated")
    s = (ac * bb - ab * bc) / den
    t = (ab * ac - aa * bc) / den
    return 0.5 * (s * a + (c + t * b))


def triangulate_opencv(uv_left_ideal, uv_right_ideal, rig: StereoRig) -> np.ndarray:
    """``cv2.triangulatePoints`` (linear DLT) on ideal pixels; returns (3,) in the left frame."""
    P1 = rig.left.K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = rig.right.K @ np.hstack([rig.R, np.asarray(rig.T, float).reshape(3, 1)])
    X = cv2.triangulatePoints(P1, P2, np.asarray(uv_left_ideal, float).reshape(2, 1),
                              np.asarray(uv_right_ideal, float).reshape(2, 1))
    return (X[:3] / X[3]).ravel()


def rectified_point(stereo_px, rect: Rectification) -> np.ndarray:
    """3D point (3,) in the rectified left frame from rectified (u_left, u_right, v) via Q."""
    uL, uR, v = (float(x) for x in stereo_px)
    X = rect.Q @ np.array([uL, v, uL - uR, 1.0])
    return X[:3] / X[3]


def stereo_pixel_covariance(stereo_sigma_px, rho: float | None = None) -> np.ndarray:
    """(3, 3) covariance of rectified ``(u_left, u_right, v)`` from their 1-σ and the
    correlation ``rho`` of the two columns' errors (None or 0: independent)."""
    s = np.asarray(stereo_sigma_px, float)
    S = np.diag(s ** 2)
    if rho:
        S[0, 1] = S[1, 0] = float(rho) * s[0] * s[1]
    return S


def rectified_covariance(stereo_px, stereo_sigma_px, rect: Rectification, rho: float | None = None) -> np.ndarray:
    """First-order covariance (3×3, rectified left frame) of the point from (u_left, u_right, v)
    with 1-σ ``stereo_sigma_px`` and column correlation ``rho`` (:func:`stereo_pixel_covariance`).

    ``X_h = Q [u, v, d, 1]ᵀ``, ``p = X_h[:3] / X_h[3]``, ``d = u_left − u_right``.
    """
    uL, uR, v = (float(x) for x in stereo_px)
    s = np.array([uL, v, uL - uR, 1.0])
    Xh = rect.Q @ s
    W = Xh[3]
    p = Xh[:3] / W
    Jh = rect.Q[:, :3]  # ∂X_h/∂(u, v, d)
    Jp = (Jh[:3] - np.outer(p, Jh[3])) / W
    A = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, -1.0, 0.0]])  # (u, v, d) from (uL, uR, v)
    J = Jp @ A
    return J @ stereo_pixel_covariance(stereo_sigma_px, rho) @ J.T


STEREO_CENTRES = ("cone", "centroid")
TRIANGULATIONS = ("midpoint", "opencv", "rectified")
STEREO_DISPARITIES = ("edges", "centres")


def stereo_estimate(det_left: Detection, det_right: Detection, rig: StereoRig,
                    triangulation: str = "midpoint", centre: str = "cone",
                    noise: NoiseModel = DEFAULT_NOISE, disparity: str = "edges",
                    fruit: FruitModel = DEFAULT_FRUIT) -> PointEstimate:
    """Fruit centre in the left frame from a matched pair of detections.

    Parameters
    ----------
    triangulation : 'midpoint' (Bouguet), 'opencv' (cv2.triangulatePoints) or 'rectified'
        (Q matrix on rectified (u_left, u_right, v)).
    centre : 'cone' (default: triangulate the silhouette-cone axes, which pass through a
        sphere's centre) or 'centroid' (the ellipse centres, as in the thesis).
    disparity : 'edges' (default): the disparity of the silhouette edges both images share
        (:mod:`pipeline.edge_disparity`; leaves hide different parts of a fruit in each image,
        so the two fitted centres disagree, while the shared edges do not), when they agree
        within ``noise.edge_max_spread_px``, else the centres'. With the edges the point lies
        on the left centre's rectified ray at their disparity, whatever ``triangulation``
        says. 'centres': always the disparity of the two centres (the thesis's way).
    fruit : the size prior (its radius corrects the edges' disparity for the silhouette's
        different width in the two cameras).
    """
    if disparity not in STEREO_DISPARITIES:
        raise ValueError(f"stereo disparity must be one of {STEREO_DISPARITIES}, got {disparity!r}")
    rect = rectified_rig(rig)
    if centre == "cone":
        ray_l = detection_cone(det_left, rig.left).axis
        ray_r = detection_cone(det_right, rig.right).axis
    elif centre == "centroid":
        ray_l = ray_through(rig.left, det_left.centroid)
        ray_r = ray_through(rig.right, det_right.centroid)
    else:
        raise ValueError(f"stereo centre must be one of {STEREO_CENTRES}, got {centre!r}")
    uvL = rays_to_rectified(ray_l, rect.R1, rect.P1)[0]
    uvR = rays_to_rectified(ray_r, rect.R2, rect.P2)[0]
    stereo_px = np.array([uvL[0], uvR[0], 0.5 * (uvL[1] + uvR[1])])
    p_mid = triangulate_midpoint(ray_l, rig.R.T @ ray_r, rig.right_centre_in_left)
    sl, sr = noise.centroid_sigma(det_left), noise.centroid_sigma(det_right)
    # row: the mean of two rows plus rectification error
    sv = math.sqrt(0.25 * (sl ** 2 + sr ** 2) + noise.row_base_px ** 2)
    # disparity: split the pair's size disagreement between the two columns
    s_pair = noise.pair_sigma(size_disagreement_px(det_left, det_right, rig, p_mid)) / math.sqrt(2.0)
    if disparity == "edges":
        # the left centre keeps the pair term: when the sizes disagree, either fit may be the wrong one
        edge = _edge_estimate(det_left, det_right, rect, p_mid, uvL, stereo_px[2], math.hypot(sl, s_pair), sv,
                              noise, fruit)
        if edge is not None:
            return edge
        # no usable edges: the centres' disparity carries the two fits' errors, the more so the
        # more of an outline is hidden (fallback_gain), split between the columns like the pair term
        s_pair = math.hypot(s_pair, noise.fallback_sigma(det_left, det_right) / math.sqrt(2.0))
    stereo_sigma = np.array([math.hypot(sl, s_pair), math.hypot(sr, s_pair), sv])
    if triangulation == "midpoint":
        p = p_mid
    elif triangulation == "opencv":
        p = triangulate_opencv(project_ideal(rig.left, ray_l), project_ideal(rig.right, ray_r), rig)
    elif triangulation == "rectified":
        p = rect.R1.T @ rectified_point(stereo_px, rect)
    else:
        raise ValueError(f"triangulation must be one of {TRIANGULATIONS}, got {triangulation!r}")
    cov_rect = rectified_covariance(stereo_px, stereo_sigma, rect)
    cov = rect.R1.T @ cov_rect @ rect.R1
    return PointEstimate(p=p, cov=cov, bearing_px=project_ideal(rig.left, p), bearing_sigma_px=float(stereo_sigma[0]),
                         stereo_px=stereo_px, stereo_sigma_px=stereo_sigma)


def _edge_estimate(det_left, det_right, rect: Rectification, p_guess, uv_left_rect, row, sigma_left, sigma_row,
                   noise: NoiseModel, fruit: FruitModel) -> PointEstimate | None:
    """The stereo estimate at the silhouette edges' disparity, or None when the two outlines
    share too little edge or their edges disagree (spread above ``noise.edge_max_spread_px``).

    The left centre's column and the row fix the ray; the right column is that column minus
    the edge disparity. Errors: the left column's is the left centre's (σ_u), the disparity's
    its own (σ_d, from the edges' spread), independent; so the right column's σ is
    √(σ_u² + σ_d²) and the two columns' correlation σ_u / √(σ_u² + σ_d²)."""
    from .edge_disparity import edge_disparity, shared_edges

    edges = shared_edges(det_left, det_right, rect)
    if edges is None:
        return None
    offset = float(rect.P1[0, 2] - rect.P2[0, 2])
    near = rect.R1 @ np.asarray(p_guess, float)
    guess_disparity = rect.fx * rect.baseline / near[2] if near[2] > 0 else np.inf
    # the sphere correction wants the centre roughly (≈ 0.05 px per px of disparity off): a second
    # pass from the first pass's point when that moved the disparity by more than a pixel
    for _ in range(2):
        edge = edge_disparity(edges, rect, near, fruit.equatorial_radius)
        if edge is None or not edge.spread_px <= noise.edge_max_spread_px or edge.disparity_px <= 0.0:
            return None
        stereo_px = np.array([uv_left_rect[0], uv_left_rect[0] - offset - edge.disparity_px, row])
        near = rectified_point(stereo_px, rect)
        if abs(edge.disparity_px - guess_disparity) <= 1.0:
            break
        guess_disparity = edge.disparity_px
    sigma_d = math.hypot(noise.edge_base_px, noise.edge_spread_gain * edge.spread_px)
    return _edge_point(stereo_px, sigma_left, sigma_row, sigma_d, rect)


def _edge_point(stereo_px, sigma_left: float, sigma_row: float, sigma_d: float, rect: Rectification) -> PointEstimate:
    """The estimate at rectified ``stereo_px`` (u_left, u_right, v) whose disparity came from
    silhouette edges: the left column's error σ_u (``sigma_left``) and the disparity's σ_d are
    independent, so the right column's σ is √(σ_u² + σ_d²) and the two columns' correlation
    σ_u / √(σ_u² + σ_d²)."""
    sigma_right = math.hypot(sigma_left, sigma_d)
    stereo_sigma = np.array([sigma_left, sigma_right, sigma_row])
    rho = sigma_left / sigma_right
    p = rect.R1.T @ rectified_point(stereo_px, rect)
    cov = rect.R1.T @ rectified_covariance(stereo_px, stereo_sigma, rect, rho) @ rect.R1
    return PointEstimate(p=p, cov=cov, bearing_px=project_ideal(rect.rig.left, p), bearing_sigma_px=float(sigma_left),
                         stereo_px=stereo_px, stereo_sigma_px=stereo_sigma, stereo_rho=rho)


@dataclass(frozen=True)
class MaskEdgeConfig:
    """When a left detection with no right match may take its disparity from the right image's
    fruit mask (:func:`mask_edge_estimate`).

    window : the disparities searched, as multiples of the detection's statistical disparity
        (a partly hidden fruit's known-size range is long, so its disparity short: on simulated
        canopy views the true one was 1.0–1.4 times it).
    min_share : least share of the outline points that pair with a limb of the right mask.
    max_runner_up : the best count more than 3 px from the winner, at most this share of it (0.5
        let in wrong pairs with a neighbour's limbs on 13 simulated canopy sessions: 4 more false
        map fruit; 0.3 none; docs/fusion.md).
    size_gain : a σ term from the size disagreement Δ (pixels): the left fit's semi-major axis
        minus the one the fruit's equatorial radius would have at the estimate's range.  These
        left detections are those the matcher left alone, often because their fit is off, and a
        fit Δ too large or too small has its centre off by about Δ: σ_u gets ``size_gain`` · Δ.
    disparity_floor_px : the least disparity σ (the mask's limbs are whole pixels).
        Without these two, 66–68 % of these estimates' errors were within 3σ on 27 simulated
        canopy sessions; with 1.0 and 0.5 px, 89 % on the 19 they were chosen on and 86 % on the
        other 8, the rest mostly pairs with another fruit's limbs (docs/fusion.md).
    """

    window: tuple[float, float] = (0.85, 1.6)
    min_share: float = 0.3
    max_runner_up: float = 0.3
    size_gain: float = 1.0
    disparity_floor_px: float = 0.5


def mask_edge_estimate(det_left: Detection, limbs, rig: StereoRig, statistical_range_m: float,
                       noise: NoiseModel = DEFAULT_NOISE, fruit: FruitModel = DEFAULT_FRUIT,
                       config: MaskEdgeConfig = MaskEdgeConfig()) -> PointEstimate | None:
    """A stereo estimate of a left detection that no right detection matched, from the right
    image's fruit mask: its silhouette points are paired with the mask's limbs on the same rows
    (:func:`pipeline.edge_disparity.mask_edge_pairs`), searched about the disparity its
    ``statistical_range_m`` gives, and the median of those pairs, corrected for a sphere's
    silhouettes, is the disparity (as :func:`_edge_estimate` does for a matched pair).

    A leaf may hide a fruit from the right camera while the left one sees it half: the right
    detector then finds no fruit there, but the part both cameras see is still fruit-coloured
    on the right mask.  None when too few points pair, another disparity pairs nearly as many,
    or the pairs disagree (``noise.edge_max_spread_px``)."""
    from .edge_disparity import edge_disparity, mask_edge_pairs

    rect = rectified_rig(rig)
    d_stat = rect.fx * rect.baseline / statistical_range_m if statistical_range_m > 0 else 0.0
    found = mask_edge_pairs(det_left, limbs, rect, (config.window[0] * d_stat, config.window[1] * d_stat),
                            fruit.equatorial_radius)
    if found is None:
        return None
    edges, share, runner_up = found
    if share < config.min_share or runner_up > config.max_runner_up:
        return None
    ray_l = detection_cone(det_left, rig.left).axis
    uvL = rays_to_rectified(ray_l, rect.R1, rect.P1)[0]
    offset = float(rect.P1[0, 2] - rect.P2[0, 2])
    disparity = float(np.median(edges.differences))
    edge = None
    for _ in range(2):  # the sphere correction from the point of the uncorrected, then the corrected disparity
        near = rectified_point(np.array([uvL[0], uvL[0] - offset - disparity, uvL[1]]), rect)
        edge = edge_disparity(edges, rect, near, fruit.equatorial_radius)
        if edge is None or not edge.spread_px <= noise.edge_max_spread_px or edge.disparity_px <= 0.0:
            return None
        disparity = edge.disparity_px
    stereo_px = np.array([uvL[0], uvL[0] - offset - edge.disparity_px, uvL[1]])
    p = rect.R1.T @ rectified_point(stereo_px, rect)
    # the left fit against the size the fruit would have at this range (MaskEdgeConfig)
    major = float(det_left.semi_axes[0])
    delta = abs(major - 0.5 * (rig.left.K[0, 0] + rig.left.K[1, 1]) * fruit.equatorial_radius / float(np.linalg.norm(p)))
    sl = math.hypot(noise.centroid_sigma(det_left), config.size_gain * delta)
    sv = math.hypot(noise.centroid_sigma(det_left), noise.row_base_px)
    sigma_d = max(math.hypot(noise.edge_base_px, noise.edge_spread_gain * edge.spread_px), config.disparity_floor_px)
    return _edge_point(stereo_px, sl, sv, sigma_d, rect)


def size_disagreement_px(det_left: Detection, det_right: Detection, rig: StereoRig, p_left: np.ndarray) -> float:
    """How far apart, in pixels, the two silhouettes' sizes are once the different distances of
    the two cameras to the fruit at ``p_left`` (left frame, m) are allowed for.

    Sizes are the mean silhouette half-angles; the right one is predicted from the left by
    sin α_r = sin α_l · range_l / range_r.  Returns f̄ · |α_r − α_r,predicted|.
    """
    a_l = float(np.mean(detection_cone(det_left, rig.left).half_angles))
    a_r = float(np.mean(detection_cone(det_right, rig.right).half_angles))
    p = np.asarray(p_left, float)
    range_l = float(np.linalg.norm(p))
    range_r = float(np.linalg.norm(p - rig.right_centre_in_left))
    if not (math.isfinite(range_l) and math.isfinite(range_r)) or range_r <= 0.0:
        return 0.0
    a_pred = math.asin(min(1.0, math.sin(a_l) * range_l / range_r))
    f = 0.5 * (rig.right.fx + rig.right.fy)
    return f * abs(a_r - a_pred)


# --------------------------------------------------------------------------- block (thesis exp1)
def order_corners(corners: np.ndarray) -> np.ndarray:
    """Order (4,2) quadrilateral corners top-left, top-right, bottom-right, bottom-left."""
    c = np.asarray(corners, float).reshape(4, 2)
    centre = c.mean(axis=0)
    ang = np.arctan2(c[:, 1] - centre[1], c[:, 0] - centre[0])
    c = c[np.argsort(ang)]  # clockwise in image (y down) from the left
    start = np.argmin(c.sum(axis=1))  # top-left has the smallest u + v
    return np.roll(c, -start, axis=0)


def block_statistical(corners_ideal: np.ndarray, camera: Camera, perimeter_m: float) -> np.ndarray:
    """The thesis's statistical range for a block of known perimeter: Z = f̄·P_o/P_i along the
    ray through the quadrilateral's centroid.  Returns (3,) in the camera frame."""
    c = order_corners(corners_ideal)
    P_i = float(np.sum(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
    f = 0.5 * (camera.fx + camera.fy)
    Z = f * perimeter_m / P_i
    return Z * ray_through(camera, c.mean(axis=0))


def triangulate_pixels(uv_left_ideal: np.ndarray, uv_right_ideal: np.ndarray, rig: StereoRig,
                       method: str = "midpoint") -> np.ndarray:
    """Triangulate (N,2) matched ideal pixels; returns (N,3) in the left frame."""
    out = []
    R, centre_r = rig.R, rig.right_centre_in_left
    for ul, ur in zip(np.asarray(uv_left_ideal, float).reshape(-1, 2), np.asarray(uv_right_ideal, float).reshape(-1, 2)):
        if method == "midpoint":
            out.append(triangulate_midpoint(ray_through(rig.left, ul), R.T @ ray_through(rig.right, ur), centre_r))
        else:
            out.append(triangulate_opencv(ul, ur, rig))
    return np.array(out).reshape(-1, 3)
