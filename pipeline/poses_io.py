"""The poses CSV: one pose ``world_T_left`` a line, as a robot's log or the simulator writes it.

Header ``view,tx,ty,tz,qw,qx,qy,qz`` and optionally ``stamp``: the view id, the translation in
metres and the unit quaternion (w x y z) of the left camera in the world, and a time in seconds.
The simulator writes its true poses in this format (``ground_truth_poses.csv``), and
``citrusmap make-session`` reads a rig's poses from it.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import CitrusmapError
from .frames import make_transform, matrix_to_quaternion, quaternion_to_matrix

POSES_HEADER = ("view", "tx", "ty", "tz", "qw", "qx", "qy", "qz")
OPTIONAL_COLUMNS = ("stamp",)
#: |‖q‖ − 1| accepted (then renormalised), as in session.yaml
QUATERNION_TOLERANCE = 1e-3


class PosesFileError(CitrusmapError):
    """A poses CSV that cannot be read: the message names the file, line and column."""


@dataclass
class PoseRow:
    view: str
    world_T_left: np.ndarray  # (4, 4)
    stamp: float | None = None


def pose_row(view_id: str, T: np.ndarray) -> list[str]:
    """One CSV row of ``view_id`` and the (4, 4) ``T`` (9 decimals of metres, 12 of quaternion)."""
    q = matrix_to_quaternion(np.asarray(T, float)[:3, :3])
    return [view_id] + [f"{x:.9f}" for x in np.asarray(T, float)[:3, 3]] + [f"{x:.12f}" for x in q]


def write_poses_csv(path: str | Path, poses) -> Path:
    """Write ``poses``, (view id, (4, 4) transform) pairs, as a poses CSV (header :data:`POSES_HEADER`)."""
    path = Path(path)
    path.write_text(",".join(POSES_HEADER) + "\n" + "".join(",".join(pose_row(v, T)) + "\n" for v, T in poses))
    return path


def read_poses_csv(path: str | Path) -> list[PoseRow]:
    """The rows of a poses CSV, in file order.

    Raises
    ------
    PosesFileError naming the file and, for a bad value, its line and column: a missing column,
    a value that is not a finite number, a quaternion that is not unit length, a repeated view id.
    """
    path = Path(path)
    try:
        with open(path, newline="") as f:
            text = f.read()
    except OSError as exc:
        raise PosesFileError(f"{path}: cannot read the poses file ({exc.strerror or exc})") from None
    reader = csv.DictReader(io.StringIO(text))
    columns = [c.strip() for c in (reader.fieldnames or [])]
    missing = [c for c in POSES_HEADER if c not in columns]
    if missing:
        raise PosesFileError(f"{path}: header needs columns {','.join(POSES_HEADER)} (optional: "
                             f"{','.join(OPTIONAL_COLUMNS)}); missing {', '.join(missing)}")
    reader.fieldnames = columns
    rows: list[PoseRow] = []
    seen: dict[str, int] = {}
    for line, raw in enumerate(reader, start=2):
        where = f"{path}, line {line}"
        view = (raw.get("view") or "").strip()
        if not view:
            raise PosesFileError(f"{where}: column 'view' is empty")
        if view in seen:
            raise PosesFileError(f"{where}: view '{view}' again (first on line {seen[view]})")
        seen[view] = line

        def number(column: str) -> float:
            value = (raw.get(column) or "").strip()
            try:
                out = float(value)
            except ValueError:
                raise PosesFileError(f"{where}, column '{column}': not a number: {value!r}") from None
            if not math.isfinite(out):
                raise PosesFileError(f"{where}, column '{column}': NaN or infinity")
            return out

        t = [number(c) for c in ("tx", "ty", "tz")]
        q = np.array([number(c) for c in ("qw", "qx", "qy", "qz")])
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise PosesFileError(f"{where}: quaternion {q.tolist()} is not unit length (norm {norm:.6g}; "
                                 f"w x y z order, |norm − 1| ≤ {QUATERNION_TOLERANCE:g})")
        stamp = number("stamp") if (raw.get("stamp") or "").strip() else None
        rows.append(PoseRow(view, make_transform(quaternion_to_matrix(q / norm), t), stamp))
    if not rows:
        raise PosesFileError(f"{path}: no poses (a header and no rows)")
    return rows
