"""The persistent map: one SQLite file (stdlib ``sqlite3``, WAL journal), versioned schema.

Tables
------
``sessions``      name, rig (JSON calibration, so a map can be rebuilt without the session folder)
``views``         ingest order ``idx`` (= pose key ``X(idx)``), session, view id, reported and fused
                  pose (JSON 4×4), pose σ, stamp, ingested_at
``observations``  every field a factor needs, the association decision (``action``), the
                  landmark it was attached to — enough to rebuild the graph exactly — and, for an
                  observation left out of the graph, why (``reason``, see
                  :data:`fusion.mapper.REASONS`)
``landmarks``     ``idx`` (= point key ``L(idx)``), fruit, epoch, view that created it, initial value
``links``         Point3 between factors (epoch links, duplicate merges) and the view that added them
``fruits``        current state: position, covariance, status, first/last seen, n_views, epoch …
``clouds``        named point clouds (N×3 float32 blobs) for the planner
``meta``          counters and settings; ``cloud_views:NAME`` lists the (session, view) pairs cloud
                  NAME was built from

``PRAGMA user_version`` holds the schema version; opening a newer map fails with a clear error,
an older one is migrated, a file that is not a map is refused before anything is written to it,
and one that lacks a table is refused as damaged.  Every view is written in one transaction (``BEGIN IMMEDIATE`` …
``COMMIT``), so a crash mid-write leaves the map as it was before that view.
"""
from __future__ import annotations

import json
import os
import sqlite3
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import CitrusmapError
from pipeline.rig import Camera, StereoRig

from .model import CENTRE_BIAS_SIGMA_M, STATUSES, MapFruit

SCHEMA_VERSION = 3


class MapStoreError(CitrusmapError):
    """The map file is unreadable, from a newer version, or asked for something it does not hold."""


_SCHEMA = """
CREATE TABLE sessions(name TEXT PRIMARY KEY, rig TEXT NOT NULL, created_at REAL NOT NULL);
CREATE TABLE views(
    idx INTEGER PRIMARY KEY, session TEXT NOT NULL REFERENCES sessions(name), view_id TEXT NOT NULL,
    reported_pose TEXT NOT NULL, fused_pose TEXT, sigma_t REAL, sigma_r REAL, stamp REAL,
    ingested_at REAL NOT NULL, n_observations INTEGER NOT NULL, UNIQUE(session, view_id));
CREATE TABLE landmarks(
    idx INTEGER PRIMARY KEY, fruit_id TEXT NOT NULL, epoch INTEGER NOT NULL,
    created_view INTEGER NOT NULL REFERENCES views(idx), x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL);
CREATE TABLE links(
    id INTEGER PRIMARY KEY, view_idx INTEGER NOT NULL REFERENCES views(idx), stage INTEGER NOT NULL,
    a INTEGER NOT NULL, b INTEGER NOT NULL, sigma REAL NOT NULL, kind TEXT NOT NULL);
CREATE TABLE observations(
    id INTEGER PRIMARY KEY, view_idx INTEGER NOT NULL REFERENCES views(idx), det_id INTEGER NOT NULL,
    method TEXT NOT NULL, action TEXT NOT NULL, landmark INTEGER, fruit_id TEXT,
    bearing_u REAL NOT NULL, bearing_v REAL NOT NULL, bearing_sigma REAL NOT NULL,
    stereo_ul REAL, stereo_ur REAL, stereo_v REAL, stereo_sul REAL, stereo_sur REAL, stereo_sv REAL,
    range_m REAL, range_sigma REAL, px REAL NOT NULL, py REAL NOT NULL, pz REAL NOT NULL,
    cov TEXT NOT NULL, quality REAL NOT NULL, radius REAL, stereo_rho REAL, reason TEXT);
CREATE INDEX observations_view ON observations(view_idx);
CREATE INDEX observations_landmark ON observations(landmark);
CREATE TABLE fruits(
    id TEXT PRIMARY KEY, x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL, cov TEXT NOT NULL,
    status TEXT NOT NULL, first_seen TEXT NOT NULL, last_seen TEXT NOT NULL, n_views INTEGER NOT NULL,
    epoch INTEGER NOT NULL, landmark INTEGER NOT NULL, radius REAL NOT NULL, n_missed INTEGER NOT NULL,
    picked_at REAL);
CREATE TABLE clouds(name TEXT PRIMARY KEY, n INTEGER NOT NULL, points BLOB NOT NULL);
CREATE TABLE meta(key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""

#: The tables every map has (read from the schema, so the two cannot disagree).
_SCHEMA_TABLES = tuple(stmt.split("CREATE TABLE", 1)[1].split("(", 1)[0].strip()
                       for stmt in _SCHEMA.split(";") if "CREATE TABLE" in stmt)

# Migrations from version v to v+1, applied in order when an older map is opened.
_MIGRATIONS: dict[int, str] = {
    # 2: the correlation of an edge-disparity stereo observation's two columns (NULL: independent)
    1: "ALTER TABLE observations ADD COLUMN stereo_rho REAL",
    # 3: why an observation was ignored, rejected or absorbed (NULL: it is in the graph, or the
    # view was ingested before reasons were kept)
    2: "ALTER TABLE observations ADD COLUMN reason TEXT",
}


@dataclass
class MapView:
    """One ingested view as the map holds it."""

    index: int
    session: str
    view_id: str
    reported_pose: np.ndarray
    fused_pose: np.ndarray | None
    sigma_t: float | None
    sigma_r: float | None
    stamp: float | None
    ingested_at: float
    n_observations: int

    @property
    def pose(self) -> np.ndarray:
        """(4, 4) best pose: fused when available, else reported."""
        return self.fused_pose if self.fused_pose is not None else self.reported_pose


def pose_to_json(T: np.ndarray) -> str:
    return json.dumps([float(x) for x in np.asarray(T, float).ravel()])


def pose_from_json(text: str | None) -> np.ndarray | None:
    return None if text is None else np.array(json.loads(text), float).reshape(4, 4)


def cov_to_json(C: np.ndarray) -> str:
    return json.dumps([float(x) for x in np.asarray(C, float).ravel()])


def cov_from_json(text: str) -> np.ndarray:
    return np.array(json.loads(text), float).reshape(3, 3)


def rig_to_json(rig: StereoRig) -> str:
    def cam(c: Camera | None):
        return None if c is None else {"K": c.K.tolist(), "D": np.asarray(c.D).tolist(), "width": c.width,
                                       "height": c.height}
    return json.dumps({"left": cam(rig.left), "right": cam(rig.right), "R": np.asarray(rig.R).tolist(),
                       "T": np.asarray(rig.T).ravel().tolist()})


def _wal_path(path: Path) -> Path:
    return path.with_name(path.name + "-wal")


def _access_problem(path: Path, exc: Exception) -> str:
    """What keeps SQLite from using the map at ``path``, in words, from its error ``exc``."""
    text = str(exc)
    if "locked" in text or "busy" in text:
        return "another process has held it locked for 30 s; try again when it is done"
    if path.exists() and not os.access(path, os.W_OK):
        return "the file is read-only"
    if not os.access(path.parent, os.W_OK):
        return f"folder {path.parent} is not writable (SQLite keeps the map's -wal and -shm files beside it)"
    for side in (_wal_path(path), path.with_name(path.name + "-shm")):
        if side.exists() and not os.access(side, os.W_OK):
            return f"its file {side.name} is read-only"
    return text


def same_rig(a: StereoRig, b: StereoRig) -> bool:
    """Whether two rigs have the same cameras (K, D, size) and extrinsics, to float precision as
    the map stores them (JSON)."""
    a, b = rig_from_json(rig_to_json(a)), rig_from_json(rig_to_json(b))

    def close(x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        return x.shape == y.shape and np.allclose(x, y, rtol=1e-9, atol=1e-12)

    def same_camera(c, d):
        return (c is None) == (d is None) and (c is None or (
            close(c.K, d.K) and close(c.D, d.D) and (c.width, c.height) == (d.width, d.height)))
    return same_camera(a.left, b.left) and same_camera(a.right, b.right) and close(a.R, b.R) and close(a.T, b.T)


def rig_from_json(text: str) -> StereoRig:
    d = json.loads(text)

    def cam(c):
        return None if c is None else Camera(np.array(c["K"]), np.array(c["D"]), int(c["width"]), int(c["height"]))
    return StereoRig(cam(d["left"]), cam(d["right"]), np.array(d["R"]), np.array(d["T"]))


class MapStore:
    """A map file.  Use as a context manager, or :meth:`open` / :meth:`close`.

    Parameters
    ----------
    path : the SQLite file; created with the current schema when absent (or empty).
    create : False for commands that only use an existing map: an absent or empty file is then
        an error, not a new map.
    """

    def __init__(self, path: str | Path, create: bool = True):
        self.path = Path(path)
        self.db = None
        if self.path.exists() and self.path.is_dir():
            raise MapStoreError(f"{self.path}: is a directory, expected a map file (.sqlite)")
        if not self.path.parent.exists():
            raise MapStoreError(f"{self.path}: folder {self.path.parent} does not exist")
        if not create and (not self.path.is_file() or self.path.stat().st_size == 0):
            raise MapStoreError(f"{self.path}: map file not found" if not self.path.is_file()
                                else f"{self.path}: empty file, not a citrusmap map")
        if not create and not (os.access(self.path.parent, os.W_OK) and os.access(self.path, os.W_OK)) \
                and not _wal_path(self.path).exists():
            # a read-only file or folder: no process can write the map, so the file as it stands is
            # all of it; opened normally, SQLite would fail to make (or leave read-only) the -wal
            # and -shm files it reads a WAL map with
            self._open_read_only()
            return
        with self._opening():
            self.db = sqlite3.connect(str(self.path), isolation_level=None, timeout=30.0)
            # look before changing anything: switching to WAL rewrites the file's header, and a
            # file that is not a map must be left as it was
            self._refuse_foreign()
            self.db.execute("PRAGMA journal_mode=WAL")
            # NORMAL is durable against a killed process in WAL mode (only power loss may drop
            # the last commit, never corrupt the file).
            self.db.execute("PRAGMA synchronous=NORMAL")
            self.db.execute("PRAGMA foreign_keys=ON")
            self._check_schema()

    def _open_read_only(self) -> None:
        with self._opening():
            self.db = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro&immutable=1", uri=True,
                                      isolation_level=None)
            self._refuse_foreign()
            version = self.db.execute("PRAGMA user_version").fetchone()[0]
            if version != SCHEMA_VERSION:
                raise MapStoreError(f"{self.path}: map schema version {version}, this citrusmap reads "
                                    f"{SCHEMA_VERSION}; the map is read-only, so it cannot be migrated")
            self._check_tables(version)

    @contextmanager
    def _opening(self):
        """Opening the file: on any failure the connection is closed, and SQLite's errors become
        MapStoreErrors that name the file."""
        try:
            yield
        except sqlite3.OperationalError as exc:  # permissions or locks, not the file's content
            self.close()
            raise MapStoreError(f"{self.path}: cannot open the map: {_access_problem(self.path, exc)}") from None
        except sqlite3.DatabaseError as exc:
            self.close()
            raise MapStoreError(f"{self.path}: not a citrusmap map file ({exc})") from None
        except BaseException:
            self.close()
            raise

    @classmethod
    def open(cls, path: str | Path) -> "MapStore":
        return cls(path)

    def close(self) -> None:
        if self.db is not None:
            self.db.close()
            self.db = None

    def __enter__(self) -> "MapStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- schema ---------------------------------------------------------------------------
    def _refuse_foreign(self) -> None:
        """MapStoreError for an SQLite file that holds tables but no citrusmap schema."""
        version = self.db.execute("PRAGMA user_version").fetchone()[0]
        tables = self._tables()
        if version == 0 and tables:
            raise MapStoreError(f"{self.path}: an SQLite file without a citrusmap schema (tables {sorted(tables)})")

    def _tables(self) -> set[str]:
        return {r[0] for r in self.db.execute("SELECT name FROM sqlite_master WHERE type='table'")}

    def _check_schema(self) -> None:
        version = self.db.execute("PRAGMA user_version").fetchone()[0]
        if version == 0 and not self._tables():
            with self.transaction():
                for stmt in _SCHEMA.strip().split(";"):
                    if stmt.strip():
                        self.db.execute(stmt)
                self.db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
            return
        if version > SCHEMA_VERSION:
            raise MapStoreError(f"{self.path}: map schema version {version} is newer than this citrusmap "
                                f"understands ({SCHEMA_VERSION}); upgrade citrusmap")
        while version < SCHEMA_VERSION:
            if version not in _MIGRATIONS:
                raise MapStoreError(f"{self.path}: no migration from map schema version {version}")
            with self.transaction():
                for stmt in _MIGRATIONS[version].split(";"):
                    if stmt.strip():
                        self.db.execute(stmt)
                version += 1
                self.db.execute(f"PRAGMA user_version={version}")
        self._check_tables(version)

    def _check_tables(self, version: int) -> None:
        missing = sorted(set(_SCHEMA_TABLES) - self._tables())
        if missing:
            raise MapStoreError(f"{self.path}: damaged map file: table(s) {', '.join(missing)} missing "
                                f"(schema version {version})")

    @contextmanager
    def transaction(self):
        """``BEGIN IMMEDIATE`` … ``COMMIT``; rolls back on any exception.  A map that cannot be
        written (read-only file or folder, locked by another process for 30 s) is a MapStoreError
        naming the file, and nothing is changed."""
        try:
            self.db.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:
            raise self._cannot_write(exc) from None
        try:
            yield self.db
        except sqlite3.OperationalError as exc:
            self.db.execute("ROLLBACK")
            if "readonly" not in str(exc) and "locked" not in str(exc):
                raise
            raise self._cannot_write(exc) from None
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        try:
            self.db.execute("COMMIT")
        except sqlite3.OperationalError as exc:
            self.db.execute("ROLLBACK")
            raise self._cannot_write(exc) from None

    def _cannot_write(self, exc: sqlite3.OperationalError) -> "MapStoreError":
        return MapStoreError(f"{self.path}: cannot write to the map: {_access_problem(self.path, exc)}")

    # -- meta -----------------------------------------------------------------------------
    def get_meta(self, key: str, default: str | None = None) -> str | None:
        row = self.db.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
        return default if row is None else row[0]

    def set_meta(self, key: str, value) -> None:
        self.db.execute("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", (key, str(value)))

    # -- sessions and views ---------------------------------------------------------------
    def session_rig(self, name: str) -> StereoRig | None:
        row = self.db.execute("SELECT rig FROM sessions WHERE name=?", (name,)).fetchone()
        return None if row is None else rig_from_json(row[0])

    def has_view(self, session: str, view_id: str) -> bool:
        return self.db.execute("SELECT 1 FROM views WHERE session=? AND view_id=?",
                               (session, view_id)).fetchone() is not None

    def views(self, session: str | None = None) -> list[MapView]:
        """Ingested views in ingest order (optionally of one session)."""
        q = ("SELECT idx, session, view_id, reported_pose, fused_pose, sigma_t, sigma_r, stamp, ingested_at, "
             "n_observations FROM views")
        rows = self.db.execute(q + (" WHERE session=? ORDER BY idx" if session else " ORDER BY idx"),
                               (session,) if session else ()).fetchall()
        return [MapView(r[0], r[1], r[2], pose_from_json(r[3]), pose_from_json(r[4]), r[5], r[6], r[7], r[8], r[9])
                for r in rows]

    # -- fruits ---------------------------------------------------------------------------
    def fruits(self, include_picked: bool = True, include_lost: bool = False,
               include_tentative: bool = True, bias_sigma_m: float = CENTRE_BIAS_SIGMA_M) -> list[MapFruit]:
        """Map fruits sorted by id.  ``seen_from`` holds the fused left optical centres of the
        views with a measurement of the fruit.

        ``covariance`` is the graph's marginal plus ``bias_sigma_m``² per axis (see
        :data:`~fusion.model.CENTRE_BIAS_SIGMA_M`); the store itself keeps the plain marginal.
        """
        floor = bias_sigma_m ** 2 * np.eye(3)
        statuses = ["confirmed"] + (["tentative"] if include_tentative else []) + \
            (["picked"] if include_picked else []) + (["lost"] if include_lost else [])
        marks = ",".join("?" * len(statuses))
        rows = self.db.execute(
            f"SELECT id, x, y, z, cov, status, n_views, first_seen, last_seen, radius FROM fruits "
            f"WHERE status IN ({marks}) ORDER BY id", statuses).fetchall()
        centres: dict[str, list[np.ndarray]] = {}
        for fid, reported, fused in self.db.execute(
                "SELECT DISTINCT l.fruit_id, v.reported_pose, v.fused_pose FROM observations o "
                "JOIN landmarks l ON o.landmark = l.idx JOIN views v ON v.idx = o.view_idx ORDER BY v.idx"):
            T = pose_from_json(fused if fused is not None else reported)
            centres.setdefault(fid, []).append(T[:3, 3])
        return [MapFruit(id=r[0], position=np.array(r[1:4], float), covariance=cov_from_json(r[4]) + floor,
                         status=r[5],
                         n_views=int(r[6]), first_seen=r[7], last_seen=r[8],
                         seen_from=np.array(centres.get(r[0], np.zeros((0, 3)))).reshape(-1, 3), radius=float(r[9]))
                for r in rows]

    def fruit_status(self) -> dict[str, str]:
        return dict(self.db.execute("SELECT id, status FROM fruits").fetchall())

    def mark_picked(self, fruit_id: str) -> bool:
        """Mark a fruit picked: no longer planned for; its empty place spawns no new fruit.

        Returns
        -------
        True when the fruit was marked now, False when it was already picked (its pick time,
        ``picked_at``, stays the first one).

        Raises
        ------
        MapStoreError
            For an id the map does not hold.
        """
        with self.transaction():
            row = self.db.execute("SELECT status FROM fruits WHERE id=?", (fruit_id,)).fetchone()
            if row is None:
                raise MapStoreError(f"{self.path}: no fruit '{fruit_id}' in the map")
            if row[0] == "picked":
                return False
            self.db.execute("UPDATE fruits SET status='picked', picked_at=? WHERE id=?", (time.time(), fruit_id))
        return True

    def set_status(self, fruit_id: str, status: str) -> None:
        if status not in STATUSES:
            raise MapStoreError(f"status '{status}' is not one of {STATUSES}")
        with self.transaction():
            if self.db.execute("UPDATE fruits SET status=? WHERE id=?", (status, fruit_id)).rowcount == 0:
                raise MapStoreError(f"{self.path}: no fruit '{fruit_id}' in the map")

    # -- clouds ---------------------------------------------------------------------------
    def put_cloud(self, name: str, points: np.ndarray, views: list[tuple[str, str]] | None = None) -> None:
        """Store (replace) a named (N, 3) point cloud, world metres, as float32.

        ``views``: the (session, view id) pairs the cloud is built from, kept with it in the same
        transaction (:meth:`cloud_views`), so that views ingested without their part of the cloud
        (an interrupted run) can be found and added later.
        """
        pts = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        with self.transaction():
            self.db.execute("INSERT OR REPLACE INTO clouds(name, n, points) VALUES (?, ?, ?)",
                            (name, len(pts), pts.tobytes()))
            if views is not None:
                self._set_cloud_views(name, views)

    def set_cloud_views(self, name: str, views) -> None:
        """Record the (session, view id) pairs cloud ``name`` is built from (:meth:`put_cloud`)."""
        with self.transaction():
            self._set_cloud_views(name, views)

    def _set_cloud_views(self, name: str, views) -> None:
        self.set_meta(f"cloud_views:{name}", json.dumps(sorted({(str(a), str(b)) for a, b in views})))

    def cloud_views(self, name: str) -> set[tuple[str, str]] | None:
        """The (session, view id) pairs cloud ``name`` was built from; None when the map does not
        say (a cloud stored without them, e.g. by an older citrusmap)."""
        text = self.get_meta(f"cloud_views:{name}")
        return None if text is None else {(a, b) for a, b in json.loads(text)}

    def get_cloud(self, name: str) -> np.ndarray | None:
        """The (N, 3) float32 cloud stored under ``name``, or None."""
        row = self.db.execute("SELECT n, points FROM clouds WHERE name=?", (name,)).fetchone()
        return None if row is None else np.frombuffer(row[1], np.float32).reshape(row[0], 3).copy()

    def cloud_names(self) -> list[str]:
        return [r[0] for r in self.db.execute("SELECT name FROM clouds ORDER BY name")]
