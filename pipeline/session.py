"""Capture sessions: the folder format ``citrus-session/1`` (see ``docs/session-format.md``).

Reading validates everything but the image pixels up front (format version, calibration,
view ids, poses, pose sigmas, and each image's existence, type and size from its header
bytes) and decodes images lazily, one view at a time, so a session with thousands of views
opens quickly.  :func:`validate_images` decodes every image when that is wanted.  Every
error is a :class:`SessionError` whose message names the file, the view and the key at
fault, e.g. ``S/left/v003.png: view 'v003', key 'left': image is 320×240, calibration
calibration.yaml says 640×480``.
"""
from __future__ import annotations

import csv
import difflib
import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from .errors import CitrusmapError
from .frames import make_transform, matrix_to_quaternion, quaternion_to_matrix
from .rig import CalibrationError, StereoRig, load_calibration, save_calibration

FORMAT = "citrus-session/1"
# libyaml's C parser reads a 2000-view session.yaml ~10× faster than the pure-Python one.
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
QUATERNION_TOLERANCE = 1e-3  # |‖q‖ − 1| accepted (then renormalised): 4-decimal hand-typed q pass
# fruit, working_distance: citrusmap extensions (docs/session-format.md)
SESSION_KEYS = ("format", "calibration", "views", "fruit", "working_distance")
VIEW_KEYS = ("id", "left", "right", "stamp", "pose", "pose_sigma")


def image_header(path: Path) -> tuple[str, int, int, int, int]:
    """``(kind, width, height, bits per channel, colour channels)`` of a PNG or JPEG file from its
    first bytes; channels is 1 for a grey image, 3 for a colour one (alpha not counted).

    Reads at most the JPEG segments before the first frame header, so it costs one small
    read per image instead of decoding it (a 2000-view session opens in well under a second).

    Raises
    ------
    ValueError
        The file is neither a PNG nor a baseline/progressive JPEG, or is truncated.
    """
    with open(path, "rb") as f:
        head = f.read(26)
        if head[:8] == b"\x89PNG\r\n\x1a\n":
            if len(head) < 25 or head[12:16] != b"IHDR":
                raise ValueError("PNG without an IHDR header (truncated or corrupt)")
            width, height = struct.unpack(">II", head[16:24])
            colour_type = head[25] if len(head) > 25 else 2
            return "png", width, height, head[24], 1 if colour_type in (0, 4) else 3  # 0, 4: grey (+ alpha)
        if head[:2] != b"\xff\xd8":
            raise ValueError(f"not a PNG or JPEG file (starts with {head[:8]!r})")
        f.seek(2)
        while True:
            byte = f.read(1)
            while byte and byte != b"\xff":  # garbage between segments: skip to the next marker
                byte = f.read(1)
            while byte == b"\xff":  # fill bytes
                byte = f.read(1)
            if not byte:
                raise ValueError("JPEG ends before its frame header (truncated or corrupt)")
            marker = byte[0]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                continue  # markers without a length
            if marker in (0xD9, 0xDA):
                raise ValueError("JPEG has no frame header before its image data (corrupt)")
            length_bytes = f.read(2)
            if len(length_bytes) < 2:
                raise ValueError("JPEG segment truncated")
            length = struct.unpack(">H", length_bytes)[0]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # SOFn
                sof = f.read(6)
                if len(sof) < 6:
                    raise ValueError("JPEG frame header truncated")
                precision, height, width, components = struct.unpack(">BHHB", sof)
                return "jpeg", width, height, precision, 1 if components == 1 else 3
            f.seek(length - 2, os.SEEK_CUR)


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
        if path is None or not Path(path).is_file():
            raise SessionError(f"{path}: view '{self.id}', key '{which}': image file not found")
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise SessionError(f"{path}: view '{self.id}', key '{which}': image cannot be read "
                               f"(not a decodable PNG/JPEG)")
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


FRUIT_SEMI_AXIS_RANGE_M = (0.005, 0.25)  # a semi-axis outside it is a unit error (44.5 is millimetres)
# camera-to-fruit distances a working_distance may give, metres: nearer than 5 cm no fruit fits in
# a 640×480 image, and beyond 20 m it is a unit error (1500 is millimetres)
WORKING_DISTANCE_RANGE_M = (0.05, 20.0)


@dataclass(frozen=True)
class FruitPrior:
    """The ``fruit`` key of ``session.yaml`` (a citrusmap extension): the size of the fruit of
    the scanned tree, which the single-camera range, the detector's radius range and the
    matcher's size check rest on, and the distances fusion's association and merges use
    (``fusion.mapper.for_fruit_size``).

    semi_axes : (a, b, c) metres; a, b equatorial, c polar (along the stalk).
    size_sigma : 1-σ of the equatorial semi-axis from fruit to fruit, metres, or None for the
        perception's default (:class:`pipeline.estimate.FruitModel`).
    """

    semi_axes: tuple[float, float, float]
    size_sigma: float | None = None

    @property
    def mean_semi_axis_m(self) -> float:
        """(a + b + c) / 3, metres: what fusion's distances follow (``fusion.mapper.for_fruit_size``)."""
        return float(sum(self.semi_axes)) / 3.0

    def to_yaml(self) -> dict:
        out = {"semi_axes": [float(x) for x in self.semi_axes]}
        if self.size_sigma is not None:
            out["size_sigma"] = float(self.size_sigma)
        return out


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
    warnings: tuple[str, ...] = ()  # keys that look like misspelt format keys (read, then ignored)
    fruit: FruitPrior | None = None  # the session's fruit size, when it gives one
    # (near, far) camera-to-fruit distance of the session's fruit, metres, when it gives one
    working_distance: tuple[float, float] | None = None

    @property
    def fruit_mean_semi_axis_m(self) -> float | None:
        """The ``fruit`` key's mean semi-axis (:attr:`FruitPrior.mean_semi_axis_m`), None without
        the key: what fusion's distances follow (``fusion.mapper.for_fruit_size``)."""
        return None if self.fruit is None else self.fruit.mean_semi_axis_m

    def view(self, view_id: str) -> View:
        """The view with id ``view_id`` (KeyError naming the session if there is none)."""
        index = self.__dict__.get("_index")
        if index is None or len(index) != len(self.views):
            index = self.__dict__["_index"] = {v.id: v for v in self.views}
        if view_id not in index:
            raise KeyError(f"{self.root / 'session.yaml'}: no view '{view_id}'")
        return index[view_id]

    def __len__(self) -> int:
        return len(self.views)

    @property
    def ground_truth_path(self) -> Path:
        return self.root / "ground_truth.csv"

    def ground_truth(self) -> list[GroundTruthFruit]:
        """True fruits from ``ground_truth.csv`` (evaluation only); [] when absent."""
        return read_ground_truth(self.ground_truth_path) if self.ground_truth_path.exists() else []


def _finite_list(value, n, where):
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise SessionError(f"{where}: expected a list of {n} numbers, got {value!r}")
    if any(isinstance(x, bool) for x in value):
        raise SessionError(f"{where}: expected numbers, got {value!r}")
    try:
        out = np.array([float(x) for x in value])
    except (TypeError, ValueError):
        raise SessionError(f"{where}: expected numbers, got {value!r}") from None
    if not np.all(np.isfinite(out)):
        raise SessionError(f"{where}: contains NaN or infinity: {value!r}")
    return out


def _near_miss(key, known: tuple[str, ...]) -> str | None:
    """The format key that ``key`` looks like a misspelling of, or None.

    Version 1 readers ignore keys they do not know (the format's extensions rely on that), so a
    misspelt ``pose_sigma`` would silently make a view's pose exact.  Only keys this close to a
    known one are reported; other unknown keys are taken as some writer's extension.
    """
    if not isinstance(key, str) or key in known:
        return None
    lowered = {k.lower(): k for k in known}
    if key.lower() in lowered:
        return lowered[key.lower()]
    close = difflib.get_close_matches(key.lower(), list(lowered), n=1, cutoff=0.75)
    return lowered[close[0]] if close else None


def _misspelt_key_warnings(meta: dict, views: list, meta_path: Path) -> tuple[str, ...]:
    """One message per misspelt-looking key, naming the file, the views and the key meant."""
    out = []
    for key in meta:
        meant = _near_miss(key, SESSION_KEYS)
        if meant is not None and meant not in meta:
            out.append(f"{meta_path}: key {key!r} is not a key of {FORMAT} and is ignored; did you mean {meant!r}?")
    by_key: dict[tuple[str, str], list[str]] = {}
    for rv in views:
        for key in rv:
            meant = _near_miss(key, VIEW_KEYS)
            if meant is not None and meant not in rv:
                by_key.setdefault((key, meant), []).append(str(rv.get("id")))
    for (key, meant), ids in by_key.items():
        listed = ", ".join(ids[:3]) + (f" … ({len(ids)} views)" if len(ids) > 3 else "")
        effect = " Those views are taken as exact poses." if meant == "pose_sigma" else ""
        out.append(f"{meta_path}: view {listed}: key {key!r} is not a key of {FORMAT} and is ignored; "
                   f"did you mean {meant!r}?{effect}")
    return tuple(out)


def _missing(key: str, mapping: dict) -> str:
    """' (found 'Pose': misspelt?)' when ``mapping`` has a key that looks like ``key``."""
    for other in mapping:
        if isinstance(other, str) and _near_miss(other, (key,)) == key:
            return f" (found {other!r}: misspelt?)"
    return ""


def _number(value, where: str) -> float:
    """``float(value)``, or a SessionError naming ``where``: a bool, a word, NaN or infinity is not
    a number of this format."""
    try:
        if isinstance(value, bool):
            raise TypeError
        out = float(value)
    except (TypeError, ValueError):
        raise SessionError(f"{where}: not a number: {value!r}") from None
    if not math.isfinite(out):
        raise SessionError(f"{where}: NaN or infinity, got {value!r}")
    return out


def _parse_pose(pose, where) -> np.ndarray:
    if not isinstance(pose, dict) or "t" not in pose or "q" not in pose:
        raise SessionError(f"{where}, key 'pose': needs keys 't' (metres) and 'q' (w x y z), got {pose!r}")
    t = _finite_list(pose["t"], 3, f"{where}, key 'pose.t'")
    q = _finite_list(pose["q"], 4, f"{where}, key 'pose.q'")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        raise SessionError(f"{where}, key 'pose.q': quaternion {q.tolist()} is not unit length "
                           f"(norm {norm:.6g}; w x y z order, |norm − 1| ≤ {QUATERNION_TOLERANCE:g})")
    R = quaternion_to_matrix(q / norm)
    return make_transform(R, t)


def _parse_sigma(sigma, where) -> PoseSigma | None:
    if sigma is None:
        return None
    if not isinstance(sigma, dict) or "t" not in sigma or "r" not in sigma:
        raise SessionError(f"{where}, key 'pose_sigma': needs keys 't' (metres) and 'r' (radians), got {sigma!r}")
    values = {}
    for key in ("t", "r"):
        values[key] = _number(sigma[key], f"{where}, key 'pose_sigma.{key}'")
        if values[key] < 0:
            raise SessionError(f"{where}, key 'pose_sigma.{key}': must be ≥ 0, got {sigma[key]!r}")
    return PoseSigma(values["t"], values["r"])


def parse_working_distance(value, key: str) -> tuple[float, float] | None:
    """``(near, far)`` metres from a ``working_distance`` value (None: None), or a SessionError
    that starts with ``key``, the file and key (or option) the value came from."""
    if value is None:
        return None
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise SessionError(f"{key}: needs [near, far], the camera-to-fruit distances in metres, got {value!r}")
    near, far = (_number(x, key) for x in value)
    lo, hi = WORKING_DISTANCE_RANGE_M
    if not lo <= near < far <= hi:
        hint = " (millimetres? the format wants metres)" if far > hi else ""
        raise SessionError(f"{key}: [{near:g}, {far:g}] must satisfy {lo:g} ≤ near < far ≤ {hi:g} m{hint}")
    return near, far


def _parse_fruit(value, where) -> FruitPrior | None:
    if value is None:
        return None
    if not isinstance(value, dict) or "semi_axes" not in value:
        raise SessionError(f"{where}, key 'fruit': needs key 'semi_axes' ([a, b, c] metres) and optionally "
                           f"'size_sigma' (metres), got {value!r}")
    axes = _finite_list(value["semi_axes"], 3, f"{where}, key 'fruit.semi_axes'")
    lo, hi = FRUIT_SEMI_AXIS_RANGE_M
    if not np.all((axes >= lo) & (axes <= hi)):
        hint = " (millimetres? the format wants metres)" if np.all(axes > hi) else ""
        raise SessionError(f"{where}, key 'fruit.semi_axes': {axes.tolist()} is outside {lo:g}–{hi:g} m{hint}")
    sigma = value.get("size_sigma")
    if sigma is not None:
        sigma = _number(sigma, f"{where}, key 'fruit.size_sigma'")
        if not 0 <= sigma < float(axes.min()):
            raise SessionError(f"{where}, key 'fruit.size_sigma': must be ≥ 0 and below the smallest semi-axis "
                               f"({axes.min():g} m), got {value['size_sigma']!r}")
    return FruitPrior(tuple(float(x) for x in axes), sigma)


def check_image(path: Path, vid: str, which: str, size: tuple[int, int] | None, calib_path: Path) -> None:
    """Raise SessionError if ``path`` is missing, not a PNG/JPEG, or of the wrong size (header only)."""
    if not path.is_file():
        raise SessionError(f"{path}: view '{vid}', key '{which}': image file not found")
    try:
        kind, w, h, bits, channels = image_header(path)
    except (OSError, ValueError) as exc:
        raise SessionError(f"{path}: view '{vid}', key '{which}': unreadable image: {exc}") from None
    if bits != 8:
        raise SessionError(f"{path}: view '{vid}', key '{which}': {bits}-bit {kind.upper()}, "
                           f"the format wants 8 bits per channel")
    if channels == 1:  # decoded as colour it would pass, and no fruit would be found in it
        raise SessionError(f"{path}: view '{vid}', key '{which}': a grey (1-channel) {kind.upper()}; the format "
                           f"wants colour images (8-bit BGR/RGB): fruit are told from leaves by their colour")
    if size is not None and (w, h) != tuple(size):
        raise SessionError(f"{path}: view '{vid}', key '{which}': image is {w}×{h}, "
                           f"calibration {calib_path.name} says {size[0]}×{size[1]}")


def load_session(root: str | Path, check_images: bool = True) -> Session:
    """Open and validate a session folder (image pixels are read later, per view).

    Parameters
    ----------
    root : the session folder (with ``session.yaml``).
    check_images : also read each image's header (a few bytes) to check that it is a PNG or
        JPEG of the calibration's size.  The pixels are not decoded; use
        :func:`validate_images` for that.

    Raises
    ------
    SessionError
        One error, whose message names the file, the view and the key at fault.
    """
    root = Path(root)
    meta_path = root / "session.yaml"
    if not root.is_dir():
        raise SessionError(f"{root}: session folder not found")
    if not meta_path.is_file():
        raise SessionError(f"{meta_path}: session.yaml not found (is {root} a session folder?)")
    try:
        meta = read_session_yaml(meta_path)
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise SessionError(f"{meta_path}: not valid YAML ({exc})") from None
    if not isinstance(meta, dict):
        raise SessionError(f"{meta_path}: expected a mapping with keys 'format', 'calibration', 'views'")
    fmt = meta.get("format")
    if fmt != FORMAT:
        raise SessionError(f"{meta_path}: key 'format': unknown format version {fmt!r}, expected '{FORMAT}'"
                           f"{_missing('format', meta) if fmt is None else ''}")
    calib_name = meta.get("calibration")
    if not isinstance(calib_name, str) or not calib_name:
        raise SessionError(f"{meta_path}: key 'calibration' must name the calibration file, got {calib_name!r}"
                           f"{_missing('calibration', meta) if calib_name is None else ''}")
    calib_path = root / calib_name
    if not calib_path.is_file():
        raise SessionError(f"{calib_path}: calibration file not found (key 'calibration' in {meta_path})")
    try:
        rig = load_calibration(calib_path)
    except CalibrationError as exc:
        raise SessionError(f"{exc} (key 'calibration' in {meta_path})") from None
    fruit = _parse_fruit(meta.get("fruit"), str(meta_path))
    working_distance = parse_working_distance(meta.get("working_distance"), f"{meta_path}, key 'working_distance'")
    raw_views = meta.get("views")
    if not isinstance(raw_views, list) or not raw_views:
        raise SessionError(f"{meta_path}: key 'views' must be a non-empty list"
                           f"{_missing('views', meta) if raw_views is None else ''}")
    views: list[View] = []
    seen: dict[str, int] = {}
    for i, rv in enumerate(raw_views):
        if not isinstance(rv, dict):
            raise SessionError(f"{meta_path}: views[{i}]: expected a mapping, got {rv!r}")
        if rv.get("id") is None or str(rv["id"]) == "":
            raise SessionError(f"{meta_path}: views[{i}]: key 'id' is missing{_missing('id', rv)}")
        vid = str(rv["id"])
        where = f"{meta_path}: view '{vid}'"
        if vid in seen:
            raise SessionError(f"{where}: key 'id': duplicate view id (views[{seen[vid]}] and views[{i}])")
        seen[vid] = i
        if not isinstance(rv.get("left"), str) or not rv["left"]:
            raise SessionError(f"{where}: key 'left' is missing or not a path{_missing('left', rv)}")
        left = root / rv["left"]
        right = None
        if rv.get("right") is not None:
            if not isinstance(rv["right"], str) or not rv["right"]:
                raise SessionError(f"{where}: key 'right' is not a path: {rv['right']!r}")
            right = root / rv["right"]
            if rig.right is None:
                raise SessionError(f"{where}: key 'right': the calibration {calib_path} has no right camera")
            if right.resolve() == left.resolve():
                raise SessionError(f"{where}: keys 'left' and 'right' name the same file {rv['left']!r}; "
                                   f"a stereo view needs the two cameras' images")
        for which, path in (("left", left), ("right", right)):
            if path is None:
                continue
            if check_images:
                check_image(path, vid, which, rig.image_size, calib_path)
            elif not path.is_file():
                raise SessionError(f"{path}: view '{vid}', key '{which}': image file not found")
        if "pose" not in rv:
            raise SessionError(f"{where}: key 'pose' is missing{_missing('pose', rv)}")
        pose = _parse_pose(rv["pose"], where)
        sigma = _parse_sigma(rv.get("pose_sigma"), where)
        stamp = rv.get("stamp")
        if stamp is not None:
            stamp = _number(stamp, f"{where}: key 'stamp'")
        views.append(View(vid, left, right, pose, sigma, stamp, rig.image_size))
    return Session(root=root, rig=rig, views=views, calibration_path=calib_path,
                   warnings=_misspelt_key_warnings(meta, raw_views, meta_path), fruit=fruit,
                   working_distance=working_distance)


def validate_images(session: Session, show_progress: bool = True) -> None:
    """Decode every image of ``session`` once and check its size (slow: reads all pixels).

    Raises
    ------
    SessionError
        For the first image that cannot be decoded or has the wrong size.
    """
    from .progress import progress

    views = progress(session.views, desc="checking images") if show_progress else session.views
    for view in views:
        view.load_left()
        view.load_right()


class _SessionDumper(getattr(yaml, "CSafeDumper", yaml.SafeDumper)):  # libyaml when available
    """Writes short number lists in flow style (``t: [0.1, 0.0, 0.5]``), like the spec."""


def _represent_list(dumper, data):
    flow = len(data) <= 4 and all(isinstance(x, (int, float)) for x in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_SessionDumper.add_representer(list, _represent_list)


def pose_to_yaml(world_T_left: np.ndarray) -> dict:
    return {"t": [float(x) for x in world_T_left[:3, 3]],
            "q": [float(x) for x in matrix_to_quaternion(world_T_left[:3, :3])]}


def view_entry(view: dict) -> dict:
    """One ``views`` entry of ``session.yaml`` from a dict with keys ``id``, ``left``, optional
    ``right`` (paths relative to the session folder), ``world_T_left`` (4×4), optional
    ``pose_sigma`` (:class:`PoseSigma`) and ``stamp``."""
    entry = {"id": view["id"], "left": Path(view["left"]).as_posix()}
    if view.get("right") is not None:
        entry["right"] = Path(view["right"]).as_posix()
    if view.get("stamp") is not None:
        entry["stamp"] = float(view["stamp"])
    entry["pose"] = pose_to_yaml(view["world_T_left"])
    if view.get("pose_sigma") is not None:
        entry["pose_sigma"] = {"t": float(view["pose_sigma"].t), "r": float(view["pose_sigma"].r)}
    return entry


def write_session_yaml(path: str | Path, meta: dict) -> None:
    """Write a ``session.yaml`` mapping atomically: a reader sees the old file or the new one."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(yaml.dump(meta, Dumper=_SessionDumper, sort_keys=False, allow_unicode=True))
    tmp.replace(path)


def read_session_yaml(path: str | Path):
    """The raw mapping of a ``session.yaml`` (no validation; :func:`load_session` validates)."""
    return yaml.load(Path(path).read_text(), Loader=_YAML_LOADER)


def write_session(root: str | Path, rig: StereoRig, views: list[dict],
                  ground_truth: list[GroundTruthFruit] | None = None, fruit: FruitPrior | None = None,
                  working_distance: tuple[float, float] | None = None) -> Path:
    """Write ``session.yaml``, ``calibration.yaml`` and (optionally) ``ground_truth.csv``.

    ``views`` are dicts as :func:`view_entry` takes them; the images must be written by the
    caller.  ``fruit``: the session's fruit size (the ``fruit`` key), ``working_distance`` its
    (near, far) fruit distances in metres (the ``working_distance`` key); None leaves a key out.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    save_calibration(rig, root / "calibration.yaml")
    meta = {"format": FORMAT, "calibration": "calibration.yaml"}
    if fruit is not None:
        meta["fruit"] = fruit.to_yaml()
    if working_distance is not None:
        meta["working_distance"] = [float(x) for x in working_distance]
    meta["views"] = [view_entry(v) for v in views]
    write_session_yaml(root / "session.yaml", meta)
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
        reader = csv.DictReader(f)
        missing = [k for k in ("id", "x", "y", "z") if k not in (reader.fieldnames or [])]
        if missing:
            raise SessionError(f"{path}: header lacks column(s) {', '.join(missing)} (want id,x,y,z[,a,b,c])")
        for row in reader:
            try:
                c = np.array([float(row["x"]), float(row["y"]), float(row["z"])])
                axes = None
                if row.get("a"):
                    axes = np.array([float(row["a"]), float(row["b"]), float(row["c"])])
            except (KeyError, TypeError, ValueError) as exc:
                raise SessionError(f"{path}: fruit '{row.get('id')}': bad value ({exc})") from None
            out.append(GroundTruthFruit(row["id"], c, axes))
    return out
