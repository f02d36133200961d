"""Tracking one known fruit in windows of a stereo pair (pipeline.track)."""
import numpy as np
import pytest

from pipeline.frames import invert_transform, transform_points
from pipeline.perceive import PerceptionConfig, perceive_images
from pipeline.rig import thesis_rig
from pipeline.segment import load_model
from pipeline.track import TrackConfig, crop_camera, fruit_window, track_fruit


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    sim = pytest.importorskip("pipeline.sim")
    from pipeline.session import load_session
    root = tmp_path_factory.mktemp("sim") / "exp2"
    sim.simulate_session("exp2", 5, root, n_views=1, scale=0.5)
    session = load_session(root)
    view = session.views[0]
    left, right = view.load_left(), view.load_right()
    truth = [transform_points(invert_transform(view.world_T_left), g.center) for g in session.ground_truth()]
    whole = perceive_images(view.id, left, right, session.rig, view.world_T_left, load_model("sim"),
                            PerceptionConfig(method="best"))
    return session.rig, left, right, truth, whole


def test_crop_camera_projects_like_the_whole_camera_shifted():
    cam = thesis_rig().left
    p = np.array([[0.1, -0.05, 0.8], [-0.2, 0.1, 1.2]])
    crop = crop_camera(cam, 100, 40, 300, 240)
    np.testing.assert_allclose(crop.project(p), cam.project(p) - [100, 40], atol=1e-9)
    uv = cam.project(p)
    np.testing.assert_allclose(crop.undistort_pixels(uv - [100, 40]), cam.undistort_pixels(uv) - [100, 40], atol=1e-6)


def test_tracked_fruit_matches_the_whole_pair_pipeline(scene):
    """From a prediction 1 cm off, each fruit is found, by the same method as the whole-pair
    pipeline finds it, and with nearly the same estimate: the same fruit's outline, fitted in a
    window instead of the whole image (a blob clipped by the window is thinned and searched a
    little differently, hence up to a millimetre or so apart; a wrong window offset would put it
    centimetres off)."""
    rig, left, right, truth, whole = scene
    rng = np.random.default_rng(0)
    model = load_model("sim")
    methods = []
    for p_true in truth:
        res = track_fruit(left, right, rig, p_true + rng.normal(0, 0.01, 3), model)
        assert res.estimate is not None
        assert np.linalg.norm(res.estimate.p - p_true) < 0.08 * p_true[2]
        (same,) = [o for o in whole.observations if np.hypot(*(o.left.centroid - res.left.centroid)) < 0.05]
        assert res.method == same.method
        np.testing.assert_allclose(res.estimate.p, same.p_left, atol=0.002)
        np.testing.assert_allclose(np.sqrt(np.diag(res.estimate.cov)), np.sqrt(np.diag(same.cov_left)), rtol=0.2)
        methods.append(res.method)
    assert methods.count("stereo") >= len(truth) - 1  # one fruit is outside the right image


def test_prediction_off_the_image_or_bad_images_find_nothing(scene):
    rig, left, right, truth, _ = scene
    behind = track_fruit(left, right, rig, np.array([0.0, 0.0, -1.0]), None)
    assert behind.estimate is None and behind.windows["left"] is None
    aside = track_fruit(left, right, rig, np.array([5.0, 0.0, 1.0]))
    assert aside.estimate is None and aside.windows["left"] is None
    for bad_left in (None, np.zeros((10, 10, 3), np.uint8), np.zeros_like(left)):
        assert track_fruit(bad_left, right, rig, truth[0]).estimate is None
    # left image only: the statistical estimate from the fruit's size
    mono = track_fruit(left, None, rig, truth[0], load_model("sim"))
    assert mono.method == "statistical" and mono.right is None


def test_window_covers_the_prediction_and_the_fruit():
    cam = thesis_rig().left
    cfg = TrackConfig()
    (x0, y0, x1, y1), uv, r_px = fruit_window(cam, np.array([0.0, 0.0, 0.6]), 0.0445, cfg)
    assert x0 < uv[0] - cfg.window_radii * r_px + 1 and x1 > uv[0] + cfg.window_radii * r_px - 1
    assert y0 < uv[1] - cfg.window_radii * r_px + 1 and y1 > uv[1] + cfg.window_radii * r_px - 1
    assert 0.9 * cam.fx * 0.0445 / 0.6 < r_px < 1.1 * cam.fx * 0.0445 / 0.6


def test_detect_near_a_point_finds_that_fruit_alone_and_the_same(scene):
    """detect_fruits(near=…) searches only the blobs reaching the disc and grows only the arcs
    centred in it: the fruit there comes out exactly as in a search of the whole image."""
    from pipeline.detect import detect_fruits

    rig, left, _, _, _ = scene
    model = load_model("sim")
    every = detect_fruits(left, rig.left, model)
    assert len(every) >= 3
    for d in every:
        u, v = d.raw_centroid
        near = detect_fruits(left, rig.left, model, near=(u, v, 0.5 * d.semi_axes[0]))
        assert 1 <= len(near) < len(every)
        (same,) = [e for e in near if np.hypot(*(e.centroid - d.centroid)) < 1e-6]
        np.testing.assert_allclose(same.semi_axes, d.semi_axes, atol=1e-9)
