"""``citrusmap make-session``: a session folder from a rig's images, calibration and poses CSV."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from pipeline.assemble import assemble_session
from pipeline.cli import main
from pipeline.frames import invert_transform, make_transform, matrix_to_quaternion, quaternion_to_matrix
from pipeline.poses_io import PosesFileError, PoseRow, pose_row, read_poses_csv
from pipeline.session import SessionError, load_session


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """A rig's capture as it might lie on disk: two image folders, a calibration, a poses log
    (a simulated exp3 session of 5 views at half resolution, taken apart)."""
    from pipeline.sim import simulate_session

    sim = simulate_session("exp3", 2, tmp_path_factory.mktemp("sim") / "exp3", scale=0.5)
    return sim, load_session(sim)


def _poses_csv(path, rows, extra_header=""):
    path.write_text("view,tx,ty,tz,qw,qx,qy,qz" + extra_header + "\n"
                    + "".join(",".join(r) + "\n" for r in rows))
    return path


def test_a_capture_becomes_the_session_it_came_from(capture, tmp_path, capsys):
    sim, original = capture
    out = tmp_path / "S"
    assert main(["make-session", str(out), "--calibration", str(sim / "calibration.yaml"),
                 "--left", str(sim / "left"), "--right", str(sim / "right" / "*.png"),
                 "--poses", str(sim / "ground_truth_poses.csv"), "--pose-sigma", "0.003,0.0017",
                 "--working-distance", "0.3,1.6"]) == 0
    assert "5 stereo views" in capsys.readouterr().out
    session = load_session(out)
    true = {r.view: r.world_T_left for r in read_poses_csv(sim / "ground_truth_poses.csv")}
    assert [v.id for v in session.views] == [v.id for v in original.views]
    for v, o in zip(session.views, original.views):
        assert np.allclose(v.world_T_left, true[v.id], atol=1e-9)
        assert v.pose_sigma.t == 0.003 and v.pose_sigma.r == 0.0017
        assert v.left == out / "left" / o.left.name and v.left.read_bytes() == o.left.read_bytes()
        assert v.right.read_bytes() == o.right.read_bytes()
    assert session.working_distance == (0.3, 1.6) and session.fruit is None
    assert np.allclose(session.rig.left.K, original.rig.left.K) and np.allclose(session.rig.T, original.rig.T)


def test_flange_poses_and_the_camera_on_the_flange_give_the_camera_poses(capture, tmp_path):
    sim, original = capture
    tool_T_left = make_transform(quaternion_to_matrix(np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2])),
                                 [0.05, -0.02, 0.11])
    flange = [PoseRow(v.id, v.world_T_left @ invert_transform(tool_T_left)) for v in original.views]
    session = assemble_session(tmp_path / "S", sim / "calibration.yaml", [v.left for v in original.views], flange,
                               tool_T_left=tool_T_left)
    for v, o in zip(session.views, original.views):
        assert np.allclose(v.world_T_left, o.world_T_left, atol=1e-12) and v.right is None and v.pose_sigma is None


def test_images_already_in_the_folder_stay_there(capture, tmp_path):
    sim, original = capture
    out = tmp_path / "capture"
    shutil.copytree(sim / "left", out / "cam0")
    poses = [PoseRow(v.id, v.world_T_left, 0.1 * k) for k, v in enumerate(original.views)]
    session = assemble_session(out, sim / "calibration.yaml", sorted((out / "cam0").glob("*.png")), poses)
    assert not (out / "left").exists()
    assert [v.left for v in session.views] == sorted((out / "cam0").glob("*.png"))
    assert [v.stamp for v in session.views] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    with pytest.raises(SessionError, match="exists; pass overwrite"):
        assemble_session(out, sim / "calibration.yaml", sorted((out / "cam0").glob("*.png")), poses)
    assemble_session(out, sim / "calibration.yaml", sorted((out / "cam0").glob("*.png")), poses, overwrite=True)


def test_wrong_inputs_are_named_and_nothing_is_written(capture, tmp_path, capsys):
    sim, original = capture
    calib = sim / "calibration.yaml"
    lefts = [v.left for v in original.views]
    poses = [PoseRow(v.id, v.world_T_left) for v in original.views]
    out = tmp_path / "S"
    with pytest.raises(SessionError, match="5 left images but 4 poses"):
        assemble_session(out, calib, lefts, poses[:4])
    with pytest.raises(SessionError, match="5 left images but 3 right images"):
        assemble_session(out, calib, lefts, poses, right_images=[v.right for v in original.views][:3])
    small = tmp_path / "small.png"
    import cv2

    cv2.imwrite(str(small), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(SessionError, match="small.png"):
        assemble_session(out, calib, lefts[:4] + [small], poses)
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(lefts[0], other / lefts[1].name)
    with pytest.raises(SessionError, match="both would be copied"):
        assemble_session(out, calib, [lefts[0], lefts[1], other / lefts[1].name, lefts[3], lefts[4]], poses)
    assert not out.exists()  # every refusal came before anything was written

    log = _poses_csv(tmp_path / "poses.csv", [pose_row(v.id, v.world_T_left) for v in original.views])
    assert len(read_poses_csv(log)) == 5
    bad_q = pose_row("v9", np.eye(4))[:4] + ["2", "0", "0", "0"]
    for rows, header, parts in (
            ([pose_row("v0", np.eye(4))], "", None),
            ([["v0", "0", "0", "x", "1", "0", "0", "0"]], "", ["line 2", "column 'tz'", "not a number"]),
            ([bad_q], "", ["line 2", "not unit length"]),
            ([pose_row("v0", np.eye(4)), pose_row("v0", np.eye(4))], "", ["line 3", "view 'v0' again"]),
            ([pose_row("v0", np.eye(4)) + ["nan"]], ",stamp", ["column 'stamp'", "NaN"]),
            ([], "", ["no poses"])):
        path = _poses_csv(tmp_path / "p.csv", rows, header)
        if parts is None:
            assert read_poses_csv(path)[0].view == "v0"
            continue
        with pytest.raises(PosesFileError) as err:
            read_poses_csv(path)
        assert all(p in str(err.value) for p in [str(path)] + parts), str(err.value)
    (tmp_path / "cols.csv").write_text("view,x,y,z\nv0,0,0,0\n")
    with pytest.raises(PosesFileError, match="missing tx, ty, tz, qw, qx, qy, qz"):
        read_poses_csv(tmp_path / "cols.csv")

    # the command says what is wrong and exits 2
    assert main(["make-session", str(out), "--calibration", str(calib), "--left", str(sim / "left"),
                 "--poses", str(tmp_path / "cols.csv")]) == 2
    assert "cols.csv" in capsys.readouterr().err
    assert main(["make-session", str(out), "--calibration", str(calib), "--left", str(tmp_path / "nothing*.png"),
                 "--poses", str(log)]) == 2
    assert "no image files match" in capsys.readouterr().err
    assert main(["make-session", str(out), "--calibration", str(calib), "--left", str(sim / "left"),
                 "--poses", str(log), "--tool-T-left", "0,0,0,2,0,0,0"]) == 2
    assert "not unit length" in capsys.readouterr().err
    assert not out.exists()


def test_the_simulators_poses_file_is_this_format(capture):
    sim, original = capture
    rows = read_poses_csv(sim / "ground_truth_poses.csv")
    assert [r.view for r in rows] == [v.id for v in original.views]
    q = matrix_to_quaternion(rows[0].world_T_left[:3, :3])
    assert abs(np.linalg.norm(q) - 1.0) < 1e-9


def test_the_made_session_maps_as_the_original(capture, tmp_path):
    """The capture's reported poses and σ in a poses CSV: the session made from them gives the same
    map, fruit for fruit, as the simulated session they came from."""
    sim, original = capture
    sigma = original.views[0].pose_sigma
    assert all(v.pose_sigma == sigma for v in original.views)
    log = _poses_csv(tmp_path / "poses.csv", [pose_row(v.id, v.world_T_left) for v in original.views])
    out = tmp_path / "S"
    assert main(["make-session", str(out), "--calibration", str(sim / "calibration.yaml"), "--left", str(sim / "left"),
                 "--right", str(sim / "right"), "--poses", str(log), "--pose-sigma", f"{sigma.t!r},{sigma.r!r}"]) == 0
    exports = []
    for k, root in enumerate((sim, out)):
        db = tmp_path / f"m{k}.sqlite"
        assert main(["map", str(root), "--db", str(db), "--no-cloud", "--model", "sim"]) == 0
        assert main(["export", "--db", str(db), "--csv", str(tmp_path / f"f{k}.csv")]) == 0
        exports.append((tmp_path / f"f{k}.csv").read_text())
    assert exports[0] == exports[1] and len(exports[0].splitlines()) > 1
