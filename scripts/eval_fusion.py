"""Measure fusion's acceptance figures on simulated sessions (real chain: images → perception → map).

Usage::

    .venv/bin/python scripts/eval_fusion.py SESSION_DIR [SESSION_DIR ...] [--methods stereo,statistical,best]

For each session and method: perceives every view once (method 'both', cached in the session
folder as ``.fusion_obs-<hash of noise model, detector settings and model>.pkl``), builds a map from the stereo / statistical / best observations,
and prints single-view vs fused errors, depth error %, recall/precision, 3-σ consistency, and
the reported vs fused pose errors against ``ground_truth_poses.csv``.  The map is compared with
single views on the same fruit: the best view (chosen with the truth) and the view of the
smallest reported σ (the one a user would choose).

Perception takes the session's ``fruit`` and ``working_distance`` keys, and fusion's distances
the ``fruit`` key's size (``fusion.mapper.for_fruit_size``; off with ``--no-fruit-radii``), as
``citrusmap map`` does.

``--exact-measurements`` replaces perception by perfect measurements in each view's true frame
(:func:`exact_observations`), so only the pose error is left: the ceiling of any fusion of these
pose priors (docs/fusion-log.md, "Fused against the best single view").
"""
from __future__ import annotations

import argparse
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusion.mapper import Mapper, MapperConfig, for_fruit_size  # noqa: E402
from fusion.store import MapStore  # noqa: E402
from fusion.synthetic import score_map  # noqa: E402
from pipeline.commands import worker_count  # noqa: E402
from pipeline.frames import invert_transform, rotation_angle, transform_points  # noqa: E402
from pipeline.session import load_session  # noqa: E402


NOISE_OVERRIDES: dict = {}  # NoiseModel fields from --noise (to compare noise models)
MAPPER_OVERRIDES: dict = {}  # MapperConfig fields, from --mapper
PERCEPTION_OVERRIDES: dict = {}  # PerceptionConfig fields, e.g. {"dense": True} from --dense
FRUIT_RADII = True  # fusion's distances follow the session's fruit size, as in `citrusmap map` (--no-fruit-radii)
JOBS = 1  # worker processes for perception (--jobs; the observations are the same for any number)


def perceive_all(session, root: Path):
    import hashlib
    import json

    from pipeline.estimate import NoiseModel
    from pipeline.perceive import PerceptionConfig, for_session, perceive_views

    import dataclasses

    from pipeline.detect import DetectorConfig

    noise = NoiseModel(**NOISE_OVERRIDES)
    model = detector_model()
    # the cache is keyed by what made the observations (noise model, detector settings and
    # model): a changed detector or model must not reuse old observations
    # the session's fruit size and working distance (its `fruit` / `working_distance` keys), as
    # `citrusmap map` applies them (pipeline.perceive.for_session)
    config = for_session(PerceptionConfig(method="both", noise=noise, **PERCEPTION_OVERRIDES), session)
    from pipeline.dense import DenseConfig

    what = {"noise": vars(noise), "detector": dataclasses.asdict(config.detect_config or DetectorConfig()),
            "dense": config.dense, "fruit": dataclasses.asdict(config.fruit),
            "perception": {k: v for k, v in PERCEPTION_OVERRIDES.items() if k != "dense"},
            "dense_config": dataclasses.asdict(config.dense_config or DenseConfig()),
            "model": {"w": list(map(float, model.w)), "threshold": float(model.threshold)}}
    # … and by perception's code: a change that moves estimates must not reuse old ones either
    from perception_eval import source_hash  # on the path since detector_model()

    what["code"] = source_hash(Path(__file__).resolve().parents[1] / "pipeline")
    key = hashlib.sha1(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:10]
    cache = root / f".fusion_obs-{key}.pkl"
    if cache.exists():
        return pickle.loads(cache.read_bytes())
    out = {v.id: res.observations for v, res in perceive_views(session.views, session.rig, model, config, jobs=JOBS)}
    cache.write_bytes(pickle.dumps(out))
    return out


def detector_model():
    """The shipped simulator model (scripts/perception_eval.py), named on stderr."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from perception_eval import detector_model as pick_model

    model, what = pick_model()
    print(f"detector model: {what}", file=sys.stderr)
    return model


def exact_observations(obs_by_view, session, true_poses, centres, gate_m: float = 0.05):
    """The observations as perfect perception would make them: each one within ``gate_m`` of a
    true fruit measures that fruit exactly in its view's *true* left-camera frame (centre,
    rectified stereo pixels, bearing and range), keeps its σ's, and is placed in the world
    through the view's *reported* pose; the rest (phantoms) are dropped.  What is left of the
    error is the pose error alone, so a map of these shows how far any fusion of these views'
    pose priors can go (docs/fusion-log.md, "Fused against the best single view")."""
    from dataclasses import replace as _replace

    from pipeline.estimate import project_ideal, rectified_rig
    from pipeline.rig import project_rectified

    rect = rectified_rig(session.rig) if session.rig.is_stereo else None
    out = {}
    for v in session.views:
        kept = []
        for o in obs_by_view[v.id]:
            d = np.linalg.norm(centres - o.p_world, axis=1)
            k = int(np.argmin(d))
            if d[k] >= gate_m:
                continue
            p_left = transform_points(invert_transform(true_poses[v.id]), centres[k])
            kw = {"p_left": p_left, "p_world": transform_points(v.world_T_left, p_left),
                  "bearing_px": project_ideal(session.rig.left, p_left)}
            if o.stereo_px is not None and rect is not None:
                kw["stereo_px"] = project_rectified(rect, p_left[None])[0]
            if o.range_m is not None:
                kw["range_m"] = float(np.linalg.norm(p_left))
            kept.append(_replace(o, **kw))
        out[v.id] = kept
    return out


def select(observations, method):
    if method == "best":
        return observations
    return [o for o in observations if o.method == method]


def fuse_views(store, session, root: Path, obs_by_view, method: str):
    """Ingest every view's ``method`` observations into ``store``, in session order, with the
    mapper settings of ``--mapper`` (:data:`MAPPER_OVERRIDES`), their distances scaled to the
    session's fruit size as `citrusmap map` does (unless ``--no-fruit-radii``).  Returns the
    mapper and each view's update time in seconds."""
    config = mapper_config()
    if FRUIT_RADII:
        config = for_fruit_size(config, session.fruit_mean_semi_axis_m)
    mapper = Mapper(store, session.rig, session=root.name, config=config)
    update = [mapper.ingest(v, select(obs_by_view[v.id], method)).update_seconds for v in session.views]
    return mapper, update


def mapper_config() -> MapperConfig:
    """MapperConfig with :data:`MAPPER_OVERRIDES`; a nested config given as a JSON object
    (``{"association": {"move_radius_m": 0.04}}``) overrides only the fields it names."""
    import dataclasses

    kw = dict(MAPPER_OVERRIDES)
    base = MapperConfig()
    for name in ("association", "graph"):
        if isinstance(kw.get(name), dict):
            kw[name] = dataclasses.replace(getattr(base, name), **kw[name])
    return dataclasses.replace(base, **kw)


def rotation_deg(A, B):
    return float(np.degrees(rotation_angle(A[:3, :3].T @ B[:3, :3])))


def same_fruit_comparison(per_view_errors: list[dict], fused_errors: dict, view_sigmas=None) -> dict:
    """Fused map against single views on the *same* fruit.

    ``per_view_errors``: per view, {true fruit index: error (m)} of its observations;
    ``fused_errors``: {true fruit index: error (m)} of the matched map fruit; ``view_sigmas``:
    per view, the mean reported 1-σ (m) of its observations.  A view's RMS over the fruit it saw
    is compared with the map's RMS over those fruit (a view that saw only its easiest fruit is
    not compared with the map's hardest).  Returns the best view's pair
    (``best_view_same_rms_mm`` / ``fused_on_best_view_rms_mm``, best = the lowest view RMS, an
    oracle's choice; a fruit the map lacks counts with the view's own error, i.e. no gain), the
    same pair for the view a user without the truth would pick, the one with the smallest
    reported σ (``chosen_view_same_rms_mm`` / ``fused_on_chosen_view_rms_mm``), and the share
    of views the map beats (``views_beaten``).
    """
    rows = []
    for by_fruit in per_view_errors:
        ks = list(by_fruit)
        view_rms = float(np.sqrt(np.mean([by_fruit[k] ** 2 for k in ks])))
        fused_rms = float(np.sqrt(np.mean([fused_errors.get(k, by_fruit[k]) ** 2 for k in ks])))
        rows.append((view_rms, fused_rms))
    if not rows:
        return {"best_view_same_rms_mm": float("nan"), "fused_on_best_view_rms_mm": float("nan"),
                "chosen_view_same_rms_mm": float("nan"), "fused_on_chosen_view_rms_mm": float("nan"),
                "views_beaten": float("nan")}
    best = min(rows)
    chosen = rows[int(np.argmin(view_sigmas))] if view_sigmas is not None else (float("nan"),) * 2
    return {"best_view_same_rms_mm": 1000 * best[0], "fused_on_best_view_rms_mm": 1000 * best[1],
            "chosen_view_same_rms_mm": 1000 * chosen[0], "fused_on_chosen_view_rms_mm": 1000 * chosen[1],
            "views_beaten": float(np.mean([f < v for v, f in rows]))}


def half_visible_in_both(visibility: list[dict]) -> set[str]:
    """Fruit at least half visible in the left *and* the right image of one view (rows of
    ``ground_truth_views.csv``; empty for a monocular session)."""
    by_view: dict[tuple[str, str], dict[str, float]] = {}
    for r in visibility:
        by_view.setdefault((r["view"], r["fruit"]), {})[r["camera"]] = r["visible_fraction"]
    return {fruit for (_, fruit), cams in by_view.items()
            if cams.get("left", 0.0) >= 0.5 and cams.get("right", 0.0) >= 0.5}


def evaluate(root: Path, method: str, exact_measurements: bool = False) -> dict:
    """Acceptance figures of one session and method (``exact_measurements``: perception replaced
    by :func:`exact_observations`)."""
    from pipeline.sim import read_true_poses, read_view_visibility

    session = load_session(root)
    truth = session.ground_truth()
    centres = np.array([g.center for g in truth])
    ids = [g.id for g in truth]
    true_poses = read_true_poses(root)
    vis = read_view_visibility(root)
    half_visible = {r["fruit"] for r in vis if r["camera"] == "left" and r["visible_fraction"] >= 0.5}
    # of those, the fruit some view shows at least half visible in *both* images: what a stereo
    # pair can place; the others only the known-size range of a partly hidden silhouette can
    half_visible_pair = half_visible_in_both(vis) & half_visible
    obs_by_view = perceive_all(session, root)
    if exact_measurements:
        obs_by_view = exact_observations(obs_by_view, session, true_poses, centres)

    single_err, single_depth, per_view_rms, detected = [], [], [], set()
    per_view_errors = []  # per view: {true fruit index: that view's error}
    view_sigmas = []  # per view: the mean reported 1-σ of its observations (what a user can see)
    for v in session.views:
        errs, by_fruit = [], {}
        selected = select(obs_by_view[v.id], method)
        for o in selected:
            d = np.linalg.norm(centres - o.p_world, axis=1)
            k = int(np.argmin(d))
            if d[k] < 0.05:
                errs.append(d[k])
                by_fruit[k] = min(d[k], by_fruit.get(k, np.inf))
                detected.add(ids[k])
                p_true = transform_points(invert_transform(true_poses[v.id]), centres[k])
                p_est = transform_points(invert_transform(true_poses[v.id]), o.p_world)
                single_depth.append(abs(p_est[2] - p_true[2]) / p_true[2])
        single_err += errs
        if errs:
            per_view_rms.append(float(np.sqrt(np.mean(np.square(errs)))))
            per_view_errors.append(by_fruit)
            view_sigmas.append(float(np.mean([np.sqrt(np.trace(o.cov_world)) for o in selected])))

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp, MapStore(Path(tmp) / "map.sqlite") as store:
        mapper, update = fuse_views(store, session, root, obs_by_view, method)
        fruits = store.fruits(include_picked=True, include_lost=False)
        # the map reports its marginals plus the view-correlated centre bias floor
        # (fusion.model.CENTRE_BIAS_SIGMA_M); the plain marginals, for comparison:
        plain = store.fruits(include_picked=True, include_lost=False, bias_sigma_m=0.0)
        lost = [f for f in store.fruits(include_lost=True) if f.status == "lost"]
        views = store.views()
        elapsed = time.perf_counter() - t0
        mapper.optimize_batch()  # the offline optimum, for comparison
        batch = score_map(store.fruits(include_picked=True, include_lost=False), centres)
    score = score_map(fruits, centres)
    confirmed = score_map([f for f in fruits if f.status != "tentative"], centres)
    loose = score_map(fruits, centres, max_dist=0.09)  # a fruit diameter: mislocated, not phantoms
    score_plain = score_map(plain, centres)
    matched_true = {ids[c] for _, c in score["matched"]}
    same_fruit = same_fruit_comparison(per_view_errors, {c: float(np.linalg.norm(fruits[r].position - centres[c]))
                                                         for r, c in score["matched"]}, view_sigmas)
    depth = []
    for r, c in score["matched"]:
        for v in session.views:  # depth error of the fused centre in every view that saw the fruit
            p_true = transform_points(invert_transform(true_poses[v.id]), centres[c])
            p_est = transform_points(invert_transform(true_poses[v.id]), fruits[r].position)
            if p_true[2] > 0 and ids[c] in {x["fruit"] for x in vis if x["view"] == v.id}:
                depth.append(abs(p_est[2] - p_true[2]) / p_true[2])
    rep_t = [np.linalg.norm(v.world_T_left[:3, 3] - true_poses[v.id][:3, 3]) for v in session.views]
    fus_t = [np.linalg.norm(mv.fused_pose[:3, 3] - true_poses[mv.view_id][:3, 3]) for mv in views]
    rep_r = [rotation_deg(v.world_T_left, true_poses[v.id]) for v in session.views]
    fus_r = [rotation_deg(mv.fused_pose, true_poses[mv.view_id]) for mv in views]
    return {
        "session": root.name, "method": method, "views": len(session.views), "true_fruits": len(truth),
        "half_visible": len(half_visible), "map_fruits": len(fruits), "lost": len(lost),
        "recall_half_visible": len(half_visible & matched_true) / max(1, len(half_visible)),
        "obs_recall_half_visible": len(half_visible & detected) / max(1, len(half_visible)),  # the ceiling
        "half_visible_pair": len(half_visible_pair),
        "found_half_visible_pair": len(half_visible_pair & matched_true),
        "found_half_visible_left_only": len((half_visible - half_visible_pair) & matched_true),
        "precision": score["precision"], "false_map_fruits": len(fruits) - len(score["matched"]),
        "fused_rms_mm": 1000 * score["rms"],
        "tentative": sum(f.status == "tentative" for f in fruits),
        "precision_9cm": loose["precision"],
        "recall_9cm_half_visible": len(half_visible & {ids[c] for _, c in loose["matched"]}) / max(1, len(half_visible)),
        "recall_confirmed": len(half_visible & {ids[c] for _, c in confirmed["matched"]}) / max(1, len(half_visible)),
        "precision_confirmed": confirmed["precision"],
        "fused_batch_rms_mm": 1000 * batch["rms"],
        "single_mean_mm": 1000 * float(np.mean(single_err)) if single_err else float("nan"),
        "single_rms_mm": 1000 * float(np.sqrt(np.mean(np.square(single_err)))) if single_err else float("nan"),
        "best_view_rms_mm": 1000 * min(per_view_rms) if per_view_rms else float("nan"),
        **same_fruit,
        "single_depth_pct": 100 * float(np.mean(single_depth)) if single_depth else float("nan"),
        "fused_depth_pct": 100 * float(np.mean(depth)) if depth else float("nan"),
        "within_3sigma": score["within_3sigma"], "within_3sigma_plain_marginal": score_plain["within_3sigma"],
        "pose_t_reported_mm": 1000 * float(np.mean(rep_t)), "pose_t_fused_mm": 1000 * float(np.mean(fus_t)),
        "pose_r_reported_deg": float(np.mean(rep_r)), "pose_r_fused_deg": float(np.mean(fus_r)),
        "mean_update_ms": 1000 * float(np.mean(update)), "map_seconds": elapsed,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="+", type=Path)
    ap.add_argument("--methods", default="stereo,statistical,best")
    ap.add_argument("--noise", default="{}", help="JSON of NoiseModel fields to override, e.g. "
                    "'{\"occlusion_gain\": 0.35, \"occlusion_power\": 1}'")
    add_map_perception_arguments(ap)
    ap.add_argument("--perception", default="{}", help="JSON of PerceptionConfig fields to override, e.g. "
                    "'{\"stereo_disparity\": \"centres\"}'")
    ap.add_argument("--mapper", default="{}", help="JSON of MapperConfig fields to override, e.g. "
                    "'{\"confirm_views\": 3}'; nested: '{\"association\": {\"move_radius_m\": 0.04}}'")
    ap.add_argument("--fruit-radii", action=argparse.BooleanOptionalAction, default=True,
                    help="scale fusion's distances to the session's `fruit` key, as `citrusmap map` "
                    "(fusion.mapper.for_fruit_size; default) or keep the thesis fruit's")
    ap.add_argument("--exact-measurements", action="store_true",
                    help="snap every observation to its true fruit (pose error only; see exact_observations)")
    ap.add_argument("--jobs", type=worker_count, default=1,
                    help="worker processes for perception (the same observations; 0: one per core)")
    args = ap.parse_args(argv)
    import json
    try:
        PERCEPTION_OVERRIDES.update(perception_overrides(json.loads(args.perception)))
    except (ValueError, TypeError) as exc:
        ap.error(f"--perception: {exc}")
    apply_overrides(ap, args.noise, args.mapper)
    global FRUIT_RADII, JOBS
    FRUIT_RADII = args.fruit_radii
    JOBS = args.jobs
    apply_map_perception(args)
    results = []
    for root in args.sessions:
        for method in args.methods.split(","):
            m = evaluate(root, method, args.exact_measurements)
            results.append(m)
            print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in m.items()), flush=True)
    print()
    print(summary_table(results))
    return 0


def add_map_perception_arguments(ap) -> None:
    """``--dense`` and ``--mask-edges`` (both on by default, as in ``citrusmap map``)."""
    ap.add_argument("--dense", action=argparse.BooleanOptionalAction, default=True,
                    help="perception with the dense-stereo estimates, as `citrusmap map` (default) or without")
    ap.add_argument("--mask-edges", action=argparse.BooleanOptionalAction, default=True,
                    help="perception with the right-mask stereo estimates of left-only detections, as `citrusmap map` "
                         "(default) or without")


def perception_overrides(fields: dict) -> dict:
    """``--perception``'s JSON object as PerceptionConfig fields: a nested ``mask_edge_config`` or
    ``dense_config`` object becomes its dataclass (only the fields it names differ from the
    defaults; JSON lists become tuples).  An unknown field of a nested config is a TypeError."""
    from pipeline.dense import DenseConfig
    from pipeline.estimate import MaskEdgeConfig

    out = dict(fields)
    for key, cls in (("mask_edge_config", MaskEdgeConfig), ("dense_config", DenseConfig)):
        if isinstance(out.get(key), dict):
            out[key] = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in out[key].items()})
    return out


def apply_map_perception(args) -> None:
    """The :func:`add_map_perception_arguments` of ``args`` into :data:`PERCEPTION_OVERRIDES`."""
    if args.dense:
        PERCEPTION_OVERRIDES["dense"] = True
    if args.mask_edges:
        PERCEPTION_OVERRIDES["mask_edges"] = True


def apply_overrides(ap, noise_json: str, mapper_json: str) -> None:
    """``--noise`` and ``--mapper`` (JSON objects of NoiseModel / MapperConfig fields) into
    :data:`NOISE_OVERRIDES` and :data:`MAPPER_OVERRIDES`; an unknown MapperConfig field is an
    argparse error of ``ap``."""
    import dataclasses
    import json

    NOISE_OVERRIDES.update(json.loads(noise_json))
    mapper = json.loads(mapper_json)
    unknown = sorted(set(mapper) - {f.name for f in dataclasses.fields(MapperConfig)})
    if unknown:
        ap.error(f"--mapper: no MapperConfig field {', '.join(unknown)}")
    MAPPER_OVERRIDES.update(mapper)


def summary_table(results: list[dict]) -> str:
    """Markdown table of means over the sessions of each scenario (session name up to '-s<seed>')
    and method, as in docs/fusion.md."""
    import re
    groups: dict[tuple[str, str], list[dict]] = {}
    for m in results:
        scenario = re.sub(r"-s\d+.*$", "", m["session"])
        groups.setdefault((scenario, m["method"]), []).append(m)
    lines = ["| scenario, method | seeds | single view mean / RMS | best single view / fused on its fruit | fused < best "
             "| fused < least-σ view | views beaten | fused RMS | single depth % | fused depth % | recall ½-visible (ceiling) | precision "
             "| confirmed only: recall / precision (tentative) "
             "| fused within 3σ plain (as reported) | pose error reported → fused |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for (scenario, method), ms in groups.items():
        def mean(key):
            vals = [m[key] for m in ms if np.isfinite(m[key])]
            return float(np.mean(vals)) if vals else float("nan")
        beats = sum(m["fused_on_best_view_rms_mm"] < m["best_view_same_rms_mm"] for m in ms)
        beats_chosen = sum(m["fused_on_chosen_view_rms_mm"] < m["chosen_view_same_rms_mm"] for m in ms)
        exact = mean("pose_t_reported_mm") < 1e-6
        pose = "exact" if exact else f"{mean('pose_t_reported_mm'):.2f} → {mean('pose_t_fused_mm'):.2f}"
        lines.append(
            f"| {scenario} {method} | {len(ms)} | {mean('single_mean_mm'):.1f} / {mean('single_rms_mm'):.1f} "
            f"| {mean('best_view_same_rms_mm'):.1f} / {mean('fused_on_best_view_rms_mm'):.1f} | {beats}/{len(ms)} "
            f"| {beats_chosen}/{len(ms)} | {mean('views_beaten'):.2f} | {mean('fused_rms_mm'):.1f} | {mean('single_depth_pct'):.2f} "
            f"| **{mean('fused_depth_pct'):.2f}** | {mean('recall_half_visible'):.2f} ({mean('obs_recall_half_visible'):.2f}) "
            f"| {mean('precision'):.2f} | {mean('recall_confirmed'):.2f} / {mean('precision_confirmed'):.2f} "
            f"({mean('tentative'):.1f}) "
            f"| {mean('within_3sigma_plain_marginal'):.2f} ({mean('within_3sigma'):.2f}) | {pose} |")
    lines += ["", "| scenario, method | ½-visible fruit found (pooled) | false map fruit | "
              "½-visible in both images of a view: found | ½-visible in the left image only: found |",
              "|---|---:|---:|---:|---:|"]
    for (scenario, method), ms in groups.items():
        def total(key):
            return sum(m[key] for m in ms)
        # the counts themselves, not the ratios times their denominators rounded back
        found = total("found_half_visible_pair") + total("found_half_visible_left_only")
        pair, single = total("half_visible_pair"), total("half_visible") - total("half_visible_pair")
        lines.append(f"| {scenario} {method} | {found} / {total('half_visible')} | {total('false_map_fruits')} "
                     f"of {total('map_fruits')} "
                     f"| {total('found_half_visible_pair')} / {pair} "
                     f"| {total('found_half_visible_left_only')} / {single} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
