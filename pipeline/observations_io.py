"""``observations.csv``: per-view fruit estimates, one a line (what ``citrusmap detect`` writes).

Columns (header line first)::

    view,det,method,u,v,major_px,minor_px,angle_deg,x,y,z,sx,sy,sz,quality

* ``u, v``: the left detection's ellipse centre in **raw** pixels of the recorded left image
  (what a user sees when opening the image);
* ``major_px, minor_px``: semi-axes of the fitted ellipse, ideal pixels; ``angle_deg`` its
  major-axis angle from the image x axis, degrees;
* ``x, y, z``: fruit centre in the **world** frame via the view's reported pose, metres;
* ``sx, sy, sz``: 1-σ along the world axes (square roots of the covariance diagonal), metres;
* ``quality``: detection quality in [0, 1].
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import CitrusmapError
from .observation import Observation

COLUMNS = ["view", "det", "method", "u", "v", "major_px", "minor_px", "angle_deg",
           "x", "y", "z", "sx", "sy", "sz", "quality"]


class ObservationsFileError(CitrusmapError):
    """An observations.csv is missing, has the wrong header or a bad value (file, line, column named)."""


@dataclass
class ObservationRecord:
    """One line of observations.csv (units as in the module docstring)."""

    view: str
    det: int
    method: str
    u: float
    v: float
    major_px: float
    minor_px: float
    angle_deg: float
    xyz: np.ndarray
    sigma: np.ndarray
    quality: float


def observation_row(o: Observation) -> list[str]:
    raw = np.asarray(o.left.raw_centroid, float)
    sig = np.sqrt(np.maximum(np.diag(o.cov_world), 0.0))
    vals = [o.view_id, str(o.det_id), o.method,
            f"{raw[0]:.3f}", f"{raw[1]:.3f}", f"{o.left.semi_axes[0]:.3f}", f"{o.left.semi_axes[1]:.3f}",
            f"{math.degrees(o.left.angle):.2f}",
            *(f"{x:.6f}" for x in o.p_world), *(f"{s:.6f}" for s in sig), f"{o.quality:.4f}"]
    return vals


def write_observations(path: str | Path, observations: list[Observation]) -> Path:
    """Write observations to ``path`` (parent folders created); returns the path.

    Written to a temporary file first and renamed, so an existing file is never left half
    written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for o in observations:
            w.writerow(observation_row(o))
    tmp.replace(path)
    return path


def read_observations(path: str | Path) -> list[ObservationRecord]:
    """Read an observations.csv written by :func:`write_observations`.

    Raises
    ------
    ObservationsFileError
        Naming the file, line and column at fault.
    """
    path = Path(path)
    if not path.is_file():
        raise ObservationsFileError(f"{path}: observations file not found")
    out = []
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header != COLUMNS:
            raise ObservationsFileError(f"{path}: line 1: header must be {','.join(COLUMNS)}, got {header!r}")
        for lineno, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(COLUMNS):
                raise ObservationsFileError(f"{path}: line {lineno}: expected {len(COLUMNS)} columns, got {len(row)}")
            rec = dict(zip(COLUMNS, row))
            try:
                num = {k: float(rec[k]) for k in COLUMNS[3:]}
                det = int(rec["det"])
            except ValueError:
                bad = next(k for k in COLUMNS[1:] if k != "method" and not _is_number(rec[k]))
                raise ObservationsFileError(f"{path}: line {lineno}: column '{bad}': not a number: {rec[bad]!r}") from None
            out.append(ObservationRecord(
                view=rec["view"], det=det, method=rec["method"], u=num["u"], v=num["v"],
                major_px=num["major_px"], minor_px=num["minor_px"], angle_deg=num["angle_deg"],
                xyz=np.array([num["x"], num["y"], num["z"]]), sigma=np.array([num["sx"], num["sy"], num["sz"]]),
                quality=num["quality"]))
    return out


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False
