"""Map accuracy against ground truth: pure metric functions, a markdown report and PNG plots.

Definitions: see :data:`DEFINITIONS` (the report prints them).
"""
from __future__ import annotations

import csv
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from .errors import CitrusmapError
from .frames import invert_transform

CHI2_3DOF_3SIGMA = 14.156  # χ²₃ quantile of 0.9973 = P(|x| ≤ 3σ) in 1-D
DEFAULT_GATE_M = 0.045

#: What the report's figures mean (markdown; printed under every report).
DEFINITIONS = """\
* **Matching**: map fruits are matched one-to-one to true fruits by the Hungarian method on
  the 3D distance between centres; a pair farther apart than the gate (default 45 mm, about
  one fruit radius) is not a match.
* **Reference camera** of a matched fruit: of the views that observed it (the map's
  `seen_from` optical centres; without them, every view that has the true centre in its
  image), the one whose left camera is nearest to the true centre.
* **Per-axis errors**: the error `e = estimate − truth` expressed in the reference camera's
  optical frame (X right, Y down, Z forward), as the thesis's tables are; world-axis errors
  are reported too.
* **Depth** is Z in the reference camera (the distance along its optical axis);
  **depth error %** = |e_Z| / Z_true · 100, averaged over matched fruit.
* **Within 3σ**: (a) Mahalanobis: eᵀ Σ⁻¹ e ≤ 14.16, the χ² (3 dof) quantile of 0.9973 (the
  probability of the 1-D ±3σ interval); (b) per axis: |e_i| ≤ 3 σ_i on every world axis.
* **Map recall** = matched true fruit at least half visible in some view / true fruit at least
  half visible in some view (`ground_truth_views.csv`; without it, all true fruit); a map fruit
  matched to a fruit seen less than half counts for precision, not for recall (until
  2026-12-25 it counted for both, and recall could pass 100 %). **Map precision** = matched map
  fruit / map fruit.  **Count error** = map fruit − true fruit.
* **Detection recall / precision** (per-view detections, when given): a detection matches a
  true fruit of that view when its centroid is within the fruit's projected radius of the
  projected true centre (Hungarian); recall is over fruit at least half visible in the view.
"""
HALF_VISIBLE = 0.5


class EvaluationError(CitrusmapError):
    """Evaluation input is missing or inconsistent (the message names the file)."""


# --------------------------------------------------------------------------- matching
def match_points(estimates: np.ndarray, truths: np.ndarray, gate: float) -> np.ndarray:
    """One-to-one matches of (N,3) estimates to (M,3) truths by Hungarian on distance.

    Returns
    -------
    (K, 2) int array of (estimate index, truth index) with distance ≤ ``gate`` (metres or pixels,
    the same unit as the points).
    """
    est, tru = np.asarray(estimates, float), np.asarray(truths, float)
    if len(est) == 0 or len(tru) == 0:
        return np.zeros((0, 2), int)
    est, tru = est.reshape(len(est), -1), tru.reshape(len(tru), -1)
    d = np.linalg.norm(est[:, None, :] - tru[None, :, :], axis=2)
    cost = np.where(d <= gate, d, 1e6)  # out-of-gate pairs are possible but never chosen over none
    rows, cols = linear_sum_assignment(cost)
    keep = d[rows, cols] <= gate
    return np.column_stack([rows[keep], cols[keep]]).astype(int)


@dataclass
class FruitError:
    """One matched map fruit and its error.

    Attributes
    ----------
    map_id, truth_id : ids.
    estimate, truth : (3,) world, metres.
    covariance : (3, 3) fused covariance, m².
    error_world : (3,) estimate − truth, world axes, metres.
    error_cam : (3,) the same in the reference camera's optical frame, metres.
    depth : Z of the true centre in the reference camera, metres.
    view : the reference camera's view id.
    mahalanobis2 : eᵀ Σ⁻¹ e.
    """

    map_id: str
    truth_id: str
    estimate: np.ndarray
    truth: np.ndarray
    covariance: np.ndarray
    error_world: np.ndarray
    error_cam: np.ndarray
    depth: float
    view: str
    mahalanobis2: float

    @property
    def depth_error_pct(self) -> float:
        return float(abs(self.error_cam[2]) / self.depth * 100.0)

    @property
    def within_3sigma_axes(self) -> bool:
        sigma = np.sqrt(np.clip(np.diag(self.covariance), 0, None))
        return bool(np.all(np.abs(self.error_world) <= 3.0 * sigma))


def _in_image(rig, left_T_world, point) -> bool:
    p = left_T_world[:3, :3] @ point + left_T_world[:3, 3]
    if p[2] <= 0:
        return False
    uv = rig.left.project(p[None])[0]
    return bool(0 <= uv[0] < rig.left.width and 0 <= uv[1] < rig.left.height)


def reference_view(truth: np.ndarray, seen_from: np.ndarray, views, rig=None):
    """The view (of ``views``, each with ``id`` and ``world_T_left``) that serves as depth reference.

    Views observing the fruit are those whose left optical centre is within 1 mm of one of
    ``seen_from`` (K,3); when there are none, views whose left image contains the true centre
    (needs ``rig``), else all views.  Of those, the nearest to ``truth``.
    """
    centres = np.array([v.world_T_left[:3, 3] for v in views]).reshape(-1, 3)
    candidates = []
    seen_from = np.asarray(seen_from, float).reshape(-1, 3)
    if len(seen_from):
        d = np.linalg.norm(centres[:, None] - seen_from[None], axis=2).min(axis=1)
        candidates = list(np.flatnonzero(d < 1e-3))
    if not candidates and rig is not None:
        candidates = [i for i, v in enumerate(views) if _in_image(rig, invert_transform(v.world_T_left), truth)]
    if not candidates:
        candidates = list(range(len(views)))
    best = min(candidates, key=lambda i: np.linalg.norm(centres[i] - truth))
    return views[best]


def fruit_errors(fruits, truth_ids, truth_centers, views, rig=None, gate: float = DEFAULT_GATE_M
                 ) -> list[FruitError]:
    """Match map fruits to true fruits and compute each match's error.

    Parameters
    ----------
    fruits : ``fusion.model.MapFruit`` list (already filtered to the statuses evaluated).
    truth_ids : (M,) ids; truth_centers : (M, 3) world, metres.
    views : session views (``id``, ``world_T_left``) for the reference camera.
    rig : StereoRig, to find views that see a fruit when the map has no ``seen_from``.
    gate : matching gate, metres.
    """
    truth_centers = np.asarray(truth_centers, float).reshape(-1, 3)
    est = np.array([f.position for f in fruits], float).reshape(-1, 3)
    out = []
    for i, j in match_points(est, truth_centers, gate):
        f, t = fruits[i], truth_centers[j]
        view = reference_view(t, f.seen_from, views, rig)
        left_T_world = invert_transform(view.world_T_left)
        e = est[i] - t
        e_cam = left_T_world[:3, :3] @ e
        depth = float((left_T_world[:3, :3] @ t + left_T_world[:3, 3])[2])
        try:
            m2 = float(e @ np.linalg.solve(f.covariance, e))
        except np.linalg.LinAlgError:
            m2 = float("inf")
        out.append(FruitError(f.id, truth_ids[j], est[i], t, np.asarray(f.covariance, float), e, e_cam,
                              depth, view.id, m2))
    return out


# --------------------------------------------------------------------------- visibility
def read_truth_views(path: str | Path) -> list[dict]:
    """Rows of ``ground_truth_views.csv``: view, fruit id, visible fraction, optional u, v, radius_px.

    Accepts the column names ``view``; ``id``/``fruit``/``fruit_id``; ``visible_fraction``/
    ``visible``/``visibility``; ``u``, ``v`` (raw left pixels); ``radius_px``/``r_px`` or
    ``full_px`` (radius ≈ √(full_px/π)); with a ``camera`` column only ``left`` rows are kept.
    """
    path = Path(path)
    rows = []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        cols = reader.fieldnames or []

        def pick(*names):
            for n in names:
                if n in cols:
                    return n
            return None
        c_view, c_id = pick("view", "view_id"), pick("id", "fruit", "fruit_id")
        c_vis = pick("visible_fraction", "visible", "visibility", "left_visible_fraction")
        if c_view is None or c_id is None or c_vis is None:
            raise EvaluationError(f"{path}: needs columns view, id and visible_fraction; has {cols}")
        c_u, c_v, c_r = pick("u", "left_u"), pick("v", "left_v"), pick("radius_px", "r_px", "left_radius_px")
        c_full = pick("full_px")  # pixels of the whole fruit: radius ≈ √(full/π)
        c_cam = pick("camera")
        for k, row in enumerate(reader, start=2):
            if c_cam and row[c_cam] not in ("left", ""):
                continue  # detection scores are for the left image
            try:
                radius = float(row[c_r]) if c_r and row[c_r] not in ("", None) else None
                if radius is None and c_full and row[c_full] not in ("", None):
                    radius = float(np.sqrt(float(row[c_full]) / np.pi))
                rows.append({
                    "view": row[c_view], "id": row[c_id], "visible": float(row[c_vis]),
                    "u": float(row[c_u]) if c_u and row[c_u] not in ("", None) else None,
                    "v": float(row[c_v]) if c_v and row[c_v] not in ("", None) else None,
                    "radius_px": radius,
                })
            except ValueError as exc:
                raise EvaluationError(f"{path}: line {k}: bad number ({exc})") from None
    return rows


def half_visible_ids(truth_views: list[dict], threshold: float = HALF_VISIBLE) -> set[str]:
    """Ids of true fruit at least ``threshold`` visible in some view."""
    return {r["id"] for r in truth_views if r["visible"] >= threshold}


def detection_scores(detections_by_view: dict, truth_views: list[dict], threshold: float = HALF_VISIBLE,
                     default_radius_px: float = 20.0) -> dict:
    """Per-view detection recall and precision against projected true centres.

    Parameters
    ----------
    detections_by_view : {view id: (N, 2) detection centroids, raw left pixels}.
    truth_views : rows of :func:`read_truth_views` with ``u``, ``v`` (and ``radius_px``).
    threshold : visible fraction from which a fruit must be found (recall's denominator).

    A detection matched to a fruit less visible than the threshold is neither a hit nor a
    false positive (it found a real, mostly hidden fruit).
    """
    tp = fn = fp = 0
    by_view: dict[str, list[dict]] = {}
    for r in truth_views:
        if r["u"] is not None:
            by_view.setdefault(r["view"], []).append(r)
    for vid, dets in detections_by_view.items():
        dets = np.asarray(dets, float).reshape(-1, 2)
        rows = [r for r in by_view.get(vid, []) if r["visible"] > 0]
        truth_uv = np.array([[r["u"], r["v"]] for r in rows]).reshape(-1, 2)
        radii = np.array([r["radius_px"] or default_radius_px for r in rows])
        if len(dets) and len(rows):
            d = np.linalg.norm(dets[:, None] - truth_uv[None], axis=2)
            cost = np.where(d <= radii[None], d, 1e6)
            ri, ci = linear_sum_assignment(cost)
            ok = d[ri, ci] <= radii[ci]
            matched_det, matched_truth = set(ri[ok]), set(ci[ok])
        else:
            matched_det, matched_truth = set(), set()
        for k, r in enumerate(rows):
            if r["visible"] >= threshold:
                tp += k in matched_truth
                fn += k not in matched_truth
        fp += len(dets) - len(matched_det)
    recall = tp / (tp + fn) if tp + fn else float("nan")
    precision = tp / (tp + fp) if tp + fp else float("nan")
    return {"tp": tp, "fn": fn, "fp": fp, "recall": recall, "precision": precision}


# --------------------------------------------------------------------------- summary
@dataclass
class Evaluation:
    """Everything the report shows."""

    errors: list[FruitError]
    n_map: int
    n_truth: int
    n_truth_visible: int
    status_counts: dict
    gate: float
    detection: dict | None = None
    extra: dict = field(default_factory=dict)
    visible_ids: set[str] | None = None  # the fruit recall is over (None: every true fruit)

    def summary(self) -> dict:
        """Scalar figures (mm, %, shares) of the evaluation."""
        n = len(self.errors)
        # recall's numerator and denominator are the same set of fruit
        n_visible_matched = n if self.visible_ids is None else sum(e.truth_id in self.visible_ids for e in self.errors)
        s = {"n_map": self.n_map, "n_truth": self.n_truth, "n_truth_visible": self.n_truth_visible,
             "n_matched": n, "n_matched_visible": n_visible_matched, "count_error": self.n_map - self.n_truth,
             "map_recall": n_visible_matched / self.n_truth_visible if self.n_truth_visible else float("nan"),
             "map_precision": n / self.n_map if self.n_map else float("nan")}
        if n:
            ec = np.array([e.error_cam for e in self.errors]) * 1000
            ew = np.array([e.error_world for e in self.errors]) * 1000
            s.update({
                "mae_cam_mm": np.abs(ec).mean(axis=0), "std_cam_mm": ec.std(axis=0, ddof=1 if n > 1 else 0),
                "mae_world_mm": np.abs(ew).mean(axis=0), "std_world_mm": ew.std(axis=0, ddof=1 if n > 1 else 0),
                "rms_3d_mm": float(np.sqrt((ew ** 2).sum(axis=1).mean())),
                "depth_error_pct": float(np.mean([e.depth_error_pct for e in self.errors])),
                "depth_error_pct_max": float(np.max([e.depth_error_pct for e in self.errors])),
                "within_3sigma_mahalanobis": float(np.mean([e.mahalanobis2 <= CHI2_3DOF_3SIGMA for e in self.errors])),
                "within_3sigma_axes": float(np.mean([e.within_3sigma_axes for e in self.errors])),
                "depth_range_m": (float(min(e.depth for e in self.errors)), float(max(e.depth for e in self.errors))),
            })
        if self.detection:
            s["detection_recall"] = self.detection["recall"]
            s["detection_precision"] = self.detection["precision"]
        return s


def evaluate_map(fruits, truth, views, rig=None, truth_views: list[dict] | None = None,
                 statuses=("confirmed", "tentative"), gate: float = DEFAULT_GATE_M,
                 detections_by_view: dict | None = None) -> Evaluation:
    """Evaluate map fruits (``MapFruit`` list) against true fruits (``GroundTruthFruit`` list).

    Only fruits whose status is in ``statuses`` count as the map.  ``truth_views`` (rows of
    :func:`read_truth_views`) restricts recall to fruit at least half visible in some view and
    allows detection scores from ``detections_by_view``.
    """
    counts: dict[str, int] = {}
    for f in fruits:
        counts[f.status] = counts.get(f.status, 0) + 1
    mapped = [f for f in fruits if f.status in statuses]
    ids = [t.id for t in truth]
    centers = np.array([t.center for t in truth], float).reshape(-1, 3)
    errors = fruit_errors(mapped, ids, centers, views, rig, gate)
    n_visible, visible = len(truth), None
    if truth_views:
        visible = half_visible_ids(truth_views) & set(ids)
        n_visible = len(visible)
    det = detection_scores(detections_by_view, truth_views) if (detections_by_view and truth_views) else None
    return Evaluation(errors, len(mapped), len(truth), n_visible, counts, gate, det, visible_ids=visible)


# --------------------------------------------------------------------------- report
def _fmt(x, nd=2):
    if isinstance(x, float) and not np.isfinite(x):
        return "–"
    return f"{x:.{nd}f}"


def report_markdown(ev: Evaluation, title: str = "Map evaluation", plots: dict | None = None) -> str:
    """Thesis-style markdown tables of an :class:`Evaluation` (mm and % in tables)."""
    s = ev.summary()
    lines = [f"# {title}", ""]
    lines += ["| quantity | value |", "|---|---|",
              f"| true fruit | {s['n_truth']} |",
              f"| true fruit at least half visible in some view | {s['n_truth_visible']} |",
              f"| map fruit evaluated (statuses: {', '.join(f'{k} {v}' for k, v in sorted(ev.status_counts.items())) or 'none'}) | {s['n_map']} |",
              f"| matched (gate {ev.gate * 1000:.0f} mm) | {s['n_matched']} "
              f"({s['n_matched_visible']} of them at least half visible in some view) |",
              f"| map count error (map − truth) | {s['count_error']:+d} |",
              f"| map recall | {_fmt(100 * s['map_recall'], 1)} % |",
              f"| map precision | {_fmt(100 * s['map_precision'], 1)} % |"]
    if "detection_recall" in s:
        d = ev.detection
        lines += [f"| per-view detection recall (≥ half visible) | {_fmt(100 * s['detection_recall'], 1)} % "
                  f"({d['tp']}/{d['tp'] + d['fn']}) |",
                  f"| per-view detection precision | {_fmt(100 * s['detection_precision'], 1)} % "
                  f"({d['tp']}/{d['tp'] + d['fp']}) |"]
    if s["n_matched"]:
        lo, hi = s["depth_range_m"]
        lines += [f"| RMS 3D error | {_fmt(s['rms_3d_mm'])} mm |",
                  f"| **mean depth error** | **{_fmt(s['depth_error_pct'], 3)} %** (max {_fmt(s['depth_error_pct_max'], 2)} %, depths {lo:.2f}–{hi:.2f} m) |",
                  f"| errors within 3σ (Mahalanobis, χ²₃ ≤ {CHI2_3DOF_3SIGMA}) | {_fmt(100 * s['within_3sigma_mahalanobis'], 1)} % |",
                  f"| errors within 3σ (every world axis) | {_fmt(100 * s['within_3sigma_axes'], 1)} % |"]
        for k, v in ev.extra.items():
            lines.append(f"| {k} | {v} |")
        lines += ["", "Per-axis error of the fused map, reference camera frame (X right, Y down, Z = depth), "
                  "and world axes:", "",
                  "| frame | mean abs X (mm) | mean abs Y (mm) | mean abs Z (mm) | std X (mm) | std Y (mm) | std Z (mm) |",
                  "|---|---|---|---|---|---|---|",
                  "| camera | " + " | ".join(_fmt(x) for x in s["mae_cam_mm"]) + " | "
                  + " | ".join(_fmt(x) for x in s["std_cam_mm"]) + " |",
                  "| world | " + " | ".join(_fmt(x) for x in s["mae_world_mm"]) + " | "
                  + " | ".join(_fmt(x) for x in s["std_world_mm"]) + " |",
                  "", "Per fruit:", "",
                  "| map id | true id | depth (m) | eX (mm) | eY (mm) | eZ (mm) | depth err (%) | Mahalanobis² | ref. view |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for e in sorted(ev.errors, key=lambda e: e.truth_id):
            lines.append(f"| {e.map_id} | {e.truth_id} | {e.depth:.3f} | " + " | ".join(_fmt(x * 1000) for x in e.error_cam)
                         + f" | {_fmt(e.depth_error_pct, 3)} | {_fmt(e.mahalanobis2, 2)} | {e.view} |")
    else:
        lines += ["", "No map fruit matched a true fruit."]
    if plots:
        lines += [""] + [f"![{name}]({path})" for name, path in plots.items()]
    lines += ["", "## Definitions", "", DEFINITIONS]
    return "\n".join(lines)


def write_plots(ev: Evaluation, out_dir: str | Path, prefix: str = "report-", truth=None, fruits=None) -> dict:
    """Draw the report's PNGs (error vs distance, estimated vs actual, top view) into ``out_dir``.

    Returns {name: file name}.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {}
    errs = ev.errors
    depth = np.array([e.depth for e in errs])
    ec = np.array([e.error_cam for e in errs]).reshape(-1, 3) * 1000

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    for k, (name, c) in enumerate(zip("XYZ", ("tab:red", "tab:green", "tab:blue"))):
        ax.scatter(depth, ec[:, k], s=14, color=c, label=f"e{name}")
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xlabel("depth Z of the true centre in the reference camera (m)")
    ax.set_ylabel("error (mm)")
    ax.set_title("Fused map error vs distance (camera frame)")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    files["error vs distance"] = f"{prefix}error-vs-distance.png"
    fig.savefig(out_dir / files["error vs distance"])
    plt.close(fig)

    fig, axes = plt.subplots(1, 3, figsize=(10, 3.5), dpi=110)
    est = np.array([e.estimate for e in errs]).reshape(-1, 3)
    tru = np.array([e.truth for e in errs]).reshape(-1, 3)
    for k, ax in enumerate(axes):
        ax.scatter(tru[:, k], est[:, k], s=12)
        if len(tru):
            lo, hi = min(tru[:, k].min(), est[:, k].min()), max(tru[:, k].max(), est[:, k].max())
            ax.plot([lo, hi], [lo, hi], "k--", lw=0.7)
        ax.set_xlabel(f"actual {'xyz'[k]} (m, world)")
        ax.set_ylabel(f"estimated {'xyz'[k]} (m)")
        ax.grid(alpha=0.3)
    fig.suptitle("Estimated vs actual fruit centre per world axis")
    fig.tight_layout()
    files["estimated vs actual"] = f"{prefix}estimated-vs-actual.png"
    fig.savefig(out_dir / files["estimated vs actual"])
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 5), dpi=110)
    if truth is not None:
        tc = np.array([t.center for t in truth]).reshape(-1, 3)
        ax.scatter(tc[:, 0], tc[:, 1], s=120, facecolors="none", edgecolors="k", label="true fruit")
        for t in truth:
            ax.annotate(t.id, t.center[:2], fontsize=6, xytext=(4, 4), textcoords="offset points")
    if fruits is not None:
        from matplotlib.patches import Ellipse
        colors = {"tentative": "gold", "confirmed": "tab:green", "picked": "grey", "lost": "tab:red"}
        for f in fruits:
            cov = np.asarray(f.covariance)[:2, :2]
            w, v = np.linalg.eigh(cov)
            ang = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
            ax.add_patch(Ellipse(f.position[:2], 2 * 3 * np.sqrt(max(w[1], 0)), 2 * 3 * np.sqrt(max(w[0], 0)),
                                 angle=ang, color=colors.get(f.status, "b"), alpha=0.35))
            ax.plot(*f.position[:2], "+", color=colors.get(f.status, "b"), ms=6)
        for st, c in colors.items():
            if any(f.status == st for f in fruits):
                ax.plot([], [], "s", color=c, alpha=0.6, label=f"map: {st} (+ centre, 3σ ellipse)")
    if truth is not None and len(truth):  # frame the tree, not the widest ellipse
        lo, hi = tc[:, :2].min(axis=0) - 0.15, tc[:, :2].max(axis=0) + 0.15
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, world)")
    ax.set_ylabel("y (m, world)")
    ax.set_title("Top view: map vs truth")
    ax.legend(loc="best", fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    files["top view"] = f"{prefix}top-view.png"
    fig.savefig(out_dir / files["top view"])
    plt.close(fig)
    return files


@contextmanager
def open_inputs(session_root: str | Path, db: str | Path):
    """Load a session and its ground truth and open the map store ``db`` read-only.

    A context manager yielding ``(session, truth, store)``: the :class:`fusion.store.MapStore`
    is opened once, with ``create=False`` (an absent map is an error, not a new map), and closed
    on exit, so a caller can read both the fruit and the views from the one connection.

    Raises
    ------
    EvaluationError
        The session has no ground_truth.csv, or ``db`` is not a file (checked in this order,
        after the session itself).
    """
    from fusion.store import MapStore
    from .session import load_session

    session = load_session(session_root)
    if not session.ground_truth_path.exists():
        raise EvaluationError(f"{session.ground_truth_path}: ground truth not found; evaluation needs it")
    truth = session.ground_truth()
    db = Path(db)
    if not db.is_file():
        raise EvaluationError(f"{db}: map database not found")
    with MapStore(db, create=False) as store:
        yield session, truth, store


def evaluate_session_map(session, truth, fruits, gate: float = DEFAULT_GATE_M,
                         statuses=("confirmed", "tentative")) -> Evaluation:
    """:func:`evaluate_map` of ``fruits`` against a loaded session's ``truth``, with its
    ``ground_truth_views.csv`` when the session has one."""
    tv_path = session.root / "ground_truth_views.csv"
    truth_views = read_truth_views(tv_path) if tv_path.exists() else None
    return evaluate_map(fruits, truth, session.views, session.rig, truth_views, statuses, gate)
