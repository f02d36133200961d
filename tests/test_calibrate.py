"""Chessboard calibration on the shared real image sets (see their README.md files)."""
from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from pipeline.calibrate import (DegenerateCalibrationError, calibrate, check_result, expand_pattern,
                                image_number, parse_board, save_result)
from pipeline.cli import main
from pipeline.rig import CalibrationError, load_calibration


@pytest.fixture(scope="module")
def opencv_set(shared_data):
    return shared_data / "calibration" / "opencv-stereo-9x6"


@pytest.fixture(scope="module")
def webcam_set(shared_data):
    return shared_data / "calibration" / "webcam-7x5-same-pose"


@pytest.fixture(scope="module")
def opencv_result(opencv_set):
    return calibrate(expand_pattern(opencv_set / "left*.jpg"), expand_pattern(opencv_set / "right*.jpg"),
                     (9, 6), square=1.0)


@pytest.fixture(scope="module")
def webcam_result(webcam_set):
    return calibrate(expand_pattern(webcam_set / "left*.jpg"), expand_pattern(webcam_set / "right*.jpg"),
                     (7, 5), square=1.0)


def test_stereo_rms_below_half_pixel(opencv_result):
    r = opencv_result
    assert len(r.pair_names) == 13 and r.skipped == []
    assert r.rms_stereo < 0.5
    assert r.left.rms < 0.5 and r.right.rms < 0.5
    assert r.per_pair_rms.shape == (13, 2) and r.per_pair_rms.max() < 0.5
    assert len(r.left.per_view_rms) == 13
    assert r.issues == []  # a well-posed set passes the degeneracy check
    # the right camera is ~3.3 squares to the right: T_x < 0
    assert r.rig.T[0] < -3.0 and abs(r.rig.T[1]) < 0.3


def _direct_opencv(folder, board, half_window, square=1.0):
    """Plain OpenCV, written out here independently of pipeline.calibrate."""
    cols, rows = board
    objp = np.zeros((cols * rows, 3), np.float32)
    objp[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    pts = {}
    for side in ("left", "right"):
        pts[side] = []
        for f in sorted(folder.glob(f"{side}*.jpg")):
            gray = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            ok, c = cv2.findChessboardCorners(gray, board, flags=cv2.CALIB_CB_ADAPTIVE_THRESH |
                                              cv2.CALIB_CB_NORMALIZE_IMAGE)
            assert ok, f
            pts[side].append(cv2.cornerSubPix(gray, c, (half_window, half_window), (-1, -1),
                                              (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-3)))
    size = gray.shape[::-1]
    obj = [objp] * len(pts["left"])
    _, K1, D1, _, _ = cv2.calibrateCamera(obj, pts["left"], size, None, None)
    _, K2, D2, _, _ = cv2.calibrateCamera(obj, pts["right"], size, None, None)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(obj, pts["left"], pts["right"], K1, D1, K2, D2, size,
                                                          flags=cv2.CALIB_USE_INTRINSIC_GUESS)
    return rms, K1, D1.ravel(), K2, D2.ravel(), R, T.ravel()


@pytest.mark.parametrize("fixed", [False, True])
def test_same_as_direct_opencv(opencv_set, fixed):
    half_window = 5
    ours = calibrate(expand_pattern(opencv_set / "left*.jpg"), expand_pattern(opencv_set / "right*.jpg"),
                     (9, 6), 1.0, stereo_mode="fixed" if fixed else "refine", half_window=half_window)
    rms, K1, D1, K2, D2, R, T = _direct_opencv(opencv_set, (9, 6), half_window)
    if fixed:  # intrinsics stay those of the per-camera calibration; only R, T compared loosely
        np.testing.assert_allclose(ours.rig.left.K, ours.left.camera.K)
        assert ours.rms_stereo == pytest.approx(ours.rms_stereo_fixed)
        assert ours.rms_stereo >= rms - 1e-9  # the joint fit can only be better
        np.testing.assert_allclose(ours.rig.T, T, rtol=0.01, atol=0.01 * np.linalg.norm(T))
        return
    assert ours.rms_stereo == pytest.approx(rms, rel=0.01)
    assert ours.rms_stereo < 0.5
    for mine, theirs in ((ours.rig.left.K, K1), (ours.rig.right.K, K2)):
        np.testing.assert_allclose(mine, theirs, rtol=0.01, atol=1e-9)
    for mine, theirs in ((ours.rig.left.D, D1), (ours.rig.right.D, D2)):
        np.testing.assert_allclose(mine, theirs, rtol=0.01, atol=0.01 * np.abs(theirs).max())
    np.testing.assert_allclose(ours.rig.R, R, atol=0.01)
    rot_diff = np.linalg.norm(cv2.Rodrigues(ours.rig.R @ R.T)[0])
    assert rot_diff < 0.01 * max(np.linalg.norm(cv2.Rodrigues(R)[0]), 1e-3) + 1e-6
    np.testing.assert_allclose(ours.rig.T, T, rtol=0.01, atol=0.01 * np.linalg.norm(T))


def test_webcam_set_is_flagged(webcam_result):
    r = webcam_result
    text = "\n".join(r.issues)
    # the one-pose set: both cameras' board orientations within a degree, right fx σ > 100 %
    assert "left camera: the board's orientation varies by only" in text
    assert "right camera: fx = " in text and "standard deviation above" in text
    assert r.right.relative_std["fx"] > 1.0
    assert r.left.board_spread_deg < 2 and r.right.board_spread_deg < 2
    with pytest.raises(DegenerateCalibrationError, match="do not pin the camera intrinsics down"):
        check_result(r)


def test_cli_refuses_degenerate_set(webcam_set, tmp_path, capsys):
    out = tmp_path / "calibration.yaml"
    code = main(["calibrate", "--left", str(webcam_set / "left*.jpg"), "--right", str(webcam_set / "right*.jpg"),
                 "--board", "7x5", "--square", "1", "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and not out.exists()
    assert "do not pin the camera intrinsics down" in err and "fx = " in err
    code = main(["calibrate", "--left", str(webcam_set / "left*.jpg"), "--board", "7x5", "--square", "1",
                 "-o", str(out), "--force"])
    assert code == 0 and out.exists() and "DESPITE" in capsys.readouterr().err


def test_cli_stereo_writes_loadable_file(opencv_set, tmp_path, capsys):
    out = tmp_path / "calibration.yaml"
    code = main(["calibrate", "--left", str(opencv_set / "left*.jpg"), "--right", str(opencv_set / "right*.jpg"),
                 "--board", "9x6", "--square", "1.0", "-o", str(out)])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "left01.jpg" in printed and "stereo: 13 pairs" in printed
    rig = load_calibration(out)
    assert rig.right is not None and rig.image_size == (640, 480)
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert 0 < fs.getNode("rms_stereo").real() < 0.5
    fs.release()


def test_mono_calibration_and_skips(opencv_set, tmp_path):
    """Mono from five images; a blank image and an unreadable one are skipped by name."""
    for n in (1, 2, 3, 4, 5):
        shutil.copy(opencv_set / f"left0{n}.jpg", tmp_path / f"left0{n}.jpg")
    cv2.imwrite(str(tmp_path / "left06.jpg"), np.full((480, 640), 128, np.uint8))
    (tmp_path / "left07.jpg").write_bytes(b"not a jpeg")
    r = calibrate(expand_pattern(tmp_path / "left*.jpg"), None, (9, 6), 0.025)
    assert r.right is None and r.rig.right is None
    assert len(r.left.view_names) == 5 and r.left.rms < 0.5
    skipped = dict(r.skipped)
    assert "board 9x6 not found" in skipped[str(tmp_path / "left06.jpg")]
    assert "cannot be read" in skipped[str(tmp_path / "left07.jpg")]
    save_result(r, tmp_path / "mono.yaml")
    assert load_calibration(tmp_path / "mono.yaml").right is None


def test_stereo_pairs_by_number(opencv_set, tmp_path):
    """Pairs go by the number in the name; an image without a partner is named, not used."""
    for n in ("01", "02", "03", "04"):
        shutil.copy(opencv_set / f"left{n}.jpg", tmp_path / f"left{n}.jpg")
        shutil.copy(opencv_set / f"right{n}.jpg", tmp_path / f"cam2_{n}.jpg")
    shutil.copy(opencv_set / "left05.jpg", tmp_path / "left05.jpg")
    r = calibrate(expand_pattern(tmp_path / "left*.jpg"), expand_pattern(tmp_path / "cam2_*.jpg"), (9, 6), 1.0)
    assert r.pair_names == [f"left{n}.jpg+cam2_{n}.jpg" for n in ("01", "02", "03", "04")]
    assert ("no right image with the same number" in dict(r.skipped)[str(tmp_path / "left05.jpg")])


def test_small_inputs_rejected(tmp_path, opencv_set):
    assert parse_board("9x6") == (9, 6) and image_number(opencv_set / "right13.jpg") == 13
    with pytest.raises(CalibrationError, match="--board"):
        parse_board("nine by six")
    with pytest.raises(CalibrationError, match="no image files match"):
        expand_pattern(tmp_path / "left*.jpg")
    shutil.copy(opencv_set / "left01.jpg", tmp_path / "left01.jpg")
    with pytest.raises(DegenerateCalibrationError, match="only 1 view"):
        calibrate(expand_pattern(tmp_path / "left*.jpg"), None, (9, 6))


def _chessboard_images(folder, n=1, board=(9, 6), square=20, margin=30):
    """``n`` copies of a synthetic chessboard with ``board`` inner corners, left01.png …"""
    cols, rows = board[0] + 1, board[1] + 1
    img = np.full((rows * square + 2 * margin, cols * square + 2 * margin), 255, np.uint8)
    for r in range(rows):
        for c in range(cols):
            if (r + c) % 2 == 0:
                y, x = margin + r * square, margin + c * square
                img[y:y + square, x:x + square] = 0
    for i in range(1, n + 1):
        cv2.imwrite(str(folder / f"left{i:02d}.png"), img)
    return img.shape


@pytest.mark.parametrize("window, words", [
    ("-3", ["--subpix-window must be a whole number of pixels ≥ 0", "got -3"]),
    ("10000", ["--subpix-window 10000 is too large for", "left01.png (260×200)", "at most 97"]),
])
def test_cli_rejects_bad_subpix_window(tmp_path, capsys, window, words):
    _chessboard_images(tmp_path)
    code = main(["calibrate", "--left", str(tmp_path / "left*.png"), "--subpix-window", window,
                 "-o", str(tmp_path / "c.yaml")])
    err = capsys.readouterr().err
    assert code == 2, err
    for w in words:
        assert w in err, (w, err)


def test_no_board_found_names_the_board_size(tmp_path):
    _chessboard_images(tmp_path, n=2, board=(7, 5))
    with pytest.raises(DegenerateCalibrationError,
                       match=r"no 9x6 chessboard .* found in the 2 left image\(s\) \(left01.png, left02.png\)"):
        calibrate(expand_pattern(tmp_path / "left*.png"), None, (9, 6))


def test_stereo_fits_the_reader_would_refuse_are_issues():
    from pipeline.calibrate import stereo_issues
    from pipeline.rig import StereoRig, thesis_rig

    rig = thesis_rig()
    assert stereo_issues(rig, 0.2, 0.025) == []
    assert "RMS reprojection error 9.5 px above 2 px" in " ".join(stereo_issues(rig, 9.5, 0.025))
    in_mm = StereoRig(rig.left, rig.right, rig.R, rig.T * 1000)
    assert "is --square (25) in metres?" in " ".join(stereo_issues(in_mm, 0.2, 25))
    swapped = StereoRig(rig.left, rig.right, rig.R, -rig.T)
    assert "look swapped" in " ".join(stereo_issues(swapped, 0.2, 0.025))


def test_a_corner_window_too_large_for_the_squares_is_refused(opencv_set, tmp_path, capsys):
    # 30 px on the 9x6 set's ~25 px squares: RMS 9.5 px, and the file used to be written
    out = tmp_path / "calibration.yaml"
    rc = main(["calibrate", "--left", str(opencv_set / "left*.jpg"), "--board", "9x6", "--square", "0.025",
               "--subpix-window", "30", "-o", str(out)])
    assert rc == 2 and not out.exists()
    assert "px above 2 px" in capsys.readouterr().err
