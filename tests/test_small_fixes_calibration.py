"""load_calibration refuses a principal point off the image and a skewed camera matrix."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.rig import CalibrationError, load_calibration, save_calibration, thesis_rig


def _save(tmp_path, K1=None, K2=None):
    rig = thesis_rig()
    if K1 is not None:
        rig.left.K = K1
    if K2 is not None:
        rig.right.K = K2
    path = tmp_path / "calibration.yaml"
    save_calibration(rig, path)
    return path


def _with(K, ij, value):
    K = np.array(K, float)
    K[ij] = value
    return K


@pytest.mark.parametrize("which, ij, value, shown", [
    ("K1", (0, 2), 700.0, r"\(700, 245.38\)"),    # past the 640-px width
    ("K1", (0, 2), -1.0, r"\(-1, 245.38\)"),
    ("K2", (1, 2), 480.5, r"\(325.67, 480.5\)"),  # past the 480-px height
    ("K2", (1, 2), -0.25, r"\(325.67, -0.25\)"),
], ids=["K1_cx_right", "K1_cx_left", "K2_cy_below", "K2_cy_above"])
def test_a_principal_point_off_the_image_is_refused(tmp_path, which, ij, value, shown):
    K = thesis_rig().left.K if which == "K1" else thesis_rig().right.K
    path = _save(tmp_path, **{which: _with(K, ij, value)})
    with pytest.raises(CalibrationError, match=rf"calibration.yaml: key '{which}' is not a camera matrix: "
                                               rf"principal point \(cx, cy\) = .* = {shown} lies outside "
                                               r"the 640×480 image"):
        load_calibration(path)


def test_a_principal_point_on_the_image_border_is_accepted(tmp_path):
    K = _with(_with(thesis_rig().left.K, (0, 2), 640.0), (1, 2), 0.0)
    assert load_calibration(_save(tmp_path, K1=K)).left.cx == 640.0


@pytest.mark.parametrize("which", ["K1", "K2"])
def test_a_skewed_camera_matrix_is_refused(tmp_path, which):
    # Camera.rays / back_project ignore K[0,1] while cv2.projectPoints uses it: refuse, not mix
    K = thesis_rig().left.K if which == "K1" else thesis_rig().right.K
    path = _save(tmp_path, **{which: _with(K, (0, 1), 2.5)})
    with pytest.raises(CalibrationError, match=rf"calibration.yaml: key '{which}' is not a camera matrix: "
                                               rf"skew {which}\[0,1\] = 2.5, must be 0: the pipeline assumes "
                                               r"zero skew \(as OpenCV's calibrateCamera produces\)"):
        load_calibration(path)


def test_skew_round_off_is_accepted(tmp_path):
    K = _with(thesis_rig().left.K, (0, 1), 1e-4)  # 1e-4 px < 1e-6 · fx: digits of a written file
    assert load_calibration(_save(tmp_path, K1=K)).left.K[0, 1] == pytest.approx(1e-4)


def test_the_simulators_scaled_calibrations_still_load(tmp_path):
    from pipeline.sim import scaled_rig

    for scale in (0.05, 0.5, 1.0, 4.0):  # the whole --scale range
        rig = scaled_rig(thesis_rig(), scale)
        path = tmp_path / f"calibration-{scale}.yaml"
        save_calibration(rig, path)
        assert load_calibration(path).image_size == rig.image_size
