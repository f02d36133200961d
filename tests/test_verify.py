"""The detection verifier: training, the model file, applying it, and the shipped model on a real photo."""
import json

import cv2
import numpy as np
import pytest

from pipeline.detect import DetectorConfig, detect_fruits, detection_boxes, detection_candidates
from pipeline.errors import CitrusmapError
from pipeline.segment import LDAModel, load_model, save_model, train_lda
from pipeline.verify import FEATURES, Verifier, matched_boxes, train_verifier

H, W = 480, 640
ORANGE, YELLOW = (20, 120, 225), (60, 205, 230)  # BGR: fruit, and a sunlit leaf the colour model also takes
CONFIG = DetectorConfig(radius_px=(14.0, 30.0))


def _scene(seed, other=YELLOW):
    """An image with orange fruit and discs of another colour on a green background; boxes around
    the fruit only."""
    rng = np.random.default_rng(seed)
    img = np.clip(np.array([40, 110, 50]) + rng.normal(0, 15, (H, W, 3)), 0, 255).astype(np.uint8)
    boxes = []
    centres = [(x, y) for y in range(60, H - 40, 90) for x in range(60, W - 40, 90)]
    order = rng.permutation(len(centres))
    for k, idx in enumerate(order[:16]):
        x, y = centres[idx]
        x, y = x + rng.integers(-10, 11), y + rng.integers(-10, 11)
        r = int(rng.integers(18, 26))
        colour = ORANGE if k % 2 == 0 else other
        disc = np.zeros((H, W), np.uint8)
        cv2.circle(disc, (int(x), int(y)), r, 255, -1)
        sel = disc > 0
        img[sel] = np.clip(rng.normal(colour, 10, (np.count_nonzero(sel), 3)), 0, 255)
        if colour == ORANGE:
            boxes.append([x - r, y - r, x + r, y + r])
    return img, np.array(boxes, float)


@pytest.fixture(scope="module")
def colour_model():
    """A colour model that takes orange and yellow alike as fruit (as real ones take sunlit leaves)."""
    rng = np.random.default_rng(1)
    fruit = np.vstack([rng.normal(ORANGE, 10, (3000, 3)), rng.normal(YELLOW, 10, (3000, 3))])
    background = rng.normal((40, 110, 50), 15, (6000, 3))
    return train_lda(np.clip(fruit, 0, 255), np.clip(background, 0, 255), "rgb", 0.5)


@pytest.fixture(scope="module")
def trained(colour_model):
    samples = []
    for seed in (10, 11):
        img, boxes = _scene(seed)
        dets, X = detection_candidates(img, None, colour_model, CONFIG)
        assert X.shape == (len(dets), len(FEATURES))
        samples.append((X, detection_boxes(dets), boxes))
    verifier = train_verifier(samples, {"min_quality": 0.0})
    model = LDAModel.from_dict(colour_model.to_dict())
    model.verifier = verifier
    return model


def test_colour_model_alone_takes_the_yellow_discs(colour_model):
    img, boxes = _scene(12)
    dets = detect_fruits(img, None, colour_model, CONFIG)
    assert len(dets) >= 14  # 8 fruit + 8 yellow discs, nearly all found
    assert matched_boxes(boxes, detection_boxes(dets)).all()


def test_verifier_keeps_the_fruit_and_drops_the_yellow_discs(trained):
    img, boxes = _scene(12)  # not a training image
    kept = detect_fruits(img, None, trained, CONFIG)
    hit = matched_boxes(detection_boxes(kept), boxes)
    assert hit.all() and len(kept) == len(boxes), (len(kept), int(hit.sum()), len(boxes))
    # turned off, the colour model's yellow discs come back
    assert len(detect_fruits(img, None, trained, DetectorConfig(radius_px=(14.0, 30.0), verify=False))) >= 14
    cv = trained.verifier.training["cross_validated"]
    assert cv["precision"] == 1.0 and cv["recall"] == 1.0


def test_verifier_round_trips_through_the_model_file(trained, tmp_path):
    path = save_model(trained, tmp_path / "model.json")
    again = load_model(path)
    assert isinstance(again.verifier, Verifier)
    X = np.random.default_rng(0).normal(size=(5, len(FEATURES)))
    np.testing.assert_allclose(again.verifier.probability(X), trained.verifier.probability(X))
    assert again.verifier.candidate_settings == {"min_quality": 0.0}


@pytest.mark.parametrize("change, words", [
    (lambda v: v.update(weights=[1.0, 2.0]), ["'verifier'", "'weights'", "shape"]),
    (lambda v: v.pop("bias"), ["'verifier'", "'bias'", "missing"]),
    (lambda v: v.update(features=["colour_of_sky"] + v["features"][1:]), ["'verifier'", "colour_of_sky"]),
    (lambda v: v.update(candidate_settings={"min_qualty": 0.1}), ["'verifier'", "min_qualty"]),
    (lambda v: v.update(threshold=1.5), ["'verifier'", "threshold"]),
])
def test_bad_verifier_block_names_the_file_and_key(trained, tmp_path, change, words):
    d = trained.to_dict()
    change(d["verifier"])
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(CitrusmapError) as err:
        load_model(path)
    for w in [str(path)] + words:
        assert w in str(err.value), (w, str(err.value))


def test_training_needs_both_kinds_of_candidate():
    X = np.zeros((12, len(FEATURES)))
    boxes = np.array([[0, 0, 10, 10]] * 12, float)
    with pytest.raises(CitrusmapError, match="both fruit and non-fruit"):
        train_verifier([(X, boxes, np.zeros((0, 4)))], {})


def test_shipped_verifier_on_a_held_out_seville_photo(shared_data):
    """DJI_0048 is held out from the shipped model's training (colour model and verifier)."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from eval_detection import BOX_SCALE, match_boxes, prf, seville_config
    from pipeline.segment import read_boxes

    root = shared_data / "orchard-seville"
    img = cv2.imread(str(root / "DJI_0048.jpg"))
    boxes = read_boxes(root / "DJI_0048.boxes.json")
    model = load_model()
    assert model.verifier is not None and "DJI_0048" not in model.verifier.training["images"]
    scores = {}
    for verify in (True, False):
        dets = detect_fruits(img, None, model, seville_config(verify=verify))
        scores[verify] = prf(*match_boxes(detection_boxes(dets, scale=BOX_SCALE), boxes))
    p, r, f = scores[True]
    assert p >= 0.70 and r >= 0.70, scores  # measured 0.715 / 0.802
    assert f > scores[False][2] + 0.03, scores  # without it (floor 0.48): F1 0.695


def test_train_detector_cli_writes_a_model_with_its_verifier(tmp_path, capsys):
    from pipeline.cli import main

    for seed in (10, 11):
        # light orange discs: a colour model trained on these boxes takes them for fruit too
        img, boxes = _scene(seed, other=(25, 135, 230))
        cv2.imwrite(str(tmp_path / f"scene{seed}.png"), img)
        (tmp_path / f"scene{seed}.boxes.json").write_text(json.dumps(
            [{"label": "orange", "x0": b[0], "y0": b[1], "x1": b[2], "y1": b[3]} for b in boxes.tolist()]))
    out = tmp_path / "model.json"
    args = ["train-detector", "--images", str(tmp_path / "scene*.png"), "--boxes-suffix", ".boxes.json",
            "--features", "rgb", "--verifier", "--radius-px", "14,30", "-o", str(out)]
    assert main(args) == 0
    model = load_model(out)
    assert model.verifier is not None and model.verifier.training["images"] == ["scene10", "scene11"]
    assert "verifier on 15 features" in capsys.readouterr().out
    assert main(args[:-4] + ["--radius-px", "30", "-o", str(tmp_path / "bad.json")]) == 2
    assert "--radius-px '30'" in capsys.readouterr().err
    assert not (tmp_path / "bad.json").exists()
