"""Hand–eye calibration (``pipeline.hand_eye``, ``citrusmap calibrate-hand-eye``) on simulated captures."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.frames import invert_transform, make_transform
from pipeline.hand_eye import (HandEyeError, calibrate_hand_eye, load_hand_eye, motion_issues, save_hand_eye,
                               solve_hand_eye)
from pipeline.poses_io import read_poses_csv, write_poses_csv
from pipeline.rig import load_calibration, thesis_rig
from pipeline.sim.board import simulate_hand_eye_capture


def _errors(truth, found):
    """Translation (m) and rotation (rad) of truth⁻¹ · found, and the six per-axis errors."""
    E = invert_transform(truth) @ found
    axes = np.concatenate([cv2.Rodrigues(E[:3, :3])[0].ravel(), E[:3, 3]])
    return float(np.linalg.norm(E[:3, 3])), float(np.linalg.norm(axes[:3])), axes


@pytest.fixture(scope="module")
def exact(tmp_path_factory):
    """10 stations, flange poses reported exactly."""
    return simulate_hand_eye_capture(tmp_path_factory.mktemp("he_exact"), thesis_rig(), n_stations=10, seed=3,
                                     flange_sigma=(0.0, 0.0))


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    """12 stations, flange poses off by a robot's repeatability (0.5 mm, 0.05° per axis)."""
    return simulate_hand_eye_capture(tmp_path_factory.mktemp("he_noisy"), thesis_rig(), n_stations=12, seed=5)


def test_exact_flange_poses_give_the_mounting_to_a_tenth_of_a_millimetre(exact):
    camera = load_calibration(exact.calibration).left
    # told that the robot repeats its poses to 20 µm / 0.002°
    res = calibrate_hand_eye(exact.images, read_poses_csv(exact.poses_csv), camera, (9, 6), 0.03,
                             flange_sigma=(2e-5, np.radians(0.002)))
    dt, dr, _ = _errors(exact.tool_T_left, res.tool_T_left)
    assert dt < 1e-4 and np.degrees(dr) < 0.02
    assert res.rms_px < 0.15 and len(res.stations) == 10 and not res.issues and not res.skipped
    assert set(res.closed_form_rms_px) == {"tsai", "park", "horaud", "andreff", "daniilidis"}
    # the refinement reprojects at least as well as the best closed form
    assert res.rms_px <= min(res.closed_form_rms_px.values()) + 1e-9
    _, _, board = _errors(exact.world_T_board, res.world_T_board)
    assert np.abs(board[3:]).max() < 3e-4


def test_noisy_flange_poses_give_an_honest_sigma(noisy):
    camera = load_calibration(noisy.calibration).left
    res = calibrate_hand_eye(noisy.images, read_poses_csv(noisy.poses_csv), camera, (9, 6), 0.03)
    dt, dr, axes = _errors(noisy.tool_T_left, res.tool_T_left)
    sigma = np.concatenate([res.sigma_r, res.sigma_t])
    assert dt < 0.01 and np.degrees(dr) < 2.0  # mm-level: the flange's noise, not a wrong solution
    assert np.all(np.abs(axes) <= 3 * sigma), (axes / sigma).round(2)
    # the spread is the flange's error (one per station), far above what the pixels alone would give
    assert res.sigma_t.max() > 2e-4 and not res.outliers
    # the corners' own scatter, estimated: the renderer's anti-aliased edges give about 0.05 px
    assert 0.02 < res.corner_sigma_px < 0.15


def test_one_bad_flange_reading_is_named_and_does_not_drag_the_mounting(noisy):
    camera = load_calibration(noisy.calibration).left
    poses = read_poses_csv(noisy.poses_csv)
    poses[4].world_T_left[:3, 3] += [0.02, 0.0, 0.0]  # one reading 2 cm off
    res = calibrate_hand_eye(noisy.images, poses, camera, (9, 6), 0.03)
    closed = calibrate_hand_eye(noisy.images, poses, camera, (9, 6), 0.03, method="daniilidis", refine=False)
    dt, _, _ = _errors(noisy.tool_T_left, res.tool_T_left)
    dt_closed, _, _ = _errors(noisy.tool_T_left, closed.tool_T_left)
    assert dt < 0.0015 < dt_closed
    assert res.refined and not closed.refined and closed.method == "daniilidis (not refined)"
    assert len(res.outliers) == 1 and res.outliers[0].startswith(res.stations[4])
    assert res.flange_correction[4, 0] > 0.015


def test_degenerate_stations_are_named():
    turn = [make_transform(cv2.Rodrigues(np.array([0.0, 0.0, a]))[0], [0.1 * a, 0.0, 0.0]) for a in (0.0, 0.3, 0.6, 0.9)]
    assert "about one axis only" in " ".join(motion_issues(turn))
    still = [make_transform(np.eye(3), [0.1 * k, 0.0, 0.0]) for k in range(4)]
    assert "turned at most 0.0°" in " ".join(motion_issues(still))
    assert "only 2 station(s)" in " ".join(motion_issues(still[:2]))


def test_inputs_that_do_not_pair_are_refused(exact, tmp_path):
    camera = load_calibration(exact.calibration).left
    poses = read_poses_csv(exact.poses_csv)
    with pytest.raises(HandEyeError, match="10 images but 9 flange poses"):
        calibrate_hand_eye(exact.images, poses[:9], camera, (9, 6), 0.03)
    with pytest.raises(HandEyeError, match="board was found in 0 of 10 images"):
        calibrate_hand_eye(exact.images, poses, camera, (7, 7), 0.03)
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((240, 320), np.uint8))
    with pytest.raises(HandEyeError, match=r"small.png: 320×240 px, but the calibration is for 640×480"):
        calibrate_hand_eye([small] + exact.images[1:], poses, camera, (9, 6), 0.03)
    with pytest.raises(HandEyeError, match="method 'best'"):
        solve_hand_eye(camera, np.zeros((54, 3)), [np.zeros((54, 1, 2))] * 3, [np.eye(4)] * 3, method="best")


def test_hand_eye_file_round_trip_and_bad_files(exact, tmp_path):
    camera = load_calibration(exact.calibration).left
    res = calibrate_hand_eye(exact.images, read_poses_csv(exact.poses_csv), camera, (9, 6), 0.03, refine=False)
    path = tmp_path / "he.yaml"
    save_hand_eye(res, path)
    assert np.allclose(load_hand_eye(path), res.tool_T_left, atol=1e-12)
    with pytest.raises(HandEyeError, match="no such hand-eye file"):
        load_hand_eye(tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\n---\nrms_px: 1.0\n")
    with pytest.raises(HandEyeError, match="bad.yaml: key 'tool_T_left' missing"):
        load_hand_eye(bad)
    fs = cv2.FileStorage(str(bad), cv2.FILE_STORAGE_WRITE)
    fs.write("tool_T_left", np.diag([1.0, 2.0, 1.0, 1.0]))
    fs.release()
    with pytest.raises(HandEyeError, match="not a rigid transform"):
        load_hand_eye(bad)


def test_the_chain_simulate_calibrate_make_session(tmp_path, capsys):
    """A capture simulated by the command line, calibrated by it, and its mounting used to turn
    flange poses into a session's camera poses."""
    from pipeline.sim import simulate_session

    he = tmp_path / "he"
    assert main(["simulate", "--scenario", "hand-eye", "--seed", "2", "--views", "8", "--scale", "0.5",
                 "--out", str(he)]) == 0
    out = tmp_path / "hand_eye.yaml"
    assert main(["calibrate-hand-eye", "--calibration", str(he / "calibration.yaml"), "--images", str(he / "left"),
                 "--poses", str(he / "flange_poses.csv"), "--square", "0.03", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "8 stations" in printed and "--tool-T-left " in printed and f"wrote {out}" in printed
    assert "corner σ" in printed  # refined: the corner σ it used
    fs = cv2.FileStorage(str(he / "ground_truth_hand_eye.yaml"), cv2.FILE_STORAGE_READ)
    truth = fs.getNode("tool_T_left").mat()
    fs.release()
    dt, dr, _ = _errors(truth, load_hand_eye(out))
    assert dt < 0.01 and np.degrees(dr) < 2.0

    # a half-scale exp3 session taken by the same camera: its true poses as flange poses
    sim = simulate_session("exp3", 2, tmp_path / "exp3", scale=0.5)
    true = read_poses_csv(sim / "ground_truth_poses.csv")
    flange = write_poses_csv(tmp_path / "flange.csv", [(r.view, r.world_T_left @ invert_transform(truth)) for r in true])
    session_dir = tmp_path / "S"
    assert main(["make-session", str(session_dir), "--calibration", str(sim / "calibration.yaml"),
                 "--left", str(sim / "left"), "--poses", str(flange), "--hand-eye", str(out)]) == 0
    from pipeline.session import load_session

    for view, row in zip(load_session(session_dir).views, true):
        # the camera pose is off by the mounting's error, lever arm included: millimetres
        assert np.linalg.norm(view.world_T_left[:3, 3] - row.world_T_left[:3, 3]) < 0.015


def test_degenerate_capture_writes_nothing_unless_forced(exact, tmp_path, capsys):
    poses = read_poses_csv(exact.poses_csv)
    # the same flange orientation at every station: only translations
    R = poses[0].world_T_left[:3, :3]
    flat = write_poses_csv(tmp_path / "flat.csv", [(p.view, make_transform(R, p.world_T_left[:3, 3])) for p in poses])
    out = tmp_path / "he.yaml"
    args = ["calibrate-hand-eye", "--calibration", str(exact.calibration), "--images", str(exact.images[0].parent),
            "--poses", str(flat), "--square", "0.03", "-o", str(out)]
    assert main(args) == 2 and not out.exists()
    assert main(args + ["--flange-sigma", "0.5,0.05", "--force"]) == 2 and not out.exists()  # 0.5 m: mm meant
    capsys.readouterr()
    assert main(args + ["--force"]) == 0 and out.exists()
    printed = capsys.readouterr().out
    assert "(not refined: the stations are degenerate)" in printed and "corner σ" not in printed


def test_a_capture_written_over_another_holds_only_its_own_stations(tmp_path, capsys):
    """``simulate --scenario hand-eye --overwrite`` with fewer stations: the earlier capture's
    images go (they would pair with no flange pose), what the user put there stays."""
    out = tmp_path / "he"
    assert main(["simulate", "--scenario", "hand-eye", "--views", "5", "--scale", "0.5", "--out", str(out)]) == 0
    (out / "notes.txt").write_text("mine")
    assert main(["simulate", "--scenario", "hand-eye", "--views", "4", "--scale", "0.5", "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err and len(list((out / "left").iterdir())) == 5
    assert main(["simulate", "--scenario", "hand-eye", "--views", "3", "--scale", "0.5", "--out", str(out),
                 "--overwrite"]) == 0
    assert len(list((out / "left").iterdir())) == 3 == len(read_poses_csv(out / "flange_poses.csv"))
    assert (out / "notes.txt").read_text() == "mine"
