"""Write the map as ``fruits.csv`` (docs/session-format.md), PLY and JSON.

Each writer takes a list of :class:`~fusion.model.MapFruit` (world frame, metres) and writes
to a temporary file that is renamed into place, so a failed export never leaves half a file;
the path ``-`` (:data:`STDOUT`) writes to standard output instead.
"""
from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from pipeline.errors import CitrusmapError

from .model import MapFruit

CSV_HEADER = ["id", "x", "y", "z", "sx", "sy", "sz", "n_views", "status"]
STATUS_COLOURS = {"confirmed": (255, 140, 0), "tentative": (255, 220, 90), "picked": (120, 120, 120),
                  "lost": (200, 40, 40)}


class ExportError(CitrusmapError):
    """An export file cannot be written."""


STDOUT = "-"  # as a path: standard output (``citrusmap export --csv - | …``)


def check_output_path(path: str | Path) -> None:
    """ExportError when ``path`` cannot be an export file (its folder is missing, or it is a
    folder); ``-`` (standard output) is always fine.  Callers writing several files check them
    all first, so that a bad last path does not leave the first files overwritten."""
    if str(path) == STDOUT:
        return
    path = Path(path)
    if not path.parent.exists():
        raise ExportError(f"{path}: folder {path.parent} does not exist")
    if path.is_dir():
        raise ExportError(f"{path}: is a folder, expected a file name")


def _atomic_write(path: Path, write) -> Path:
    if str(path) == STDOUT:
        import sys

        write(sys.stdout)
        sys.stdout.flush()
        return Path(STDOUT)
    check_output_path(path)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", newline="") as f:
            write(f)
        os.replace(tmp, path)
    except OSError as exc:
        raise ExportError(f"{path}: cannot write ({exc.strerror})") from None
    return path


def write_fruits_csv(path: str | Path, fruits: list[MapFruit]) -> Path:
    """``id,x,y,z,sx,sy,sz,n_views,status`` one fruit a line (metres; σ = 1-sigma per axis)."""
    def write(f):
        w = csv.writer(f)
        w.writerow(CSV_HEADER)
        for fr in fruits:
            w.writerow([fr.id, *(f"{x:.6f}" for x in fr.position), *(f"{s:.6f}" for s in fr.sigma),
                        int(fr.n_views), fr.status])
    return _atomic_write(Path(path), write)


def read_fruits_csv(path: str | Path) -> list[dict]:
    """Rows of a ``fruits.csv`` as dicts with floats/ints (for tests and evaluation)."""
    out = []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames != CSV_HEADER:
            raise ExportError(f"{path}: header {reader.fieldnames} is not {CSV_HEADER}")
        for row in reader:
            out.append({"id": row["id"], **{k: float(row[k]) for k in CSV_HEADER[1:7]},
                        "n_views": int(row["n_views"]), "status": row["status"]})
    return out


def write_ply(path: str | Path, fruits: list[MapFruit]) -> Path:
    """ASCII PLY of fruit centres, coloured by status, with σ, radius and n_views as extra properties."""
    def write(f):
        f.write("ply\nformat ascii 1.0\ncomment citrusmap fruit map, world frame, metres\n")
        f.write(f"element vertex {len(fruits)}\n")
        for p in ("x", "y", "z"):
            f.write(f"property float {p}\n")
        for p in ("red", "green", "blue"):
            f.write(f"property uchar {p}\n")
        for p in ("sx", "sy", "sz", "radius"):
            f.write(f"property float {p}\n")
        f.write("property int n_views\nend_header\n")
        for fr in fruits:
            c = STATUS_COLOURS.get(fr.status, (255, 255, 255))
            f.write(" ".join([*(f"{x:.6f}" for x in fr.position), *(str(v) for v in c),
                              *(f"{s:.6f}" for s in fr.sigma), f"{fr.radius:.6f}", str(int(fr.n_views))]) + "\n")
    return _atomic_write(Path(path), write)


def fruit_to_dict(f: MapFruit) -> dict:
    """One map fruit as JSON-ready data (floats survive JSON exactly): the JSON export's fruit,
    read back by :func:`fruit_from_dict`."""
    return {"id": f.id, "position": [float(x) for x in f.position],
            "covariance": np.asarray(f.covariance, float).tolist(), "sigma": [float(s) for s in f.sigma],
            "status": f.status, "n_views": int(f.n_views), "first_seen": f.first_seen,
            "last_seen": f.last_seen, "radius": float(f.radius),
            "seen_from": np.asarray(f.seen_from, float).tolist()}


def fruit_from_dict(d: dict) -> MapFruit:
    """The map fruit of :func:`fruit_to_dict` (``sigma`` follows from the covariance)."""
    return MapFruit(id=d["id"], position=np.array(d["position"], float), covariance=np.array(d["covariance"], float),
                    status=d["status"], n_views=int(d["n_views"]), first_seen=d["first_seen"],
                    last_seen=d["last_seen"], seen_from=np.array(d["seen_from"], float).reshape(-1, 3),
                    radius=float(d["radius"]))


def map_to_dict(fruits: list[MapFruit], views=None) -> dict:
    """JSON-ready dict: fruits with full covariance, and (optionally) the views' poses."""
    out = {"format": "citrusmap-map/1", "frame": "world", "units": "metres",
           "fruits": [fruit_to_dict(f) for f in fruits]}
    if views is not None:
        out["views"] = [{"index": v.index, "session": v.session, "id": v.view_id,
                         "reported_pose": np.asarray(v.reported_pose).tolist(),
                         "fused_pose": None if v.fused_pose is None else np.asarray(v.fused_pose).tolist(),
                         "pose_sigma": None if v.sigma_t is None else {"t": v.sigma_t, "r": v.sigma_r},
                         "n_observations": v.n_observations} for v in views]
    return out


def write_json(path: str | Path, fruits: list[MapFruit], views=None) -> Path:
    return _atomic_write(Path(path), lambda f: json.dump(map_to_dict(fruits, views), f, indent=1))
