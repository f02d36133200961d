"""Fruit inside clumps from their specular highlights (pipeline.highlights, the detector's pass)."""
from dataclasses import replace

import cv2
import numpy as np
import pytest

from pipeline.detect import DetectorConfig, detect_fruits
from pipeline.outlines import _highlight_pass
from pipeline.highlights import HighlightConfig, explained, highlight_offset, highlight_spots, seed_circle
from pipeline.segment import pixels_from_mask, train_lda

H, W = 480, 640
FRUIT_BGR = (20, 120, 220)
OFFSET = np.array([-0.3, -0.35])  # where the sun puts each fruit's highlight, in fruit radii
CFG = DetectorConfig(radius_px=(20, 90))


def _pass(img, mask, detections, radius_range, config=CFG):
    """The detector's highlight pass on an undistorted image at processing scale 1."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return _highlight_pass(img, mask, contours, detections, (1.0, 1.0), radius_range, None, False, config, "left")


def _disc(c, r):
    yy, xx = np.mgrid[0:H, 0:W]
    return (xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= r * r


def _scene(fruit, rng):
    """Background with orange discs (centre, radius), each with a white highlight at OFFSET."""
    img = np.clip(np.array([40, 110, 50]) + rng.normal(0, 18, (H, W, 3)), 0, 255).astype(np.uint8)
    for c, r in fruit:
        m = _disc(c, r)
        img[m] = np.clip(rng.normal(FRUIT_BGR, 10, (np.count_nonzero(m), 3)), 0, 255)
    for c, r in fruit:
        img[_disc(np.add(c, OFFSET * r), 3)] = (250, 250, 250)
    return img


@pytest.fixture(scope="module")
def model():
    rng = np.random.default_rng(0)
    img = _scene([((320, 240), 50)], rng)
    m = _disc((320, 240), 50) & ~_disc(np.add((320, 240), OFFSET * 50), 4)
    return train_lda(*pixels_from_mask(img, m), "rgb")


def test_spots_are_white_and_inside_the_fruit_mask():
    rng = np.random.default_rng(1)
    img = _scene([((200, 200), 40)], rng)
    img[_disc((500, 100), 3)] = (250, 250, 250)  # a white fleck on the background: no fruit's
    img[_disc((200, 230), 3)] = (120, 200, 250)  # bright but coloured: not a highlight
    mask = _disc((200, 200), 40).astype(np.uint8) * 255
    spots = highlight_spots(img, mask, HighlightConfig())
    assert spots.shape == (1, 2)
    np.testing.assert_allclose(spots[0], np.add((200, 200), OFFSET * 40), atol=0.5)
    assert highlight_spots(img[..., 0], mask, HighlightConfig()).shape == (0, 2)  # grey: none
    assert highlight_spots(np.zeros_like(img), mask, HighlightConfig()).shape == (0, 2)


def test_offset_needs_two_fruit_and_explains_each_fruits_own_spot():
    centres, radii = np.array([[100.0, 100.0], [300.0, 120.0]]), np.array([30.0, 40.0])
    spots = centres + OFFSET * radii[:, None]
    hc = HighlightConfig()
    fruit = [(c, r, 0.9) for c, r in zip(centres, radii)]
    assert highlight_offset(spots, fruit[:1], hc) is None  # one fruit is no light model
    assert highlight_offset(spots, [(c, r, 0.3) for c, r, _ in fruit], hc) is None  # poor fits
    offset = highlight_offset(spots, fruit, hc)
    np.testing.assert_allclose(offset, OFFSET)
    np.testing.assert_array_equal(explained(spots, offset, centres, radii, 0.5), np.eye(2, dtype=bool))


def test_seed_circle_finds_the_radius_the_outline_supports():
    t = np.linspace(-0.5 * np.pi, np.pi, 200)  # three quarters of a circle of radius 33
    c, r = np.array([200.0, 150.0]), 33.0
    pts = np.column_stack([c[0] + r * np.cos(t), c[1] + r * np.sin(t)])
    seed = seed_circle(c + OFFSET * r, OFFSET, pts, np.ones(len(pts), bool), (20.0, 90.0), HighlightConfig())
    assert seed is not None
    centre, radius, inliers, coverage = seed
    assert abs(radius - r) < 1.5 and np.hypot(*(centre - c)) < 1.0 and coverage > 0.6
    assert seed_circle(c, OFFSET, pts[:10], np.ones(10, bool), (20.0, 90.0), HighlightConfig()) is None


def test_a_clump_ellipse_gives_way_to_the_fruit_its_highlights_show(model):
    rng = np.random.default_rng(2)
    single = [((110, 110), 35), ((530, 110), 35), ((110, 380), 30)]
    pair = [((290, 300), 34), ((352, 300), 34)]  # touching, one blob
    img = _scene(single + pair, rng)
    dets, mask = detect_fruits(img, None, model, replace(CFG, highlight_pass=False), return_mask=True)
    singles = [min(dets, key=lambda d: np.hypot(*(d.centroid - c))) for c, _ in single]
    assert all(np.hypot(*(d.centroid - c)) < 2 for d, (c, _) in zip(singles, single))
    # as the detector fails on clumps whose neck it cannot see: one ellipse over both fruit
    clump = replace(singles[0], centroid=np.array([321.0, 300.0]), raw_centroid=np.array([321.0, 300.0]),
                    semi_axes=np.array([66.0, 35.0]), angle=0.0, quality=0.7)
    out = _pass(img, mask, singles + [clump], (20.0, 90.0))
    assert not any(d is clump for d in out)
    assert len(out) == 5
    for c, r in single + pair:
        d = min(out, key=lambda d: np.hypot(*(d.centroid - c)))
        assert np.hypot(*(d.centroid - c)) < 0.25 * r
    # without highlights there is nothing to go by: the detections stay as they are
    plain = _scene([], rng)
    assert _pass(plain, mask, singles + [clump], (20.0, 90.0)) == singles + [clump]


def test_the_pass_is_part_of_the_default_detector_and_keeps_a_clean_scene(model):
    rng = np.random.default_rng(3)
    fruit = [((110, 110), 35), ((530, 110), 35), ((110, 380), 30), ((420, 350), 40)]
    img = _scene(fruit, rng)
    assert DetectorConfig().highlight_pass
    dets = detect_fruits(img, None, model, CFG)
    assert len(dets) == len(fruit)  # every highlight explained: nothing added, nothing dropped
    for c, r in fruit:
        assert min(np.hypot(*(d.centroid - c)) for d in dets) < 2


def test_a_seeded_fruit_is_no_bigger_than_the_fruit_detected_in_its_blob(model):
    # touching fruit hang at about one distance: a highlight next to a small detected fruit may
    # not seed a circle much bigger than it (a clump's hull is the outline's best circle often)
    rng = np.random.default_rng(4)
    single = [((110, 110), 35), ((530, 110), 35)]
    pair = [((300, 300), 22), ((352, 300), 34)]  # one blob: a small fruit touching a big one
    img = _scene(single + pair, rng)
    dets, mask = detect_fruits(img, None, model, replace(CFG, highlight_pass=False), return_mask=True)
    keep = [min(dets, key=lambda d: np.hypot(*(d.centroid - c))) for c, _ in single + pair[:1]]
    assert np.hypot(*(keep[2].centroid - pair[0][0])) < 2
    out = _pass(img, mask, keep, (15.0, 90.0))
    added = [d for d in out if not any(d is k for k in keep)]
    assert all(np.sqrt(d.semi_axes[0] * d.semi_axes[1]) <= 1.3 * 22 + 1.5 for d in added)
    # the same highlight with the blob's detected fruit as big as its neighbour seeds it
    out = _pass(img, mask, keep[:2] + [replace(keep[2], semi_axes=np.array([30.0, 30.0]))], (15.0, 90.0))
    assert any(np.hypot(*(d.centroid - pair[1][0])) < 0.25 * 34 for d in out)


def _grid(c0, r, n=3):
    """n × n touching discs of radius r from c0 (the middle one's outline lies inside the blob)."""
    step = 1.9 * r
    return [((c0[0] + i * step, c0[1] + j * step), r) for j in range(n) for i in range(n)]


def test_a_fruit_only_its_highlight_shows_takes_its_neighbours_size(model):
    """The middle fruit of a 3 × 3 clump has no outline of its own: its highlight alone places a
    fruit of the size of the blob's detected fruit, with a low quality and no visible boundary;
    off (``spot_only_min_fill=None``) it is not found."""
    rng = np.random.default_rng(5)
    clump = _grid((250, 160), 30)
    img = _scene(clump, rng)
    dets, mask = detect_fruits(img, None, model, replace(CFG, highlight_pass=False), return_mask=True)
    template = max(dets, key=lambda d: d.quality)
    outer = [replace(template, centroid=np.array(c, float), raw_centroid=np.array(c, float),
                     semi_axes=np.array([30.0, 30.0]), angle=0.0, quality=0.8)
             for k, (c, _) in enumerate(clump) if k != 4]
    middle = np.array(clump[4][0])
    out = _pass(img, mask, outer, (20.0, 90.0))
    found = [d for d in out if np.hypot(*(d.centroid - middle)) < 0.25 * 30]
    assert len(found) == 1 and len(out) == 9
    d = found[0]
    assert d.visible_fraction == 0.0 and len(d.boundary) == 0
    assert d.quality == HighlightConfig().spot_only_quality < 0.4  # too poor to start a fruit alone
    assert abs(d.semi_axes[0] - 30.0) < 1.0
    off = DetectorConfig(radius_px=CFG.radius_px, highlights={"spot_only_min_fill": None})  # as from JSON
    assert off.highlights == HighlightConfig(spot_only_min_fill=None)
    assert not any(np.hypot(*(d.centroid - middle)) < 0.25 * 30 for d in _pass(img, mask, outer, (20.0, 90.0), off))


def test_an_ellipse_holding_two_highlights_gives_way_even_when_its_centre_fits_one(model):
    """One ellipse over two touching fruit, its centre where one fruit's highlight puts a fruit of
    its size: that highlight counts as explained, and the ellipse stays, unless an ellipse that
    holds two highlights is taken for the clump it is (``clump_min_spots``, the default)."""
    rng = np.random.default_rng(6)
    single = [((110, 110), 35), ((530, 110), 35), ((110, 380), 30)]
    pair = [((290, 300), 34), ((352, 300), 34)]
    img = _scene(single + pair, rng)
    dets, mask = detect_fruits(img, None, model, replace(CFG, highlight_pass=False), return_mask=True)
    singles = [min(dets, key=lambda d: np.hypot(*(d.centroid - c))) for c, _ in single]
    clump = replace(singles[0], centroid=np.array([310.0, 300.0]), raw_centroid=np.array([310.0, 300.0]),
                    semi_axes=np.array([66.0, 35.0]), angle=0.0, quality=0.7)
    r_clump = np.sqrt(66.0 * 35.0)
    spot_a = np.add(pair[0][0], OFFSET * pair[0][1])
    assert explained(spot_a[None], OFFSET, clump.centroid, r_clump, 0.5)[0, 0]  # the trap
    out = _pass(img, mask, singles + [clump], (20.0, 90.0))
    assert not any(d is clump for d in out) and len(out) == 5
    for c, r in pair:
        assert min(np.hypot(*(d.centroid - c)) for d in out) < 0.25 * r
    off = replace(CFG, highlights=HighlightConfig(clump_min_spots=None))
    assert any(d is clump for d in _pass(img, mask, singles + [clump], (20.0, 90.0), off))


def test_a_highlight_a_leaf_cuts_in_two_is_one_fruits(model):
    """Two spots close together on one fruit (its highlight cut by a leaf's shadow) do not make it
    a clump: they are less than ``clump_min_spread`` of its radius apart."""
    rng = np.random.default_rng(7)
    fruit = [((110, 110), 35), ((530, 110), 35), ((320, 300), 40)]
    img = _scene(fruit, rng)
    cut = np.add(fruit[2][0], OFFSET * fruit[2][1])
    img[_disc(cut + (9, 4), 3)] = (250, 250, 250)  # the second piece, 10 px from the first
    dets, mask = detect_fruits(img, None, model, replace(CFG, highlight_pass=False), return_mask=True)
    assert len(dets) == 3
    assert len(highlight_spots(img, mask, HighlightConfig())) == 4
    out = _pass(img, mask, dets, (20.0, 90.0))
    assert len(out) == 3 and all(any(d is o for o in out) for d in dets)
