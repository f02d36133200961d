"""A session folder from what a rig records: image files, a calibration and a poses CSV.

A real rig leaves its images in folders and its poses in a log. :func:`assemble_session` pairs
them (the i-th left image, the i-th right image and the i-th pose; ``citrusmap make-session``
orders the images by file name, numbers by value, as ``citrusmap calibrate`` does), checks every image against the calibration before it writes anything, copies the
images into the session's ``left/`` and ``right/`` (images already there stay where they are)
and writes ``calibration.yaml`` and ``session.yaml`` (docs/session-format.md).

The poses are the left camera's (``world_T_left``), or, with ``tool_T_left``, the tool flange's
as a robot reports it: then ``world_T_left = world_T_tool · tool_T_left``, the camera's mounting
on the flange from a hand–eye calibration (``citrusmap calibrate-hand-eye``, :mod:`pipeline.hand_eye`).
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from .poses_io import PoseRow
from .rig import load_calibration
from .session import (FruitPrior, PoseSigma, SessionError, check_image, load_session, parse_working_distance,
                      write_session)


def assemble_session(out, calibration, left_images, poses: list[PoseRow], right_images=None,
                     pose_sigma: PoseSigma | None = None, tool_T_left: np.ndarray | None = None,
                     fruit: FruitPrior | None = None, working_distance=None, overwrite: bool = False):
    """Write a session folder and return it as :func:`pipeline.session.load_session` reads it.

    Parameters
    ----------
    out : session folder (created if absent).
    calibration : path of an OpenCV calibration file (``citrusmap calibrate`` writes one).
    left_images, right_images : image paths, paired in the order given (right None: a mono session).
    poses : one :class:`~pipeline.poses_io.PoseRow` a view, in view order; their ids become the views'.
    pose_sigma : the poses' 1-σ (None: taken as exact).
    tool_T_left : (4, 4) the left camera in the tool-flange frame, when ``poses`` are the flange's.
    fruit, working_distance : the session's ``fruit`` and ``working_distance`` keys (None: left out).
    overwrite : replace an existing ``session.yaml`` in ``out``.

    Raises
    ------
    SessionError (or CalibrationError) naming the file or value at fault; nothing is written then.
    """
    out = Path(out)
    calibration = Path(calibration)
    if (out / "session.yaml").exists() and not overwrite:
        raise SessionError(f"{out / 'session.yaml'}: exists; pass overwrite (--overwrite) to replace it")
    rig = load_calibration(calibration)
    left = [Path(p) for p in left_images]
    right = None if right_images is None else [Path(p) for p in right_images]
    if not left:
        raise SessionError("no left images given")
    if right is not None:
        if rig.right is None:
            raise SessionError(f"{calibration}: has no right camera, but right images were given")
        if len(right) != len(left):
            raise SessionError(f"{len(left)} left images but {len(right)} right images: each view needs one of each")
    if len(poses) != len(left):
        raise SessionError(f"{len(left)} left images but {len(poses)} poses: one pose a view, in the images' order")
    if working_distance is not None:
        working_distance = parse_working_distance(list(working_distance), "working distance")  # checked, as read
    # every image checked against the calibration before anything is written
    for k, row in enumerate(poses):
        check_image(left[k], row.view, "left", rig.image_size, calibration)
        if right is not None:
            check_image(right[k], row.view, "right", rig.image_size, calibration)
    placed_left = _placements(out, "left", left)
    placed_right = None if right is None else _placements(out, "right", right)

    views = []
    for k, row in enumerate(poses):
        T = np.asarray(row.world_T_left, float)
        if tool_T_left is not None:
            T = T @ np.asarray(tool_T_left, float)
        views.append({"id": row.view, "left": placed_left[k][1], "world_T_left": T, "stamp": row.stamp,
                      "pose_sigma": pose_sigma, "right": None if placed_right is None else placed_right[k][1]})
    out.mkdir(parents=True, exist_ok=True)
    for source, relative in placed_left + (placed_right or []):
        target = out / relative
        if source.resolve() != target.resolve():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    write_session(out, rig, views, fruit=fruit, working_distance=working_distance)
    return load_session(out)


def _placements(out: Path, folder: str, images: list[Path]) -> list[tuple[Path, str]]:
    """(source, path relative to ``out``) of each image: one already inside ``out`` stays there,
    the others go to ``out/folder/`` under their file names, which must then differ."""
    root = out.resolve()
    placed, names = [], {}
    for path in images:  # those in place first: a copy must not land on one of them
        resolved = path.resolve()
        if resolved.is_relative_to(root):
            names[resolved.relative_to(root).as_posix()] = path
    for path in images:
        resolved = path.resolve()
        if resolved.is_relative_to(root):
            placed.append((path, resolved.relative_to(root).as_posix()))
            continue
        relative = f"{folder}/{path.name}"
        if relative in names:
            raise SessionError(f"{path} and {names[relative]}: both would be copied to {out / relative}; "
                               f"rename one")
        names[relative] = path
        placed.append((path, relative))
    return placed
