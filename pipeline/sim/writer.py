"""Write simulated scenarios as capture sessions (``citrus-session/1``) with ground truth.

Besides the standard files (``session.yaml``, ``calibration.yaml``, ``left/``, ``right/``,
``ground_truth.csv``) a simulated session holds three compatible extensions (readers of the
format ignore them; see ``docs/session-format.md``, "Extensions"):

* ``ground_truth_poses.csv`` — ``view,tx,ty,tz,qw,qx,qy,qz``: the *true* world_T_left of each
  view (the reported pose in ``session.yaml`` is perturbed when ``pose_sigma`` is set);
* ``ground_truth_views.csv`` — ``view,camera,fruit,visible_fraction,visible_px,full_px,u,v``:
  per view, camera and fruit in the image, the share of the fruit's pixels that are visible
  (visible pixels / pixels of the fruit rendered alone) and the raw-pixel projection of its centre;
* ``simulation.yaml`` — scenario name, seed and options, so the scene can be rebuilt exactly.
"""
from __future__ import annotations

import csv
import shutil
from pathlib import Path

import cv2
import numpy as np
import yaml

from ..poses_io import POSES_HEADER, pose_row, read_poses_csv
from ..progress import progress
from ..rig import StereoRig, load_calibration
from ..session import (FORMAT, FruitPrior, GroundTruthFruit, PoseSigma, read_session_yaml, view_entry,
                       write_ground_truth, write_session, write_session_yaml)
from .render import RenderedView, fruit_visibility, render_view
from .scenarios import (DEFAULT_SEMI_AXES, DEFAULT_SIZE_SIGMA, ScenarioSpec, SimulationError, build_scenario,
                        describe)
from .scene import Scene

POSES_FILE = "ground_truth_poses.csv"
VIEWS_FILE = "ground_truth_views.csv"
SIM_FILE = "simulation.yaml"
POSE_HEADER = list(POSES_HEADER)  # the poses CSV of pipeline.poses_io
VIEW_HEADER = ["view", "camera", "fruit", "visible_fraction", "visible_px", "full_px", "u", "v"]
OUTPUTS = ("session.yaml", "calibration.yaml", "ground_truth.csv", POSES_FILE, VIEWS_FILE, SIM_FILE)
SERIALISABLE_OPTIONS = ("n_fruits", "n_views", "size_sigma", "semi_axes", "pose_sigma", "scale", "image_format")


def view_seed(seed: int, index: int) -> np.random.Generator:
    """The generator of view ``index``'s lighting and sensor noise (independent of other views)."""
    return np.random.default_rng([int(seed), 2, int(index)])


def prepare_output(out_dir: Path, overwrite: bool, outputs=OUTPUTS) -> Path:
    """``out_dir`` made ready for a simulation: created, or refused when it holds anything unless
    ``overwrite``, which removes ``left/``, ``right/`` and the files ``outputs`` of an earlier
    simulation there (so none of its images is left beside the new ones) and nothing else."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise SimulationError(f"{out_dir}: exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()):
        if not overwrite:
            raise SimulationError(f"{out_dir}: folder is not empty; choose another --out or pass --overwrite")
        # remove only what a simulated session consists of; anything else the user put there stays
        for name in ("left", "right"):
            if (out_dir / name).is_dir():
                shutil.rmtree(out_dir / name)
        for name in outputs:
            (out_dir / name).unlink(missing_ok=True)
    (out_dir / "left").mkdir(parents=True, exist_ok=True)
    return out_dir


def _write_image(path: Path, image: np.ndarray) -> None:
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if path.suffix == ".jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    if not cv2.imwrite(str(path), image, params):
        raise SimulationError(f"{path}: cannot write image")


def _render_and_write(root: Path, scene: Scene, rig: StereoRig, view_id: str, world_T_left: np.ndarray,
                      rng, image_format: str):
    """Render one view, write its images; returns (RenderedView, image paths, visibility rows)."""
    rv = render_view(scene, rig, world_T_left, rng)
    left_rel = Path("left") / f"{view_id}.{image_format}"
    _write_image(root / left_rel, rv.left)
    right_rel = None
    rows = [dict(view=view_id, camera="left", **r) for r in fruit_visibility(scene, rig.left, world_T_left, rv.fruit_ids_left)]
    if rv.right is not None:
        (root / "right").mkdir(exist_ok=True)
        right_rel = Path("right") / f"{view_id}.{image_format}"
        _write_image(root / right_rel, rv.right)
        rows += [dict(view=view_id, camera="right", **r)
                 for r in fruit_visibility(scene, rig.right, rv.world_T_right, rv.fruit_ids_right)]
    return rv, left_rel, right_rel, rows


def _view_row(r):
    return [r["view"], r["camera"], r["fruit"], f"{r['visible_fraction']:.4f}", r["visible_px"], r["full_px"],
            f"{r['u']:.3f}", f"{r['v']:.3f}"]


def _append_csv(path: Path, header, rows) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(header)
        w.writerows(rows)


def write_scenario(spec: ScenarioSpec, out_dir, overwrite: bool = False) -> Path:
    """Render every view of ``spec`` and write the session folder ``out_dir``; returns it."""
    root = prepare_output(Path(out_dir), overwrite)
    views, pose_rows, vis_rows = [], [], []
    for i, vid in enumerate(progress(spec.view_ids, desc=f"simulate {spec.name}")):
        _, left_rel, right_rel, rows = _render_and_write(root, spec.scene, spec.rig, vid, spec.true_poses[i],
                                                         view_seed(spec.seed, i), spec.image_format)
        views.append({"id": vid, "left": left_rel.as_posix(),
                      "right": right_rel.as_posix() if right_rel else None, "stamp": float(i),
                      "world_T_left": spec.reported_poses[i], "pose_sigma": spec.pose_sigma})
        pose_rows.append(pose_row(vid, spec.true_poses[i]))
        vis_rows += [_view_row(r) for r in rows]
    write_session(root, spec.rig, views, spec.ground_truth, fruit=fruit_prior(spec))
    (root / POSES_FILE).unlink(missing_ok=True)
    (root / VIEWS_FILE).unlink(missing_ok=True)
    _append_csv(root / POSES_FILE, POSE_HEADER, pose_rows)
    _append_csv(root / VIEWS_FILE, VIEW_HEADER, vis_rows)
    options = {k: _plain(v) for k, v in spec.overrides.items() if k in SERIALISABLE_OPTIONS}
    meta = {"generator": "citrusmap simulate", "scenario": spec.name, "seed": int(spec.seed), "options": options,
            "description": describe(spec),
            "pose_sigma": None if spec.pose_sigma is None else {"t": spec.pose_sigma.t, "r": spec.pose_sigma.r}}
    (root / SIM_FILE).write_text(yaml.safe_dump(meta, sort_keys=False))
    return root


def fruit_prior(spec: ScenarioSpec) -> FruitPrior | None:
    """The ``fruit`` key for a scenario built with other fruit than the thesis's (``semi_axes`` or
    ``size_sigma`` given), so that perception expects the fruit the scene holds; None otherwise,
    which leaves the session files of the default scenarios as they were."""
    o = spec.overrides
    if o.get("semi_axes") is None and o.get("size_sigma") is None:
        return None
    a, c = o.get("semi_axes") or DEFAULT_SEMI_AXES
    sigma = o.get("size_sigma")
    return FruitPrior((float(a), float(a), float(c)), float(DEFAULT_SIZE_SIGMA if sigma is None else sigma))


def _plain(v):
    if isinstance(v, PoseSigma):
        return [float(v.t), float(v.r)]
    if isinstance(v, (tuple, list, np.ndarray)):
        return [float(x) for x in v]
    if isinstance(v, (np.integer, np.floating)):
        return v.item()
    return v


def simulate_session(name: str, seed: int, out_dir, overwrite: bool = False, **overrides) -> Path:
    """Build scenario ``name`` for ``seed`` (see :func:`build_scenario` for ``overrides``), render
    it and write a complete session folder at ``out_dir``; returns its path.

    Raises :class:`SimulationError` if ``out_dir`` is not empty and ``overwrite`` is False.
    """
    return write_scenario(build_scenario(name, seed, **overrides), out_dir, overwrite)


def scenario_of_session(session_dir) -> ScenarioSpec:
    """Rebuild the :class:`ScenarioSpec` a simulated session was written from (``simulation.yaml``)."""
    path = Path(session_dir) / SIM_FILE
    if not path.is_file():
        raise SimulationError(f"{path}: not found; the session was not written by the simulator")
    meta = yaml.safe_load(path.read_text())
    opts = dict(meta.get("options") or {})
    if "semi_axes" in opts:
        opts["semi_axes"] = tuple(opts["semi_axes"])
    if opts.get("pose_sigma") is not None:
        opts["pose_sigma"] = PoseSigma(*opts["pose_sigma"])
    return build_scenario(meta["scenario"], int(meta["seed"]), **opts)


def append_view(session_dir, scene: Scene, world_T_left: np.ndarray, *, view_id: str | None = None,
                rig: StereoRig | None = None, reported_pose: np.ndarray | None = None,
                pose_sigma: PoseSigma | None = None, seed=0, stamp: float | None = None,
                image_format: str | None = None) -> tuple[str, RenderedView]:
    """Render ``scene`` from the true pose ``world_T_left`` and add it as a new view of an
    existing session (images, an entry in ``session.yaml``, rows in the ground-truth extensions).

    Used by picking loops: render the scene without the picked fruit (``scene.without``) and with
    neighbours moved (``scene.with_displacements``) and append the view.  ``ground_truth.csv`` is
    left as it is; call :func:`write_scene_ground_truth` to record an edited scene's truth.

    Parameters
    ----------
    view_id : new unique id; default ``v%03d`` of the current number of views.
    rig : defaults to the session's calibration.
    reported_pose : pose written to ``session.yaml``; default ``world_T_left``.
    pose_sigma : written with the view (None: exact pose).
    seed : seed or Generator of this view's lighting and noise.
    stamp : seconds; default one more than the last view's.
    image_format : ``png``/``jpg``; default that of the session's first view.

    Returns
    -------
    (view_id, RenderedView)
    """
    root = Path(session_dir)
    meta_path = root / "session.yaml"
    if not meta_path.is_file():
        raise SimulationError(f"{meta_path}: session.yaml not found")
    meta = read_session_yaml(meta_path)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise SimulationError(f"{meta_path}: key 'format': not a {FORMAT} session")
    views = meta.get("views") or []
    ids = {str(v.get("id")) for v in views}
    if view_id is None:
        k = len(views)
        while f"v{k:03d}" in ids:
            k += 1
        view_id = f"v{k:03d}"
    if view_id in ids:
        raise SimulationError(f"{meta_path}: view '{view_id}': key 'id': already in the session")
    if rig is None:
        rig = load_calibration(root / meta.get("calibration", "calibration.yaml"))
    if image_format is None:
        image_format = Path(views[0]["left"]).suffix.lstrip(".") if views else "png"
    if stamp is None:
        stamps = [float(v["stamp"]) for v in views if v.get("stamp") is not None]
        stamp = (max(stamps) + 1.0) if stamps else float(len(views))
    world_T_left = np.asarray(world_T_left, float)
    rv, left_rel, right_rel, rows = _render_and_write(root, scene, rig, view_id, world_T_left, seed, image_format)
    _append_csv(root / POSES_FILE, POSE_HEADER, [pose_row(view_id, world_T_left)])
    _append_csv(root / VIEWS_FILE, VIEW_HEADER, [_view_row(r) for r in rows])
    entry = view_entry({"id": view_id, "left": left_rel, "right": right_rel, "stamp": stamp, "pose_sigma": pose_sigma,
                        "world_T_left": world_T_left if reported_pose is None else np.asarray(reported_pose, float)})
    meta["views"] = views + [entry]
    write_session_yaml(meta_path, meta)  # atomic: a crash leaves the old or the new session.yaml
    return view_id, rv


def write_scene_ground_truth(session_dir, scene: Scene, name: str = "ground_truth.csv") -> Path:
    """Write the fruits of ``scene`` (e.g. after picking and displacements) as ground truth."""
    path = Path(session_dir) / name
    write_ground_truth(path, [GroundTruthFruit(f.id, f.center.copy(), f.semi_axes.copy()) for f in scene.fruits])
    return path


def read_true_poses(session_dir) -> dict[str, np.ndarray]:
    """``ground_truth_poses.csv`` as {view id: (4, 4) true world_T_left}."""
    return {row.view: row.world_T_left for row in read_poses_csv(Path(session_dir) / POSES_FILE)}


def read_view_visibility(session_dir) -> list[dict]:
    """``ground_truth_views.csv`` rows with numeric fields converted."""
    out = []
    with open(Path(session_dir) / VIEWS_FILE, newline="") as f:
        for row in csv.DictReader(f):
            out.append({"view": row["view"], "camera": row["camera"], "fruit": row["fruit"],
                        "visible_fraction": float(row["visible_fraction"]), "visible_px": int(row["visible_px"]),
                        "full_px": int(row["full_px"]), "u": float(row["u"]), "v": float(row["v"])})
    return out
