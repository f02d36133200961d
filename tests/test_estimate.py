"""Statistical and stereo estimators on analytic silhouettes (exact ellipsoid outlines)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.ellipse import conic_to_ellipse
from pipeline.estimate import (FruitModel, NoiseModel, block_statistical, detection_cone,
                               ellipse_to_conic, match_costs, match_detections, match_greedy, match_hungarian,
                               order_corners, ramanujan_perimeter, rectified_covariance, rectified_point,
                               rectified_rig, size_disagreement_px, statistical_estimate, stereo_estimate,
                               triangulate_pixels)
from pipeline.rig import ideal_to_rectified, thesis_rig
from pipeline.silhouette import ellipsoid_detection

SPHERE = FruitModel(semi_axes=(0.0445, 0.0445, 0.0445))
FRUIT = FruitModel()


@pytest.fixture(scope="module")
def rig():
    return thesis_rig()


def right_frame(rig, p_left):
    return rig.R @ p_left + rig.T


def test_conic_round_trip():
    c, axes, ang = np.array([320.5, 200.25]), np.array([40.0, 25.0]), 0.7
    c2, axes2, ang2 = conic_to_ellipse(ellipse_to_conic(c, axes, ang) * -3.0)
    assert np.allclose(c, c2) and np.allclose(axes, axes2) and math.isclose(ang, ang2, abs_tol=1e-9)


def test_thesis_mode_is_the_formula(rig):
    cam = rig.left
    det = ellipsoid_detection(cam, np.array([0.12, -0.05, 0.9]), [0.0445, 0.0445, 0.0375])
    est = statistical_estimate(det, cam, FRUIT, mode="thesis")
    Z = (cam.fx + cam.fy) / 2 * FRUIT.mean_perimeter / det.perimeter
    x = np.linalg.solve(cam.K, [det.centroid[0], det.centroid[1], 1.0])
    assert np.allclose(est.p, Z * x / np.linalg.norm(x), rtol=0, atol=1e-15)
    assert est.range_m == pytest.approx(Z)


@pytest.mark.parametrize("centre", [(0.0, 0.0, 0.8), (0.3, 0.2, 0.7), (-0.25, 0.15, 0.4), (0.4, -0.3, 1.5)])
def test_cone_mode_recovers_sphere_centre_off_axis(rig, centre):
    c = np.array(centre)
    det = ellipsoid_detection(rig.left, c, [0.0445] * 3)
    est = statistical_estimate(det, rig.left, SPHERE, mode="cone")
    assert np.linalg.norm(est.p - c) < 1e-9
    spheroid = statistical_estimate(det, rig.left, SPHERE)  # the default, both axes
    assert np.linalg.norm(spheroid.p - c) / np.linalg.norm(c) < 0.005
    # the thesis's formula is biased off-axis and puts the point on the centre's ray only on-axis
    thesis = statistical_estimate(det, rig.left, SPHERE, mode="thesis")
    if c[0] != 0:
        assert np.linalg.norm(thesis.p - c) > 1e-3


def test_cone_mode_spheroid_any_orientation(rig):
    rng = np.random.default_rng(1)
    errors, minor_errors = [], []
    for k in range(100):
        c = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.3, 1.5)])
        R = Rotation.random(random_state=k).as_matrix()
        det = ellipsoid_detection(rig.left, c, FRUIT.semi_axes, R)
        est = statistical_estimate(det, rig.left, FRUIT, mode="cone")
        errors.append(np.linalg.norm(est.p - c) / np.linalg.norm(c))
        # the minor half-angle with a mean radius is orientation-biased
        alpha_minor = detection_cone(det, rig.left).half_angles[1]
        minor_errors.append(abs(0.041 / math.sin(alpha_minor) - np.linalg.norm(c)) / np.linalg.norm(c))
    assert max(errors) < 0.005
    assert np.mean(errors) < np.mean(minor_errors) / 5


def test_spheroid_mode_averages_both_size_errors(rig):
    """Fruit of random size (σ 1.5 mm on a and c), polar axis within 25° of the image's y axis:
    using both axes beats the major axis alone, and both beat the thesis's formula."""
    rng = np.random.default_rng(3)
    err = {"spheroid": [], "cone": [], "thesis": []}
    for k in range(120):
        c = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.15, 0.15), rng.uniform(0.4, 1.4)])
        a, cc = rng.normal(0.0445, 0.0015), rng.normal(0.0375, 0.0015)
        tilt = Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix()
        R = tilt @ np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # polar axis (local z) along -y
        det = ellipsoid_detection(rig.left, c, [a, a, cc], R)
        for mode in err:
            err[mode].append(abs(statistical_estimate(det, rig.left, FRUIT, mode=mode).p[2] - c[2]) / c[2])
    m = {k: np.mean(v) for k, v in err.items()}
    assert m["spheroid"] < m["cone"] < m["thesis"]
    assert m["spheroid"] < 0.026


def test_statistical_covariance_along_ray(rig):
    c = np.array([0.2, 0.1, 0.8])
    det = ellipsoid_detection(rig.left, c, [0.0445] * 3)
    est = statistical_estimate(det, rig.left, SPHERE, mode="cone")
    u = c / np.linalg.norm(c)
    w, V = np.linalg.eigh(est.cov)
    assert abs(abs(V[:, 2] @ u) - 1) < 1e-9  # the largest axis is along the ray
    rel = math.sqrt(w[2]) / np.linalg.norm(c)
    assert rel == pytest.approx(est.range_sigma_m / est.range_m)
    assert 0.0337 <= rel < 0.05  # size spread 1.5/44.5 dominates


@pytest.mark.parametrize("triangulation", ["midpoint", "opencv", "rectified"])
def test_stereo_cone_axes_give_centre(rig, triangulation):
    for c in [np.array([0.0, 0.0, 0.6]), np.array([0.25, -0.15, 0.9]), np.array([-0.3, 0.2, 1.4])]:
        dl = ellipsoid_detection(rig.left, c, [0.0445] * 3)
        dr = ellipsoid_detection(rig.right, right_frame(rig, c), [0.0445] * 3, rotation=rig.R, name="right")
        est = stereo_estimate(dl, dr, rig, triangulation=triangulation)
        assert np.linalg.norm(est.p - c) < 1e-6
        centroid = stereo_estimate(dl, dr, rig, triangulation=triangulation, centre="centroid")
        assert np.linalg.norm(centroid.p - c) < 0.02  # close, but biased off-axis


def test_stereo_size_disagreement_widens_disparity_sigma(rig):
    """One sphere gives silhouettes of consistent size in both cameras (near and off axis); a right
    fit too small by 3 px means one fit is wrong, and the disparity σ grows by about as much."""
    for c in [np.array([0.0, 0.0, 0.4]), np.array([0.3, -0.2, 0.8])]:
        dl = ellipsoid_detection(rig.left, c, [0.0445] * 3)
        dr = ellipsoid_detection(rig.right, right_frame(rig, c), [0.0445] * 3, rotation=rig.R, name="right")
        assert size_disagreement_px(dl, dr, rig, c) < 0.05
        exact = stereo_estimate(dl, dr, rig)
        dr_small = dataclasses.replace(dr, semi_axes=dr.semi_axes - 3.0)
        assert 2.5 < size_disagreement_px(dl, dr_small, rig, c) < 3.5
        disparity_sigma = lambda e: math.hypot(e.stereo_sigma_px[0], e.stereo_sigma_px[1])  # noqa: E731
        assert disparity_sigma(exact) < 0.2
        wrong = stereo_estimate(dl, dr_small, rig, noise=NoiseModel(pair_gain=1.0))
        assert 2.5 < disparity_sigma(wrong) < 3.5
        assert disparity_sigma(exact) < disparity_sigma(stereo_estimate(dl, dr_small, rig)) < disparity_sigma(wrong)
        no_pair_term = stereo_estimate(dl, dr_small, rig, noise=NoiseModel(pair_gain=0.0))
        assert disparity_sigma(no_pair_term) < 0.2


def test_stereo_px_reproduces_point(rig):
    c = np.array([0.1, 0.05, 0.7])
    dl = ellipsoid_detection(rig.left, c, [0.0445] * 3)
    dr = ellipsoid_detection(rig.right, right_frame(rig, c), [0.0445] * 3, rotation=rig.R, name="right")
    est = stereo_estimate(dl, dr, rig)
    rect = rectified_rig(rig)
    assert np.allclose(rect.R1.T @ rectified_point(est.stereo_px, rect), c, atol=1e-6)


def test_rectified_covariance_monte_carlo(rig):
    rect = rectified_rig(rig)
    rng = np.random.default_rng(7)
    for c in [np.array([0.0, 0.0, 0.5]), np.array([0.2, -0.1, 1.2])]:
        p_rect = rect.R1 @ c
        uL = rect.P1[0, 0] * p_rect[0] / p_rect[2] + rect.P1[0, 2]
        uR = rect.P2[0, 0] * (p_rect[0] - rect.baseline) / p_rect[2] + rect.P2[0, 2]
        v = rect.P1[1, 1] * p_rect[1] / p_rect[2] + rect.P1[1, 2]
        s = np.array([uL, uR, v])
        sigma = np.array([0.4, 0.5, 0.3])
        cov = rectified_covariance(s, sigma, rect)
        samples = np.array([rectified_point(s + rng.normal(0, sigma), rect) for _ in range(4000)])
        mc = np.cov(samples.T)
        assert np.allclose(np.sqrt(np.diag(mc)), np.sqrt(np.diag(cov)), rtol=0.08)


def test_hungarian_beats_greedy_where_greedy_fails():
    cost = np.array([[1.0, 2.0], [1.5, np.inf]])
    assert match_greedy(cost) == [(0, 0)]  # greedy takes (0,0) and strands left 1
    assert sorted(match_hungarian(cost)) == [(0, 1), (1, 0)]
    assert match_hungarian(np.full((2, 3), np.inf)) == []


def test_matching_two_fruits_on_nearly_the_same_row(rig):
    """Greedy (thesis) lets left 0 take the right detection of fruit 1 (nearer row, after a
    4 px row error) and strands fruit 1, whose only feasible partner that was; Hungarian
    matches both correctly."""
    fruits = [np.array([0.20, 0.0, 0.8]), np.array([-0.05, 0.0006, 0.7])]
    left = [ellipsoid_detection(rig.left, c, [0.0445] * 3) for c in fruits]
    right = [ellipsoid_detection(rig.right, right_frame(rig, c), [0.0445] * 3, rotation=rig.R, name="right")
             for c in fruits]
    left[0].centroid = left[0].centroid + [0, 4.0]
    # the thesis's cost (row distance in pixels) for both algorithms
    assert match_detections(left, right, rig, "hungarian", noise=None) == [(0, 0), (1, 1)]
    assert match_detections(left, right, rig, "greedy", noise=None) == [(0, 1)]


def test_size_prior_keeps_same_row_fruit_apart(rig):
    """Two fruit side by side at one depth: row errors of ~1.6 px make the crossed pairing the
    cheapest by rows alone; the disparity predicted from the known fruit size rejects it."""
    fruits = [np.array([0.0, 0.0, 0.8]), np.array([0.1, 0.0, 0.8])]
    left = [ellipsoid_detection(rig.left, c, [0.0445] * 3) for c in fruits]
    right = [ellipsoid_detection(rig.right, right_frame(rig, c), [0.0445] * 3, rotation=rig.R, name="right")
             for c in fruits]
    for d in left + right:
        d.visible_fraction = 0.8
    # the two fruit's rows differ by ~1.6 px after rectification: swap the left rows
    rect = rectified_rig(rig)
    rows = ideal_to_rectified(rect, np.array([d.centroid for d in left]), "left")[:, 1]
    dv = rows[1] - rows[0]
    left[0].centroid = left[0].centroid + [0, dv]
    left[1].centroid = left[1].centroid - [0, dv]
    assert match_detections(left, right, rig, "hungarian", noise=None) == [(0, 1), (1, 0)]  # crossed by rows
    assert match_detections(left, right, rig, "hungarian") == [(0, 0), (1, 1)]


def test_matching_gates_reject_negative_disparity_and_size(rig):
    rect = rectified_rig(rig)
    L = np.array([[300.0, 200.0]])
    R = np.array([[310.0, 200.0], [250.0, 200.0], [260.0, 200.0]])
    cost = match_costs(L, R, np.array([30.0]), np.array([30.0, 60.0, 31.0]), rect)
    assert not np.isfinite(cost[0, 0])  # negative disparity
    assert not np.isfinite(cost[0, 1])  # size mismatch
    assert np.isfinite(cost[0, 2])


def test_block_statistical_and_corners(rig):
    cam = rig.left
    corners3 = np.array([[-0.044, -0.037, 0.6], [0.044, -0.037, 0.6], [0.044, 0.037, 0.6], [-0.044, 0.037, 0.6]])
    corners3 = corners3 + [0.05, 0.02, 0]
    uv = cam.project(corners3, distort=False)
    p = block_statistical(uv[[2, 0, 3, 1]], cam, 0.324)
    assert np.linalg.norm(p - corners3.mean(axis=0)) / 0.6 < 0.01
    assert np.allclose(order_corners(uv[[2, 0, 3, 1]]), uv)
    uvr = rig.right.project(corners3 @ rig.R.T + rig.T, distort=False)
    assert np.allclose(triangulate_pixels(uv, uvr, rig), corners3, atol=1e-9)
    assert np.allclose(triangulate_pixels(uv, uvr, rig, method="opencv"), corners3, atol=1e-6)


def test_ramanujan_circle():
    assert ramanujan_perimeter(1.0, 1.0) == pytest.approx(2 * math.pi)


def test_noise_model_grows_with_occlusion(rig):
    det = ellipsoid_detection(rig.left, np.array([0, 0, 0.8]), [0.0445] * 3)
    nm = NoiseModel()
    s_full = nm.centroid_sigma(det)
    det.visible_fraction = 0.5
    assert nm.centroid_sigma(det) > 3 * s_full


def test_noise_model_calibrated_shape(rig):
    """The calibrated model: sub-pixel for a visible, well-fitted outline; growing with the hidden
    share and with the fit residual; the size σ follows the same pattern."""
    nm = NoiseModel()
    det = ellipsoid_detection(rig.left, np.array([0, 0, 0.8]), [0.0445] * 3, residual=0.35)
    assert 0.05 < nm.centroid_sigma(det) < 0.3 and 0.05 < nm.axis_sigma(det) < 0.3
    sig = []
    for vis in (1.0, 0.9, 0.7, 0.5):
        det.visible_fraction = vis
        sig.append(nm.centroid_sigma(det))
    assert np.all(np.diff(sig) > 0) and sig[1] < 1.0 < sig[3]
    det.fit_residual = 1.0
    assert nm.centroid_sigma(det) > 1.5 * sig[3]
    det.fit_residual = float("nan")  # a broken fit gets a finite, large σ, never NaN
    assert math.isfinite(nm.centroid_sigma(det)) and math.isfinite(nm.axis_sigma(det))


def test_block_corners_from_drawn_block(rig):
    """A drawn 88 × 74 mm block (outline through the lens distortion) at 0.7 m: corners to
    sub-pixel, stereo centre within 2 mm, the monocular ones within 2 % (cv2.fillPoly also fills
    the pixels the edge only touches, so the drawn block is ~½ px larger than the true one)."""
    import cv2

    from pipeline.block import block_estimates
    w, h = 0.044, 0.037
    t = np.linspace(0, 1, 60)[:, None]
    local = np.array([[-w, -h, 0], [w, -h, 0], [w, h, 0], [-w, h, 0]])
    outline = np.vstack([local[k] + t * (local[(k + 1) % 4] - local[k]) for k in range(4)])
    centre = np.array([0.03, -0.02, 0.7])
    images = []
    for cam, pts in ((rig.left, outline + centre), (rig.right, (outline + centre) @ rig.R.T + rig.T)):
        img = np.full((480, 640, 3), 200, np.uint8)
        poly = np.round(cam.project(pts) * 16).astype(np.int32)
        cv2.fillPoly(img, [poly], (20, 90, 230), cv2.LINE_8, 4)
        images.append(img)
    est = block_estimates(images[0], images[1], rig)
    assert np.linalg.norm(est["stereo"] - centre) < 0.002
    assert np.linalg.norm(est["pnp"] - centre) / 0.7 < 0.02
    assert np.linalg.norm(est["thesis"] - centre) / 0.7 < 0.02
    assert np.allclose(est["corners_stereo"], local + centre, atol=0.004)
    assert block_estimates(np.zeros((480, 640, 3), np.uint8), None, rig) == {}
