"""Where a fused map's recall and precision go, on simulated sessions.

For every true fruit at least half visible in some view that the map lacks, and for every live map
fruit that matches no true fruit (a phantom), one cause, read from the map's own record (each
observation's association decision and, for those left out of the graph, its reason —
:data:`fusion.mapper.REASONS`):

missed fruit, the first that applies
  ``no observation within 5 cm``      perception: not detected, or every estimate of it is off
  ``observations left out: CODE``     every estimate near it was rejected, ignored or absorbed
  ``its map fruit was lost``          a map fruit within 4 cm was marked lost (predicted, not seen)
  ``its map fruit is 4–9 cm off``     fused, but beyond the 4 cm match gate
  ``its map fruit matched another``   the map fruit near it was given to a neighbour (Hungarian)
  ``observations went elsewhere``     its estimates fed map fruit more than 9 cm from it

phantom, the first that applies
  ``duplicate``                       its nearest true fruit (≤ 4 cm) is matched to another map fruit
  ``mislocated real fruit``           a true fruit lies 4–9 cm away
  ``nothing within 9 cm``             no true fruit near; ``range off`` when the rays of its estimates
                                      pass within 2 cm of a true fruit (the bearing right, the range
                                      not), else ``no fruit on its rays`` (a false detection)
  each phantom cause ends with the methods of its estimates and its status

For each missed fruit it also counts the views with an estimate whose *ray* passes within
``RAY_M`` of the fruit's centre, at any range, kept or left out, and not one that fed a map fruit
matched to another true fruit (``ray_views``): how many views give its bearing, which a fruit
placed from the bearings of several views would need.

Usage::

    python scripts/diagnose_map.py SESSION [SESSION …] [--method best|stereo|statistical] [--no-dense]
        [--no-mask-edges]
        [--mapper JSON] [--noise JSON] [-v]

Perception runs as in ``scripts/eval_fusion.py`` (same cache); the map is built in a temporary
file with the default :class:`fusion.mapper.MapperConfig` (or ``--mapper`` / ``--noise`` overrides,
as in ``scripts/eval_fusion.py``). ``diagnose`` itself works on any
:class:`fusion.store.MapStore`.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusion.synthetic import score_map  # noqa: E402

MATCH_GATE_M = 0.04   # as scripts/eval_fusion.py scores maps
NEAR_M = 0.05         # an estimate "of" a fruit
OFF_M = 0.09          # a map fruit this near is that fruit mislocated
RAY_M = 0.015         # an estimate's ray this near a fruit's centre gives that fruit's bearing


def diagnose(store, centres: np.ndarray, ids: list[str], half_visible: set[str]) -> dict:
    """Causes of the misses and phantoms of the map in ``store`` against true ``centres`` (N, 3).

    Returns ``{"missed": {fruit id: cause}, "phantoms": {map fruit id: cause}, "ray_views":
    {missed fruit id: (views with an estimate on its ray, True when all those estimates are
    single-camera ones the map ignored or rejected)}, "recall": …, "precision": …}``; recall is over
    ``half_visible``, precision over live map fruit.
    """
    centres = np.asarray(centres, float).reshape(-1, 3)
    live = store.fruits(include_picked=True, include_lost=False)
    every = {f.id: f for f in store.fruits(include_picked=True, include_lost=True)}
    score = score_map(live, centres, MATCH_GATE_M)
    fruit_of_truth = {c: live[f].id for f, c in score["matched"]}
    truth_of_fruit = {live[f].id: c for f, c in score["matched"]}
    rows = store.db.execute("SELECT action, fruit_id, reason, px, py, pz, view_idx, method FROM observations").fetchall()
    obs_pos = np.array([r[3:6] for r in rows], float).reshape(-1, 3)
    cameras = {v.index: v.reported_pose[:3, 3] for v in store.views()}
    obs_cam = np.array([cameras[r[6]] for r in rows], float).reshape(-1, 3)
    obs_ray = obs_pos - obs_cam
    obs_ray /= np.maximum(np.linalg.norm(obs_ray, axis=1, keepdims=True), 1e-12)
    used_by = {}  # map fruit → [(method, camera centre, estimate)] of the estimates it took
    for fid, method, view_idx, *p in store.db.execute(
            "SELECT fruit_id, method, view_idx, px, py, pz FROM observations WHERE action IN ('new', 'match', 'move')"):
        used_by.setdefault(fid, []).append((method, cameras[view_idx], np.array(p, float)))

    missed, ray_views = {}, {}
    for c, fid in enumerate(ids):
        if fid not in half_visible or c in fruit_of_truth:
            continue
        on_ray = [i for i in np.flatnonzero(_off_ray(obs_cam, obs_ray, centres[c]) < RAY_M)
                  if truth_of_fruit.get(rows[i][1], c) == c]  # not an estimate of the fruit in front or behind
        ray_views[fid] = (len({rows[i][6] for i in on_ray}), bool(len(on_ray)) and all(
            rows[i][7] != "stereo" and rows[i][0] in ("ignored", "rejected") for i in on_ray))
        near = [rows[i] for i in np.flatnonzero(np.linalg.norm(obs_pos - centres[c], axis=1) < NEAR_M)]
        fed = {r[1] for r in near if r[1] is not None and r[1] in every}
        dist = {f: float(np.linalg.norm(every[f].position - centres[c])) for f in fed}
        if not near:
            missed[fid] = "no observation within 5 cm"
        elif not fed:
            codes = sorted({(r[2] or r[0]).split(":")[0] for r in near})
            missed[fid] = "observations left out: " + ", ".join(codes)
        elif any(every[f].status == "lost" and d < MATCH_GATE_M for f, d in dist.items()):
            missed[fid] = "its map fruit was lost"
        elif any(every[f].status != "lost" and d < MATCH_GATE_M for f, d in dist.items()):
            missed[fid] = "its map fruit matched another"
        elif any(d < OFF_M for d in dist.values()):
            missed[fid] = "its map fruit is 4–9 cm off"
        else:
            missed[fid] = "observations went elsewhere"

    phantoms = {}
    for f in live:
        if f.id in truth_of_fruit:
            continue
        d = np.linalg.norm(centres - f.position, axis=1) if len(centres) else np.array([np.inf])
        k = int(np.argmin(d))
        if d[k] < MATCH_GATE_M and k in fruit_of_truth:
            cause = "duplicate"
        elif d[k] < OFF_M:
            cause = "mislocated real fruit"
        else:
            across = [_ray_distance(camera, p, centres) for _, camera, p in used_by.get(f.id, [])]
            cause = "nothing within 9 cm, " + ("range off" if across and min(across) < 0.02 else "no fruit on its rays")
        methods = "+".join(sorted({m for m, _, _ in used_by.get(f.id, [])})) or "none"
        phantoms[f.id] = f"{cause} ({methods}, {f.status})"
    n_half = len(half_visible & set(ids))
    recall = sum(1 for c in fruit_of_truth if ids[c] in half_visible) / n_half if n_half else float("nan")
    precision = len(truth_of_fruit) / len(live) if live else float("nan")
    return {"missed": missed, "phantoms": phantoms, "ray_views": ray_views, "recall": recall, "precision": precision}


def _ray_distance(camera: np.ndarray, point: np.ndarray, centres: np.ndarray) -> float:
    """Least distance (m) of the true ``centres`` from the ray camera → point, in front of the camera."""
    ray = (point - camera) / np.linalg.norm(point - camera)
    return float(np.min(_off_ray(camera, ray, centres))) if len(centres) else float("inf")


def _off_ray(origins: np.ndarray, rays: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance (m) of ``points`` from the rays from ``origins`` along unit ``rays`` (each (3,) or
    (N, 3), broadcast against each other); inf for a point behind its ray's origin."""
    rel = points - origins
    along = np.einsum("...i,...i->...", rel, rays)
    across = np.linalg.norm(rel - along[..., None] * rays, axis=-1)
    return np.where(along > 0, across, np.inf)


def diagnose_session(root: Path, method: str) -> dict:
    """Perceive (cached), fuse into a temporary map and :func:`diagnose` one simulated session."""
    import eval_fusion

    from fusion.store import MapStore
    from pipeline.session import load_session
    from pipeline.sim import read_view_visibility

    session = load_session(root)
    truth = session.ground_truth()
    half = {r["fruit"] for r in read_view_visibility(root) if r["camera"] == "left" and r["visible_fraction"] >= 0.5}
    obs = eval_fusion.perceive_all(session, root)
    with tempfile.TemporaryDirectory() as tmp, MapStore(Path(tmp) / "map.sqlite") as store:
        eval_fusion.fuse_views(store, session, root, obs, method)
        return diagnose(store, np.array([g.center for g in truth]), [g.id for g in truth], half)


def main(argv=None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import eval_fusion

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sessions", nargs="+", type=Path)
    ap.add_argument("--method", default="best", choices=("best", "stereo", "statistical"))
    eval_fusion.add_map_perception_arguments(ap)
    ap.add_argument("--mapper", default="{}", help="JSON of MapperConfig fields to override, as in eval_fusion.py")
    ap.add_argument("--noise", default="{}", help="JSON of NoiseModel fields to override, as in eval_fusion.py")
    ap.add_argument("-v", "--verbose", action="store_true", help="one line per missed fruit and phantom")
    args = ap.parse_args(argv)
    eval_fusion.apply_overrides(ap, args.noise, args.mapper)
    eval_fusion.apply_map_perception(args)
    missed, phantoms, on_rays = Counter(), Counter(), Counter()
    for root in args.sessions:
        d = diagnose_session(root, args.method)
        print(f"{root.name} ({args.method}): recall ½-visible {d['recall']:.2f}, precision {d['precision']:.2f}, "
              f"{len(d['missed'])} missed, {len(d['phantoms'])} phantoms")
        for what, table, total in (("missed", d["missed"], missed), ("phantom", d["phantoms"], phantoms)):
            for fid, cause in sorted(table.items()):
                total[cause] += 1
                if args.verbose:
                    extra = ""
                    if what == "missed":
                        n, left_out = d["ray_views"][fid]
                        extra = f"; on the ray of estimates in {n} view(s)" + (", all left out" if left_out else "")
                    print(f"  {what} {fid}: {cause}{extra}")
        for n, left_out in d["ray_views"].values():
            on_rays["none" if n == 0 else "one view" if n == 1 else
                    "two or more views, all left-out single-camera" if left_out else "two or more views"] += 1
    for title, total in (("missed half-visible fruit", missed), ("phantoms (live map fruit matching no fruit)", phantoms)):
        print(f"\n| {title} | count |\n|---|---:|")
        for cause, n in total.most_common():
            print(f"| {cause} | {n} |")
    print(f"\n| missed fruit: views with an estimate on its ray (≤ {100 * RAY_M:.1f} cm) | count |\n|---|---:|")
    for what in ("none", "one view", "two or more views", "two or more views, all left-out single-camera"):
        print(f"| {what} | {on_rays[what]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
