"""Fisher-LDA segmentation: training from pixels/masks/boxes, threshold, model files, speed path."""
import json

import numpy as np
import pytest

from pipeline.errors import CitrusmapError
from pipeline.segment import (FEATURE_SPACES, LDAModel, bayes_threshold, features, load_model,
                              masks_from_boxes, pixels_from_mask, save_model, segment, train_lda,
                              training_pixels)


def _classes(rng, n=4000):
    fruit = rng.normal([30, 110, 220], [12, 15, 12], (n, 3)).clip(0, 255)
    background = rng.normal([50, 120, 60], [15, 25, 15], (n, 3)).clip(0, 255)
    return fruit, background


def test_lda_recovers_known_direction():
    # two Gaussian classes with equal covariance: w ∝ Σ⁻¹ (m1 − m0)
    rng = np.random.default_rng(0)
    cov = np.array([[100.0, 40, 0], [40, 100, 0], [0, 0, 50]])
    m0, m1 = np.array([60.0, 100, 80]), np.array([90.0, 100, 100])
    L = np.linalg.cholesky(cov)
    x0 = m0 + rng.standard_normal((20000, 3)) @ L.T
    x1 = m1 + rng.standard_normal((20000, 3)) @ L.T
    # pixels are BGR; the 'rgb' feature space reverses to RGB and divides by 255
    model = train_lda(x1[:, ::-1], x0[:, ::-1], "rgb")
    w_true = np.linalg.solve(cov, m1 - m0)
    w_true /= np.linalg.norm(w_true)
    assert abs(model.w @ w_true) > 0.999
    assert model.projected["training_miss_rate"] < 0.2


def test_bayes_threshold_equal_gaussians_midpoint():
    rng = np.random.default_rng(1)
    yb = rng.normal(0.0, 1.0, 50000)
    yf = rng.normal(4.0, 1.0, 50000)
    t, err = bayes_threshold(yf, yb, 0.5)
    assert abs(t - 2.0) < 0.1
    assert 0.015 < err < 0.03  # Φ(−2) = 0.0228
    # a small fruit prior moves the threshold towards the fruit class
    t2, _ = bayes_threshold(yf, yb, 0.05)
    assert t2 > t + 0.3


def test_all_feature_spaces_train_and_segment():
    rng = np.random.default_rng(2)
    fruit, background = _classes(rng)
    img = np.concatenate([fruit[:1600], background[:1600]]).reshape(40, 80, 3).astype(np.uint8)
    for fs in FEATURE_SPACES:
        model = train_lda(fruit, background, fs)
        mask = segment(img, model)
        assert mask.shape == (40, 80) and mask.dtype == np.uint8
        assert set(np.unique(mask)) <= {0, 255}
        assert (mask[:20] > 0).mean() > 0.97 and (mask[20:] > 0).mean() < 0.03, fs
        # the look-up table agrees with the direct projection (quantisation aside)
        direct = model.project(img.reshape(-1, 3)) >= model.threshold
        assert np.mean(direct == (mask.ravel() > 0)) > 0.98


def test_train_from_mask_and_boxes():
    rng = np.random.default_rng(3)
    img = np.clip(rng.normal([50, 120, 60], 15, (200, 300, 3)), 0, 255).astype(np.uint8)
    mask = np.zeros((200, 300), np.uint8)
    boxes = np.array([[40, 40, 100, 100], [180, 90, 250, 160]], float)
    import cv2
    for x0, y0, x1, y1 in boxes:
        cv2.ellipse(mask, (int((x0 + x1) / 2), int((y0 + y1) / 2)), (int((x1 - x0) / 2), int((y1 - y0) / 2)),
                    0, 0, 360, 255, -1)
    img[mask > 0] = np.clip(rng.normal([30, 110, 220], 12, (np.count_nonzero(mask), 3)), 0, 255)
    f, b = pixels_from_mask(img, mask)
    m_mask = train_lda(f, b, "rgb")
    fruit, ignore = masks_from_boxes(img.shape[:2], boxes, shrink=0.8)
    assert fruit[70, 70] and not fruit[41, 41] and ignore[41, 41] and not ignore[5, 5]
    f2, b2 = training_pixels([img], boxes=[boxes])
    m_box = train_lda(f2, b2, "rgb")
    assert m_mask.w @ m_box.w > 0.99
    seg = segment(img, m_box) > 0
    assert np.mean(seg == (mask > 0)) > 0.98
    with pytest.raises(CitrusmapError):
        training_pixels([img])
    for bad in (0, -1.0, float("nan")):  # OpenCV's resize would fail with its own assertion
        with pytest.raises(CitrusmapError, match="scale"):
            training_pixels([img], boxes=[boxes], scale=bad)


def test_model_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    fruit, background = _classes(rng, 500)
    model = train_lda(fruit, background, "quad", 0.2, {"images": ["a"]})
    path = save_model(model, tmp_path / "m.json")
    back = load_model(path)
    assert back.feature_space == "quad" and back.training == {"images": ["a"]}
    np.testing.assert_allclose(back.w, model.w)
    assert back.threshold == model.threshold
    img = fruit[:100].reshape(10, 10, 3).astype(np.uint8)
    np.testing.assert_array_equal(segment(img, back), segment(img, model))


def test_bad_model_files(tmp_path):
    with pytest.raises(CitrusmapError, match="not found"):
        load_model(tmp_path / "missing.json")
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(CitrusmapError, match="bad.json"):
        load_model(p)
    d = load_model().to_dict()
    d["w"] = d["w"][:2]
    p.write_text(json.dumps(d))
    with pytest.raises(CitrusmapError, match="'w'"):
        load_model(p)
    with pytest.raises(CitrusmapError, match="feature space"):
        features(np.zeros((1, 3)), "nope")


def test_default_model_ships_and_segments_edge_cases():
    model = load_model()
    assert isinstance(model, LDAModel) and model.training.get("images")
    for img in (np.zeros((0, 0, 3), np.uint8), np.zeros((1, 1, 3), np.uint8), np.full((5, 7), 255, np.uint8)):
        assert segment(img, model).shape == img.shape[:2]


def test_model_for_session_picks_the_simulator_model_for_simulated_sessions(tmp_path):
    from pipeline.segment import load_model, model_for_session

    real = tmp_path / "real"
    real.mkdir()
    sim = tmp_path / "sim"
    sim.mkdir()
    (sim / "simulation.yaml").write_text("scenario: canopy\n")
    assert model_for_session(real) is load_model(None)  # models are cached per file
    assert model_for_session(sim) is load_model("sim")
    assert model_for_session(sim) is not load_model(None)
    assert model_for_session(sim, "default") is load_model("default")


def _box_file(tmp_path, boxes, name="img.boxes.json"):
    """A box file whose box [0] is good and the rest are ``boxes`` (dicts or raw JSON text)."""
    good = '{"label": "orange", "x0": 10, "y0": 10, "x1": 30, "y1": 30}'
    path = tmp_path / name
    path.write_text("[" + ", ".join([good] + [b if isinstance(b, str) else json.dumps(b) for b in boxes]) + "]")
    return path


@pytest.mark.parametrize("box, words", [
    ('{"x0": 40, "y0": 40, "x1": "abc", "y1": 60}', ["'x1'", "'abc'"]),
    ('{"x0": NaN, "y0": 40, "x1": 60, "y1": 60}', ["'x0'", "nan"]),
    ('{"x0": 40, "y0": 40, "x1": 60, "y1": Infinity}', ["'y1'", "inf"]),
    ('{"x0": 40, "y0": 40, "x1": true, "y1": 60}', ["'x1'", "True"]),
    ('{"x0": 40, "y0": 40, "x1": 60}', ["'y1'", "missing"]),
    ('[40, 40, 60, 60]', ["not a {x0,y0,x1,y1} object"]),
    ('{"x0": 60, "y0": 40, "x1": 40, "y1": 60}', ["inverted", "x0 60", "x1 40"]),
    ('{"x0": 40, "y0": 60, "x1": 60, "y1": 60}', ["inverted or empty", "y0 60", "y1 60"]),
])
def test_read_boxes_names_file_box_and_value(tmp_path, box, words):
    from pipeline.segment import read_boxes

    path = _box_file(tmp_path, [box])
    with pytest.raises(CitrusmapError) as err:
        read_boxes(path)
    for w in [str(path), "box [1]"] + words:
        assert w in str(err.value), (w, str(err.value))


def test_read_boxes_outside_the_image(tmp_path):
    from pipeline.segment import read_boxes

    partly = {"x0": 90, "y0": 40, "x1": 130, "y1": 60}  # clipped by masks_from_boxes, as before
    path = _box_file(tmp_path, [partly])
    np.testing.assert_array_equal(read_boxes(path, 0.5, image_shape=(80, 100)),
                                  [[5, 5, 15, 15], [45, 20, 65, 30]])
    for outside in ({"x0": 100, "y0": 10, "x1": 120, "y1": 30}, {"x0": 10, "y0": -30, "x1": 30, "y1": 0}):
        path = _box_file(tmp_path, [partly, outside])
        assert read_boxes(path).shape == (3, 4)  # without the image size nothing to check against
        with pytest.raises(CitrusmapError, match=r"img\.boxes\.json: box \[2\] .* wholly outside the 100×80 image"):
            read_boxes(path, image_shape=(80, 100))


def _train_cli(tmp_path, boxes, *extra):
    """Run ``citrusmap train-detector`` on one 100×80 image with ``boxes``; (exit code, stderr)."""
    import cv2

    from pipeline.cli import main

    img = np.full((80, 100, 3), (50, 120, 60), np.uint8)
    img[10:30, 10:30] = (30, 110, 220)
    cv2.imwrite(str(tmp_path / "img.png"), img)
    _box_file(tmp_path, boxes)
    return main(["train-detector", "--images", str(tmp_path / "*.png"), "--boxes-suffix", ".boxes.json",
                 "--features", "rgb", "-o", str(tmp_path / "m.json"), *extra])


def test_train_detector_cli_rejects_bad_boxes(tmp_path, capsys):
    assert _train_cli(tmp_path, [{"x0": 40, "y0": 40, "x1": "abc", "y1": 60}]) == 2
    assert "img.boxes.json: box [1]: 'x1' is 'abc'" in capsys.readouterr().err
    assert _train_cli(tmp_path, [{"x0": 500, "y0": 500, "x1": 600, "y1": 600}], "--scale", "0.5") == 2
    assert "img.boxes.json: box [1] (500, 500)–(600, 600) lies wholly outside the 100×80 image" \
        in capsys.readouterr().err
    assert not (tmp_path / "m.json").exists()
    assert _train_cli(tmp_path, [], "--scale", "0.5") == 0


@pytest.mark.parametrize("scale", ["-1", "0", "nan", "inf", "half"])
def test_train_detector_cli_rejects_bad_scale(tmp_path, capsys, scale):
    with pytest.raises(SystemExit) as exc:
        _train_cli(tmp_path, [], "--scale", scale)
    assert exc.value.code == 2 and "argument --scale" in capsys.readouterr().err


@pytest.mark.parametrize("flag, value", [("--shrink", "0"), ("--shrink", "nan"), ("--margin", "-0.1"),
                                         ("--margin", "inf"), ("--max-per-class", "0"), ("--max-per-class", "1.5")])
def test_train_detector_cli_rejects_bad_sampling_options(tmp_path, capsys, flag, value):
    with pytest.raises(SystemExit) as exc:
        _train_cli(tmp_path, [], flag, value)
    assert exc.value.code == 2 and f"argument {flag}" in capsys.readouterr().err
