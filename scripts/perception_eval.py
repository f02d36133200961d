"""Shared helpers of scripts/reproduce_thesis.py and scripts/bench_perception.py: simulated
sessions, a detector model for them, and per-view estimates scored against the simulator's truth.

Not part of the product (it reads the simulator's ground-truth files)."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from pipeline.frames import invert_transform, transform_points
from pipeline.sim import read_true_poses, read_view_visibility  # noqa: F401  (read_true_poses: for the scripts)

REPO = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("CITRUSMAP_EVAL_CACHE", "/tmp/citrusmap-perception-eval"))


def source_hash(folder: Path) -> str:
    """SHA-1 of the Python source under ``folder`` (every ``*.py``, in path order): what cached
    results are keyed by, so that a changed module does not reuse them."""
    import hashlib
    return hashlib.sha1(b"".join(f.read_bytes() for f in sorted(Path(folder).rglob("*.py")))).hexdigest()


def simulator_fingerprint() -> str:
    """Short hash of the simulator's source (``pipeline/sim``): a session cached by an earlier
    renderer or scenario must not be scored as if it were the current one."""
    return source_hash(REPO / "pipeline" / "sim")[:8]


def session_dir(name: str, seed: int, **overrides) -> Path:
    """A simulated session, cached in ``CACHE/<simulator fingerprint>/`` by name, seed and options."""
    from pipeline.sim import simulate_session
    tag = "-".join(f"{k}{v}" for k, v in sorted(overrides.items()))
    out = CACHE / simulator_fingerprint() / f"{name}-s{seed}{'-' + tag if tag else ''}"
    if not (out / "session.yaml").is_file():
        simulate_session(name, seed, out, overwrite=True, **overrides)
    return out


def seeds_arg(text: str, whole: str | None = None) -> list[int]:
    """``1-4,7`` → [1, 2, 3, 4, 7]; an argparse type (bad text, or no seed, raises
    ``argparse.ArgumentTypeError`` quoting ``whole``, the argument ``text`` came from, or ``text``)."""
    import argparse

    whole = text if whole is None else whole

    seeds: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        try:
            seeds += range(int(lo), int(hi or lo) + 1)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{whole!r}: seeds must be integers or ranges, e.g. 1-4") from None
    if not seeds:
        raise argparse.ArgumentTypeError(f"{whole!r}: no seed")
    return seeds


def sessions_arg(text: str) -> list[Path]:
    """``NAME:SEEDS`` (e.g. ``canopy:1-4`` or ``exp4:1,3``) → the session folders, simulated into
    the cache when absent; an argparse type (bad text raises ``argparse.ArgumentTypeError``)."""
    import argparse

    name, _, seeds = text.partition(":")
    if not seeds:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME:SEEDS, e.g. canopy:1-4 or exp4:1,3")
    return [session_dir(name, s) for s in seeds_arg(seeds, text)]


def detector_model():
    """The shipped simulator model and its file name (simulated sessions are what this scores)."""
    from pipeline.segment import load_model
    return load_model("sim"), "configs/detector-sim.json"


def read_visibility(root: Path) -> dict[tuple[str, str, str], float]:
    """{(view, camera, fruit): visible fraction} from ``ground_truth_views.csv`` ({} if absent)."""
    if not (root / "ground_truth_views.csv").is_file():
        return {}
    return {(r["view"], r["camera"], r["fruit"]): r["visible_fraction"] for r in read_view_visibility(root)}


@dataclass
class Scored:
    """One estimate against the truth.

    err_cam : (3,) estimate − truth in the *reported* left camera frame (what the thesis tables
        measure: the estimate through the reported pose vs the true position), metres.
    err_true_cam : (3,) estimate − truth in the *true* left camera frame (perception alone).
    cov : (3, 3) the estimate's covariance, left camera frame.
    truth_cam : (3,) truth in the true left camera frame.
    """

    view: str
    target: str
    method: str
    err_cam: np.ndarray
    err_true_cam: np.ndarray
    cov: np.ndarray | None
    truth_cam: np.ndarray
    visible: float = 1.0
    source_method: str = ""  # the observation's own method ('stereo', 'stereo-mask': paired with the right mask, 'dense', 'statistical')


def assign_to_truth(observations, truth_cam: dict[str, np.ndarray], rig, gate_frac: float = 0.8):
    """Pair each left detection with a true fruit whose centre projects inside its ellipse."""
    ids = list(truth_cam)
    dets = {}
    for o in observations:
        dets.setdefault(o.det_id, o.left)
    det_ids = list(dets)
    if not det_ids or not ids:
        return {}
    proj = rig.left.project(np.array([truth_cam[i] for i in ids]), distort=False)
    cost = np.full((len(det_ids), len(ids)), 1e6)
    for a, d in enumerate(det_ids):
        det = dets[d]
        dist = np.linalg.norm(proj - det.centroid, axis=1)
        ok = (dist < gate_frac * det.semi_axes[0]) & (np.array([truth_cam[i][2] for i in ids]) > 0)
        cost[a, ok] = dist[ok]
    r, c = linear_sum_assignment(cost)
    return {det_ids[i]: ids[j] for i, j in zip(r, c) if cost[i, j] < 1e6}


def score_session(root: Path, config, model, method_label: str | None = None, views=None):
    """Perceive every view of a simulated session and score the observations against the truth."""
    from pipeline.perceive import perceive_view
    from pipeline.session import load_session
    session = load_session(root)
    truth = {g.id: g.center for g in session.ground_truth()}
    true_poses = read_true_poses(root)
    vis = read_visibility(root)
    out, results = [], []
    for view in session.views if views is None else [v for v in session.views if v.id in views]:
        res = perceive_view(view, session.rig, model, config)
        results.append(res)
        left_T_world_true = invert_transform(true_poses[view.id])
        left_T_world_rep = invert_transform(view.world_T_left)
        truth_cam = {k: transform_points(left_T_world_true, c) for k, c in truth.items()}
        pairing = assign_to_truth(res.observations, truth_cam, session.rig)
        for o in res.observations:
            t = pairing.get(o.det_id)
            if t is None:
                continue
            label = method_label or o.method
            if o.method == "statistical" and method_label is None:
                label = f"statistical-{config.statistical_mode}"
            out.append(Scored(view.id, t, label,
                              err_cam=transform_points(left_T_world_rep, o.p_world) - transform_points(left_T_world_rep, truth[t]),
                              err_true_cam=o.p_left - truth_cam[t], cov=o.cov_left, truth_cam=truth_cam[t],
                              visible=vis.get((view.id, "left", t), 1.0),
                              source_method="stereo-mask" if o.from_right_mask else o.method))
    return out, results, session


def within_3sigma(scored: list[Scored]) -> tuple[float, float]:
    """Shares of errors (true camera frame) inside 3σ: (every axis |e_i| ≤ 3σ_i, Mahalanobis
    d² ≤ 14.16 — the 3-D equivalent of 3σ, 99.73 %)."""
    axis, maha = [], []
    for s in scored:
        if s.cov is None:
            continue
        e = s.err_true_cam
        sd = np.sqrt(np.diag(s.cov))
        axis.append(bool(np.all(np.abs(e) <= 3 * sd)))
        maha.append(float(e @ np.linalg.solve(s.cov, e)) <= 14.16)
    if not axis:
        return float("nan"), float("nan")
    return float(np.mean(axis)), float(np.mean(maha))


def assign_dets(dets, truth_cam: dict[str, np.ndarray], camera, gate_frac: float = 0.8) -> dict[int, str]:
    """Pair detections (ideal pixels of ``camera``) with true fruit (camera frame) whose centre
    projects inside 0.8 of the semi-major axis (Hungarian on pixel distance)."""
    ids = [k for k, c in truth_cam.items() if c[2] > 0]
    if not dets or not ids:
        return {}
    proj = camera.project(np.array([truth_cam[i] for i in ids]), distort=False)
    cost = np.full((len(dets), len(ids)), 1e6)
    for a, det in enumerate(dets):
        dist = np.linalg.norm(proj - det.centroid, axis=1)
        ok = dist < gate_frac * det.semi_axes[0]
        cost[a, ok] = dist[ok]
    r, c = linear_sum_assignment(cost)
    return {int(i): ids[j] for i, j in zip(r, c) if cost[i, j] < 1e6}


def match_quality(results, session, root: Path) -> dict:
    """Stereo matching against the truth: pairs possible (same fruit detected in both images),
    found, and correct."""
    truth = {g.id: g.center for g in session.ground_truth()}
    true_poses = read_true_poses(root)
    possible = found = correct = 0
    for res in results:
        left_T_world = invert_transform(true_poses[res.view_id])
        tl = {k: transform_points(left_T_world, c) for k, c in truth.items()}
        tr = {k: session.rig.R @ c + session.rig.T for k, c in tl.items()}
        al = assign_dets(res.left_detections, tl, session.rig.left)
        ar = assign_dets(res.right_detections, tr, session.rig.right)
        possible += len(set(al.values()) & set(ar.values()))
        found += len(res.matches)
        correct += sum(1 for i, j in res.matches if i in al and al[i] == ar.get(j))
    return {"possible": possible, "found": found, "correct": correct}
