"""A chessboard seen by a camera on a robot's flange: images and flange poses for hand–eye calibration.

:func:`render_board` draws a flat chessboard through a camera's lens (its distortion included:
every pixel's ray is cut with the board's plane, 3 × 3 rays a pixel for anti-aliased edges).
:func:`simulate_hand_eye_capture` moves a camera mounted on a flange (``tool_T_left``) through
stations around a board fixed in the world and writes what a rig would record for
``citrusmap calibrate-hand-eye``: the left images, the flange poses as the robot reports them
(with its repeatability as noise), the rig's calibration and the true mounting.

Board frame: origin at the first inner corner, x along a row of inner corners, y down the
columns, z into the board (the order of :func:`pipeline.calibrate.board_points`).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..frames import invert_transform, look_at, make_transform
from ..rig import Camera, StereoRig
from .render import pixel_rays

#: supersampling of :func:`render_board` per axis (3 × 3 rays a pixel)
SUPERSAMPLE = 3
#: the truth file of a simulated capture
TRUTH_FILE = "ground_truth_hand_eye.yaml"
#: the flange poses file of a simulated capture (header of :mod:`pipeline.poses_io`)
FLANGE_POSES_FILE = "flange_poses.csv"


@functools.lru_cache(maxsize=2)
def _supersampled_rays(K_bytes: bytes, D_bytes: bytes, w: int, h: int) -> np.ndarray:
    """Unit rays (H·s · W·s, 3) through the sub-pixel samples of every pixel (cached: the
    undistortion of 2.8 million points is most of a drawing's cost)."""
    s = SUPERSAMPLE
    # sample centres tile each pixel evenly (pixel centres at integer coordinates)
    first = 0.5 / s - 0.5
    u, v = np.meshgrid(np.arange(w * s) / s + first, np.arange(h * s) / s + first)
    rays = pixel_rays(np.frombuffer(K_bytes).reshape(3, 3), np.frombuffer(D_bytes),
                      np.column_stack([u.ravel(), v.ravel()]))
    rays = rays.astype(np.float32)
    rays.setflags(write=False)
    return rays


def render_board(camera: Camera, cam_T_board: np.ndarray, board: tuple[int, int], square: float,
                 margin_squares: float = 1.0, noise_sigma: float = 1.0, seed: int = 0) -> np.ndarray:
    """A greyscale (H, W) uint8 image of a chessboard through ``camera``.

    Parameters
    ----------
    camera : the camera (K, D, size).
    cam_T_board : (4, 4) the board in the camera frame.
    board : inner corners (cols, rows); the board has (cols + 1) × (rows + 1) squares.
    square : side of a square, metres.
    margin_squares : white border around the squares, in squares.
    noise_sigma : Gaussian pixel noise, grey levels.
    seed : noise seed.
    """
    cols, rows = board
    w, h, s = camera.width, camera.height, SUPERSAMPLE
    rays = _supersampled_rays(np.ascontiguousarray(camera.K, float).tobytes(),
                              np.ascontiguousarray(camera.D, float).tobytes(), w, h)
    # a ray's point at depth λ has board coordinates Rᵀ(λ·ray − t): its z_b is 0 on the board
    R, t = np.asarray(cam_T_board[:3, :3], float), np.asarray(cam_T_board[:3, 3], float)
    along = rays @ R.astype(np.float32)  # (N, 3): the ray's components along the board's axes
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.float32(t @ R[:, 2]) / along[:, 2]
        x = (depth * along[:, 0] - np.float32(t @ R[:, 0])) / np.float32(square)
        y = (depth * along[:, 1] - np.float32(t @ R[:, 1])) / np.float32(square)
    hit = np.isfinite(depth) & (depth > 0)
    # squares run from -1 to cols (x) and -1 to rows (y); the corner (0, 0) is the first inner one
    inside = hit & (x >= -1) & (x < cols) & (y >= -1) & (y < rows)
    m = margin_squares
    on_board = hit & (x >= -1 - m) & (x < cols + m) & (y >= -1 - m) & (y < rows + m)
    dark = inside & ((np.floor(x).astype(np.int64) + np.floor(y).astype(np.int64)) % 2 == 0)
    grey = np.where(on_board, np.float32(225.0), np.float32(110.0))
    grey[dark] = 25.0
    image = grey.reshape(h * s, w * s)
    image = image.reshape(h, s, w, s).mean(axis=(1, 3))
    rng = np.random.default_rng(seed)
    image = image + rng.normal(0.0, noise_sigma, image.shape)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


@dataclass
class HandEyeCapture:
    """What :func:`simulate_hand_eye_capture` made (all transforms (4, 4), metres).

    Attributes
    ----------
    images : left image paths, station order.
    poses_csv : the flange poses as reported (true poses with the robot's repeatability added).
    calibration : the rig's calibration file.
    tool_T_left : the true mounting of the left camera on the flange.
    world_T_board : the true board.
    world_T_tool : the true flange poses.
    """

    images: list[Path]
    poses_csv: Path
    calibration: Path
    tool_T_left: np.ndarray
    world_T_board: np.ndarray
    world_T_tool: list[np.ndarray]


#: a camera 12 cm in front of the flange, 4 cm off its axis and tilted 8°: a typical eye-in-hand mount
DEFAULT_TOOL_T_LEFT = make_transform(cv2.Rodrigues(np.radians([3.0, -8.0, 90.0]))[0], [0.04, -0.015, 0.12])


def _station(rng, world_T_board, board_centre, distance, tilt_deg, roll_deg) -> np.ndarray:
    """``world_T_left`` of a camera looking at the board centre from a tilted direction."""
    n = world_T_board[:3, :3] @ np.array([0.0, 0.0, -1.0])  # the board's face points -z_b
    a, b = np.radians(rng.uniform(-tilt_deg, tilt_deg, 2))
    axis_u = world_T_board[:3, :3][:, 0]
    axis_v = world_T_board[:3, :3][:, 1]
    d = n * np.cos(a) * np.cos(b) + axis_u * np.sin(a) + axis_v * np.sin(b) * np.cos(a)
    d /= np.linalg.norm(d)
    target = board_centre + rng.normal(0.0, 0.01, 3)
    world_T_left = look_at(target + d * distance, target)
    roll = cv2.Rodrigues(np.array([0.0, 0.0, np.radians(rng.uniform(-roll_deg, roll_deg))]))[0]
    world_T_left[:3, :3] = world_T_left[:3, :3] @ roll
    return world_T_left


def simulate_hand_eye_capture(out, rig: StereoRig, n_stations: int = 15, seed: int = 0,
                              tool_T_left: np.ndarray | None = None, board: tuple[int, int] = (9, 6),
                              square: float = 0.03, distance_m: tuple[float, float] = (0.45, 0.75),
                              tilt_deg: float = 30.0, roll_deg: float = 40.0,
                              flange_sigma: tuple[float, float] = (0.0005, np.radians(0.05)),
                              overwrite: bool = False) -> HandEyeCapture:
    """Write a simulated hand–eye capture into ``out`` and return what it holds.

    ``out`` gets ``left/station_NNN.png``, ``flange_poses.csv`` (:mod:`pipeline.poses_io`),
    ``calibration.yaml`` and ``ground_truth_hand_eye.yaml`` (the true ``tool_T_left`` and
    ``world_T_board``).  Stations whose board would not lie wholly inside the image are drawn
    again; the flange poses get Gaussian noise of ``flange_sigma`` (metres, radians per axis),
    a robot's repeatability.  A folder that holds anything is refused unless ``overwrite``, which
    replaces an earlier capture's files there (its images included) and keeps everything else.
    """
    from ..poses_io import write_poses_csv
    from ..rig import save_calibration
    from .writer import prepare_output

    out = prepare_output(Path(out), overwrite, outputs=(FLANGE_POSES_FILE, "calibration.yaml", TRUTH_FILE))
    rng = np.random.default_rng(seed)
    tool_T_left = DEFAULT_TOOL_T_LEFT if tool_T_left is None else np.asarray(tool_T_left, float)
    cols, rows = board
    # the board stands upright 1 m in front of the robot base (world z up), its face towards the
    # base: x_b along world x, y_b down (-z), z_b into the board (+y)
    world_T_board = make_transform(np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]), [-0.12, 1.0, 1.2])
    centre = world_T_board[:3, :3] @ np.array([(cols - 1) * square / 2, (rows - 1) * square / 2, 0.0]) \
        + world_T_board[:3, 3]
    corners_board = np.zeros(((cols + 2) * (rows + 2), 3))
    gx, gy = np.meshgrid(np.arange(-1, cols + 1), np.arange(-1, rows + 1))
    corners_board[:, 0], corners_board[:, 1] = gx.ravel() * square, gy.ravel() * square
    cam = rig.left
    images, world_T_tool, reported_poses = [], [], []
    while len(images) < n_stations:
        world_T_left = _station(rng, world_T_board, centre, rng.uniform(*distance_m), tilt_deg, roll_deg)
        left_T_board = invert_transform(world_T_left) @ world_T_board
        p = corners_board @ left_T_board[:3, :3].T + left_T_board[:3, 3]
        uv = cam.project(p)
        margin = 10
        if np.any(p[:, 2] <= 0) or uv[:, 0].min() < margin or uv[:, 1].min() < margin or \
                uv[:, 0].max() > cam.width - margin or uv[:, 1].max() > cam.height - margin:
            continue
        i = len(images)
        path = out / "left" / f"station_{i:03d}.png"
        cv2.imwrite(str(path), render_board(cam, left_T_board, board, square, seed=seed * 1000 + i))
        w_T_tool = world_T_left @ invert_transform(tool_T_left)
        reported = w_T_tool.copy()
        reported[:3, 3] += rng.normal(0.0, flange_sigma[0], 3)
        reported[:3, :3] = reported[:3, :3] @ cv2.Rodrigues(rng.normal(0.0, flange_sigma[1], 3))[0]
        images.append(path)
        world_T_tool.append(w_T_tool)
        reported_poses.append((f"station_{i:03d}", reported))
    poses_csv = write_poses_csv(out / FLANGE_POSES_FILE, reported_poses)
    calibration = out / "calibration.yaml"
    save_calibration(rig, calibration)
    fs = cv2.FileStorage(str(out / TRUTH_FILE), cv2.FILE_STORAGE_WRITE)
    fs.write("tool_T_left", tool_T_left)
    fs.write("world_T_board", world_T_board)
    fs.write("board", f"{cols}x{rows}")
    fs.write("square", float(square))
    fs.release()
    return HandEyeCapture(images, poses_csv, calibration, tool_T_left, world_T_board, world_T_tool)
