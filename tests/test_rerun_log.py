"""The Rerun log, read back with Rerun's own reader (rerun.chunk.RrdReader)."""
from __future__ import annotations

import numpy as np

from fusion.model import MapFruit
from pipeline.frames import look_at, make_transform
from pipeline.observation import Detection, Observation
from pipeline.rerun_log import RerunLog, covariance_ellipsoid, ideal_to_raw, read_recording_summary
from pipeline.rig import thesis_rig


def _detection(u, v, camera="left"):
    c = np.array([u, v], float)
    return Detection(centroid=c, semi_axes=np.array([30.0, 25.0]), angle=0.3, perimeter=173.0, area=2300.0,
                     quality=0.9, visible_fraction=1.0, fit_residual=0.2, raw_centroid=c, camera=camera)


def _fruit(i, status, pos):
    return MapFruit(id=f"F{i:04d}", position=np.array(pos, float), covariance=np.diag([1e-6, 4e-6, 9e-6]),
                    status=status, n_views=2, first_seen="v000", last_seen="v001")


def _image(rng, h=480, w=640):
    return (rng.random((h, w, 3)) * 255).astype(np.uint8)


def test_covariance_ellipsoid_axes_and_rotation():
    R = look_at([0, 0, 0], [1, 1, 0.3])[:3, :3]
    cov = R @ np.diag([4e-6, 1e-6, 9e-6]) @ R.T
    half, q_xyzw = covariance_ellipsoid(cov, 3.0)
    assert np.allclose(sorted(half), [0.003, 0.006, 0.009])
    from pipeline.frames import quaternion_to_matrix
    Rq = quaternion_to_matrix([q_xyzw[3], *q_xyzw[:3]])
    # the rotated diagonal of (half/3)^2 reproduces the covariance
    assert np.allclose(Rq @ np.diag((half / 3) ** 2) @ Rq.T, cov, atol=1e-12)


def test_ideal_to_raw_inverts_undistortion():
    cam = thesis_rig().left
    raw = np.array([[100.0, 80.0], [600.0, 400.0], [345.0, 245.0]])
    assert np.allclose(ideal_to_raw(cam, cam.undistort_pixels(raw)), raw, atol=0.05)


def test_recording_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    rig = thesis_rig()
    path = tmp_path / "t.rrd"
    log = RerunLog(path, recording_id="test")
    views = ["v000", "v001", "v002"]
    fruits = []
    for k, vid in enumerate(views):
        log.set_time(view=k, pick=0)
        pose = make_transform(np.eye(3), [0.1 * k, 0, 0])
        mask = np.zeros((480, 640), np.uint8)
        mask[200:260, 300:360] = 1
        left = [_detection(330, 230), _detection(100, 100)]
        right = [_detection(250, 231, "right")]
        obs = [Observation(view_id=vid, det_id=0, method="stereo", left=left[0], right=right[0],
                           p_left=np.array([0.0, 0.0, 0.8]), cov_left=np.eye(3) * 1e-6,
                           p_world=np.array([0.1 * k, 0, 0.8]), cov_world=np.eye(3) * 1e-6,
                           bearing_px=left[0].centroid, bearing_sigma_px=0.5, quality=0.9),
               # the second left detection has no right match; its outline paired with the right mask
               Observation(view_id=vid, det_id=1, method="stereo", left=left[1], right=None,
                           p_left=np.array([-0.3, -0.2, 0.9]), cov_left=np.eye(3) * 1e-6,
                           p_world=np.array([0.1 * k - 0.3, -0.2, 0.9]), cov_world=np.eye(3) * 1e-6,
                           bearing_px=left[1].centroid, bearing_sigma_px=0.5, quality=0.8)]
        log.log_view(vid, pose, rig, _image(rng), _image(rng), left_mask=mask, right_mask=mask,
                     left_detections=left, right_detections=right, matches=[(0, 0)], observations=obs)
        fruits.append(_fruit(k, "tentative" if k == 2 else "confirmed", [0.1 * k, 0, 0.8]))
        log.log_map(fruits)
    log.log_truth(["t0", "t1", "t2"], np.array([[0, 0, 0.8], [0.1, 0, 0.8], [0.2, 0, 0.8]]))
    log.log_canopy(rng.random((5000, 3)))
    log.log_plan([np.array([[0, 0, 0], [0.1, 0, 0.7]]), np.array([[0.1, 0, 0.7], [0.2, 0, 0.7]])],
                 ["F0001", "F0002"], np.array([[0.1, 0, 0.8], [0.2, 0, 0.8]]), start=np.zeros(3))
    # one picking step: F0001 picked, so the live map shrinks to 2
    log.set_time(view=3, pick=1)
    fruits[1].status = "picked"
    log.log_map(fruits)
    log.text("picked F0001")
    log.close()

    assert path.stat().st_size > 0
    summary = read_recording_summary(path)
    ents = summary["entities"]
    for vid in views:
        base = f"/world/rig/{vid}"
        assert base in ents
        for cam in ("left", "right"):
            assert f"{base}/{cam}" in ents  # pinhole
            assert summary["rows"][f"{base}/{cam}/image"]["EncodedImage:blob"] == 1
            assert f"{base}/{cam}/mask" in ents
            assert f"{base}/{cam}/ellipses" in ents
        assert summary["rows"][f"{base}/matches"]["LineStrips3D:strips"] == 1
    for e in ("/world/map/fruits", "/world/map/picked", "/world/truth/fruits", "/world/canopy",
              "/world/plan/path", "/world/plan/order", "/log"):
        assert e in ents, e
    last = summary["last"]
    assert len(last["/world/map/fruits"]["Ellipsoids3D:centers"]) == 2
    assert sorted(last["/world/map/fruits"]["Ellipsoids3D:labels"]) == ["F0000", "F0002"]
    assert last["/world/map/picked"]["Points3D:labels"] == ["F0001"]
    # a pair shares its colour; a right-mask estimate's detection is black and says so, as does its point
    ellipses = last["/world/rig/v002/left/ellipses"]
    assert ellipses["LineStrips2D:labels"] == ["d0·m0", "d1·mask"]
    assert last["/world/rig/v002/observations"]["Points3D:labels"] == ["ster d0", "mask d1"]
    assert summary["rows"]["/world/rig/v002/matches"]["LineStrips3D:strips"] == 1  # rays of the pair only
    # images are JPEG
    assert last["/world/rig/v000/left/image"]["EncodedImage:media_type"] == ["image/jpeg"]


def test_two_recordings_side_by_side(tmp_path):
    a, b = RerunLog(tmp_path / "a.rrd"), RerunLog(tmp_path / "b.rrd")
    a.text("a only")
    b.log_map([_fruit(0, "lost", [0, 0, 1])])
    a.close(), b.close()
    assert "/world/map/fruits" not in read_recording_summary(tmp_path / "a.rrd")["entities"]
    sb = read_recording_summary(tmp_path / "b.rrd")
    assert len(sb["last"]["/world/map/fruits"]["Ellipsoids3D:centers"]) == 1
