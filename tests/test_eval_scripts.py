"""The evaluation scripts' own arithmetic: perfect-measurement observations (scripts/eval_fusion.py),
the oracle-view odds (scripts/oracle_view_odds.py) and the per-view honesty's pairing and frame
(scripts/eval_honesty.py); and that the planner benchmark's real chain runs (scripts/bench_planner.py)."""
from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

from eval_demo import table  # noqa: E402
from eval_fusion import exact_observations, half_visible_in_both, perception_overrides  # noqa: E402
from fusion.synthetic import synthetic_scenario  # noqa: E402
from oracle_view_odds import odds, rms_error  # noqa: E402
from perception_eval import seeds_arg  # noqa: E402
from pipeline.estimate import project_ideal, rectified_rig  # noqa: E402
from pipeline.frames import invert_transform, transform_points  # noqa: E402
from pipeline.rig import triangulate_rectified  # noqa: E402


def test_exact_observations_keep_only_the_pose_error_and_drop_phantoms():
    rig, centres, views = synthetic_scenario(seed=3, n_fruits=6, n_views=3, pixel_sigma=1.5)
    session = SimpleNamespace(rig=rig, views=[v for v, _, _, _ in views])
    true_poses = {v.id: true for v, true, _, _ in views}
    obs_by_view = {v.id: list(obs) for v, _, obs, _ in views}
    first = session.views[0].id
    phantom = replace(obs_by_view[first][0], p_world=obs_by_view[first][0].p_world + [0.0, 0.0, 0.3])
    obs_by_view[first].append(phantom)

    exact = exact_observations(obs_by_view, session, true_poses, centres)

    rect = rectified_rig(rig)
    assert len(exact[first]) == len(obs_by_view[first]) - 1  # the phantom is gone
    for (v, true, obs, truth) in views:
        assert len(exact[v.id]) == len(obs)
        for o, k in zip(exact[v.id], truth):
            p_left = transform_points(invert_transform(true), centres[k])
            np.testing.assert_allclose(o.p_left, p_left, atol=1e-12)
            np.testing.assert_allclose(o.p_world, transform_points(v.world_T_left, p_left), atol=1e-12)
            np.testing.assert_allclose(o.bearing_px, project_ideal(rig.left, p_left), atol=1e-9)
            np.testing.assert_allclose(triangulate_rectified(rect, o.stereo_px[None])[0], p_left, atol=1e-9)
            # what is left is the reported pose's error, nothing of the noisy measurement
            pose_error = transform_points(v.world_T_left @ invert_transform(true), centres[k]) - centres[k]
            np.testing.assert_allclose(o.p_world - centres[k], pose_error, atol=1e-12)
    assert any(np.linalg.norm(o.p_left - e.p_left) > 1e-4 for o, e in zip(obs_by_view[first], exact[first]))


def test_half_visible_in_both_images_needs_both_in_the_same_view():
    rows = [{"view": "v0", "camera": "left", "fruit": "a", "visible_fraction": 0.9},
            {"view": "v0", "camera": "right", "fruit": "a", "visible_fraction": 0.5},   # a: both, in v0
            {"view": "v0", "camera": "left", "fruit": "b", "visible_fraction": 0.8},
            {"view": "v0", "camera": "right", "fruit": "b", "visible_fraction": 0.3},
            {"view": "v1", "camera": "left", "fruit": "b", "visible_fraction": 0.2},
            {"view": "v1", "camera": "right", "fruit": "b", "visible_fraction": 0.9},   # b: never both in one view
            {"view": "v1", "camera": "left", "fruit": "c", "visible_fraction": 0.7}]    # c: a mono view
    assert half_visible_in_both(rows) == {"a"}


def test_eval_demo_seeds_and_totals():
    import argparse

    assert seeds_arg("1-4,7") == [1, 2, 3, 4, 7]
    assert seeds_arg("16") == [16]
    with pytest.raises(argparse.ArgumentTypeError, match="'1-x'"):
        seeds_arg("1-x")
    run = {"true": 32, "picked": 32, "left": 0, "empty": 5, "empty_last_try": 4, "last_try_found": 1,
           "unreachable": 0, "reappeared": 0, "depth_pct": 0.2, "seconds": 80.0, "status": "done"}
    text = table([{**run, "seed": 1}, {**run, "seed": 2, "picked": 31, "left": 1, "status": "step limit"}])
    assert "| 2 | 31 / 32 (step limit) | 1 | 5 (4) | 1 |" in text
    assert text.splitlines()[-1].startswith("| all 2 | **63 / 64** | 1 | 10 (8) | 2 | 0 | 0 |")


def test_oracle_view_odds():
    rng = np.random.default_rng(0)
    assert rms_error(np.zeros(3), np.zeros(3)) == 0.0
    assert rms_error(np.array([0.003, 0.0, 0.0]), np.zeros(3)) == 0.003
    # one view: the fusion is that view, never strictly better
    assert odds(1, 50, 0.003, np.radians(0.1), rng) == (0.0, 1.0)
    # many views: the mean of the pose errors usually beats even the luckiest view, not always
    share, ratio = odds(15, 400, 0.003, np.radians(0.1), rng)
    assert 0.6 < share < 0.9 and ratio < 1.0


def test_bench_planner_chain_runs_the_map_command_with_its_own_defaults(tmp_path, capsys):
    """scripts/bench_planner.py --chain once built `citrusmap map`'s arguments by hand and failed
    when the command gained an option; a small canopy must go through map and plan."""
    import bench_planner

    bench_planner.bench_chain([6], 0, tmp_path)
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("6,")]
    assert len(rows) == 1 and "failed" not in rows[0], rows
    cols = rows[0].split(",")
    assert int(cols[2]) >= 1 and int(cols[9]) >= 1  # map fruit, planned fruit
    assert cols[-1] == "True"  # every leg collision-free


def test_honesty_pairs_each_detection_with_the_fruit_under_its_centre():
    """The pairing eval_honesty.py scores with (perception_eval.assign_to_truth): one to one,
    the nearer detection gets the fruit, and a fruit beyond 0.8 of a detection's semi-major axis
    is not its fruit."""
    from perception_eval import assign_to_truth
    from pipeline.rig import thesis_rig

    rig = thesis_rig()
    truth = {"f0": np.array([0.0, 0.0, 1.0]), "f1": np.array([0.2, 0.0, 1.0]), "f2": np.array([-0.2, 0.0, 1.0])}
    uv = {k: rig.left.project(c[None], distort=False)[0] for k, c in truth.items()}

    def obs(det_id, centre):
        return SimpleNamespace(det_id=det_id, left=SimpleNamespace(centroid=np.asarray(centre, float),
                                                                   semi_axes=np.array([20.0, 20.0])))

    observations = [obs(0, uv["f0"] + [1.0, 0.0]), obs(1, uv["f0"] + [4.0, 0.0]), obs(2, uv["f2"] + [18.0, 0.0])]
    assert assign_to_truth(observations, truth, rig) == {0: "f0"}
    assert assign_to_truth([], truth, rig) == {} and assign_to_truth(observations, {}, rig) == {}


def test_honesty_scores_estimates_in_the_true_camera_frame(tmp_path):
    """The reported poses do not enter the score: moved by 5 cm, the errors and shares stay the
    same, and the stereo estimates of exp2's fully visible fruit stay millimetres off (through the
    reported poses they would be 5 cm off)."""
    import yaml

    from eval_honesty import session_scores
    from perception_eval import within_3sigma
    from pipeline.sim import simulate_session

    root = simulate_session("exp2", 5, tmp_path / "exp2", n_views=2, scale=0.5)
    scored = session_scores(root)
    stereo = np.array([np.linalg.norm(s.err_true_cam) for s in scored if s.source_method == "stereo"])
    assert len(stereo) >= 4 and np.median(stereo) < 0.003
    assert {"stereo", "statistical"} <= {s.source_method for s in scored}

    spec = yaml.safe_load((root / "session.yaml").read_text())
    for view in spec["views"]:
        view["pose"]["t"] = [float(x) + 0.05 for x in view["pose"]["t"]]
    (root / "session.yaml").write_text(yaml.safe_dump(spec))
    moved = session_scores(root)
    assert [(s.source_method, s.target) for s in moved] == [(s.source_method, s.target) for s in scored]
    assert all(np.array_equal(a.err_true_cam, b.err_true_cam) for a, b in zip(moved, scored))
    assert within_3sigma(moved) == within_3sigma(scored)


def test_cached_sessions_are_keyed_by_the_simulator_source(tmp_path, monkeypatch):
    """A session simulated by an earlier renderer or scenario is not reused: the cache folder
    carries a fingerprint of ``pipeline/sim``, which any change to its source moves."""
    import perception_eval
    import pipeline.sim

    repo = tmp_path / "repo"
    (repo / "pipeline" / "sim").mkdir(parents=True)
    source = repo / "pipeline" / "sim" / "scene.py"
    source.write_text("LEAVES = 10\n")
    monkeypatch.setattr(perception_eval, "REPO", repo)
    monkeypatch.setattr(perception_eval, "CACHE", tmp_path / "cache")
    made = []

    def fake_simulate(name, seed, out, overwrite=False, **overrides):
        made.append(out)
        Path(out).mkdir(parents=True)
        (Path(out) / "session.yaml").write_text("views: []\n")

    monkeypatch.setattr(pipeline.sim, "simulate_session", fake_simulate)
    first = perception_eval.session_dir("exp4", 1)
    assert perception_eval.session_dir("exp4", 1) == first and len(made) == 1  # cached
    source.write_text("LEAVES = 12\n")
    second = perception_eval.session_dir("exp4", 1)
    assert second != first and len(made) == 2
    assert second.parent.parent == first.parent.parent == tmp_path / "cache"


def test_ellipse_disc_iou_against_the_closed_form():
    # two equal discs of radius R, centres d apart: IoU = A / (2πR² − A), A the lens area
    from eval_detection import ellipse_disc_iou
    R = 30.0
    for d in (0.0, 15.0, 22.5, 45.0, 61.0):
        det = SimpleNamespace(semi_axes=np.array([R, R]), raw_centroid=np.array([200.0 + d, 100.0]), angle=0.3)
        lens = 2 * R * R * np.arccos(min(1.0, d / (2 * R))) - 0.5 * d * np.sqrt(max(0.0, 4 * R * R - d * d))
        expected = lens / (2 * np.pi * R * R - lens)
        assert abs(ellipse_disc_iou(det, 200.0, 100.0, R) - expected) < 0.02
    # an ellipse 2:1 inside its circumscribed disc: IoU = b / a
    det = SimpleNamespace(semi_axes=np.array([40.0, 20.0]), raw_centroid=np.array([50.0, 60.0]), angle=1.0)
    assert abs(ellipse_disc_iou(det, 50.0, 60.0, 40.0) - 0.5) < 0.02


def test_detection_scoring_criteria_on_a_simulated_view(tmp_path):
    # the canopy's detections scored by the centre rule and by IoU, touching pairs in the image
    # and in the scene: the looser criteria can only match more
    from eval_detection import evaluate_session
    from pipeline.segment import load_model
    from pipeline.sim import simulate_session
    root = simulate_session("canopy", 3, tmp_path / "s", n_views=1)
    model = load_model("sim")
    runs = {(m, t): evaluate_session(root, model, match=m, touching=t, verbose=False)
            for m in ("centre", "iou") for t in ("image", "3d")}
    centre, iou = runs["centre", "image"], runs["iou", "image"]
    assert centre["fruit"] == iou["fruit"] > 10 and centre["dets"] == iou["dets"]
    assert iou["found"] >= centre["found"] > 0.7 * centre["fruit"]
    assert iou["wrong"] <= centre["wrong"]
    # pairs touching in the scene also nearly touch in the image; not the other way round
    assert 0 < runs["centre", "3d"]["pairs"] <= centre["pairs"]
    with pytest.raises(ValueError, match="touching"):
        evaluate_session(root, model, touching="scene", verbose=False)


def test_perception_overrides_build_the_nested_configs():
    """``eval_fusion.py --perception``: a nested ``dense_config`` / ``mask_edge_config`` object
    becomes its dataclass with only the named fields changed; an unknown field is an error."""
    from pipeline.dense import DenseConfig
    from pipeline.estimate import MaskEdgeConfig

    out = perception_overrides({"dense_config": {"fallback_to_dense": True},
                                "mask_edge_config": {"window": [0.8, 2.0]}, "stereo_disparity": "centres"})
    assert out["dense_config"] == DenseConfig(fallback_to_dense=True)
    assert out["mask_edge_config"] == MaskEdgeConfig(window=(0.8, 2.0))
    assert out["stereo_disparity"] == "centres"
    with pytest.raises(TypeError):
        perception_overrides({"dense_config": {"no_such_field": 1}})
