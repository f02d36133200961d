"""Blobs to fruit detections: ellipse fits, occlusion, splitting, bad images, a real photo."""
import cv2
import numpy as np
import pytest

from pipeline.detect import DetectorConfig, detect_fruits, detection_boxes
from pipeline.ellipse import fit_conic_thesis, fit_ellipse_direct, ramanujan_perimeter
from pipeline.rig import Camera
from pipeline.segment import load_model, pixels_from_mask, train_lda

H, W = 480, 640
FRUIT_BGR = (20, 120, 220)


def _background(rng):
    img = np.clip(np.array([40, 110, 50]) + rng.normal(0, 18, (H, W, 3)), 0, 255)
    return img.astype(np.uint8)


def _ellipse_mask(centre, axes, angle):
    """Pixels whose centre lies inside the ellipse (an exact rasterisation)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    dx, dy = xx - centre[0], yy - centre[1]
    u = dx * np.cos(angle) + dy * np.sin(angle)
    v = -dx * np.sin(angle) + dy * np.cos(angle)
    return (u / axes[0]) ** 2 + (v / axes[1]) ** 2 <= 1


def _paint(img, mask, bgr, rng, sigma=12):
    img[mask] = np.clip(rng.normal(bgr, sigma, (np.count_nonzero(mask), 3)), 0, 255)


def _nearest(dets, xy):
    """The detection whose centroid is nearest to ``xy`` (pixels)."""
    return min(dets, key=lambda d: np.hypot(*(d.centroid - xy)))


@pytest.fixture(scope="module")
def synthetic_model():
    rng = np.random.default_rng(0)
    img = _background(rng)
    m = _ellipse_mask((320, 240), (60, 50), 0.0)
    _paint(img, m, FRUIT_BGR, rng)
    f, b = pixels_from_mask(img, m)
    return train_lda(f, b, "rgb")


CFG = DetectorConfig(radius_px=(20, 90))


@pytest.mark.parametrize("fit", ["thesis", "robust", "arcs"])
def test_fits_recover_unoccluded_ellipse(fit, synthetic_model):
    rng = np.random.default_rng(1)
    img = _background(rng)
    truth = [((200.3, 180.6), (50.0, 42.0), 0.4), ((450.0, 320.0), (35.0, 30.0), -0.6)]
    for c, ax, a in truth:
        _paint(img, _ellipse_mask(c, ax, a), FRUIT_BGR, rng)
    dets = detect_fruits(img, None, synthetic_model, DetectorConfig(fit=fit, radius_px=(20, 90)))
    assert len(dets) == 2
    dets.sort(key=lambda d: d.centroid[0])
    for d, (c, ax, a) in zip(dets, truth):
        np.testing.assert_allclose(d.centroid, c, atol=0.5)
        np.testing.assert_allclose(d.semi_axes, ax, atol=0.6)  # boundary offset corrected
        assert abs(np.angle(np.exp(2j * (d.angle - a)))) / 2 < 0.05
        assert d.visible_fraction > 0.95 and d.quality > 0.9
        assert d.perimeter == pytest.approx(ramanujan_perimeter(*d.semi_axes))
        assert d.camera == "left" and len(d.boundary) > 50
        np.testing.assert_allclose(d.raw_centroid, d.centroid)


def test_robust_fit_handles_occlusion_thesis_does_not(synthetic_model):
    rng = np.random.default_rng(2)
    img = _background(rng)
    c, ax = (320.0, 240.0), (50.0, 44.0)
    fruit = _ellipse_mask(c, ax, 0.2)
    _paint(img, fruit, FRUIT_BGR, rng)
    # a leaf hides ~35 % of the fruit
    leaf = _ellipse_mask((320 + 42, 240 + 10), (28, 70), 0.3)
    _paint(img, leaf, (30, 90, 40), rng, 8)
    hidden = np.count_nonzero(fruit & leaf) / np.count_nonzero(fruit)
    assert 0.28 < hidden < 0.42
    robust = detect_fruits(img, None, synthetic_model, DetectorConfig(fit="robust", radius_px=(20, 90)))
    assert len(robust) == 1
    np.testing.assert_allclose(robust[0].centroid, c, atol=1.5)
    np.testing.assert_allclose(robust[0].semi_axes, ax, atol=1.5)
    assert 0.4 < robust[0].visible_fraction < 0.9
    thesis = detect_fruits(img, None, synthetic_model, DetectorConfig(fit="thesis", radius_px=(20, 90)))
    err_thesis = np.inf if not thesis else np.linalg.norm(thesis[0].centroid - c)
    assert err_thesis > 4.0  # the thesis's fit is pulled towards the visible part


def test_touching_fruits_are_split(synthetic_model):
    rng = np.random.default_rng(3)
    img = _background(rng)
    truth = [(250.0, 240.0, 40.0), (328.0, 246.0, 38.0), (420.0, 150.0, 30.0), (470.0, 165.0, 26.0)]
    for x, y, r in truth:
        _paint(img, _ellipse_mask((x, y), (r, r * 0.93), 0.1), FRUIT_BGR, rng)
    dets = detect_fruits(img, None, synthetic_model, CFG)
    assert len(dets) == 4
    for x, y, r in truth:
        d = _nearest(dets, (x, y))
        assert np.hypot(*(d.centroid - (x, y))) < 2.5
        assert abs(d.semi_axes[0] - r) < 2.5
    unsplit = detect_fruits(img, None, synthetic_model, DetectorConfig(radius_px=(20, 90), fit="robust", split="none"))
    assert len(unsplit) < 4


def test_distortion_is_removed_before_fitting(synthetic_model):
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    cam = Camera(K=K, D=np.array([-0.3, 0.1, 0, 0, 0]), width=W, height=H)
    rng = np.random.default_rng(4)
    img = _background(rng)
    _paint(img, _ellipse_mask((480.0, 360.0), (35.0, 33.0), 0.0), FRUIT_BGR, rng)
    (d,) = detect_fruits(img, cam, synthetic_model, CFG, camera_name="right")
    assert d.camera == "right"
    ideal = cam.undistort_pixels(np.array([[480.0, 360.0]]))[0]
    assert np.linalg.norm(d.centroid - ideal) < 1.5
    assert np.linalg.norm(d.centroid - (480, 360)) > 5  # ideal ≠ raw this far from the centre
    np.testing.assert_allclose(d.raw_centroid, (480, 360), atol=1.5)
    # expected size derived from the camera: 500 px · 37.5 mm / 1.6 m ≈ 12 px radius minimum
    assert len(detect_fruits(img, cam, synthetic_model)) == 1


def test_return_mask_and_boxes(synthetic_model):
    rng = np.random.default_rng(5)
    img = _background(rng)
    _paint(img, _ellipse_mask((300.0, 200.0), (40.0, 30.0), 0.0), FRUIT_BGR, rng)
    dets, mask = detect_fruits(img, None, synthetic_model, CFG, return_mask=True)
    assert mask.shape == (H, W) and mask.dtype == np.uint8 and mask[200, 300] == 255
    boxes = detection_boxes(dets)
    np.testing.assert_allclose(boxes[0], [260, 170, 340, 230], atol=1.5)
    assert detection_boxes([]).shape == (0, 4)
    half = detect_fruits(img, None, synthetic_model, DetectorConfig(radius_px=(20, 90), scale=0.5))
    np.testing.assert_allclose(half[0].centroid, (300, 200), atol=1.0)
    np.testing.assert_allclose(half[0].semi_axes, (40, 30), atol=1.5)


@pytest.mark.parametrize("name", ["black", "saturated", "no_fruit", "one_pixel", "tiny", "empty", "grey", "none"])
def test_bad_images_give_empty_results(name, synthetic_model):
    rng = np.random.default_rng(6)
    images = {
        "black": np.zeros((H, W, 3), np.uint8),
        "saturated": np.full((H, W, 3), 255, np.uint8),
        "no_fruit": _background(rng),
        "one_pixel": _background(rng),
        "tiny": np.full((1, 1, 3), (20, 120, 220), np.uint8),
        "empty": np.zeros((0, 0, 3), np.uint8),
        "grey": np.full((H, W), 128, np.uint8),
        "none": None,
    }
    images["one_pixel"][100, 100] = FRUIT_BGR
    for model in (synthetic_model, load_model()):
        dets = detect_fruits(images[name], None, model)
        assert dets == []
        dets, mask = detect_fruits(images[name], None, model, return_mask=True)
        assert dets == [] and mask.dtype == np.uint8


def test_conic_fits_on_exact_points():
    t = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    a, b, ang, c = 30.0, 20.0, 0.5, np.array([100.0, 80.0])
    R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    pts = c + (np.column_stack([a * np.cos(t), b * np.sin(t)]) @ R.T)
    for fit in (fit_conic_thesis, fit_ellipse_direct):
        centre, axes, angle = fit(pts)
        np.testing.assert_allclose(centre, c, atol=1e-3)
        np.testing.assert_allclose(axes, (a, b), atol=1e-3)
        assert abs(angle - ang) < 1e-3
    assert fit_conic_thesis(pts[:4]) is None
    x = np.linspace(1, 5, 40)
    assert fit_conic_thesis(np.column_stack([x, 1 / x])) is None  # a hyperbola is no ellipse


def test_seville_photo_downscaled(shared_data):
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from eval_detection import match_boxes, prf, seville_config
    from pipeline.segment import read_boxes

    root = shared_data / "orchard-seville"
    img = cv2.imread(str(root / "DJI_0048.jpg"))  # held out from the default model's training
    img = cv2.resize(img, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    boxes = read_boxes(root / "DJI_0048.boxes.json", 0.5)
    cfg = seville_config(scale=1.0)
    cfg.radius_px = tuple(r * 0.5 for r in cfg.radius_px)
    dets = detect_fruits(img, None, load_model(), cfg)
    p, r, f = prf(*match_boxes(detection_boxes(dets), boxes))
    assert p > 0.5 and r > 0.5, (p, r)


def test_circles_through_and_kasa_refinement_recover_a_circle():
    from pipeline.arcs import circles_through, refine_circles

    t = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    pts = np.column_stack([100 + 30 * np.cos(t), 50 + 30 * np.sin(t)])
    c, r = circles_through(pts[[0, 5]], pts[[10, 20]], pts[[20, 40]])
    np.testing.assert_allclose(c, [[100, 50], [100, 50]], atol=1e-9)
    np.testing.assert_allclose(r, [30, 30], atol=1e-9)
    w = np.zeros((2, 60))
    w[0, :20] = 1  # a third of the outline
    w[1, ::7] = 1
    c, r = refine_circles(pts, w)
    np.testing.assert_allclose(c, [[100, 50], [100, 50]], atol=1e-6)
    np.testing.assert_allclose(r, [30, 30], atol=1e-6)


def test_arcs_split_a_chain_of_three_and_keep_an_elongated_fruit_whole(synthetic_model):
    """Three overlapping fruit in a row are three; a fruit seen side-on (aspect 1.4) is one."""
    rng = np.random.default_rng(11)
    img = _background(rng)
    chain = [(150.0, 200.0, 36.0), (212.0, 206.0, 34.0), (272.0, 198.0, 35.0)]
    for x, y, r in chain:
        _paint(img, _ellipse_mask((x, y), (r, r * 0.95), 0.0), FRUIT_BGR, rng)
    long_fruit = ((470.0, 300.0), (70.0, 50.0), 0.5)
    _paint(img, _ellipse_mask(*long_fruit), FRUIT_BGR, rng)
    dets = detect_fruits(img, None, synthetic_model, CFG)
    assert len(dets) == 4
    for x, y, r in chain:
        d = _nearest(dets, (x, y))
        assert np.hypot(*(d.centroid - (x, y))) < 3.0
        assert abs(d.semi_axes[0] - r) < 3.0
    d = _nearest(dets, long_fruit[0])
    np.testing.assert_allclose(d.centroid, long_fruit[0], atol=1.0)
    np.testing.assert_allclose(d.semi_axes, long_fruit[1], atol=1.0)


def test_residual_pass_finds_the_fruit_in_the_middle_of_a_cluster(synthetic_model):
    """A fruit ringed by four others shows its outline only in four short pieces between them:
    no arc of its own, but once its neighbours are explained, the left-over pixels give it."""
    import dataclasses

    rng = np.random.default_rng(5)
    img = _background(rng)
    centres = [(320.0, 240.0)] + [(320 + 56 * np.cos(a), 240 + 56 * np.sin(a)) for a in np.radians([0, 90, 180, 270])]
    for c in centres:
        _paint(img, _ellipse_mask(c, (32, 31), 0.0), FRUIT_BGR, rng)
    without = detect_fruits(img, None, synthetic_model, dataclasses.replace(CFG, residual_pass=False))
    dets = detect_fruits(img, None, synthetic_model, CFG)
    assert len(without) == 4
    assert np.hypot(*(_nearest(without, centres[0]).centroid - centres[0])) > 20
    assert len(dets) == 5
    for c in centres:
        assert np.hypot(*(_nearest(dets, c).centroid - c)) < 1.5


def test_region_colour_test_drops_an_orange_ish_leaf(synthetic_model):
    """A dull orange leaf passes the threshold pixel by pixel, but its pixels sit just above it:
    the region's median projection is far below the fruit class's, so it is dropped."""
    import dataclasses

    from pipeline.segment import pixel_scores

    m = synthetic_model
    fruit, bg = np.array(FRUIT_BGR, float), np.array([40.0, 110.0, 50.0])
    # the colour between background and fruit whose projection is 1/3 of the way from the
    # threshold to the fruit mean: every pixel is "fruit", yet far below the fruit class
    target = m.threshold + (m.projected["fruit_mean"] - m.threshold) / 3
    t = np.linspace(0, 1, 1001)
    y = m.project(bg + t[:, None] * (fruit - bg))
    leaf_bgr = bg + t[int(np.argmin(np.abs(y - target)))] * (fruit - bg)
    assert m.fruit_z(m.project(leaf_bgr[None]))[0] < -2.0 and m.project(leaf_bgr[None])[0] > m.threshold
    rng = np.random.default_rng(8)
    img = _background(rng)
    _paint(img, _ellipse_mask((200, 240), (40, 39), 0.0), FRUIT_BGR, rng)
    _paint(img, _ellipse_mask((450, 240), (45, 38), 0.4), leaf_bgr, rng, sigma=2)
    kept = detect_fruits(img, None, m, dataclasses.replace(CFG, region_min_z=None))
    dets = detect_fruits(img, None, m, CFG)
    assert len(kept) == 2
    assert len(dets) == 1 and np.hypot(*(dets[0].centroid - (200, 240))) < 1.0
    # the score table is the projection of each cell's centre colour
    px = rng.integers(0, 256, (500, 3)).astype(np.uint8)
    cell = (px.astype(int) >> 2) * 4 + 1.5
    np.testing.assert_allclose(pixel_scores(px, m), m.project(cell), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(m.lut(), np.where(m.score_lut() >= m.threshold, 255, 0))


def test_region_green_red_bound_drops_a_yellow_leaf(synthetic_model):
    """A sunlit yellow leaf scores like a fruit but is yellower: the model's region bound on the
    median G/R (learned from training fruit regions) drops it; a model without one keeps it."""
    import dataclasses

    from pipeline.segment import LDAModel, region_green_red_bound

    rng = np.random.default_rng(9)
    img = _background(rng)
    fruit_mask = _ellipse_mask((200, 240), (40, 39), 0.0)
    _paint(img, fruit_mask, FRUIT_BGR, rng)
    _paint(img, _ellipse_mask((450, 240), (42, 38), 0.3), (40, 190, 235), rng, sigma=4)
    ids = np.where(fruit_mask, 0, -1)
    bound = region_green_red_bound([img], [ids])
    assert abs(bound - (FRUIT_BGR[1] / (FRUIT_BGR[2] + 1) + 0.03)) < 0.03
    no_bound = detect_fruits(img, None, synthetic_model, CFG)
    assert len(no_bound) == 2
    with_bound = dataclasses.replace(synthetic_model, region_max_green_red=bound)
    dets = detect_fruits(img, None, with_bound, CFG)
    assert len(dets) == 1 and np.hypot(*(dets[0].centroid - (200, 240))) < 1.0
    assert len(detect_fruits(img, None, with_bound, dataclasses.replace(CFG, region_chroma=False))) == 2
    # the bound round-trips through the model file; a bad value is refused by name
    d = with_bound.to_dict()
    assert LDAModel.from_dict(d).region_max_green_red == pytest.approx(bound)
    assert "region_max_green_red" not in synthetic_model.to_dict()
    with pytest.raises(Exception, match="region_max_green_red"):
        LDAModel.from_dict(dict(d, region_max_green_red=-1), "m.json")


def test_dilation_at_points_matches_whole_image_dilation():
    # the residual pass samples the dilated outline at contour points only (pipeline.detect)
    from pipeline.outlines import _dilated_at, _disc
    rng = np.random.default_rng(5)
    img = (rng.random((60, 80)) > 0.97).astype(np.uint8) * 255
    for r in (1, 3, 7):
        full = cv2.dilate(img, _disc(r)) > 0
        for _ in range(20):  # point sets anywhere, the image's edges included
            xy = np.column_stack([rng.integers(0, 80, 30), rng.integers(0, 60, 30)])
            assert np.array_equal(_dilated_at(img, _disc(r), xy), full[xy[:, 1], xy[:, 0]])
