#!/usr/bin/env python
"""Time the per-view perception of one 640×480 stereo pair on one core.

What is timed per pair (images already decoded): detect in the left and the right image
(Fisher-LDA segmentation, clean-up, splitting, ellipse fits on boundary points that are
undistorted — the pipeline rectifies *detection points*, not whole images), map the
detections to rectified pixels, match (Hungarian), triangulate and build the observations
with covariances.  Whole-image rectification (cv2.remap of both images), which the pipeline
does not need, is timed separately for reference.

Then, for visual servoing, ``pipeline.track.track_fruit`` is timed on the same pairs: one known
fruit (every fruit at least half visible in both images), searched in windows of both images
from a prediction — the true centre off by ``--track-sigma`` per axis (seeded), and the real
chain's, the fused map of these views; its error is compared with the whole-pair pipeline's
estimate of the same fruit (the observation nearest the prediction within one fruit radius).

Usage:  .venv/bin/python scripts/bench_perception.py [--pairs N] [--scenario canopy] [--write-docs]
"""
from __future__ import annotations

import argparse
import os
import platform
import re
import statistics
import sys
import time
from pathlib import Path

# one core means one BLAS thread too: NumPy's OpenBLAS would otherwise keep a thread spinning on
# the other core between its small matrix products (the citrusmap command sets the same)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))

from pipeline.perceive import PerceptionConfig, map_perception, perceive_images  # noqa: E402
from pipeline.rig import rectify, rectify_images  # noqa: E402


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def numba_version() -> str:
    import numba
    return numba.__version__


def python_loop_seconds(n: int = 3_000_000) -> float:
    """Seconds for a plain Python loop of ``n`` additions: a yardstick of the machine's speed at
    the time (shared and virtual machines change speed with their neighbours' load), to compare
    runs made at different times or on different machines."""
    t0 = time.perf_counter()
    total = 0
    for i in range(n):
        total += i
    return time.perf_counter() - t0


def load_pairs(scenario: str, n: int, seed: int):
    """(rig, [(view_id, left, right, world_T_left)], session folder) from the simulator, decoded
    up front."""
    from perception_eval import session_dir
    from pipeline.session import load_session
    root = session_dir(scenario, seed, n_views=n)
    session = load_session(root)
    pairs = [(v.id, v.load_left(), v.load_right(), v.world_T_left) for v in session.views]
    return session.rig, pairs, root


def _track_once(rig, left, right, p_true, p_pred, model, observations, times, err_track, err_whole, methods):
    """Track one fruit from ``p_pred``; record the time, the error and the whole pair's error."""
    from pipeline.estimate import DEFAULT_FRUIT
    from pipeline.track import track_fruit

    t0 = time.perf_counter()
    res = track_fruit(left, right, rig, p_pred, model)
    times.append(1e3 * (time.perf_counter() - t0))
    methods[res.method] = methods.get(res.method, 0) + 1
    err_track.append(np.inf if res.estimate is None else float(np.linalg.norm(res.estimate.p - p_true)))
    uv = rig.left.project(p_pred[None])[0]
    r_px = rig.left.fx * DEFAULT_FRUIT.equatorial_radius / np.linalg.norm(p_pred)
    near = [o for o in observations if np.hypot(*(o.left.raw_centroid - uv)) < r_px]
    best = min(near, key=lambda o: np.hypot(*(o.left.raw_centroid - uv))) if near else None
    err_whole.append(np.inf if best is None else float(np.linalg.norm(best.p_left - p_true)))


def bench_tracking(rig, pairs, root, model, results, sigma_m: float, seed: int = 0) -> list[str]:
    """Time :func:`pipeline.track.track_fruit` and compare it with the whole-pair estimates
    (``results``: view id → ViewResult), from two kinds of prediction: the true centre plus
    ``sigma_m`` noise per axis, and the real chain's (the map fused from the whole-pair
    observations of these views, each confirmed map fruit tracked in every view that shows its
    true fruit at least half in both images)."""
    import tempfile

    from fusion.mapper import Mapper
    from fusion.store import MapStore
    from pipeline.frames import invert_transform, transform_points
    from pipeline.session import load_session
    from pipeline.sim import read_view_visibility

    session = load_session(root)
    truth = {g.id: g.center for g in session.ground_truth()}
    vis = {(r["view"], r["camera"], r["fruit"]): r["visible_fraction"] for r in read_view_visibility(root)}
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory() as tmp, MapStore(Path(tmp) / "map.sqlite") as store:
        mapper = Mapper(store, rig, session="bench")
        for view in session.views:
            mapper.ingest(view, results[view.id].observations)
        mapped = {}
        for f in store.fruits(include_tentative=False):
            fid, centre = min(truth.items(), key=lambda kv: np.linalg.norm(kv[1] - f.position))
            if np.linalg.norm(centre - f.position) < 0.05:
                mapped[fid] = f.position
    lines = []
    for source in ("truth", "map"):
        times, err_track, err_whole, methods = [], [], [], {}
        map_err = []
        for vid, left, right, pose in pairs:
            for fid, centre in truth.items():
                if min(vis.get((vid, "left", fid), 0.0), vis.get((vid, "right", fid), 0.0)) < 0.5:
                    continue
                p_true = transform_points(invert_transform(pose), centre)
                if source == "truth":
                    p_pred = p_true + rng.normal(0.0, sigma_m, 3)
                elif fid in mapped:
                    p_pred = transform_points(invert_transform(pose), mapped[fid])
                    map_err.append(float(np.linalg.norm(p_pred - p_true)))
                else:
                    continue
                _track_once(rig, left, right, p_true, p_pred, model, results[vid].observations, times,
                            err_track, err_whole, methods)
        times.sort()

        def summary(e):
            e = np.array(e)
            ok = e[np.isfinite(e)]
            return (f"found {np.isfinite(e).mean():.3f}, median error {1e3 * np.median(ok):.1f} mm, within 1 / 2 / 5 cm "
                    f"{np.mean(e < 0.01):.3f} / {np.mean(e < 0.02):.3f} / {np.mean(e < 0.05):.3f}")

        med = statistics.median(times)
        found = ", ".join(f"{k or 'not found'} {v}" for k, v in methods.items())
        what = (f"prediction = truth + σ {1e3 * sigma_m:.0f} mm per axis" if source == "truth" else
                f"prediction = the fused map's confirmed fruit ({len(mapped)} matched to true fruit, "
                f"median {1e3 * np.median(map_err):.1f} mm off)")
        lines += [
            f"tracking one known fruit (pipeline.track; {what}; {len(times)} fruit-pairs with the fruit ≥ half "
            f"visible in both images): median {med:.2f} ms, p90 {times[int(0.9 * (len(times) - 1))]:.2f} ms per "
            f"pair; {found}",
            f"tracking accuracy: {summary(err_track)}; the whole-pair pipeline on the same fruit: {summary(err_whole)}",
        ]
        if source == "truth":
            lines.append(f"tracking goal ≤ 10 ms per pair: {'met' if med <= 10 else 'NOT met'} (median {med:.1f} ms)")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="canopy", help="simulator scenario providing the images")
    ap.add_argument("--pairs", type=int, default=12, help="distinct stereo pairs (views of the scenario)")
    ap.add_argument("--repeat", type=int, default=5, help="timed passes over the pairs")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--track-sigma", type=float, default=0.01,
                    help="error of the tracked fruit's predicted position per axis, metres")
    ap.add_argument("--no-track", action="store_true", help="skip the tracking benchmark")
    ap.add_argument("--write-docs", action="store_true", help="write the figures into docs/benchmarks.md")
    ap.add_argument("--profile", action="store_true",
                    help="after the timed passes, one pass under cProfile: where a pair's time goes, by step")
    args = ap.parse_args(argv)

    cv2.setNumThreads(1)
    loop_before = python_loop_seconds()
    from perception_eval import detector_model
    model, model_source = detector_model()
    rig, pairs, root = load_pairs(args.scenario, args.pairs, args.seed)
    config = PerceptionConfig(method="both")
    rect = rectify(rig)
    # warm-up (model LUT, rectification cache, remap maps)
    for vid, left, right, pose in pairs[:2]:
        perceive_images(vid, left, right, rig, pose, model, config)
        rectify_images(rect, left, right)

    from pipeline.perceive import estimate_view
    times, remap_times, est_times, n_dets, n_obs = [], [], [], [], []
    results = {}
    for _ in range(args.repeat):
        for vid, left, right, pose in pairs:
            t0 = time.perf_counter()
            res = results[vid] = perceive_images(vid, left, right, rig, pose, model, config)
            t1 = time.perf_counter()
            rectify_images(rect, left, right)
            t2 = time.perf_counter()
            estimate_view(vid, res.left_detections, res.right_detections, rig, pose, config)
            t3 = time.perf_counter()
            times.append(1e3 * (t1 - t0))
            remap_times.append(1e3 * (t2 - t1))
            est_times.append(1e3 * (t3 - t2))
            n_dets.append(len(res.left_detections) + len(res.right_detections))
            n_obs.append(len(res.observations))
    # what `citrusmap map` runs per view: stereo where matched (or paired with the right mask),
    # else the dense stereo depth of the detection's pixels (half-scale SGBM of the pair), else
    # the statistical estimate
    map_config = map_perception("best")
    map_times = []
    for _ in range(args.repeat):
        for vid, left, right, pose in pairs:
            t0 = time.perf_counter()
            perceive_images(vid, left, right, rig, pose, model, map_config)
            map_times.append(1e3 * (time.perf_counter() - t0))
    times.sort()
    med = statistics.median(times)
    p90 = times[int(0.9 * (len(times) - 1))]
    remap_med = statistics.median(remap_times)
    machine = f"{platform.platform()}, Python {platform.python_version()}, CPU: {cpu_model()}, OpenCV {cv2.__version__}, NumPy {np.__version__}, Numba {numba_version()}, 1 thread (OpenCV), OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}"
    lines = [
        f"scenario {args.scenario} (seed {args.seed}), {len(pairs)} pairs × {args.repeat} passes, "
        f"{np.mean(n_dets):.1f} detections (both images) and {np.mean(n_obs):.1f} observations per pair, "
        f"model {model_source}",
        f"per stereo pair (detect both + rectify points + match + triangulate + covariances): "
        f"median {med:.2f} ms, p90 {p90:.2f} ms, max {times[-1]:.2f} ms  (goal ≤ 10 ms)",
        f"of which match + triangulate + statistical + covariances (estimate_view, detections given): "
        f"median {statistics.median(est_times):.2f} ms; the rest is detection in both images (pipeline.detect)",
        f"as `citrusmap map` perceives (method best with right-mask and dense estimates: + half-scale SGBM of the pair): "
        f"median {statistics.median(map_times):.2f} ms per pair",
        f"load average (1 min) at the end of the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} logical cores (shared machine); "
        f"this machine's speed: a Python loop of 3 million additions took {loop_before:.2f} s before the run "
        f"and {python_loop_seconds():.2f} s after it",
        f"for reference, whole-image rectification of both images (cv2.remap, not on the pipeline's path): "
        f"median {remap_med:.2f} ms",
        f"machine: {machine}",
        f"goal ≤ 10 ms per pair: {'met' if med <= 10 else 'NOT met'} (median {med:.1f} ms)",
    ]
    if args.profile:
        lines += profile_steps(pairs, rig, model, config)
    if not args.no_track:
        lines += bench_tracking(rig, pairs, root, model, results, args.track_sigma)
    print("\n".join(lines))
    if args.write_docs:
        write_docs(lines)
    return 0


#: the steps of a pair that :func:`profile_steps` reports: (module file, function, what it is)
PROFILED_STEPS = (
    ("pipeline/segment.py", "segment", "Fisher-LDA segmentation (LUT)"),
    ("pipeline/detect.py", "clean_mask", "clean-up (opening, closing, holes)"),
    ("pipeline/arcs.py", "extract_arcs", "circular arcs of the outlines"),
    ("pipeline/outlines.py", "_contour_detections", "arcs and the ellipses grown from them"),
    ("pipeline/outlines.py", "_residual_detections", "the left-over pass"),
    ("pipeline/outlines.py", "_highlight_pass", "the highlight pass"),
    ("pipeline/detect.py", "region_colour", "region colour tests"),
    ("pipeline/perceive.py", "estimate_view", "match, triangulate, statistical, covariances"),
)


def profile_steps(pairs, rig, model, config) -> list[str]:
    """One pass over ``pairs`` under cProfile; the cumulative time of each of
    :data:`PROFILED_STEPS` per pair.  The profiler slows Python code more than the OpenCV and
    NumPy calls inside it, so the shares are rough, and a step's time includes the steps it calls
    (the arcs are inside the ellipse growth, which the left-over and highlight passes call too)."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    for vid, left, right, pose in pairs:
        perceive_images(vid, left, right, rig, pose, model, config)
    prof.disable()
    stats = pstats.Stats(prof).stats
    total = sum(tt for (_, _, _), (_, _, tt, _, _) in stats.items())
    out = [f"profile (one pass under cProfile, {len(pairs)} pairs; cumulative, nested steps included): "
           f"{1e3 * total / len(pairs):.1f} ms a pair under the profiler"]
    for path, func, what in PROFILED_STEPS:
        hits = [v[3] for (f, _, name), v in stats.items() if name == func and f.replace(os.sep, "/").endswith(path)]
        if not hits:  # a step renamed or moved: say so rather than report 0 ms
            out.append(f"  {what} ({path}:{func}): not in the profile (renamed or moved? see PROFILED_STEPS)")
            continue
        ct = sum(hits)
        out.append(f"  {what} ({func}): {1e3 * ct / len(pairs):.1f} ms a pair, {100 * ct / total:.0f} %")
    return out


def write_docs(lines: list[str]) -> None:
    """Replace the figures (the bullet list) at the top of ``## Perception`` in docs/benchmarks.md;
    the notes on earlier runs below it are kept."""
    path = REPO / "docs" / "benchmarks.md"
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    head = ("## Perception\n\n"
            "`scripts/bench_perception.py` (one core, `cv2.setNumThreads(1)`, 640×480 simulated pairs, "
            "images decoded beforehand). The pipeline undistorts and rectifies the detections' points, "
            "not whole images.\n\n" + "\n".join(f"- {ln}" for ln in lines) + "\n")
    pattern = r"## Perception\n\n[^\n]*\n\n(?:- [^\n]*\n)*"
    if re.search(pattern, text):
        text = re.sub(pattern, lambda _: head, text, count=1)
    else:
        text = text.rstrip("\n") + "\n\n" + head
    path.write_text(text)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
