"""Hand–eye calibration: where the left camera sits on the robot's tool flange (``tool_T_left``).

The model
---------
At each station ``i`` the robot reports its flange pose ``world_T_tool_i``, and the left camera
sees a chessboard that stays put in the world: ``cv2.solvePnP`` on its corners gives
``left_T_board_i``.  With the unknown mounting ``X = tool_T_left`` and the unknown board
``B = world_T_board``, every station satisfies::

    world_T_tool_i · X · left_T_board_i = B

1. **Closed form**: OpenCV's ``calibrateHandEye`` solves ``AX = XB`` over the stations' relative
   motions by each of its five methods (Tsai, Park, Horaud, Andreff, Daniilidis).  Each answer is
   scored by how far the flange poses it implies (``B · left_T_board_i⁻¹ · X⁻¹``, with ``B``
   averaged over the stations) lie from the reported ones, in units of the flange's σ.
2. **Refinement** by maximum likelihood: the best answer is refined by least squares over ``X``,
   ``B`` and a correction of every station's flange pose, on two kinds of residual: every corner's
   reprojection error over ``corner_sigma_px``, and every flange correction over the robot's
   repeatability ``flange_sigma`` (``scipy.optimize.least_squares``, Huber loss at 3 σ, so one
   station with a bad reading cannot drag the answer).  Both error sources are in the model: a
   refinement on the pixels alone, the flange poses taken as exact, came out 2–10× *worse* than
   the closed forms on simulated captures with 0.5 mm / 0.05° of flange noise, because a flange
   error moves all of a station's corners together and the pixels then pull ``X`` to absorb it.
3. **σ** of ``X`` by the jackknife over stations: the refinement is run again with each station
   left out, and the spread of those answers gives σ.  It holds whether or not the two σ given
   are the true ones (scripts/eval_hand_eye.py measures it).

Rotations of ``X`` and ``B`` are refined as right increments, ``X = X₀ · exp(δ)``, so the
reported σ are along the axes of the camera's own frame (metres, radians).  The stations must
turn the camera about at least two different axes: translations alone, or rotations about one
axis, leave part of ``X`` undetermined (:func:`motion_issues`).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .calibrate import CalibrationError, board_points, find_corners
from .frames import invert_transform, make_transform, rotation_angle, transform_points
from .rig import Camera

#: OpenCV's closed-form methods, by the names the command line takes
METHODS = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
           "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
           "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
#: fewest stations with the board found
MIN_STATIONS = 3
#: the stations' orientations must differ by at least this much (degrees) …
MIN_ROTATION_DEG = 10.0
#: … about axes at least this far apart (degrees)
MIN_AXIS_SPREAD_DEG = 10.0
#: a robot's repeatability of a flange pose, 1-σ per axis (metres, radians): --flange-sigma's default
FLANGE_SIGMA = (0.0005, float(np.radians(0.05)))
#: 1-σ of a chessboard corner found by ``cornerSubPix``, pixels, when it is not estimated
CORNER_SIGMA_PX = 0.2
#: the least corner σ an estimate from the corners' scatter may give, pixels
MIN_CORNER_SIGMA_PX = 0.02
#: Huber scale of the refinement, in σ
HUBER_SIGMAS = 3.0
#: a station whose flange pose is corrected by more than this many σ (the 3-axis norm) is named
OUTLIER_SIGMAS = 4.0


class HandEyeError(CalibrationError):
    """A hand–eye calibration that cannot be made, or a hand–eye file that cannot be read;
    the message names the file, station or key at fault."""


@dataclass
class HandEyeResult:
    """What :func:`solve_hand_eye` found.

    Attributes
    ----------
    tool_T_left : (4, 4) the left camera in the tool-flange frame, metres.
    world_T_board : (4, 4) the board in the world (robot base) frame, metres.
    method : the closed form refined (``'park'``, …), or ``'<method> (not refined)'``.
    rms_px : RMS reprojection error of all corners, pixels, with the flange poses as corrected.
    closed_form_rms_px : RMS reprojection error of each closed form, the flange poses as reported, pixels.
    closed_form_flange_rms : RMS of each closed form's flange residuals, in units of ``flange_sigma``.
    station_rms_px : (n,) RMS per station, pixels (flange poses as corrected).
    flange_correction : (n, 2) per station, how far the refinement moved the reported flange pose:
        metres and radians.  A station far beyond ``flange_sigma`` had a bad reading.
    stations : (n,) station names (the poses' view ids), in the order of ``station_rms_px``.
    sigma_t : (3,) 1-σ of ``tool_T_left``'s translation along the camera's axes, metres
        (jackknife over stations; NaN when not refined or with only :data:`MIN_STATIONS`).
    sigma_r : (3,) 1-σ of its rotation about the camera's x, y, z axes, radians.
    skipped : (station, reason) for every station left out.
    issues : :func:`motion_issues` of the stations used (empty when they pin ``X`` down).
    outliers : stations whose flange pose the refinement moved by more than
        :data:`OUTLIER_SIGMAS` × its σ (in translation or rotation): a bad reading, which the Huber
        loss kept from dragging the answer, but worth taking again.
    corner_sigma_px : the corner σ the refinement used, pixels (given, or estimated).
    refined : whether the closed form was refined (False: ``--no-refine``, or degenerate stations).
    """

    tool_T_left: np.ndarray
    world_T_board: np.ndarray
    method: str
    rms_px: float
    closed_form_rms_px: dict[str, float]
    closed_form_flange_rms: dict[str, float]
    station_rms_px: np.ndarray
    flange_correction: np.ndarray
    stations: list[str]
    sigma_t: np.ndarray
    sigma_r: np.ndarray
    skipped: list[tuple[str, str]] = field(default_factory=list)
    issues: list[str] = field(default_factory=list)
    outliers: list[str] = field(default_factory=list)
    corner_sigma_px: float = float("nan")
    refined: bool = False


def _mean_rotation(rotations) -> np.ndarray:
    """Chordal L2 mean of rotation matrices (the nearest rotation to their sum)."""
    u, _, vt = np.linalg.svd(np.sum(rotations, axis=0))
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


def motion_issues(world_T_tool: list[np.ndarray]) -> list[str]:
    """Why the stations do not determine ``tool_T_left`` ([] if they do).

    Needs at least :data:`MIN_STATIONS` stations, two of them turned at least
    :data:`MIN_ROTATION_DEG` apart, and relative rotations about axes at least
    :data:`MIN_AXIS_SPREAD_DEG` apart (rotations about one axis leave the mounting's offset
    along that axis undetermined).
    """
    n = len(world_T_tool)
    if n < MIN_STATIONS:
        return [f"only {n} station(s); at least {MIN_STATIONS} at different orientations are needed"]
    axes, largest = [], 0.0
    for a, b in itertools.combinations(world_T_tool, 2):
        R = a[:3, :3].T @ b[:3, :3]
        angle = rotation_angle(R)
        largest = max(largest, angle)
        if angle >= np.radians(MIN_ROTATION_DEG / 2):
            axes.append(cv2.Rodrigues(R)[0].ravel() / angle)
    issues = []
    if np.degrees(largest) < MIN_ROTATION_DEG:
        issues.append(f"the flange turned at most {np.degrees(largest):.1f}° between stations; turn it by "
                      f"at least {MIN_ROTATION_DEG:g}° (tilt the camera left, right, up and down)")
        return issues
    spread = 0.0
    if len(axes) >= 2:
        A = np.array(axes)
        spread = float(np.degrees(np.arccos(np.clip(np.abs(A @ A.T).min(), 0.0, 1.0))))
    if spread < MIN_AXIS_SPREAD_DEG:
        issues.append(f"the flange turned about one axis only (axes within {spread:.1f}° of each other); "
                      f"turn it about at least two (spread ≥ {MIN_AXIS_SPREAD_DEG:g}°), or the camera's offset "
                      f"along that axis is not determined")
    return issues


def board_pose(camera: Camera, corners: np.ndarray, object_points: np.ndarray) -> np.ndarray:
    """``left_T_board`` (4, 4) from a board's corners (N, 1, 2) in raw pixels (``cv2.solvePnP``)."""
    ok, rvec, tvec = cv2.solvePnP(object_points, corners, camera.K, camera.D, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise HandEyeError("solvePnP found no board pose")
    return make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())


def _project(camera, object_points, left_T_board) -> np.ndarray:
    """(N, 2) raw pixels of the board's corners (N, 3) seen from ``left_T_board``."""
    return camera.project(transform_points(left_T_board, object_points))


def _sigma_scale(flange_sigma) -> np.ndarray:
    """(6,) σ of a flange pose in the order of :func:`_log`: rotation (rad) ×3, then translation (m) ×3."""
    t, r = (float(x) for x in flange_sigma)
    return np.array([r, r, r, t, t, t])


def _log(T: np.ndarray) -> np.ndarray:
    """(6,) rotation vector (rad) and translation (m) of a small transform."""
    return np.concatenate([cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3]])


def _increment(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    return T @ make_transform(cv2.Rodrigues(np.asarray(d[:3], float))[0], d[3:])


def _board_from_stations(world_T_tool, left_T_board, X) -> np.ndarray:
    boards = [T @ X @ L for T, L in zip(world_T_tool, left_T_board)]
    return make_transform(_mean_rotation([b[:3, :3] for b in boards]), np.mean([b[:3, 3] for b in boards], axis=0))


def _flange_residuals(world_T_tool, left_T_board, X, B, flange_sigma) -> np.ndarray:
    """(n, 6) the flange poses ``X`` and ``B`` imply against the reported ones, in units of σ."""
    X_inv = invert_transform(X)
    scale = _sigma_scale(flange_sigma)
    return np.array([_log(invert_transform(T) @ B @ invert_transform(L) @ X_inv) / scale
                     for T, L in zip(world_T_tool, left_T_board)])


def _refine(camera, object_points, observed, world_T_tool, X0, B0, flange_sigma, corner_sigma_px):
    """Maximum-likelihood ``X``, ``B`` and per-station flange corrections (the module's step 2).

    Parameters: increments of ``X`` and ``B`` (6 each), then one flange correction per station (6
    each).  A station's residuals (its corners' pixels and its correction) depend on ``X``, ``B``
    and its own correction only, so the Jacobian is found by differences in 12 + 6 steps, the
    corrections of all stations stepped together, and the trust region is solved exactly: the
    iterative solver of a sparse problem crawled when the corner σ is small (thousands of steps).
    """
    from scipy.optimize import least_squares

    n, m = len(world_T_tool), len(object_points)
    scale = _sigma_scale(flange_sigma)
    per_station = 2 * m + 6
    tools = [np.asarray(T, float) for T in world_T_tool]

    def station_residuals(X, B, deltas) -> np.ndarray:
        out = np.empty((n, per_station))
        for i, T in enumerate(tools):
            pred = _project(camera, object_points, invert_transform(_increment(T, deltas[i]) @ X) @ B)
            out[i, :2 * m] = ((pred - observed[i]) / corner_sigma_px).ravel()
            out[i, 2 * m:] = deltas[i] / scale
        return out

    def unpack(p):
        return _increment(X0, p[:6]), _increment(B0, p[6:12]), p[12:].reshape(n, 6)

    def residuals(p):
        return station_residuals(*unpack(p)).ravel()

    def jacobian(p):
        X, B, deltas = unpack(p)
        base = station_residuals(X, B, deltas)
        J = np.zeros((n, per_station, 12 + 6 * n))
        h = 1e-7  # metres and radians: far below any σ, far above round-off
        for k in range(12):
            q = p.copy()
            q[k] += h
            J[:, :, k] = (station_residuals(*unpack(q)) - base) / h
        for k in range(6):
            stepped = deltas.copy()
            stepped[:, k] += h
            column = (station_residuals(X, B, stepped) - base) / h
            J[np.arange(n), :, 12 + 6 * np.arange(n) + k] = column
        return J.reshape(n * per_station, 12 + 6 * n)

    fit = least_squares(residuals, np.zeros(12 + 6 * n), jac=jacobian, loss="huber", f_scale=HUBER_SIGMAS,
                        tr_solver="exact", x_scale=np.tile(scale, 2 + n))
    X, B, deltas = unpack(fit.x)
    return X, B, deltas


def solve_hand_eye(camera: Camera, object_points: np.ndarray, image_points: list[np.ndarray],
                   world_T_tool: list[np.ndarray], stations: list[str] | None = None,
                   method: str = "auto", refine: bool = True, flange_sigma=FLANGE_SIGMA,
                   corner_sigma_px: float | None = None) -> HandEyeResult:
    """``tool_T_left`` from board corners seen at flange poses (see the module's docstring).

    Parameters
    ----------
    camera : the left camera (K, D).
    object_points : (N, 3) board corners in the board frame, metres (:func:`board_points`).
    image_points : per station, (N, 1, 2) the corners found, raw pixels.
    world_T_tool : per station, (4, 4) the flange pose the robot reported.
    stations : station names (default ``'0'``, ``'1'``, …).
    method : a key of :data:`METHODS`, or ``'auto'``: every one, the best by its flange residuals.
    refine : refine the closed form by maximum likelihood (the module's step 2).
    flange_sigma : (metres, radians) the robot's 1-σ per axis of a flange pose.
    corner_sigma_px : 1-σ of a found corner, pixels; None: estimated from the corners' scatter
        about each station's own board pose (``solvePnP``'s residual, 6 of each station's
        degrees of freedom taken off).
    """
    n = len(image_points)
    if n != len(world_T_tool):
        raise HandEyeError(f"{n} stations with corners but {len(world_T_tool)} flange poses")
    stations = [str(i) for i in range(n)] if stations is None else list(stations)
    if n < MIN_STATIONS:
        raise HandEyeError(f"only {n} station(s) with the board found; at least {MIN_STATIONS} are needed")
    if method != "auto" and method not in METHODS:
        raise HandEyeError(f"method {method!r}: expected auto or one of {', '.join(METHODS)}")
    if not (np.all(np.asarray(flange_sigma, float) > 0) and (corner_sigma_px is None or corner_sigma_px > 0)):
        raise HandEyeError(f"flange σ {tuple(flange_sigma)} and corner σ {corner_sigma_px}: must be > 0")
    object_points = np.asarray(object_points, np.float64).reshape(-1, 3)
    observed = np.array([np.asarray(c, float).reshape(-1, 2) for c in image_points])
    world_T_tool = [np.asarray(T, float) for T in world_T_tool]
    left_T_board = [board_pose(camera, c, object_points) for c in image_points]
    if corner_sigma_px is None:  # the corners' own scatter about each station's board pose
        r2 = sum(float(np.sum((_project(camera, object_points, L) - o) ** 2)) for L, o in zip(left_T_board, observed))
        corner_sigma_px = max(np.sqrt(r2 / (n * (observed[0].size - 6))), MIN_CORNER_SIGMA_PX)

    def reprojection_rms(tools, X, B) -> np.ndarray:
        pred = np.array([_project(camera, object_points, invert_transform(T @ X) @ B) for T in tools])
        return np.sqrt(np.mean(np.sum((pred - observed) ** 2, axis=2), axis=1))

    candidates, flange_rms, pixel_rms = {}, {}, {}
    for name in (METHODS if method == "auto" else [method]):
        R, t = cv2.calibrateHandEye([T[:3, :3] for T in world_T_tool], [T[:3, 3].reshape(3, 1) for T in world_T_tool],
                                    [L[:3, :3] for L in left_T_board], [L[:3, 3].reshape(3, 1) for L in left_T_board],
                                    method=METHODS[name])
        X = make_transform(R, t.ravel())
        if not np.all(np.isfinite(X)):
            continue
        B = _board_from_stations(world_T_tool, left_T_board, X)
        candidates[name] = (X, B)
        flange_rms[name] = float(np.sqrt(np.mean(_flange_residuals(world_T_tool, left_T_board, X, B, flange_sigma) ** 2)))
        pixel_rms[name] = float(np.sqrt(np.mean(reprojection_rms(world_T_tool, X, B) ** 2)))
    if not candidates:
        raise HandEyeError("no closed-form method gave a finite answer: check the flange poses' units (metres)")
    best = min(flange_rms, key=flange_rms.get)
    X, B = candidates[best]
    label, tools, refined = f"{best} (not refined)", world_T_tool, False
    deltas = np.zeros((n, 6))
    sigma_t = sigma_r = np.full(3, np.nan)
    issues = motion_issues(world_T_tool)
    if refine and issues:
        # stations that leave X undetermined leave the refinement a flat valley to wander along
        label = f"{best} (not refined: the stations are degenerate)"
    elif refine:
        X, B, deltas = _refine(camera, object_points, observed, world_T_tool, X, B, flange_sigma, corner_sigma_px)
        label, tools, refined = best, [_increment(T, d) for T, d in zip(world_T_tool, deltas)], True
        if n > MIN_STATIONS:
            # jackknife: X with each station left out, as increments in X's own frame
            X_inv, d = invert_transform(X), []
            for i in range(n):
                keep = np.delete(np.arange(n), i)
                Xi, _, _ = _refine(camera, object_points, observed[keep], [world_T_tool[k] for k in keep],
                                   X, B, flange_sigma, corner_sigma_px)
                d.append(_log(X_inv @ Xi))
            d = np.array(d)
            sd = np.sqrt((n - 1) / n * np.sum((d - d.mean(axis=0)) ** 2, axis=0))
            sigma_r, sigma_t = sd[:3], sd[3:]
    per_station = reprojection_rms(tools, X, B)
    correction = np.column_stack([np.linalg.norm(deltas[:, 3:], axis=1), np.linalg.norm(deltas[:, :3], axis=1)])
    limit = OUTLIER_SIGMAS * np.sqrt(3.0) * np.asarray(flange_sigma, float)
    outliers = [f"{name}: flange pose corrected by {1e3 * dt:.2f} mm and {np.degrees(dr):.3f}° (σ {1e3 * flange_sigma[0]:g} mm, "
                f"{np.degrees(flange_sigma[1]):g}°): a bad reading, or the board moved; take it again or leave it out"
                for name, (dt, dr) in zip(stations, correction) if dt > limit[0] or dr > limit[1]]
    return HandEyeResult(X, B, label, float(np.sqrt(np.mean(per_station ** 2))), pixel_rms, flange_rms, per_station,
                         correction, stations, np.asarray(sigma_t), np.asarray(sigma_r),
                         issues=issues, outliers=outliers, corner_sigma_px=float(corner_sigma_px),
                         refined=refined)


def calibrate_hand_eye(images: list[Path], poses, camera: Camera, board: tuple[int, int], square: float,
                       method: str = "auto", refine: bool = True, half_window: int = 0,
                       flange_sigma=FLANGE_SIGMA, corner_sigma_px: float | None = None) -> HandEyeResult:
    """Hand–eye calibration from left images of a still chessboard and the flange pose of each.

    Parameters
    ----------
    images : left image paths; the i-th is paired with ``poses[i]``.
    poses : :class:`pipeline.poses_io.PoseRow` per image, the flange's ``world_T_tool`` as the
        robot reported it (the rows' ``world_T_left`` field holds it).
    camera : the left camera's calibration.
    board, square : inner corners (cols, rows) and the side of a square, metres.
    method, refine, flange_sigma, corner_sigma_px : as :func:`solve_hand_eye`.
    half_window : ``cornerSubPix`` half window (0: from the corner spacing).

    Raises
    ------
    HandEyeError when the images and poses do not pair up, an image cannot be read or has
    another size than the calibration's, or fewer than :data:`MIN_STATIONS` images show the board.
    """
    images = [Path(p) for p in images]
    if len(images) != len(poses):
        raise HandEyeError(f"{len(images)} images but {len(poses)} flange poses: each station needs one of each "
                           f"(the i-th image, in file-name order, goes with the i-th row)")
    object_points = board_points(board, square)
    found, tools, names, skipped = [], [], [], []
    for path, row in zip(images, poses):
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise HandEyeError(f"{path}: cannot read the image")
        if (gray.shape[1], gray.shape[0]) != (camera.width, camera.height):
            raise HandEyeError(f"{path}: {gray.shape[1]}×{gray.shape[0]} px, but the calibration is for "
                               f"{camera.width}×{camera.height}")
        corners = find_corners(gray, board, half_window)
        if corners is None:
            skipped.append((path.name, f"no {board[0]}x{board[1]} board found"))
            continue
        found.append(corners)
        tools.append(row.world_T_left)
        names.append(f"{row.view} ({path.name})")
    if len(found) < MIN_STATIONS:
        raise HandEyeError(f"the board was found in {len(found)} of {len(images)} images; at least "
                           f"{MIN_STATIONS} are needed (is --board the count of inner corners?)")
    result = solve_hand_eye(camera, object_points, found, tools, names, method=method, refine=refine,
                            flange_sigma=flange_sigma, corner_sigma_px=corner_sigma_px)
    result.skipped = skipped
    return result


def tool_T_left_numbers(T: np.ndarray) -> str:
    """``tx,ty,tz,qw,qx,qy,qz`` of a transform, as ``citrusmap make-session --tool-T-left`` takes it."""
    from .frames import matrix_to_quaternion

    return ",".join(f"{x:.6f}" for x in T[:3, 3]) + "," + ",".join(f"{x:.9f}" for x in matrix_to_quaternion(T[:3, :3]))


def save_hand_eye(result: HandEyeResult, path, calibration: str | None = None, flange_sigma=None) -> None:
    """Write ``tool_T_left`` and how it was found as an OpenCV YAML file (docs/calibration.md)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise HandEyeError(f"{path}: cannot write")
    fs.write("tool_T_left", result.tool_T_left)
    fs.write("world_T_board", result.world_T_board)
    fs.write("sigma_t_m", result.sigma_t.reshape(1, 3))
    fs.write("sigma_r_rad", result.sigma_r.reshape(1, 3))
    fs.write("rms_px", result.rms_px)
    if np.isfinite(result.corner_sigma_px):
        fs.write("corner_sigma_px", result.corner_sigma_px)
    if flange_sigma is not None:
        fs.write("flange_sigma", np.asarray(flange_sigma, float).reshape(1, 2))
    fs.write("stations", len(result.stations))
    fs.write("method", result.method)
    if calibration:
        fs.write("calibration", str(calibration))
    fs.release()


def load_hand_eye(path) -> np.ndarray:
    """``tool_T_left`` (4, 4) from a file :func:`save_hand_eye` wrote.

    Raises
    ------
    HandEyeError naming the file and key: missing file or key, not 4×4, not a rigid transform.
    """
    path = Path(path)
    if not path.is_file():
        raise HandEyeError(f"{path}: no such hand-eye file")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise HandEyeError(f"{path}: not an OpenCV YAML/XML file ({str(exc).strip().splitlines()[-1]})") from None
    node = fs.getNode("tool_T_left")
    T = None if node.empty() else node.mat()
    fs.release()
    if T is None:
        raise HandEyeError(f"{path}: key 'tool_T_left' missing (a 4x4 !!opencv-matrix)")
    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise HandEyeError(f"{path}: key 'tool_T_left' must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise HandEyeError(f"{path}: key 'tool_T_left' is not a rigid transform (rotation block not "
                           f"orthonormal with determinant +1, or last row not 0 0 0 1)")
    return T
