"""Rig model: calibration file round trip, projection, rectification, fundamental matrix."""
from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from pipeline.frames import transform_points
from pipeline.rig import (CalibrationError, StereoRig, eight_point_fundamental, epipolar_distance,
                          fundamental_from_calibration, ideal_to_rectified, load_calibration,
                          normalize_fundamental, project_rectified, rectify, rectify_images, rectify_points,
                          save_calibration, thesis_rig, triangulate_rectified, undistort_image)


def _scene_points(rng, n):
    """Points in front of the thesis rig, 0.3–1.5 m away, inside both images."""
    z = rng.uniform(0.3, 1.5, n)
    x = rng.uniform(-0.15, 0.15, n) * z
    y = rng.uniform(-0.15, 0.15, n) * z
    return np.column_stack([x, y, z])


def test_calibration_round_trip(tmp_path):
    rig = thesis_rig()
    path = tmp_path / "calibration.yaml"
    save_calibration(rig, path, extra={"rms_stereo": 0.25})
    back = load_calibration(path)
    np.testing.assert_allclose(back.left.K, rig.left.K)
    np.testing.assert_allclose(back.right.D, rig.right.D)
    np.testing.assert_allclose(back.R, rig.R, atol=1e-12)
    np.testing.assert_allclose(back.T, rig.T)
    assert back.image_size == (640, 480)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.getNode("rms_stereo").real() == pytest.approx(0.25)
    fs.release()


def test_mono_round_trip(tmp_path):
    rig = StereoRig(left=thesis_rig().left, right=None)
    save_calibration(rig, tmp_path / "c.yaml")
    back = load_calibration(tmp_path / "c.yaml")
    assert back.right is None and not back.is_stereo
    with pytest.raises(CalibrationError, match="monocular"):
        rectify(back)


def test_bad_calibration_names_key(tmp_path):
    path = tmp_path / "calibration.yaml"
    save_calibration(thesis_rig(), path)
    text = path.read_text().replace("R: !!opencv-matrix", "Rx: !!opencv-matrix")
    path.write_text(text)
    with pytest.raises(CalibrationError, match=r"calibration.yaml: key 'R' is missing"):
        load_calibration(path)


def test_unparsable_calibration_is_a_clean_error(tmp_path):
    # OpenCV 5 raises a SystemError (wrapping its parser's cv2.error) for broken YAML
    path = tmp_path / "calibration.yaml"
    save_calibration(thesis_rig(), path)
    path.write_text(path.read_text().replace("data: [", "data: [ [", 1))
    with pytest.raises(CalibrationError, match=r"calibration.yaml: not a readable OpenCV FileStorage file \(.*\)"):
        load_calibration(path)


def test_cut_off_calibration_is_a_clean_error(tmp_path):
    # a file cut off inside a matrix's tag parses, but the key then holds a plain string, on
    # which OpenCV's node.mat() fails an assertion
    path = tmp_path / "calibration.yaml"
    save_calibration(thesis_rig(), path)
    text = path.read_text()
    path.write_text(text[:text.index("K2: !!opencv-matrix") + len("K2: !!op")])
    with pytest.raises(CalibrationError, match=r"calibration.yaml: key 'K2' is not a matrix"):
        load_calibration(path)
    path.write_text(text.replace("R: !!opencv-matrix", "R: 3 #", 1).split("R: 3 #")[0] + "R: 3\n")
    with pytest.raises(CalibrationError, match=r"calibration.yaml: key 'R' is not a matrix"):
        load_calibration(path)


def test_project_and_back_project():
    rig = thesis_rig()
    rng = np.random.default_rng(0)
    p = _scene_points(rng, 50)
    uv_raw = rig.project(p, "left")
    uv_ideal = rig.left.undistort_pixels(uv_raw)
    np.testing.assert_allclose(uv_ideal, rig.left.project(p, distort=False), atol=1e-3)
    back = rig.left.back_project(uv_ideal, p[:, 2])
    np.testing.assert_allclose(back, p, atol=1e-6)
    rays = rig.left.rays(uv_ideal)
    np.testing.assert_allclose(rays, p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-6)
    # the right camera sees the same points through X_right = R X_left + T
    uv_right = rig.project(p, "right")
    expected = rig.right.project(transform_points(rig.right_T_left, p))
    np.testing.assert_allclose(uv_right, expected, atol=1e-9)


def test_rectification_geometry():
    rig = thesis_rig()
    rect = rectify(rig)
    assert rect.baseline == pytest.approx(rig.baseline, rel=1e-9)
    assert rect.cx_left == pytest.approx(rect.cx_right)  # CALIB_ZERO_DISPARITY
    assert rect.fx == pytest.approx(rect.P2[0, 0])
    rng = np.random.default_rng(1)
    p = _scene_points(rng, 100)
    # raw pixels → rectified pixels: same row in both images, disparity = fx·b/Z
    rl = rectify_points(rect, rig.project(p, "left"), "left")
    rr = rectify_points(rect, rig.project(p, "right"), "right")
    np.testing.assert_allclose(rl[:, 1], rr[:, 1], atol=1e-3)
    depth_rect = (p @ rect.R1.T)[:, 2]
    np.testing.assert_allclose(rl[:, 0] - rr[:, 0], rect.fx * rect.baseline / depth_rect, atol=1e-3)
    # projection helper agrees with the pixel route, and triangulation inverts it
    s = project_rectified(rect, p)
    np.testing.assert_allclose(s[:, [0, 2]], rl, atol=1e-3)
    np.testing.assert_allclose(s[:, 1], rr[:, 0], atol=1e-3)
    np.testing.assert_allclose(triangulate_rectified(rect, s), p, atol=1e-9)
    # ideal pixels route to the same place
    np.testing.assert_allclose(ideal_to_rectified(rect, rig.project(p, "left", distort=False)), rl, atol=1e-3)
    # Q reprojects (u, v, d) into the rectified-left frame; left_T_rect takes it to the left frame
    d = s[:, 0] - s[:, 1]
    X = np.column_stack([s[:, 0], s[:, 2], d, np.ones(len(d))]) @ rect.Q.T
    X_rect = X[:, :3] / X[:, 3:]
    np.testing.assert_allclose(transform_points(rect.left_T_rect, X_rect), p, atol=1e-9)


def test_rectify_images_row_aligned():
    """A bright dot drawn at a point's raw pixels lands on the same rectified row in both images."""
    rig = thesis_rig()
    rect = rectify(rig)
    p = np.array([[0.05, -0.04, 0.8]])
    images = []
    for cam in ("left", "right"):
        img = np.zeros((480, 640), np.uint8)
        u, v = rig.project(p, cam)[0]
        cv2.circle(img, (int(round(u)), int(round(v))), 3, 255, -1)
        images.append(img)
    left, right = rectify_images(rect, *images)
    assert left.shape == (480, 640) and right.shape == (480, 640)
    centroids = [np.argwhere(im > 128).mean(axis=0) for im in (left, right)]  # (row, col)
    s = project_rectified(rect, p)[0]
    # the dots were drawn at rounded pixels, so allow ~0.7 px each
    assert abs(centroids[0][0] - s[2]) < 1.0 and abs(centroids[1][0] - s[2]) < 1.0
    assert abs(centroids[0][1] - s[0]) < 1.0 and abs(centroids[1][1] - s[1]) < 1.0
    assert rect.maps("left") is rect.maps("left")  # cached


def test_undistort_image_moves_pixels_to_ideal():
    rig = thesis_rig()
    p = np.array([[0.3, 0.22, 1.0]])  # near the image corner, where distortion is large
    uv_raw = rig.left.project(p)[0]
    uv_ideal = rig.left.project(p, distort=False)[0]
    assert np.linalg.norm(uv_raw - uv_ideal) > 5
    img = np.zeros((480, 640), np.uint8)
    cv2.circle(img, (int(round(uv_raw[0])), int(round(uv_raw[1]))), 3, 255, -1)
    out = undistort_image(rig.left, img)
    row, col = np.argwhere(out > 128).mean(axis=0)
    assert np.hypot(col - uv_ideal[0], row - uv_ideal[1]) < 1.0


def test_fundamental_from_calibration_satisfies_epipolar_constraint():
    rig = thesis_rig()
    F = fundamental_from_calibration(rig)
    assert np.linalg.matrix_rank(F, tol=1e-10) == 2
    p = _scene_points(np.random.default_rng(2), 200)
    x1 = rig.project(p, "left", distort=False)
    x2 = rig.project(p, "right", distort=False)
    assert epipolar_distance(F, x1, x2).max() < 1e-6
    # raw pixels do not obey it: this is why F is defined between ideal pixels
    raw = epipolar_distance(F, rig.project(p, "left"), rig.project(p, "right"))
    assert raw.max() > 0.5


def _noisy_matches(seed, n=200, sigma=0.5):
    rig = thesis_rig()
    rng = np.random.default_rng(seed)
    p = _scene_points(rng, n)
    x1 = rig.project(p, "left", distort=False) + rng.normal(0, sigma, (n, 2))
    x2 = rig.project(p, "right", distort=False) + rng.normal(0, sigma, (n, 2))
    return rig, x1, x2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_eight_point_matches_opencv_and_calibration(seed):
    rig, x1, x2 = _noisy_matches(seed)
    F = eight_point_fundamental(x1, x2)
    assert np.linalg.norm(F) == pytest.approx(1.0)
    assert abs(np.linalg.det(F)) < 1e-12  # rank 2 enforced
    F_cv, _ = cv2.findFundamentalMat(x1, x2, cv2.FM_8POINT)
    # The same estimator up to the normalising scale: OpenCV scales to *mean* distance √2,
    # Hartley (and we) to RMS distance √2, which moves F by ~2e-4 here (measured).
    np.testing.assert_allclose(F, normalize_fundamental(F_cv), atol=1e-3)
    r_ours = epipolar_distance(F, x1, x2)
    r_cv = epipolar_distance(F_cv, x1, x2)
    assert np.sqrt(np.mean(r_ours ** 2)) == pytest.approx(np.sqrt(np.mean(r_cv ** 2)), rel=1e-2)
    assert np.sqrt(np.mean(r_ours ** 2)) < 1.0  # ≈ σ·√2 = 0.71 px for σ = 0.5 px in both images
    # and close to the calibration's F: epipolar lines of noise-free points agree
    F_cal = fundamental_from_calibration(rig)
    p = _scene_points(np.random.default_rng(100 + seed), 100)
    c1, c2 = rig.project(p, "left", distort=False), rig.project(p, "right", distort=False)
    assert np.sqrt(np.mean(epipolar_distance(F, c1, c2) ** 2)) < 0.3  # measured 0.08–0.13 px
    assert np.sqrt(np.mean(epipolar_distance(F_cal, c1, c2) ** 2)) < 1e-6


def test_eight_point_needs_normalisation():
    """Without Hartley's normalisation the plain 8-point solution is much worse on pixel data."""
    rig, x1, x2 = _noisy_matches(5, sigma=1.0)
    h1 = np.column_stack([x1, np.ones(len(x1))])
    h2 = np.column_stack([x2, np.ones(len(x2))])
    A = (h2[:, :, None] * h1[:, None, :]).reshape(-1, 9)
    U, S, Vt = np.linalg.svd(np.linalg.svd(A)[2][-1].reshape(3, 3))
    F_plain = U @ np.diag([S[0], S[1], 0]) @ Vt
    F = eight_point_fundamental(x1, x2)
    rms = lambda G: np.sqrt(np.mean(epipolar_distance(G, x1, x2) ** 2))  # noqa: E731
    assert rms(F) < rms(F_plain)


def test_eight_point_rejects_too_few():
    with pytest.raises(ValueError, match="at least 8"):
        eight_point_fundamental(np.zeros((7, 2)), np.zeros((7, 2)))


# ----------------------------------------------------------------------------------------
# load_calibration rejects values that parse but cannot be a rig
# ----------------------------------------------------------------------------------------

def _save_modified(tmp_path, *, K1=None, K2=None, R=None, T=None):
    """The thesis rig's calibration.yaml in ``tmp_path`` with some entries replaced."""
    rig = thesis_rig()
    rig.left.K, rig.right.K = (rig.left.K if K1 is None else K1), (rig.right.K if K2 is None else K2)
    rig.R, rig.T = (rig.R if R is None else R), (rig.T if T is None else T)
    path = tmp_path / "calibration.yaml"
    save_calibration(rig, path)
    return path


def _with_entry(K, ij, value):
    K = np.array(K, float)
    K[ij] = value
    return K


@pytest.mark.parametrize("which, ij, value, message", [
    ("K1", (0, 0), -869.86, r"key 'K1' is not a camera matrix: fx = K1\[0,0\] = -869.86, must be > 0"),
    ("K1", (0, 0), 0.0, r"key 'K1' is not a camera matrix: fx = K1\[0,0\] = 0, must be > 0"),
    ("K1", (2, 2), 0.0, r"key 'K1' is not a camera matrix: K1\[2,2\] = 0, must be 1"),
    ("K1", (1, 0), 3.0, r"key 'K1' is not a camera matrix: K1\[1,0\] = 3, must be 0"),
    ("K2", (1, 1), -878.88, r"key 'K2' is not a camera matrix: fy = K2\[1,1\] = -878.88, must be > 0"),
    ("K2", (2, 1), 0.01, r"key 'K2' is not a camera matrix: K2\[2,1\] = 0.01, must be 0"),
], ids=["K1_negative_fx", "K1_zero_fx", "K1_k22_zero", "K1_k10", "K2_negative_fy", "K2_k21"])
def test_camera_matrix_must_be_a_pinhole_matrix(tmp_path, which, ij, value, message):
    K = thesis_rig().left.K if which == "K1" else thesis_rig().right.K
    path = _save_modified(tmp_path, **{which: _with_entry(K, ij, value)})
    with pytest.raises(CalibrationError, match=r"calibration.yaml: " + message):
        load_calibration(path)


def test_camera_matrix_tolerates_round_off(tmp_path):
    K = _with_entry(_with_entry(thesis_rig().left.K, (2, 2), 1 + 1e-9), (1, 0), 1e-9)
    assert load_calibration(_save_modified(tmp_path, K1=K)).left.K[2, 2] == pytest.approx(1)


def test_a_zero_baseline_is_rejected(tmp_path):
    # cv2.stereoRectify fails an assertion (nt > 0) on it
    path = _save_modified(tmp_path, T=np.zeros(3))
    with pytest.raises(CalibrationError, match=r"calibration.yaml: key 'T' = \[0.0, 0.0, 0.0\] gives a baseline "
                                               r"‖T‖ = 0 m, shorter than 1 mm"):
        load_calibration(path)


def test_a_baseline_in_millimetres_is_rejected(tmp_path):
    # 152 m: cv2.StereoSGBM would be asked for ~500 000 disparities and crash
    path = _save_modified(tmp_path, T=thesis_rig().T * 1000)
    with pytest.raises(CalibrationError, match=r"calibration.yaml: key 'T' = .* gives a baseline ‖T‖ = 151.8 m, "
                                               r"longer than 5 m: T is probably not in metres"):
        load_calibration(path)


def test_swapped_cameras_are_rejected(tmp_path):
    # the right camera to the left of the left one: every disparity would be negative
    path = _save_modified(tmp_path, T=-thesis_rig().T)
    with pytest.raises(CalibrationError, match=r"calibration.yaml: key 'T' = .* puts the right camera's centre at "
                                               r"x = -0.15.* not to its right .*swapped"):
        load_calibration(path)


@pytest.mark.parametrize("R", [2 * thesis_rig().R, thesis_rig().R @ np.diag([-1.0, 1.0, 1.0])],
                         ids=["scaled", "reflection"])
def test_R_must_be_a_rotation(tmp_path, R):
    with pytest.raises(CalibrationError, match=r"calibration.yaml: key 'R' is not a rotation matrix \(.*det = "):
        load_calibration(_save_modified(tmp_path, R=R))


@pytest.mark.parametrize("key, written, shown", [
    ("image_width", "wide", "'wide'"), ("image_width", "640.5", "640.5"), ("image_width", "-640", "-640"),
    ("image_height", "0", "0"), ("image_height", "[480]", "a sequence"),
])
def test_image_size_must_be_a_positive_integer(tmp_path, key, written, shown):
    # OpenCV reads a string node's real() as DBL_MAX, so 'wide' used to pass as a width
    path = tmp_path / "calibration.yaml"
    save_calibration(thesis_rig(), path)
    old = f"{key}: {640 if key == 'image_width' else 480}\n"
    path.write_text(path.read_text().replace(old, f"{key}: {written}\n", 1))
    with pytest.raises(CalibrationError, match=rf"calibration.yaml: key '{key}' must be a positive integer, "
                                               rf"got {re.escape(shown)}$"):
        load_calibration(path)


@pytest.mark.parametrize("text, found", [("this: is: not [ yaml\n", "top-level keys found: 'this'"),
                                         ("%YAML:1.0\n---\n", "no top-level keys")],
                         ids=["not_yaml", "no_keys"])
def test_a_file_that_is_not_a_calibration_says_so(tmp_path, text, found):
    # OpenCV's lenient parser opens both; neither is a calibration that only lacks image_width
    path = tmp_path / "calibration.yaml"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=r"calibration.yaml: not a valid OpenCV FileStorage/YAML calibration "
                                               rf"file: none of the keys image_width, image_height, K1 \({found}\)"):
        load_calibration(path)


# a principal point off the image and a skewed K (the pipeline's rays use fx, fy, cx, cy only)

@pytest.mark.parametrize("which, ij, value, shown", [
    ("K1", (0, 2), 700.0, r"\(700, 245.38\)"),    # past the 640-px width
    ("K1", (0, 2), -1.0, r"\(-1, 245.38\)"),
    ("K2", (1, 2), 480.5, r"\(325.67, 480.5\)"),  # past the 480-px height
    ("K2", (1, 2), -0.25, r"\(325.67, -0.25\)"),
], ids=["K1_cx_right", "K1_cx_left", "K2_cy_below", "K2_cy_above"])
def test_a_principal_point_off_the_image_is_refused(tmp_path, which, ij, value, shown):
    K = thesis_rig().left.K if which == "K1" else thesis_rig().right.K
    path = _save_modified(tmp_path, **{which: _with_entry(K, ij, value)})
    with pytest.raises(CalibrationError, match=rf"calibration.yaml: key '{which}' is not a camera matrix: "
                                               rf"principal point \(cx, cy\) = .* = {shown} lies outside "
                                               r"the 640×480 image"):
        load_calibration(path)


def test_a_principal_point_on_the_image_border_is_accepted(tmp_path):
    K = _with_entry(_with_entry(thesis_rig().left.K, (0, 2), 640.0), (1, 2), 0.0)
    assert load_calibration(_save_modified(tmp_path, K1=K)).left.cx == 640.0


@pytest.mark.parametrize("which", ["K1", "K2"])
def test_a_skewed_camera_matrix_is_refused(tmp_path, which):
    # Camera.rays / back_project ignore K[0,1] while cv2.projectPoints uses it: refuse, not mix
    K = thesis_rig().left.K if which == "K1" else thesis_rig().right.K
    path = _save_modified(tmp_path, **{which: _with_entry(K, (0, 1), 2.5)})
    with pytest.raises(CalibrationError, match=rf"calibration.yaml: key '{which}' is not a camera matrix: "
                                               rf"skew {which}\[0,1\] = 2.5, must be 0: the pipeline assumes "
                                               r"zero skew \(as OpenCV's calibrateCamera produces\)"):
        load_calibration(path)


def test_skew_round_off_is_accepted(tmp_path):
    K = _with_entry(thesis_rig().left.K, (0, 1), 1e-4)  # 1e-4 px < 1e-6 · fx: digits of a written file
    assert load_calibration(_save_modified(tmp_path, K1=K)).left.K[0, 1] == pytest.approx(1e-4)


def test_the_simulators_scaled_calibrations_still_load(tmp_path):
    from pipeline.sim import scaled_rig

    for scale in (0.05, 0.5, 1.0, 4.0):  # the whole --scale range
        rig = scaled_rig(thesis_rig(), scale)
        path = tmp_path / f"calibration-{scale}.yaml"
        save_calibration(rig, path)
        assert load_calibration(path).image_size == rig.image_size
