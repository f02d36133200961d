"""Chessboard calibration of one camera or a stereo pair (Zhang's method, OpenCV).

The steps: find the inner corners in every image (``findChessboardCorners`` +
``cornerSubPix``), pair left and right images by the number in their file names
(``left01.jpg`` ↔ ``right01.jpg``), calibrate each camera with
``calibrateCameraExtended`` (which also gives the standard deviation of every intrinsic
parameter), then the pair with ``stereoCalibrateExtended`` for ``R, T``
(``X_right = R · X_left + T``).

A low RMS reprojection error alone does not mean the camera is known: when all views show
the board at nearly the same pose the intrinsics are not determined, yet the fit is good.
:func:`degeneracy_issues` checks the parameter standard deviations and the spread of board
orientations and names what is not pinned down.
"""
from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .progress import progress
from .rig import CalibrationError, Camera, StereoRig, save_calibration

# Thresholds of the degeneracy check, chosen by measuring the two shared chessboard sets
# (docs/calibration.md): a well-posed set (OpenCV's 13 stereo pairs) has relative σ of
# fx, fy, cx, cy ≤ 0.5 % and board normals 65° apart; the one-pose webcam set has σ(fx)/fx
# up to 280 % in one camera and board normals within 0.4° in both.
MAX_RELATIVE_STD = 0.05
#: an RMS reprojection error above this (pixels) means the corners or the lens model are wrong
#: (good 640×480 calibrations have 0.1–0.5 px; a corner window too large for the squares gave 9.5)
MAX_RMS_PX = 2.0
MIN_BOARD_SPREAD_DEG = 10.0
MIN_VIEWS = 3

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy")
DISTORTION_NAMES = ("k1", "k2", "p1", "p2", "k3")


class DegenerateCalibrationError(CalibrationError):
    """The views do not determine the camera; the message names the parameters."""


def parse_board(text: str) -> tuple[int, int]:
    """``'9x6'`` → ``(9, 6)``: inner corners per row and per column."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise CalibrationError(f"--board: expected COLSxROWS inner corners like 9x6, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def board_points(board: tuple[int, int], square: float) -> np.ndarray:
    """(cols·rows, 3) float32 corner coordinates on the board plane (z = 0), in the order
    ``findChessboardCorners`` returns them (along a row first), units of ``square``."""
    cols, rows = board
    grid = np.zeros((rows * cols, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    return grid


def subpix_half_window(corners: np.ndarray, board: tuple[int, int]) -> int:
    """Half-size of the ``cornerSubPix`` window: a third of the smallest corner spacing,
    2–11 px.  A window wider than a square pulls corners toward the neighbouring ones
    (measured on OpenCV's 9×6 set: per-camera RMS 0.41 px with 11, 0.18 px with 7)."""
    cols, rows = board
    grid = corners.reshape(rows, cols, 2)
    spacing = min(np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
                  np.linalg.norm(np.diff(grid, axis=1), axis=2).min())
    return int(np.clip(spacing // 3, 2, 11))


def find_corners(gray: np.ndarray, board: tuple[int, int], half_window: int = 0) -> np.ndarray | None:
    """Sub-pixel inner corners (cols·rows, 1, 2) float32 of a greyscale image, or None.

    ``half_window`` 0 picks it from the corner spacing (:func:`subpix_half_window`).
    """
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, board, flags=flags)
    if not found:
        return None
    w = half_window or subpix_half_window(corners, board)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-3)
    refined = cv2.cornerSubPix(gray, corners, (w, w), (-1, -1), criteria)
    return np.asarray(refined, np.float32).reshape(-1, 1, 2)


def image_number(path: Path) -> int | None:
    """The last number in a file's stem (``left07.jpg`` → 7), or None."""
    numbers = re.findall(r"\d+", Path(path).stem)
    return int(numbers[-1]) if numbers else None


def expand_pattern(pattern: str | Path) -> list[Path]:
    """Image files matching a glob (``'DIR/left*.jpg'``) or all images in a folder, sorted."""
    p = Path(pattern).expanduser()
    if p.is_dir():
        files = [f for f in p.iterdir() if f.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")]
    else:
        anchor = Path(p.anchor) if p.is_absolute() else Path(".")
        rel = p.relative_to(anchor) if p.is_absolute() else p
        files = [f for f in anchor.glob(str(rel)) if f.is_file()]
    if not files:
        raise CalibrationError(f"{pattern}: no image files match")
    return sorted(files, key=lambda f: (image_number(f) is None, image_number(f) or 0, f.name))


@dataclass
class CameraCalibration:
    """One camera's calibration and how well the views determine it.

    Attributes
    ----------
    camera : the estimated :class:`Camera` (K in pixels, D in OpenCV order).
    rms : overall RMS reprojection error, pixels.
    per_view_rms : (n,) RMS reprojection error of each view, pixels.
    view_names : (n,) image file names, in the order of ``per_view_rms``.
    std_intrinsics : (n_params,) 1-σ of fx, fy, cx, cy, k1, k2, p1, p2, k3, … (pixels / unitless)
        as ``calibrateCameraExtended`` reports them.
    board_spread_deg : the largest angle between the board normals of two views, degrees.
    rvecs, tvecs : board poses per view (board → camera), Rodrigues / square units.
    """

    camera: Camera
    rms: float
    per_view_rms: np.ndarray
    view_names: list[str]
    std_intrinsics: np.ndarray
    board_spread_deg: float
    rvecs: list[np.ndarray] = field(repr=False)
    tvecs: list[np.ndarray] = field(repr=False)

    @property
    def relative_std(self) -> dict[str, float]:
        """σ / value of fx, fy, cx, cy (NaN σ stays NaN)."""
        K = self.camera.K
        values = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        return {n: float(s / abs(v)) if v else float("inf")
                for n, s, v in zip(INTRINSIC_NAMES, self.std_intrinsics[:4], values)}


@dataclass
class CalibrationResult:
    """What :func:`calibrate` found.

    Attributes
    ----------
    rig : the calibrated rig (``right`` None for a mono calibration).
    left, right : per-camera results.
    rms_stereo : RMS reprojection error of the stereo fit (both cameras, all pairs), pixels.
    rms_stereo_fixed : the same with the per-camera intrinsics held fixed, pixels.
    per_pair_rms : (n, 2) RMS per pair (left, right), pixels.
    pair_names : (n,) ``'left01.jpg+right01.jpg'`` names of the pairs used.
    skipped : (file, reason) for every image left out.
    issues : the degeneracy check's findings (empty when the views pin the rig down).
    stereo_mode : 'refine' (intrinsics refined jointly) or 'fixed'.
    """

    rig: StereoRig
    left: CameraCalibration
    right: CameraCalibration | None = None
    rms_stereo: float | None = None
    rms_stereo_fixed: float | None = None
    per_pair_rms: np.ndarray | None = None
    pair_names: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    issues: list[str] = field(default_factory=list)
    stereo_mode: str = "refine"
    square: float = 1.0
    board: tuple[int, int] = (9, 6)


def _board_spread_deg(rvecs) -> float:
    normals = [cv2.Rodrigues(np.asarray(r, float))[0][:, 2] for r in rvecs]
    if len(normals) < 2:
        return 0.0
    return float(max(np.degrees(np.arccos(np.clip(abs(a @ b), -1, 1)))
                     for a, b in itertools.combinations(normals, 2)))


def calibrate_camera(object_points: list[np.ndarray], image_points: list[np.ndarray],
                     image_size: tuple[int, int], view_names: list[str], flags: int = 0) -> CameraCalibration:
    """Zhang calibration of one camera (``cv2.calibrateCameraExtended``, 5-term distortion)."""
    if len(image_points) < MIN_VIEWS:
        raise DegenerateCalibrationError(
            f"only {len(image_points)} view(s) with the board found ({', '.join(view_names) or 'none'}); "
            f"at least {MIN_VIEWS} at different orientations are needed")
    rms, K, D, rvecs, tvecs, std_int, _, per_view = cv2.calibrateCameraExtended(
        object_points, image_points, image_size, None, None, flags=flags)
    camera = Camera(K, D.ravel(), int(image_size[0]), int(image_size[1]))
    return CameraCalibration(camera, float(rms), per_view.ravel(), list(view_names), std_int.ravel(),
                             _board_spread_deg(rvecs), list(rvecs), list(tvecs))


def stereo_issues(rig: StereoRig, rms_stereo: float, square: float) -> list[str]:
    """Reasons why a stereo fit is not to be used ([] if none): citrusmap's calibration reader
    (:func:`pipeline.rig.load_calibration`) would refuse the rig, or the fit does not match the
    corners."""
    from .rig import MAX_BASELINE_M, MIN_BASELINE_M

    issues = []
    if not rms_stereo <= MAX_RMS_PX:
        issues.append(f"stereo: RMS reprojection error {rms_stereo:.3g} px above {MAX_RMS_PX:g} px: the corners were "
                      f"found badly (blur; a --subpix-window too large for the squares) or the pairs do not match")
    b = rig.baseline
    if not MIN_BASELINE_M <= b <= MAX_BASELINE_M:
        issues.append(f"stereo: baseline {b:.4g} m outside {MIN_BASELINE_M * 1e3:g} mm – {MAX_BASELINE_M:g} m: "
                      f"is --square ({square:g}) in metres?")
    if not rig.left_T_right[0, 3] > 0:  # the right camera's centre, in the left camera's frame
        issues.append("stereo: the 'right' camera sits to the left of the 'left' one (T_x > 0): --left and "
                      "--right look swapped")
    return issues


def degeneracy_issues(cal: CameraCalibration, name: str = "camera",
                      max_relative_std: float = MAX_RELATIVE_STD,
                      min_spread_deg: float = MIN_BOARD_SPREAD_DEG) -> list[str]:
    """Reasons why ``cal``'s views do not pin the intrinsics down ([] if they do).

    Two tests: the 1-σ of fx, fy, cx or cy exceeds ``max_relative_std`` of its value (or is
    NaN: the normal equations are singular), and the board normals of all views lie within
    ``min_spread_deg`` of each other (Zhang's method needs differently tilted views; with one
    pose the focal length trades against distance and distortion without changing the RMS).
    """
    issues = []
    K = cal.camera.K
    values = dict(zip(INTRINSIC_NAMES, (K[0, 0], K[1, 1], K[0, 2], K[1, 2])))
    bad = [(n, values[n], cal.std_intrinsics[i], r) for i, (n, r) in enumerate(cal.relative_std.items())
           if not np.isfinite(r) or r > max_relative_std]
    if bad:
        listed = ", ".join(f"{n} = {v:.2f} ± {s:.2f} px ({100 * r:.0f} %)" for n, v, s, r in bad)
        issues.append(f"{name}: {listed}: standard deviation above {100 * max_relative_std:.0f} % of the value")
    if not cal.rms <= MAX_RMS_PX:
        issues.append(f"{name}: RMS reprojection error {cal.rms:.3g} px above {MAX_RMS_PX:g} px: the corners were "
                      f"found badly (blur; a --subpix-window too large for the squares)")
    if cal.board_spread_deg < min_spread_deg:
        issues.append(f"{name}: the board's orientation varies by only {cal.board_spread_deg:.1f}° across "
                      f"{len(cal.view_names)} views (need ≥ {min_spread_deg:.0f}°; tilt the board "
                      f"30–45° in different directions)")
    return issues


def _collect_corners(paths: list[Path], board, half_window: int, desc: str):
    """{path: corners} for images with the board, the image size, and (file, reason) skips."""
    found, skipped, size = {}, [], None
    for path in progress(paths, desc=desc):
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            skipped.append((str(path), "cannot be read as an image"))
            continue
        this_size = (gray.shape[1], gray.shape[0])
        if size is None:
            size = this_size
        elif this_size != size:
            raise CalibrationError(f"{path}: image is {this_size[0]}×{this_size[1]}, the others {size[0]}×{size[1]}")
        _check_half_window(half_window, this_size, path)
        corners = find_corners(gray, board, half_window)
        if corners is None:
            skipped.append((str(path), f"board {board[0]}x{board[1]} not found"))
        else:
            found[path] = corners
    return found, size, skipped


def _check_half_window(half_window: int, size: tuple[int, int], path: Path) -> None:
    """cornerSubPix fails on a window that does not fit the image; say so by the option's name."""
    largest = (min(size) - 5) // 2
    if half_window > largest:
        raise CalibrationError(f"--subpix-window {half_window} is too large for {path} ({size[0]}×{size[1]}): "
                               f"cornerSubPix needs 2·PX + 5 ≤ {min(size)}, so at most {largest}")


def _require_board(found: dict, paths: list[Path], board, side: str) -> None:
    """No board in any image is most often a wrong --board; name the size looked for."""
    if not found:
        names = ", ".join(p.name for p in paths[:3]) + (", …" if len(paths) > 3 else "")
        raise DegenerateCalibrationError(f"no {board[0]}x{board[1]} chessboard (inner corners) found in "
                                         f"the {len(paths)} {side} image(s) ({names}); check --board")


def _align_symmetric(left: np.ndarray, right: np.ndarray, board) -> np.ndarray:
    """Order the right corners like the left ones.  Boards with cols + rows even look the
    same turned by 180°, so findChessboardCorners may start at opposite corners in the two
    images of a pair; side-by-side cameras see the board the same way round."""
    if (board[0] + board[1]) % 2 == 0:
        lf, rf = left.reshape(-1, 2), right.reshape(-1, 2)
        if (lf[-1] - lf[0]) @ (rf[-1] - rf[0]) < 0:
            return right[::-1].copy()
    return right


def calibrate(left_images: list[Path], right_images: list[Path] | None, board: tuple[int, int],
              square: float = 1.0, stereo_mode: str = "refine", half_window: int = 0) -> CalibrationResult:
    """Calibrate a mono camera (``right_images`` None) or a stereo pair from chessboard images.

    Parameters
    ----------
    left_images, right_images : image files; pairs are matched by the number in the name.
    board : (cols, rows) inner corners.
    square : side of one square, metres (sets the unit of T).
    stereo_mode : 'refine' (``CALIB_USE_INTRINSIC_GUESS``: intrinsics refined jointly with
        R, T) or 'fixed' (``CALIB_FIX_INTRINSIC``: per-camera intrinsics kept).
    half_window : ``cornerSubPix`` half window, pixels; 0 picks it per image.

    Raises
    ------
    CalibrationError
        Too few views, mixed image sizes, unpairable names.  The degeneracy check does not
        raise: its findings are in ``result.issues`` (see :func:`check_result`).
    """
    if square <= 0 or not np.isfinite(square):
        raise CalibrationError(f"--square must be a positive length in metres, got {square}")
    if stereo_mode not in ("refine", "fixed"):
        raise ValueError(f"stereo_mode must be 'refine' or 'fixed', got {stereo_mode!r}")
    # 0 picks the window per image; a negative one is no window (cornerSubPix asserts)
    if not (isinstance(half_window, (int, np.integer)) and half_window >= 0):
        raise CalibrationError(f"--subpix-window must be a whole number of pixels ≥ 0 (0 picks it), "
                               f"got {half_window!r}")
    objp = board_points(board, square)
    left_found, size, skipped = _collect_corners(list(left_images), board, half_window, "corners left")
    if size is None:
        raise CalibrationError(f"{left_images[0]}: none of the left images can be read")
    _require_board(left_found, list(left_images), board, "left")
    left_cal = calibrate_camera([objp] * len(left_found), list(left_found.values()), size,
                                [p.name for p in left_found])
    issues = degeneracy_issues(left_cal, "left camera")
    if right_images is None:
        rig = StereoRig(left=left_cal.camera, right=None)
        return CalibrationResult(rig, left_cal, skipped=skipped, issues=issues, square=square, board=board)

    right_found, right_size, right_skipped = _collect_corners(list(right_images), board, half_window,
                                                              "corners right")
    skipped += right_skipped
    if right_size is not None and right_size != size:
        raise CalibrationError(f"{right_images[0]}: right images are {right_size[0]}×{right_size[1]}, "
                               f"left images {size[0]}×{size[1]}")
    if right_size is None:
        raise CalibrationError(f"{right_images[0]}: none of the right images can be read")
    _require_board(right_found, list(right_images), board, "right")
    right_cal = calibrate_camera([objp] * len(right_found), list(right_found.values()), size,
                                 [p.name for p in right_found])
    issues += degeneracy_issues(right_cal, "right camera")

    pairs = _pair(left_found, right_found, left_images, right_images, skipped)
    if len(pairs) < MIN_VIEWS:
        raise DegenerateCalibrationError(f"only {len(pairs)} image pair(s) with the board found in both "
                                         f"images; at least {MIN_VIEWS} are needed")
    pts_l = [left_found[lp] for lp, _ in pairs]
    pts_r = [_align_symmetric(left_found[lp], right_found[rp], board) for lp, rp in pairs]
    objs = [objp] * len(pairs)
    K1, D1, K2, D2 = left_cal.camera.K, left_cal.camera.D, right_cal.camera.K, right_cal.camera.D
    fixed = cv2.stereoCalibrateExtended(objs, pts_l, pts_r, K1.copy(), D1.copy(), K2.copy(), D2.copy(),
                                        size, None, None, flags=cv2.CALIB_FIX_INTRINSIC)
    chosen = fixed
    if stereo_mode == "refine":
        chosen = cv2.stereoCalibrateExtended(objs, pts_l, pts_r, K1.copy(), D1.copy(), K2.copy(), D2.copy(),
                                             size, None, None,
                                             flags=cv2.CALIB_USE_INTRINSIC_GUESS)
    rms, K1, D1, K2, D2, R, T = chosen[:7]
    rig = StereoRig(left=Camera(K1, D1.ravel(), *size), right=Camera(K2, D2.ravel(), *size),
                    R=R, T=T.ravel())
    issues += stereo_issues(rig, float(rms), square)
    return CalibrationResult(
        rig, left_cal, right_cal, rms_stereo=float(rms), rms_stereo_fixed=float(fixed[0]),
        per_pair_rms=np.asarray(chosen[11]).reshape(-1, 2),
        pair_names=[f"{lp.name}+{rp.name}" for lp, rp in pairs], skipped=skipped, issues=issues,
        stereo_mode=stereo_mode, square=square, board=board)


def _pair(left_found: dict, right_found: dict, left_images, right_images, skipped) -> list[tuple[Path, Path]]:
    """Match left and right images by the number in their names; note the unmatched."""
    def by_number(paths):
        out = {}
        for p in paths:
            n = image_number(p)
            if n is None:
                raise CalibrationError(f"{p}: no number in the file name to pair it with (left01 ↔ right01)")
            if n in out:
                raise CalibrationError(f"{p}: number {n} also in {out[n].name}; cannot pair")
            out[n] = p
        return out

    left_all, right_all = by_number(left_images), by_number(right_images)
    pairs = []
    for n, lp in sorted(left_all.items()):
        rp = right_all.get(n)
        if rp is None:
            skipped.append((str(lp), "no right image with the same number"))
        elif lp in left_found and rp in right_found:
            pairs.append((lp, rp))
        elif lp in left_found:
            skipped.append((str(lp), f"board not found in its pair {rp.name}; left out of the stereo fit"))
        elif rp in right_found:
            skipped.append((str(rp), f"board not found in its pair {lp.name}; left out of the stereo fit"))
    for n, rp in sorted(right_all.items()):
        if n not in left_all:
            skipped.append((str(rp), "no left image with the same number"))
    return pairs


def check_result(result: CalibrationResult) -> None:
    """Raise :class:`DegenerateCalibrationError` listing ``result.issues``, if any."""
    if result.issues:
        raise DegenerateCalibrationError(
            "this calibration cannot be trusted (the views do not pin the camera intrinsics down, or the fit "
            "is poor):\n  " + "\n  ".join(result.issues) +
            "\nRe-take the images with the board tilted 30–45° in several directions, at several distances "
            "and covering the image corners (or pass --force to write the file anyway).")


def save_result(result: CalibrationResult, path: str | Path) -> None:
    """Write ``calibration.yaml`` with the rig and the RMS / σ figures as extra keys."""
    extra = {"square_size": result.square, "rms_left": result.left.rms,
             "std_intrinsics_left": result.left.std_intrinsics[:9]}
    if result.right is not None:
        extra.update(rms_right=result.right.rms, std_intrinsics_right=result.right.std_intrinsics[:9],
                     rms_stereo=result.rms_stereo, rms_stereo_fixed_intrinsics=result.rms_stereo_fixed)
    save_calibration(result.rig, path, extra=extra)


def report(result: CalibrationResult) -> str:
    """A human-readable summary: per-image and overall RMS, parameters with 1-σ, skips, issues."""
    lines = []
    for name, cal in (("left", result.left), ("right", result.right)):
        if cal is None:
            continue
        K, D = cal.camera.K, cal.camera.D
        s = cal.std_intrinsics
        lines.append(f"{name} camera: {len(cal.view_names)} views, RMS {cal.rms:.3f} px, "
                     f"board orientation spread {cal.board_spread_deg:.1f}°")
        for view, e in zip(cal.view_names, cal.per_view_rms):
            lines.append(f"  {view:24s} {e:.3f} px")
        lines.append("  " + "  ".join(f"{n} {v:.2f} ± {sd:.2f}" for n, v, sd in
                                      zip(INTRINSIC_NAMES, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), s[:4])))
        lines.append("  " + "  ".join(f"{n} {v:.4f} ± {sd:.4f}" for n, v, sd in zip(DISTORTION_NAMES, D, s[4:9])))
    if result.right is not None:
        lines.append(f"stereo: {len(result.pair_names)} pairs, RMS {result.rms_stereo:.3f} px "
                     f"({result.stereo_mode}; with intrinsics fixed {result.rms_stereo_fixed:.3f} px)")
        for pair, (el, er) in zip(result.pair_names, result.per_pair_rms):
            lines.append(f"  {pair:32s} left {el:.3f} px  right {er:.3f} px")
        rvec = cv2.Rodrigues(result.rig.R)[0].ravel()
        lines.append(f"  R (Rodrigues, rad) {np.array2string(rvec, precision=5)}")
        lines.append(f"  T {np.array2string(result.rig.T, precision=5)} (square = {result.square:g} m), "
                     f"baseline {result.rig.baseline:.5g}")
    for f, why in result.skipped:
        lines.append(f"skipped {f}: {why}")
    for issue in result.issues:
        lines.append(f"WARNING {issue}")
    return "\n".join(lines)
