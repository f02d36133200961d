"""Plain data passed between perception stages and on to fusion.

Pixel coordinate systems (always say which one a number is in):

* **raw**: pixels of the image as recorded (with lens distortion);
* **ideal**: undistorted pixels of the same camera matrix K (pinhole, no distortion);
* **rectified**: pixels of the rectified stereo pair (``P1``/``P2`` of ``cv2.stereoRectify``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Detection:
    """One fruit found in one image.

    Geometry is in **ideal** pixels of that camera (boundary points undistorted before the
    ellipse fit), except ``raw_centroid``, which is for drawing on the recorded image.

    Attributes
    ----------
    centroid : (2,) ellipse centre, ideal pixels.
    semi_axes : (2,) semi-major ≥ semi-minor axis, pixels.
    angle : orientation of the major axis from the image x axis, radians.
    perimeter : Ramanujan perimeter of the fitted ellipse, pixels.
    area : pixel area of the blob (visible part), pixels².
    quality : in [0, 1]; 1 is a fully visible, well-fitted fruit.
    visible_fraction : share of the ellipse boundary supported by blob boundary that is not
        an occluder edge, in [0, 1].
    fit_residual : RMS algebraic-geometric distance of boundary points to the ellipse, pixels.
    raw_centroid : (2,) ellipse centre in raw pixels.
    boundary : (M, 2) boundary points used by the fit, ideal pixels (may be empty).
    camera : 'left' or 'right'.
    """

    centroid: np.ndarray
    semi_axes: np.ndarray
    angle: float
    perimeter: float
    area: float
    quality: float
    visible_fraction: float
    fit_residual: float
    raw_centroid: np.ndarray
    boundary: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    camera: str = "left"


@dataclass
class Observation:
    """One fruit estimate from one view, as fusion consumes it.

    Attributes
    ----------
    view_id : the view.
    det_id : index of the left detection within the view.
    method : 'stereo', 'statistical' or 'dense' (opt-in, :mod:`pipeline.dense`).
    left : the left-image detection.
    right : the matched right-image detection (stereo only; None for a stereo estimate from the
        right image's fruit mask, :attr:`from_right_mask`).
    p_left : (3,) fruit centre in the left-camera frame, metres.
    cov_left : (3, 3) covariance of ``p_left``, m².
    p_world : (3,) the same in the world frame via the view's reported pose.
    cov_world : (3, 3) covariance of ``p_world`` (pose uncertainty not included), m².
    stereo_px : (3,) ``(u_left, u_right, v)`` rectified pixels of the fruit centre (stereo
        only), for a GenericStereoFactor3D on the rectified rig.
    stereo_sigma_px : (3,) 1-σ of ``stereo_px``, pixels.
    stereo_rho : correlation of the u_left and u_right errors (None: independent; set for
        edge-disparity estimates, :mod:`pipeline.edge_disparity`).
    bearing_px : (2,) ideal left pixels of the fruit centre (both methods).
    bearing_sigma_px : 1-σ of ``bearing_px``, pixels.
    range_m : distance from the left optical centre to the fruit centre, metres
        (statistical only).
    range_sigma_m : its 1-σ, metres.
    quality : the detection's quality in [0, 1].
    """

    view_id: str
    det_id: int
    method: str
    left: Detection
    p_left: np.ndarray
    cov_left: np.ndarray
    p_world: np.ndarray
    cov_world: np.ndarray
    bearing_px: np.ndarray
    bearing_sigma_px: float
    quality: float
    right: Detection | None = None
    stereo_px: np.ndarray | None = None
    stereo_sigma_px: np.ndarray | None = None
    stereo_rho: float | None = None
    range_m: float | None = None
    range_sigma_m: float | None = None

    @property
    def both_cameras(self) -> bool:
        """Measured with both cameras of a matched or paired fruit: a stereo estimate, or a dense
        one standing in for a matched pair (``DenseConfig.fallback_to_dense``), which keeps its
        right detection.  Fusion takes such an observation's range as measured."""
        return self.method == "stereo" or self.right is not None

    @property
    def from_right_mask(self) -> bool:
        """A stereo estimate of a left detection no right detection matched, its disparity from
        the right image's fruit mask (``PerceptionConfig.mask_edges``)."""
        return self.method == "stereo" and self.right is None
