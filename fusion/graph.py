"""The GTSAM factor graph: a Pose3 ``X(i)`` per view (left camera) and a Point3 ``L(j)`` per fruit.

Factors
-------
* ``PriorFactorPose3`` on every ``X(i)`` from the reported pose and ``pose_sigma``.  A view
  without ``pose_sigma`` is "exact": it gets a very tight prior (:data:`EXACT_POSE_SIGMA`)
  rather than a ``NonlinearEqualityPose3``, because ISAM2's Cholesky path and its marginals
  need a finite information matrix, and a hard constraint would also forbid the landmark
  SLAM from ever moving that pose (which is what "exact" means anyway, to 1 µm).
* Stereo observations: ``GenericStereoFactor3D`` on the rectified rig (``Cal3_S2Stereo``) with
  ``body_P_sensor = left_T_rect``, so the pose variable stays the *left* optical frame.
* Statistical observations: ``GenericProjectionFactorCal3_S2`` (bearing, ideal left pixels) plus
  ``RangeFactor3D`` (Pose3–Point3 distance from the left optical centre) whose σ comes from the
  fruit-size spread, as the observation reports it.
* A weak ``PriorFactorPoint3`` on every new landmark at its initial estimate (σ
  :data:`LANDMARK_PRIOR_SIGMA` = 1 m: "the fruit is within a metre of where it was first
  seen", honest because it is wide).  It keeps the system determinate when a landmark's
  measurements give it too little information — a single bearing with a range σ of 0.4 m, or a
  projection/stereo factor whose point went behind the camera during an update (GTSAM then
  returns zero Jacobians: "Indeterminate linear system"); against real measurements
  (information ≥ 10⁴ m⁻²) it is negligible.
* Landmark links ``BetweenFactorPoint3``: loose between epochs of a moved fruit, tight between
  two landmarks merged as duplicates.

Every measurement factor has a robust (Huber) noise model, so one bad detection cannot drag
a fruit or a pose.
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from pipeline.estimate import stereo_pixel_covariance
from pipeline.rig import StereoRig, rectify

EXACT_POSE_SIGMA = (1e-6, 1e-6)  # (metres, radians) for views reported without pose_sigma
LANDMARK_PRIOR_SIGMA = 1.0  # metres: weak prior of a new landmark at its initial estimate


class GraphError(RuntimeError):
    """GTSAM refused an update (e.g. an indeterminate linear system); the graph is unusable."""


@dataclass
class RigModel:
    """Calibrations the factors need, derived once from a :class:`StereoRig`.

    Attributes
    ----------
    K_left : ideal (undistorted) pinhole of the left camera.
    K_stereo : rectified stereo calibration, or None for a monocular rig.
    left_T_rect : (4, 4) rectified-left frame in the left optical frame.
    width, height : image size, pixels.
    """

    K_left: gtsam.Cal3_S2
    K_stereo: gtsam.Cal3_S2Stereo | None
    left_T_rect: np.ndarray
    width: int
    height: int

    @property
    def body_P_sensor(self) -> gtsam.Pose3:
        return gtsam.Pose3(self.left_T_rect)


def rig_model(rig: StereoRig) -> RigModel:
    """Build the :class:`RigModel` of ``rig`` (rectifying it when it has a right camera)."""
    K = rig.left.K
    K_left = gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2])
    if rig.right is None:
        return RigModel(K_left, None, np.eye(4), rig.left.width, rig.left.height)
    rect = rectify(rig)  # the same rectification perception measures stereo_px in
    return RigModel(K_left, gtsam.Cal3_S2Stereo(rect.fx, rect.fy, 0.0, rect.cx_left, rect.cy, rect.baseline),
                    rect.left_T_rect, rig.left.width, rig.left.height)


@dataclass
class ObsRecord:
    """What a factor needs from one observation (and what the store keeps of it).

    Attributes
    ----------
    view_index : integer index ``i`` of the view (pose ``X(i)``).
    landmark : integer index ``j`` of the landmark (point ``L(j)``).
    method : 'stereo' or 'statistical'.
    stereo_px, stereo_sigma_px : (3,) rectified ``(u_left, u_right, v)`` and 1-σ, pixels.
    stereo_rho : correlation of the u_left and u_right errors (None: independent).
    bearing_px : (2,) ideal left pixels; bearing_sigma_px its 1-σ.
    range_m, range_sigma_m : distance left optical centre → fruit centre and 1-σ, metres.
    """

    view_index: int
    landmark: int
    method: str
    bearing_px: np.ndarray
    bearing_sigma_px: float
    stereo_px: np.ndarray | None = None
    stereo_sigma_px: np.ndarray | None = None
    range_m: float | None = None
    range_sigma_m: float | None = None
    stereo_rho: float | None = None


def _stereo_noise(rec: ObsRecord) -> gtsam.noiseModel.Base:
    """The stereo measurement's noise: independent columns, or (an edge-disparity estimate,
    ``stereo_rho`` set) a full covariance whose two columns share the left column's error."""
    if not rec.stereo_rho:
        return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(rec.stereo_sigma_px, float))
    return gtsam.noiseModel.Gaussian.Covariance(stereo_pixel_covariance(rec.stereo_sigma_px, rec.stereo_rho))


def _robust(base: gtsam.noiseModel.Base, huber_k: float) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k), base)


def pose_prior_factor(i: int, world_T_left: np.ndarray, sigma_t: float | None, sigma_r: float | None):
    """Prior on ``X(i)``; ``sigma_*`` None means an exact pose (tight prior)."""
    if sigma_t is None or sigma_r is None:
        sigma_t, sigma_r = EXACT_POSE_SIGMA
    # Pose3 tangent order is (rotation, translation); keep σ strictly positive.
    pose_noise = gtsam.noiseModel.Diagonal.Sigmas(
        np.array([max(sigma_r, EXACT_POSE_SIGMA[1])] * 3 + [max(sigma_t, EXACT_POSE_SIGMA[0])] * 3))
    return gtsam.PriorFactorPose3(X(i), gtsam.Pose3(world_T_left), pose_noise)


def observation_factors(rec: ObsRecord, model: RigModel, huber_k: float = 1.345) -> list:
    """Measurement factors of one observation (see module docstring)."""
    if rec.method == "stereo" and rec.stereo_px is not None and model.K_stereo is not None:
        stereo_noise = _robust(_stereo_noise(rec), huber_k)
        u_l, u_r, v = (float(x) for x in rec.stereo_px)
        return [gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(u_l, u_r, v), stereo_noise, X(rec.view_index),
                                            L(rec.landmark), model.K_stereo, False, False, model.body_P_sensor)]
    bearing_noise = _robust(gtsam.noiseModel.Isotropic.Sigma(2, float(rec.bearing_sigma_px)), huber_k)
    factors = [gtsam.GenericProjectionFactorCal3_S2(np.asarray(rec.bearing_px, float), bearing_noise,
                                                    X(rec.view_index), L(rec.landmark), model.K_left, False, False)]
    if rec.range_m is not None and rec.range_sigma_m is not None:
        range_noise = _robust(gtsam.noiseModel.Isotropic.Sigma(1, float(rec.range_sigma_m)), huber_k)
        factors.append(gtsam.RangeFactor3D(X(rec.view_index), L(rec.landmark), float(rec.range_m), range_noise))
    return factors


def landmark_prior_factor(j: int, p_world: np.ndarray, sigma_m: float = LANDMARK_PRIOR_SIGMA):
    """Weak isotropic prior (σ metres) on a new landmark ``L(j)`` at its initial estimate."""
    return gtsam.PriorFactorPoint3(L(j), np.asarray(p_world, float), gtsam.noiseModel.Isotropic.Sigma(3, sigma_m))


def landmark_link_factor(a: int, b: int, sigma_m: float):
    """``L(b) − L(a) = 0`` with isotropic σ (metres): epoch link (loose) or merge (tight)."""
    return gtsam.BetweenFactorPoint3(L(a), L(b), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, sigma_m))


@dataclass
class GraphConfig:
    """ISAM2 settings.

    relinearize_threshold : tangent-space delta (m, rad) above which a variable is relinearized.
    wildfire_threshold : back-substitution stops where the delta changes less than this.
    extra_iterations : after each view, up to this many further ISAM2 updates without new
        factors, stopped as soon as one relinearizes nothing.  ISAM2 does one Gauss–Newton step
        per update; the stereo factor is nonlinear in depth, and a single step left fused fruit
        1–2 mm from the batch optimum on exp3/exp4 (2 extra: ≤ 0.8 mm).  Thresholds of 1e-4
        (relinearize) / 1e-6 (wildfire) reach the batch optimum to 0.1 mm but cost 4–8× the
        update time at 1000 fruits (see docs/fusion.md); use ``optimize_batch`` offline.
    factorization : 'CHOLESKY' (fast) or 'QR' (slower, more robust numerically).
    """

    relinearize_threshold: float = 1e-3
    relinearize_skip: int = 1
    wildfire_threshold: float = 1e-3
    huber_k: float = 1.345
    extra_iterations: int = 2
    factorization: str = "CHOLESKY"


class FruitGraph:
    """ISAM2 over poses and fruits, plus a copy of every factor for batch Levenberg–Marquardt."""

    def __init__(self, config: GraphConfig | None = None):
        self.config = config or GraphConfig()
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        params.setFactorization(self.config.factorization)
        gauss_newton = gtsam.ISAM2GaussNewtonParams()
        gauss_newton.setWildfireThreshold(self.config.wildfire_threshold)
        params.setOptimizationParams(gauss_newton)
        self.isam = gtsam.ISAM2(params)
        self.all_factors = gtsam.NonlinearFactorGraph()
        self.initial = gtsam.Values()
        self.estimate = gtsam.Values()
        self._batch_marginals: gtsam.Marginals | None = None

    def update(self, factors: list, new_poses: dict[int, np.ndarray], new_points: dict[int, np.ndarray]) -> None:
        """One ISAM2 update with new factors and initial values of new variables."""
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for f in factors:
            graph.add(f)
            self.all_factors.add(f)
        for i, T in new_poses.items():
            values.insert(X(i), gtsam.Pose3(T))
            self.initial.insert(X(i), gtsam.Pose3(T))
        for j, p in new_points.items():
            values.insert(L(j), np.asarray(p, float))
            self.initial.insert(L(j), np.asarray(p, float))
        try:
            self.isam.update(graph, values)
            for _ in range(self.config.extra_iterations):
                if self.isam.update().getVariablesRelinearized() == 0:
                    break
        except RuntimeError as exc:  # GTSAM's IndeterminateLinearSystem, CheiralityException, …
            raise GraphError(" ".join(str(exc).split()[:14])) from exc
        self.estimate = self.isam.calculateEstimate()
        self._batch_marginals = None

    def has_point(self, j: int) -> bool:
        return self.estimate.exists(L(j))

    def point(self, j: int) -> np.ndarray:
        return np.asarray(self.estimate.atPoint3(L(j)), float)

    def pose(self, i: int) -> np.ndarray:
        return self.estimate.atPose3(X(i)).matrix()

    def point_covariance(self, j: int) -> np.ndarray:
        """(3, 3) marginal covariance of ``L(j)``, m² (world frame)."""
        if self._batch_marginals is not None:
            return np.asarray(self._batch_marginals.marginalCovariance(L(j)))
        return np.asarray(self.isam.marginalCovariance(L(j)))

    def point_covariances(self, js: list[int]) -> dict[int, np.ndarray]:
        """Marginal covariances of several landmarks at once (one joint marginal: much cheaper
        than one ``marginalCovariance`` call each on an ISAM2 Bayes tree)."""
        js = sorted(set(int(j) for j in js))
        if not js:
            return {}
        if self._batch_marginals is not None or len(js) == 1:
            return {j: self.point_covariance(j) for j in js}
        joint = self.isam.jointMarginalCovariance(gtsam.KeyVector([L(j) for j in js]))
        return {j: np.asarray(joint.at(L(j), L(j))) for j in js}

    def batch_optimize(self, max_iterations: int = 100) -> None:
        """Levenberg–Marquardt over every factor, from the current estimate; marginals by ``Marginals``."""
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        start = self.estimate if self.estimate.size() else self.initial
        self.estimate = gtsam.LevenbergMarquardtOptimizer(self.all_factors, start, params).optimize()
        self._batch_marginals = gtsam.Marginals(self.all_factors, self.estimate)
