"""Capture sessions: the folder format ``citrus-session/1`` (see ``docs/session-format.md``).

Reading validates everything but the image pixels up front (file existence, poses, ids,
format version) and loads images lazily, one view at a time, so a session with thousands
of views opens quickly.  Every error is a :class:`SessionError` whose message names the
file, the view and the key at fault.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from .errors import CitrusmapError
from .frames import make_transform, matrix_to_quaternion, quaternion_to_matrix
from .rig import CalibrationError, StereoRig, load_calibration, save_calibration

FORMAT = "citrus-session/1"


class SessionError(CitrusmapError):
    """A session folder is invalid; the message names the file, the view and the key."""


@dataclass(frozen=True)
class PoseSigma:
    """1-σ of a reported pose: ``t`` metres per axis, ``r`` radians per axis."""

    t: float
    r: float


@dataclass
class View:
    """One viewpoint of the rig.

    Attributes
    ----------
    id : unique view id within the session.
    left, right : image paths (``right`` None for a monocular view).
    world_T_left : (4, 4) reported pose of the left camera in the world (metres).
    pose_sigma : 1-σ of that pose, or None when the pose is exact.
    stamp : seconds, or None.
    """

    id: str
    left: Path
    right: Path | None
    world_T_left: np.ndarray
    pose_sigma: PoseSigma | None = None
    stamp: float | None = None
    image_size: tuple[int, int] | None = field(default=None, repr=False)  # (w, h) expected

    def _load(self, path: Path, which: str) -> np.ndarray:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise SessionError(f"{path}: view '{self.id}', key '{which}': image cannot be read")
        if self.image_size is not None and (image.shape[1], image.shape[0]) != tuple(self.image_size):
            raise SessionError(
                f"{path}: view '{self.id}', key '{which}': image is {image.shape[1]}×{image.shape[0]}, "
                f"calibration says {self.image_size[0]}×{self.image_size[1]}")
        return image

    def load_left(self) -> np.ndarray:
        """The left image, (H, W, 3) uint8 BGR."""
        return self._load(self.left, "left")

    def load_right(self) -> np.ndarray | None:
        """The right image, (H, W, 3) uint8 BGR, or None for a monocular view."""
        return None if self.right is None else self._load(self.right, "right")


@dataclass
class GroundTruthFruit:
    id: str
    center: np.ndarray  # (3,) world, metres
    semi_axes: np.ndarray | None = None  # (3,) metres


@dataclass
class Session:
    root: Path
    rig: StereoRig
    views: list[View]
    calibration_path: Path

    def view(self, view_id: str) -> View:
        for v in self.views:
            if v.id == view_id:
                return v
        raise KeyError(f"{self.root / 'session.yaml'}: no view '{view_id}'")

    @property
    def ground_truth_path(self) -> Path:
        return self.root / "ground_truth.csv"

    def ground_truth(self) -> list[GroundTruthFruit]:
        """True fruits from ``ground_truth.csv`` (evaluation only); [] when absent."""
        return read_ground_truth(self.ground_truth_path) if self.ground_truth_path.exists() else []


def _finite_list(value, n, where):
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise SessionError(f"{where}: expected a list of {n} numbers, got {value!r}")
    try:
        out = np.array([float(x) for x in value])
    except (TypeError, ValueError):
        raise SessionError(f"{where}: expected numbers, got {value!r}") from None
    if not np.all(np.isfinite(out)):
        raise SessionError(f"{where}: contains NaN or infinity: {value!r}")
    return out


def _parse_pose(pose, where) -> np.ndarray:
    if not isinstance(pose, dict) or "t" not in pose or "q" not in pose:
        raise SessionError(f"{where}: 'pose' needs keys 't' and 'q'")
    t = _finite_list(pose["t"], 3, f"{where}, key 'pose.t'")
    q = _finite_list(pose["q"], 4, f"{where}, key 'pose.q'")
    try:
        R = quaternion_to_matrix(q)
    except ValueError as exc:
        raise SessionError(f"{where}, key 'pose.q': {exc}") from None
    return make_transform(R, t)


def _parse_sigma(sigma, where) -> PoseSigma | None:
    if sigma is None:
        return None
    if not isinstance(sigma, dict) or "t" not in sigma or "r" not in sigma:
        raise SessionError(f"{where}: 'pose_sigma' needs keys 't' and 'r'")
    values = {}
    for key in ("t", "r"):
        try:
            values[key] = float(sigma[key])
        except (TypeError, ValueError):
            raise SessionError(f"{where}, key 'pose_sigma.{key}': not a number: {sigma[key]!r}") from None
        if not math.isfinite(values[key]) or values[key] < 0:
            raise SessionError(f"{where}, key 'pose_sigma.{key}': must be finite and ≥ 0, got {sigma[key]!r}")
    return PoseSigma(values["t"], values["r"])


def load_session(root: str | Path) -> Session:
    """Open and validate a session folder (images are read later, per view).

    Raises
    ------
    SessionError
        Naming the file, the view and the key at fault.
    """
    root = Path(root)
    meta_path = root / "session.yaml"
    if not meta_path.is_file():
        raise SessionError(f"{meta_path}: session.yaml not found")
    try:
        meta = yaml.safe_load(meta_path.read_text())
    except yaml.YAMLError as exc:
        raise SessionError(f"{meta_path}: not valid YAML ({exc})") from None
    if not isinstance(meta, dict):
        raise SessionError(f"{meta_path}: expected a mapping at the top level")
    fmt = meta.get("format")
    if fmt != FORMAT:
        raise SessionError(f"{meta_path}: key 'format': unknown format version {fmt!r}, expected '{FORMAT}'")
    calib_name = meta.get("calibration")
    if not isinstance(calib_name, str):
        raise SessionError(f"{meta_path}: key 'calibration' must name the calibration file")
    calib_path = root / calib_name
    try:
        rig = load_calibration(calib_path)
    except CalibrationError as exc:
        raise SessionError(str(exc)) from None
    raw_views = meta.get("views")
    if not isinstance(raw_views, list) or not raw_views:
        raise SessionError(f"{meta_path}: key 'views' must be a non-empty list")
    views: list[View] = []
    seen: set[str] = set()
    for i, rv in enumerate(raw_views):
        if not isinstance(rv, dict) or "id" not in rv:
            raise SessionError(f"{meta_path}: views[{i}]: key 'id' is missing")
        vid = str(rv["id"])
        where = f"{meta_path}: view '{vid}'"
        if vid in seen:
            raise SessionError(f"{where}: key 'id': duplicate view id")
        seen.add(vid)
        if "left" not in rv:
            raise SessionError(f"{where}: key 'left' is missing")
        left = root / str(rv["left"])
        if not left.is_file():
            raise SessionError(f"{left}: view '{vid}', key 'left': image file not found")
        right = None
        if rv.get("right") is not None:
            right = root / str(rv["right"])
            if not right.is_file():
                raise SessionError(f"{right}: view '{vid}', key 'right': image file not found")
            if rig.right is None:
                raise SessionError(f"{where}: key 'right': the calibration {calib_path} has no right camera")
        if "pose" not in rv:
            raise SessionError(f"{where}: key 'pose' is missing")
        pose = _parse_pose(rv["pose"], where)
        sigma = _parse_sigma(rv.get("pose_sigma"), where)
        stamp = rv.get("stamp")
        if stamp is not None:
            try:
                stamp = float(stamp)
            except (TypeError, ValueError):
                raise SessionError(f"{where}: key 'stamp': not a number: {stamp!r}") from None
            if not math.isfinite(stamp):
                raise SessionError(f"{where}: key 'stamp': NaN or infinity")
        views.append(View(vid, left, right, pose, sigma, stamp, rig.image_size))
    return Session(root=root, rig=rig, views=views, calibration_path=calib_path)


def pose_to_yaml(world_T_left: np.ndarray) -> dict:
    return {"t": [float(x) for x in world_T_left[:3, 3]],
            "q": [float(x) for x in matrix_to_quaternion(world_T_left[:3, :3])]}


def write_session(root: str | Path, rig: StereoRig, views: list[dict],
                  ground_truth: list[GroundTruthFruit] | None = None) -> Path:
    """Write ``session.yaml``, ``calibration.yaml`` and (optionally) ``ground_truth.csv``.

    ``views`` are dicts with keys ``id``, ``left``, optional ``right`` (paths relative to
    ``root``; the images must be written by the caller), ``world_T_left`` (4×4), optional
    ``pose_sigma`` (:class:`PoseSigma`) and ``stamp``.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    save_calibration(rig, root / "calibration.yaml")
    out_views = []
    for v in views:
        entry = {"id": v["id"], "left": str(v["left"])}
        if v.get("right") is not None:
            entry["right"] = str(v["right"])
        if v.get("stamp") is not None:
            entry["stamp"] = float(v["stamp"])
        entry["pose"] = pose_to_yaml(v["world_T_left"])
        if v.get("pose_sigma") is not None:
            entry["pose_sigma"] = {"t": float(v["pose_sigma"].t), "r": float(v["pose_sigma"].r)}
        out_views.append(entry)
    meta = {"format": FORMAT, "calibration": "calibration.yaml", "views": out_views}
    (root / "session.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    if ground_truth is not None:
        write_ground_truth(root / "ground_truth.csv", ground_truth)
    return root


def write_ground_truth(path: Path, fruits: list[GroundTruthFruit]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["id", "x", "y", "z", "a", "b", "c"])
        for fr in fruits:
            axes = fr.semi_axes if fr.semi_axes is not None else [None] * 3
            w.writerow([fr.id] + [f"{x:.6f}" for x in fr.center] +
                       ["" if a is None else f"{a:.6f}" for a in axes])


def read_ground_truth(path: Path) -> list[GroundTruthFruit]:
    out = []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            try:
                c = np.array([float(row["x"]), float(row["y"]), float(row["z"])])
                axes = None
                if row.get("a"):
                    axes = np.array([float(row["a"]), float(row["b"]), float(row["c"])])
            except (KeyError, TypeError, ValueError) as exc:
                raise SessionError(f"{path}: fruit '{row.get('id')}': bad value ({exc})") from None
            out.append(GroundTruthFruit(row["id"], c, axes))
    return out
