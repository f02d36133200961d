"""Stereo disparity from shared silhouette edges (pipeline/edge_disparity.py) on exact outlines."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.edge_disparity import silhouette_edge_disparity
from pipeline.estimate import FruitModel, NoiseModel, rectified_rig, size_disagreement_px, stereo_estimate
from pipeline.perceive import PerceptionConfig
from pipeline.rig import thesis_rig
from pipeline.silhouette import ellipsoid_detection

RADIUS = 0.0445
SPHERE = FruitModel(semi_axes=(RADIUS, RADIUS, RADIUS))


@pytest.fixture(scope="module")
def rig():
    return thesis_rig()


def outline(det, start_deg=0.0, end_deg=360.0, n=2000):
    """Points of a detection's ellipse whose image direction from its centre (degrees, x right,
    y down: 90 = bottom, 270 = top) lies between two angles."""
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    a, b = det.semi_axes
    c, s = np.cos(det.angle), np.sin(det.angle)
    x, y = a * np.cos(t), b * np.sin(t)
    pts = np.column_stack([det.centroid[0] + c * x - s * y, det.centroid[1] + s * x + c * y])
    phi = np.degrees(np.arctan2(pts[:, 1] - det.centroid[1], pts[:, 0] - det.centroid[0])) % 360.0
    return pts[(phi >= start_deg) & (phi < end_deg)]


def sphere_pair(rig, centre):
    """Exact left and right detections of a sphere at ``centre`` (left frame), whole outlines."""
    dl = ellipsoid_detection(rig.left, centre, [RADIUS] * 3)
    dr = ellipsoid_detection(rig.right, rig.R @ centre + rig.T, [RADIUS] * 3, rotation=rig.R, name="right")
    return dataclasses.replace(dl, boundary=outline(dl)), dataclasses.replace(dr, boundary=outline(dr))


def true_disparity(rect, centre):
    return rect.fx * rect.baseline / (rect.R1 @ centre)[2]


@pytest.mark.parametrize("centre", [[0.0, 0.0, 0.6], [0.25, -0.15, 0.9], [-0.3, 0.2, 1.4]])
def test_whole_outlines_give_the_centre_disparity(rig, centre):
    centre = np.array(centre)
    rect = rectified_rig(rig)
    dl, dr = sphere_pair(rig, centre)
    edge = silhouette_edge_disparity(dl, dr, rect, rect.R1 @ centre, RADIUS)
    assert edge is not None and edge.n_points > 50
    assert edge.disparity_px == pytest.approx(true_disparity(rect, centre), abs=0.05)
    assert edge.spread_px < 0.2


def test_one_limb_needs_the_width_correction(rig):
    """With only the left limbs seen, the silhouettes' different widths bias each limb's column
    difference; the correction removes it (and the limbs' nearness, 0.3 % here)."""
    centre = np.array([0.3, 0.0, 0.8])
    rect = rectified_rig(rig)
    dl, dr = sphere_pair(rig, centre)
    left_limb = [dataclasses.replace(d, boundary=outline(d, 110.0, 250.0)) for d in (dl, dr)]
    truth = true_disparity(rect, centre)
    raw = silhouette_edge_disparity(*left_limb, rect)
    corrected = silhouette_edge_disparity(*left_limb, rect, rect.R1 @ centre, RADIUS)
    assert abs(raw.disparity_px - truth) > 0.5
    assert corrected.disparity_px == pytest.approx(truth, abs=0.1)


def test_partly_hidden_fruit_edges_beat_centres(rig):
    """A leaf hides the left image's right half: the left fit (of what is left) is small and off
    centre, so the centres' disparity is several pixels off, while the edges still agree."""
    centre = np.array([0.1, 0.05, 1.1])
    dl, dr = sphere_pair(rig, centre)
    hidden_fit = dataclasses.replace(dl, centroid=dl.centroid - [3.0, 0.0], semi_axes=dl.semi_axes - 3.0,
                                     boundary=outline(dl, 100.0, 260.0), visible_fraction=0.45)
    assert size_disagreement_px(hidden_fit, dr, rig, centre) >= 0.5  # the two fits disagree
    by_centres = stereo_estimate(hidden_fit, dr, rig, fruit=SPHERE, disparity="centres")
    by_edges = stereo_estimate(hidden_fit, dr, rig, fruit=SPHERE)
    depth_error = lambda est: abs(est.p[2] - centre[2])  # noqa: E731
    assert depth_error(by_centres) > 0.02
    assert depth_error(by_edges) < 0.002
    assert by_centres.stereo_rho is None and 0.0 < by_edges.stereo_rho < 1.0
    assert np.all(np.linalg.eigvalsh(by_edges.cov) > 0)
    # the right column's σ covers the left column's and the disparity's: u_right = u_left − d
    s = by_edges.stereo_sigma_px
    assert s[1] > s[0] and by_edges.stereo_rho == pytest.approx(s[0] / s[1])


def test_exact_pair_gives_the_centre_either_way(rig):
    centre = np.array([0.1, 0.05, 1.1])
    dl, dr = sphere_pair(rig, centre)
    by_edges = stereo_estimate(dl, dr, rig, fruit=SPHERE)
    by_centres = stereo_estimate(dl, dr, rig, fruit=SPHERE, disparity="centres")
    assert by_edges.stereo_rho is not None and by_centres.stereo_rho is None
    assert np.linalg.norm(by_edges.p - centre) < 1e-5 and np.linalg.norm(by_centres.p - centre) < 1e-6
    # edges that agree exactly: the disparity's σ is the floor, the right column adds the left's
    assert by_edges.stereo_sigma_px[1] == pytest.approx(np.hypot(by_edges.stereo_sigma_px[0], 0.2))
    # without outline points (or edges that disagree) the centres' disparity is used; with
    # NoiseModel.fallback_gain its σ carries the two fits' errors
    no_outline = [dataclasses.replace(d, boundary=np.zeros((0, 2))) for d in (dl, dr)]
    fallback = stereo_estimate(*no_outline, rig, fruit=SPHERE, noise=NoiseModel(fallback_gain=1.0))
    assert fallback.stereo_rho is None and np.linalg.norm(fallback.p - centre) < 1e-6
    plain = stereo_estimate(*no_outline, rig, fruit=SPHERE, noise=NoiseModel(fallback_gain=0.0))
    np.testing.assert_allclose(plain.stereo_sigma_px, by_centres.stereo_sigma_px)
    extra = np.hypot(fallback.stereo_sigma_px[0], fallback.stereo_sigma_px[1]) ** 2 - np.hypot(
        plain.stereo_sigma_px[0], plain.stereo_sigma_px[1]) ** 2
    # … in proportion to the hidden share of the less visible outline: none for these whole fruit
    assert extra == pytest.approx(0.0, abs=1e-9)
    half_hidden = [dataclasses.replace(d, visible_fraction=v) for d, v in zip(no_outline, (0.8, 0.5))]
    plain = stereo_estimate(*half_hidden, rig, fruit=SPHERE, noise=NoiseModel(fallback_gain=0.0))
    fallback = stereo_estimate(*half_hidden, rig, fruit=SPHERE, noise=NoiseModel(fallback_gain=1.0))
    extra = np.hypot(*fallback.stereo_sigma_px[:2]) ** 2 - np.hypot(*plain.stereo_sigma_px[:2]) ** 2
    mean_major = 0.5 * (dl.semi_axes[0] + dr.semi_axes[0])
    assert np.sqrt(extra) == pytest.approx(1.0 * mean_major * 0.5)
    assert np.linalg.norm(fallback.p - plain.p) == 0.0  # only σ changes
    # on by default (1.0)
    np.testing.assert_allclose(stereo_estimate(*half_hidden, rig, fruit=SPHERE).stereo_sigma_px,
                               fallback.stereo_sigma_px)
    assert fallback.stereo_sigma_px[2] == plain.stereo_sigma_px[2]  # the row is measured as before


def test_outlines_without_shared_rows_give_none(rig):
    centre = np.array([0.0, 0.0, 0.8])
    rect = rectified_rig(rig)
    dl, dr = sphere_pair(rig, centre)
    top = dataclasses.replace(dl, boundary=outline(dl, 250.0, 290.0))  # near the top or bottom: rows left out
    assert silhouette_edge_disparity(top, dr, rect) is None
    assert silhouette_edge_disparity(dataclasses.replace(dl, boundary=np.zeros((0, 2))), dr, rect) is None


def test_unknown_disparity_source_is_refused(rig):
    with pytest.raises(ValueError, match="stereo_disparity"):
        PerceptionConfig(stereo_disparity="sideways")
    dl, dr = sphere_pair(rig, np.array([0.0, 0.0, 0.8]))
    with pytest.raises(ValueError, match="disparity"):
        stereo_estimate(dl, dr, rig, disparity="sideways")
