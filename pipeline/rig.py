"""The stereo rig: two pinhole cameras with lens distortion and their relative pose.

``calibration.yaml`` is an OpenCV FileStorage file (see ``docs/session-format.md``) with
``image_width``, ``image_height``, ``K1``, ``D1``, ``K2``, ``D2``, ``R``, ``T`` where
``X_right = R · X_left + T`` (metres).  All of the file handling lives here.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import CitrusmapError
from .frames import invert_transform, make_transform

VALID_DISTORTION_LENGTHS = (4, 5, 8, 12, 14)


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
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return (self.left.width, self.left.height)


def _read_matrix(fs: cv2.FileStorage, key: str, path: Path, shape=None, optional=False):
    node = fs.getNode(key)
    if node.empty():
        if optional:
            return None
        raise CalibrationError(f"{path}: key '{key}' is missing")
    m = node.mat()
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
    except cv2.error as exc:
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage file ({exc.msg.strip()})") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage file")
    try:
        sizes = {}
        for key in ("image_width", "image_height"):
            node = fs.getNode(key)
            if node.empty():
                raise CalibrationError(f"{path}: key '{key}' is missing")
            value = node.real()
            if not np.isfinite(value) or value <= 0 or value != int(value):
                raise CalibrationError(f"{path}: key '{key}' must be a positive integer, got {value}")
            sizes[key] = int(value)
        w, h = sizes["image_width"], sizes["image_height"]
        left = Camera(_read_matrix(fs, "K1", path, (3, 3)), _read_distortion(fs, "D1", path), w, h)
        K2 = _read_matrix(fs, "K2", path, (3, 3), optional=True)
        if K2 is None:
            return StereoRig(left=left, right=None)
        right = Camera(K2, _read_distortion(fs, "D2", path), w, h)
        R = _read_matrix(fs, "R", path, (3, 3))
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
            raise CalibrationError(f"{path}: key 'R' is not a rotation matrix")
        T = _read_matrix(fs, "T", path, (3, 1)).ravel()
        return StereoRig(left=left, right=right, R=R, T=T)
    finally:
        fs.release()


def save_calibration(rig: StereoRig, path: str | Path, extra: dict | None = None) -> None:
    """Write ``rig`` as an OpenCV FileStorage YAML file.

    ``extra`` maps further keys to scalars or arrays (e.g. ``rms_stereo``); readers ignore them.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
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
