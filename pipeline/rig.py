"""The stereo rig: two pinhole cameras with lens distortion and their relative pose.

``calibration.yaml`` is an OpenCV FileStorage file (see ``docs/session-format.md``) with
``image_width``, ``image_height``, ``K1``, ``D1``, ``K2``, ``D2``, ``R``, ``T`` where
``X_right = R · X_left + T`` (metres).  All of the file handling lives here.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import CitrusmapError
from .frames import invert_transform, make_transform

VALID_DISTORTION_LENGTHS = (4, 5, 8, 12, 14)
# |K[1,0]|, |K[2,0]|, |K[2,1]|, |K[2,2] - 1| (and |K[0,1]| / fx) above this are not a zero-skew
# pinhole camera matrix; below it they are round-off of a file written with few digits
CAMERA_MATRIX_TOL = 1e-6
# max |R·Rᵀ - I| of a rotation read from a file (OpenCV writes 17 digits; hand-typed files fewer)
ROTATION_TOL = 1e-5
# baseline limits, metres: no stereo rig is shorter than 1 mm, and a rig that looks at fruit from
# a harvester is not 5 m wide: a T outside [1 mm, 5 m] is a placeholder or in other units
MIN_BASELINE_M = 1e-3
MAX_BASELINE_M = 5.0
# the keys every calibration has; a file with none of them at top level is not a calibration
_REQUIRED_KEYS = ("image_width", "image_height", "K1")


class CalibrationError(CitrusmapError):
    """A calibration file is missing, unreadable or inconsistent; the message names file and key."""


@dataclass
class Camera:
    """One pinhole camera with OpenCV distortion.

    Attributes
    ----------
    K : (3, 3) camera matrix, pixels.
    D : (N,) distortion coefficients, OpenCV order (k1 k2 p1 p2 k3 …).
    width, height : image size in pixels.
    """

    K: np.ndarray
    D: np.ndarray
    width: int
    height: int

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def project(self, points_cam: np.ndarray, distort: bool = True) -> np.ndarray:
        """Project (N,3) camera-frame points (metres, z > 0) to (N,2) pixels.

        With ``distort=False`` the result is in ideal (undistorted) pixel coordinates of K.
        """
        p = np.asarray(points_cam, float).reshape(-1, 3)
        D = self.D if distort else np.zeros(5)
        uv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), self.K, D)
        return uv.reshape(-1, 2)

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Map (N,2) raw pixels to ideal (undistorted) pixels of the same K."""
        uv = np.asarray(uv, float).reshape(-1, 1, 2)
        return cv2.undistortPoints(uv, self.K, self.D, P=self.K).reshape(-1, 2)

    def rays(self, uv_ideal: np.ndarray) -> np.ndarray:
        """Unit viewing rays (N,3) in the camera frame through ideal pixels (N,2)."""
        uv = np.asarray(uv_ideal, float).reshape(-1, 2)
        xy = (uv - [self.cx, self.cy]) / [self.fx, self.fy]
        r = np.column_stack([xy, np.ones(len(xy))])
        return r / np.linalg.norm(r, axis=1, keepdims=True)

    def back_project(self, uv_ideal: np.ndarray, depth: np.ndarray | float) -> np.ndarray:
        """Camera-frame points (N,3) at depth ``z`` (metres, along the optical axis) through ideal pixels (N,2)."""
        uv = np.asarray(uv_ideal, float).reshape(-1, 2)
        z = np.broadcast_to(np.asarray(depth, float).reshape(-1), (len(uv),))
        xy = (uv - [self.cx, self.cy]) / [self.fx, self.fy]
        return np.column_stack([xy * z[:, None], z])

    def undistort_image(self, image: np.ndarray) -> np.ndarray:
        """The image resampled into ideal pixels of the same K (see :func:`undistort_image`)."""
        return undistort_image(self, image)


@dataclass
class StereoRig:
    """Left and right cameras and ``X_right = R · X_left + T``.

    ``right`` may be None for a monocular rig (a calibration with only K1/D1).
    """

    left: Camera
    right: Camera | None
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    T: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def right_T_left(self) -> np.ndarray:
        return make_transform(self.R, self.T)

    @property
    def left_T_right(self) -> np.ndarray:
        return invert_transform(self.right_T_left)

    @property
    def baseline(self) -> float:
        """Distance between the optical centres, metres."""
        return float(np.linalg.norm(self.T))

    @property
    def right_centre_in_left(self) -> np.ndarray:
        """(3,) the right camera's optical centre in the left-camera frame, metres."""
        return -self.R.T @ np.asarray(self.T, float)

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return (self.left.width, self.left.height)

    @property
    def is_stereo(self) -> bool:
        return self.right is not None

    def camera(self, which: str) -> Camera:
        """``'left'`` or ``'right'``; raises CalibrationError for the right camera of a mono rig."""
        if which == "left":
            return self.left
        if which == "right":
            if self.right is None:
                raise CalibrationError("the rig is monocular: it has no right camera")
            return self.right
        raise ValueError(f"camera must be 'left' or 'right', got {which!r}")

    def to_right(self, points_left: np.ndarray) -> np.ndarray:
        """Map (N,3) left-camera points into the right-camera frame: ``R · X + T``."""
        p = np.asarray(points_left, float).reshape(-1, 3)
        return p @ np.asarray(self.R).T + np.asarray(self.T).reshape(3)

    def project(self, points_left: np.ndarray, camera: str = "left", distort: bool = True) -> np.ndarray:
        """Project (N,3) left-camera points (metres) into ``camera``'s raw (or, with
        ``distort=False``, ideal) pixels, (N,2)."""
        p = np.asarray(points_left, float).reshape(-1, 3)
        if camera == "right":
            p = self.to_right(p)
        return self.camera(camera).project(p, distort=distort)


def _read_matrix(fs: cv2.FileStorage, key: str, path: Path, shape=None, optional=False):
    node = fs.getNode(key)
    if node.empty():
        if optional:
            return None
        raise CalibrationError(f"{path}: key '{key}' is missing")
    try:  # a node that is not a !!opencv-matrix map (a cut-off file, a plain value) fails here
        m = node.mat() if node.isMap() else None
    except cv2.error:
        m = None
    if m is None:
        raise CalibrationError(f"{path}: key '{key}' is not a matrix")
    m = np.asarray(m, dtype=float)
    if shape is not None and m.size != int(np.prod(shape)):
        raise CalibrationError(f"{path}: key '{key}' has shape {m.shape}, expected {shape}")
    if not np.all(np.isfinite(m)):
        raise CalibrationError(f"{path}: key '{key}' contains NaN or infinity")
    return m.reshape(shape) if shape is not None else m


def _read_distortion(fs, key, path, optional=False):
    D = _read_matrix(fs, key, path, optional=optional)
    if D is None:
        return None
    D = D.ravel()
    if D.size not in VALID_DISTORTION_LENGTHS:
        raise CalibrationError(
            f"{path}: key '{key}' has {D.size} coefficients, expected one of {VALID_DISTORTION_LENGTHS}")
    return D


def _check_camera_matrix(K: np.ndarray, key: str, path: Path, width: int, height: int) -> None:
    """Raise CalibrationError unless ``K`` is a zero-skew pinhole camera matrix of a
    ``width`` × ``height`` image.

    That is ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` with fx, fy > 0 and the principal point
    (cx, cy) inside the image, [0, width] × [0, height] pixels: a negative or zero focal length
    mirrors or collapses the image and every range computed from it, and a principal point off
    the image is a K of another image size (or a placeholder), without any error further down.
    Skew must be zero (as ``cv2.calibrateCamera`` writes it): :meth:`Camera.rays`,
    :meth:`Camera.back_project` and the map's visibility prediction
    (``fusion.associate.predicted_visible``) use only fx, fy, cx, cy, while
    OpenCV's projection and undistortion use all of K, so a skewed K would be applied
    inconsistently.
    """
    def bad(what):
        return CalibrationError(f"{path}: key '{key}' is not a camera matrix: {what}")

    for (i, j), name in (((0, 0), "fx"), ((1, 1), "fy")):
        if not K[i, j] > 0:
            raise bad(f"{name} = {key}[{i},{j}] = {K[i, j]:g}, must be > 0 (pixels)")
    for i, j in ((1, 0), (2, 0), (2, 1)):
        if abs(K[i, j]) > CAMERA_MATRIX_TOL:
            raise bad(f"{key}[{i},{j}] = {K[i, j]:g}, must be 0")
    if abs(K[2, 2] - 1.0) > CAMERA_MATRIX_TOL:
        raise bad(f"{key}[2,2] = {K[2, 2]:g}, must be 1")
    if abs(K[0, 1]) > CAMERA_MATRIX_TOL * K[0, 0]:
        raise bad(f"skew {key}[0,1] = {K[0, 1]:g}, must be 0: the pipeline assumes zero skew "
                  f"(as OpenCV's calibrateCamera produces)")
    cx, cy = K[0, 2], K[1, 2]
    if not np.all(np.isfinite(K[:2, 2])):
        raise bad(f"principal point ({cx:g}, {cy:g}) is not finite")
    if not (0 <= cx <= width and 0 <= cy <= height):
        raise bad(f"principal point (cx, cy) = ({key}[0,2], {key}[1,2]) = ({cx:g}, {cy:g}) lies outside "
                  f"the {width}×{height} image (image_width × image_height): cx must be in [0, {width}] "
                  f"and cy in [0, {height}] pixels")


def _check_rotation(R: np.ndarray, path: Path) -> None:
    """Raise CalibrationError unless ``R`` is orthonormal with determinant +1 (no reflection)."""
    off = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if off > ROTATION_TOL or det < 0:
        raise CalibrationError(
            f"{path}: key 'R' is not a rotation matrix (max |R·Rᵀ - I| = {off:.3g}, det = {det:.6g}; "
            f"a rotation has 0 and +1)")


def _check_baseline(T: np.ndarray, path: Path) -> None:
    """Raise CalibrationError unless ‖T‖ is a baseline in metres (``MIN_BASELINE_M``–``MAX_BASELINE_M``).

    A zero T makes cv2.stereoRectify fail an assertion; a T in millimetres makes SGBM search
    hundreds of thousands of disparities.
    """
    b = float(np.linalg.norm(T))
    if not np.isfinite(b) or b < MIN_BASELINE_M:
        raise CalibrationError(
            f"{path}: key 'T' = {np.round(T, 9).tolist()} gives a baseline ‖T‖ = {b:g} m, "
            f"shorter than {MIN_BASELINE_M * 1e3:g} mm: stereo needs two camera centres apart")
    if b > MAX_BASELINE_M:
        raise CalibrationError(
            f"{path}: key 'T' = {np.round(T, 6).tolist()} gives a baseline ‖T‖ = {b:.4g} m, longer than "
            f"{MAX_BASELINE_M:g} m: T is probably not in metres (read as millimetres it is {b / 1000:.4g} m); "
            f"calibration.yaml wants T in metres")


def _check_right_of_left(rig: "StereoRig", path: Path) -> None:
    """Raise CalibrationError when the right camera's centre (in the left camera's frame:
    ``rig.left_T_right``'s translation) is not to the right of the left camera (x > 0): the two
    cameras' images, or K1/K2, are swapped, and every disparity would come out negative."""
    x = float(rig.left_T_right[0, 3])
    if not x > 0:
        raise CalibrationError(
            f"{path}: key 'T' = {np.round(rig.T, 6).tolist()} puts the right camera's centre at x = {x:.4g} m "
            f"in the left camera's frame, not to its right (x > 0): are left and right swapped?")


def _check_has_calibration_keys(fs: cv2.FileStorage, path: Path) -> None:
    """Raise CalibrationError if the file has none of the keys every calibration has.

    OpenCV's YAML parser is lenient: text that is not YAML (``this: is: not [ yaml``) may
    still open, as a map of junk keys or as nothing at all, and would otherwise be reported
    as a calibration that lacks ``image_width``.
    """
    root = fs.root()
    keys = list(root.keys()) if root.isMap() else []
    if any(k in keys for k in _REQUIRED_KEYS):
        return
    found = f"top-level keys found: {', '.join(repr(k) for k in keys[:5])}" if keys else "no top-level keys"
    raise CalibrationError(
        f"{path}: not a valid OpenCV FileStorage/YAML calibration file: none of the keys "
        f"{', '.join(_REQUIRED_KEYS)} ({found})")


def _describe_node(node: cv2.FileNode) -> str:
    """A FileNode's value as the user wrote it, for error messages."""
    if node.isString():
        return repr(node.string())
    if node.isMap() or node.isSeq():
        return "a map" if node.isMap() else "a sequence"
    return f"{node.real():g}"


def _read_size(fs: cv2.FileStorage, key: str, path: Path) -> int:
    """``image_width`` or ``image_height``: a positive integer (pixels) that fits OpenCV's int."""
    node = fs.getNode(key)
    if node.empty():
        raise CalibrationError(f"{path}: key '{key}' is missing")
    # node.real() of a string is DBL_MAX, not an error: check the node's type first
    value = node.real() if (node.isInt() or node.isReal()) else None
    if value is None or not (0 < value < 2 ** 31) or value != int(value):
        raise CalibrationError(f"{path}: key '{key}' must be a positive integer, got {_describe_node(node)}")
    return int(value)


def load_calibration(path: str | Path) -> StereoRig:
    """Read a ``calibration.yaml`` (OpenCV FileStorage) into a :class:`StereoRig`.

    Raises
    ------
    CalibrationError
        Naming the file and the key at fault.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:
        # OpenCV 5's binding wraps the parser's cv2.error in a SystemError
        cause = exc if isinstance(exc, cv2.error) else exc.__cause__
        why = (cause.msg if isinstance(cause, cv2.error) else str(exc)).strip()
        # the parser puts 'file(line): what' where the function name would go
        where = re.search(r"in function '(.*)'$", why, re.S)
        why = where.group(1) if where else why
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage file ({why})") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage file")
    try:
        _check_has_calibration_keys(fs, path)
        w, h = _read_size(fs, "image_width", path), _read_size(fs, "image_height", path)
        K1 = _read_matrix(fs, "K1", path, (3, 3))
        _check_camera_matrix(K1, "K1", path, w, h)
        left = Camera(K1, _read_distortion(fs, "D1", path), w, h)
        K2 = _read_matrix(fs, "K2", path, (3, 3), optional=True)
        if K2 is None:
            return StereoRig(left=left, right=None)
        _check_camera_matrix(K2, "K2", path, w, h)
        right = Camera(K2, _read_distortion(fs, "D2", path), w, h)
        R = _read_matrix(fs, "R", path, (3, 3))
        _check_rotation(R, path)
        T = _read_matrix(fs, "T", path, (3, 1)).ravel()
        _check_baseline(T, path)
        rig = StereoRig(left=left, right=right, R=R, T=T)
        _check_right_of_left(rig, path)
        return rig
    finally:
        fs.release()


def save_calibration(rig: StereoRig, path: str | Path, extra: dict | None = None) -> None:
    """Write ``rig`` as an OpenCV FileStorage YAML file.

    ``extra`` maps further keys to scalars or arrays (e.g. ``rms_stereo``); readers ignore them.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise CalibrationError(f"{path}: cannot be written")
    try:
        fs.write("image_width", int(rig.left.width))
        fs.write("image_height", int(rig.left.height))
        fs.write("K1", np.asarray(rig.left.K, float))
        fs.write("D1", np.asarray(rig.left.D, float).reshape(1, -1))
        if rig.right is not None:
            fs.write("K2", np.asarray(rig.right.K, float))
            fs.write("D2", np.asarray(rig.right.D, float).reshape(1, -1))
            fs.write("R", np.asarray(rig.R, float))
            fs.write("T", np.asarray(rig.T, float).reshape(3, 1))
        for key, value in (extra or {}).items():
            fs.write(key, np.asarray(value, float) if not np.isscalar(value) else float(value))
    finally:
        fs.release()


def thesis_rig() -> StereoRig:
    """The thesis's calibrated 640×480 rig (Bouguet toolbox), ~152 mm baseline."""
    left = Camera(np.array([[869.86, 0, 345.0], [0, 878.88, 245.38], [0, 0, 1]]),
                  np.array([-0.269, 0.461, 0.0, 0.0, 0.0]), 640, 480)
    right = Camera(np.array([[872.50, 0, 325.67], [0, 878.88, 246.14], [0, 0, 1]]),
                   np.array([-0.256, 0.315, 0.0, 0.0, 0.0]), 640, 480)
    R, _ = cv2.Rodrigues(np.array([-0.00015, 0.01950, 0.00452]))
    T = np.array([-0.151757, -0.0028838, -0.00245389])
    return StereoRig(left=left, right=right, R=R, T=T)


# ----------------------------------------------------------------------------------------
# Undistortion and stereo rectification
# ----------------------------------------------------------------------------------------

def undistort_image(camera: Camera, image: np.ndarray) -> np.ndarray:
    """Resample a raw image (H, W[, C]) into ideal pixels of the same camera matrix K.

    Pixels that fall outside the recorded image are black.  The result is the image a
    distortion-free camera with matrix ``camera.K`` would have taken.
    """
    return cv2.undistort(image, camera.K, camera.D)


@dataclass
class Rectification:
    """Row-aligned ("rectified") stereo geometry of a rig, from ``cv2.stereoRectify``.

    Frames: the *rectified-left* frame is the left camera frame turned by ``R1`` so that
    both image planes are coplanar and rows are epipolar lines (``X_rect = R1 · X_left``).
    The rectified right camera sits at ``(baseline, 0, 0)`` in the rectified-left frame, so
    a point at depth Z has ``u_left - cx_left - (u_right - cx_right) = fx · baseline / Z``
    (rectified pixels; ``cx_left == cx_right`` with ``CALIB_ZERO_DISPARITY``).

    Attributes
    ----------
    R1, R2 : (3, 3) rotations taking left/right camera coordinates into the rectified frames.
    P1, P2 : (3, 4) projection matrices of the rectified cameras (rectified pixels).
    Q : (4, 4) disparity-to-depth matrix: ``[X Y Z W]ᵀ = Q · [u v d 1]ᵀ`` in the rectified-left
        frame, with ``d = u_left - u_right``.
    roi_left, roi_right : (x, y, w, h) all-valid-pixel rectangles of the rectified images.
    image_size : (width, height) of the rectified images, pixels.
    alpha : free-scaling parameter passed to ``cv2.stereoRectify`` (0 = only valid pixels,
        1 = all source pixels kept).
    """

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    roi_left: tuple[int, int, int, int]
    roi_right: tuple[int, int, int, int]
    image_size: tuple[int, int]
    alpha: float
    rig: StereoRig = field(repr=False)
    _maps: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def roi(self) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
        """(roi_left, roi_right)."""
        return (self.roi_left, self.roi_right)

    @property
    def fx(self) -> float:
        """Focal length of both rectified cameras, pixels (fx = fy)."""
        return float(self.P1[0, 0])

    @property
    def fy(self) -> float:
        return float(self.P1[1, 1])

    @property
    def cx_left(self) -> float:
        return float(self.P1[0, 2])

    @property
    def cx_right(self) -> float:
        return float(self.P2[0, 2])

    @property
    def cy(self) -> float:
        """Principal row, shared by both rectified cameras (pixels)."""
        return float(self.P1[1, 2])

    @property
    def baseline(self) -> float:
        """Rectified baseline, metres (positive when the right camera is to the right)."""
        return float(-self.P2[0, 3] / self.P2[0, 0])

    @property
    def left_T_rect(self) -> np.ndarray:
        """4×4: rectified-left frame → left camera frame (``R1`` maps the other way)."""
        return make_transform(self.R1.T, np.zeros(3))

    @property
    def rect_T_left(self) -> np.ndarray:
        """4×4: left camera frame → rectified-left frame."""
        return make_transform(self.R1, np.zeros(3))

    def maps(self, camera: str = "left") -> tuple[np.ndarray, np.ndarray]:
        """``cv2.remap`` maps (float32 x, y) of one camera, built on first use and cached."""
        if camera not in self._maps:
            cam = self.rig.camera(camera)
            R, P = (self.R1, self.P1) if camera == "left" else (self.R2, self.P2)
            self._maps[camera] = cv2.initUndistortRectifyMap(cam.K, cam.D, R, P, self.image_size, cv2.CV_32FC1)
        return self._maps[camera]


def rectify(rig: StereoRig, alpha: float = 0.0, image_size: tuple[int, int] | None = None) -> Rectification:
    """Stereo-rectify ``rig`` (``cv2.stereoRectify`` with ``CALIB_ZERO_DISPARITY``).

    Parameters
    ----------
    rig : a stereo rig (a monocular rig raises CalibrationError).
    alpha : 0 crops to valid pixels only, 1 keeps every source pixel; -1 is OpenCV's default.
    image_size : (width, height) of the rectified images; default the calibration's size.
    """
    if rig.right is None:
        raise CalibrationError("cannot rectify a monocular rig: the calibration has no right camera")
    size = tuple(int(x) for x in (image_size or rig.image_size))
    R1, R2, P1, P2, Q, roi1, roi2 = cv2.stereoRectify(
        rig.left.K, rig.left.D, rig.right.K, rig.right.D, rig.image_size,
        np.asarray(rig.R, float), np.asarray(rig.T, float).reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha, newImageSize=size)
    return Rectification(R1, R2, P1, P2, Q, tuple(int(v) for v in roi1), tuple(int(v) for v in roi2),
                         size, float(alpha), rig)


def rectify_images(rect: Rectification, left: np.ndarray, right: np.ndarray | None,
                   interpolation: int = cv2.INTER_LINEAR) -> tuple[np.ndarray, np.ndarray | None]:
    """Resample a raw stereo pair into rectified pixels (rows are epipolar lines)."""
    out_left = cv2.remap(left, *rect.maps("left"), interpolation)
    out_right = None if right is None else cv2.remap(right, *rect.maps("right"), interpolation)
    return out_left, out_right


def rectify_points(rect: Rectification, uv_raw: np.ndarray, camera: str = "left") -> np.ndarray:
    """Map (N,2) raw pixels of ``camera`` to (N,2) rectified pixels."""
    cam = rect.rig.camera(camera)
    R, P = (rect.R1, rect.P1) if camera == "left" else (rect.R2, rect.P2)
    uv = np.asarray(uv_raw, float).reshape(-1, 1, 2)
    return cv2.undistortPoints(uv, cam.K, cam.D, R=R, P=P).reshape(-1, 2)


def ideal_to_rectified(rect: Rectification, uv_ideal: np.ndarray, camera: str = "left") -> np.ndarray:
    """Map (N,2) ideal (undistorted) pixels of ``camera`` to (N,2) rectified pixels."""
    cam = rect.rig.camera(camera)
    R, P = (rect.R1, rect.P1) if camera == "left" else (rect.R2, rect.P2)
    uv = np.asarray(uv_ideal, float).reshape(-1, 1, 2)
    if len(uv) == 0:
        return np.zeros((0, 2))
    return cv2.undistortPoints(uv, cam.K, None, R=R, P=P).reshape(-1, 2)


def project_rectified(rect: Rectification, points_left: np.ndarray) -> np.ndarray:
    """Project (N,3) left-camera points (metres) into the rectified pair: (N,3) ``(u_left, u_right, v)``."""
    p = np.asarray(points_left, float).reshape(-1, 3) @ rect.R1.T
    z = p[:, 2]
    u_left = rect.fx * p[:, 0] / z + rect.cx_left
    u_right = rect.fx * (p[:, 0] - rect.baseline) / z + rect.cx_right
    v = rect.fy * p[:, 1] / z + rect.cy
    return np.column_stack([u_left, u_right, v])


def triangulate_rectified(rect: Rectification, stereo_px: np.ndarray) -> np.ndarray:
    """Left-camera points (N,3), metres, from (N,3) rectified ``(u_left, u_right, v)``.

    The inverse of :func:`project_rectified`; points with zero disparity come out at infinity.
    """
    s = np.asarray(stereo_px, float).reshape(-1, 3)
    disparity = (s[:, 0] - rect.cx_left) - (s[:, 1] - rect.cx_right)
    with np.errstate(divide="ignore"):
        z = rect.fx * rect.baseline / disparity
    x = (s[:, 0] - rect.cx_left) * z / rect.fx
    y = (s[:, 2] - rect.cy) * z / rect.fy
    return np.column_stack([x, y, z]) @ rect.R1  # R1ᵀ applied to row vectors


# ----------------------------------------------------------------------------------------
# Epipolar geometry
# ----------------------------------------------------------------------------------------

def skew(v: np.ndarray) -> np.ndarray:
    """3×3 cross-product matrix ``[v]×`` so that ``[v]× · w = v × w``."""
    x, y, z = np.asarray(v, float).reshape(3)
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])


def normalize_fundamental(F: np.ndarray) -> np.ndarray:
    """Scale a fundamental (or essential) matrix to unit Frobenius norm with a fixed sign.

    The sign makes the entry of largest magnitude positive, so two estimates of the same F
    compare equal element-wise.
    """
    F = np.asarray(F, float)
    F = F / np.linalg.norm(F)
    return F if F.flat[np.argmax(np.abs(F))] > 0 else -F


def essential_from_calibration(rig: StereoRig) -> np.ndarray:
    """Essential matrix ``E = [T]× R`` with ``x_rightᵀ E x_left = 0`` (normalised camera coordinates)."""
    if rig.right is None:
        raise CalibrationError("a monocular rig has no essential matrix")
    return skew(rig.T) @ np.asarray(rig.R, float)


def fundamental_from_calibration(rig: StereoRig) -> np.ndarray:
    """Fundamental matrix of the rig between **ideal** (undistorted) pixels.

    ``F = K2⁻ᵀ [T]× R K1⁻¹`` so that ``x_rightᵀ F x_left = 0`` for homogeneous ideal pixels
    ``x = (u, v, 1)`` of the same scene point (ideal = undistorted with the camera's own K,
    see :mod:`pipeline.observation`).  Raw (distorted) pixels do not obey a fundamental
    matrix exactly; undistort them first (:meth:`Camera.undistort_pixels`).  Scaled with
    :func:`normalize_fundamental`.
    """
    E = essential_from_calibration(rig)
    F = np.linalg.inv(rig.right.K).T @ E @ np.linalg.inv(rig.left.K)
    return normalize_fundamental(F)


def _hartley_normalization(x: np.ndarray) -> np.ndarray:
    """3×3 similarity moving the centroid of (N,2) points to the origin and their RMS distance to √2."""
    c = x.mean(axis=0)
    rms = np.sqrt(np.mean(np.sum((x - c) ** 2, axis=1)))
    if not np.isfinite(rms) or rms <= 0:
        raise ValueError("points are all identical; the fundamental matrix is undetermined")
    s = np.sqrt(2.0) / rms
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def eight_point_fundamental(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Normalised 8-point estimate of F from point matches (Hartley 1997).

    Parameters
    ----------
    x1, x2 : (N, 2) matching pixels in image 1 and image 2, N ≥ 8, not all on one plane
        seen edge-on (degenerate configurations give a meaningless F).

    Returns
    -------
    (3, 3) F with ``x2ᵀ F x1 = 0``, rank 2, scaled by :func:`normalize_fundamental`.

    Each image's points are moved to centroid 0 and RMS distance √2 from it, the linear
    system is solved by SVD, rank 2 is enforced by zeroing the smallest singular value and
    the normalisation is undone: ``F = T2ᵀ F̂ T1``.
    """
    x1 = np.asarray(x1, float).reshape(-1, 2)
    x2 = np.asarray(x2, float).reshape(-1, 2)
    if len(x1) != len(x2):
        raise ValueError(f"x1 has {len(x1)} points, x2 has {len(x2)}")
    if len(x1) < 8:
        raise ValueError(f"the 8-point algorithm needs at least 8 matches, got {len(x1)}")
    T1, T2 = _hartley_normalization(x1), _hartley_normalization(x2)
    h1 = np.column_stack([x1, np.ones(len(x1))]) @ T1.T
    h2 = np.column_stack([x2, np.ones(len(x2))]) @ T2.T
    # Row i of A is kron(x2_i, x1_i), so A · vec(F) = x2ᵀ F x1 with F in row-major order.
    A = (h2[:, :, None] * h1[:, None, :]).reshape(-1, 9)
    _, _, Vt = np.linalg.svd(A)
    F_hat = Vt[-1].reshape(3, 3)
    U, S, Vt = np.linalg.svd(F_hat)
    F_hat = U @ np.diag([S[0], S[1], 0.0]) @ Vt
    return normalize_fundamental(T2.T @ F_hat @ T1)


def epipolar_distance(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance (N,), pixels: mean of the distance of x2
    to ``F x1`` and of x1 to ``Fᵀ x2``."""
    h1 = np.column_stack([np.asarray(x1, float).reshape(-1, 2), np.ones(len(x1))])
    h2 = np.column_stack([np.asarray(x2, float).reshape(-1, 2), np.ones(len(x2))])
    l2 = h1 @ F.T  # lines in image 2
    l1 = h2 @ F    # lines in image 1
    r = np.sum(h2 * l2, axis=1)
    d2 = np.abs(r) / np.hypot(l2[:, 0], l2[:, 1])
    d1 = np.abs(r) / np.hypot(l1[:, 0], l1[:, 1])
    return 0.5 * (d1 + d2)
