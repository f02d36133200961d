"""The simulator: files, frames and images agree; scenarios are what they claim; deterministic."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from pipeline.frames import invert_transform
from pipeline.rig import load_calibration
from pipeline.session import load_session
from pipeline.sim import (BLOCK, SCENARIOS, SimulationError, append_view, build_scenario, read_true_poses,
                          read_view_visibility, render_view, simulate_session)
from pipeline.sim.writer import view_seed

# Reduced sessions so the whole file stays quick: half resolution, few views.
QUICK = {
    "exp1": dict(n_views=4),
    "exp2": dict(n_views=2),
    "exp3": dict(n_views=3),
    "exp4": dict(n_views=5),
    "canopy": dict(n_views=2),
    "canopy-mono": dict(n_views=2),
}
SCALE = 0.5


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """Every scenario written once (seed 3), with the spec it came from and its re-rendered views."""
    out = {}
    for name in SCENARIOS:
        opts = dict(QUICK[name], scale=SCALE)
        root = simulate_session(name, 3, tmp_path_factory.mktemp(name) / "session", **opts)
        spec = build_scenario(name, 3, **opts)
        renders = [render_view(spec.scene, spec.rig, spec.true_poses[i], view_seed(3, i))
                   for i in range(len(spec.view_ids))]
        out[name] = (root, spec, renders)
    return out


def _cam_T_world(world_T_left, rig, camera):
    world_T_cam = world_T_left if camera == "left" else world_T_left @ rig.left_T_right
    return invert_transform(world_T_cam)


def _orange(bgr):
    b, g, r = (float(x) for x in bgr)
    return r > g > b and r > 1.25 * b + 10


@pytest.mark.parametrize("name", SCENARIOS)
def test_ground_truth_projects_onto_its_own_pixels(sessions, name):
    """Project every true centre (or inset block corner) through the *written* calibration and the
    *true* pose, and find it on that object's pixels in the written image (left and right)."""
    root, spec, renders = sessions[name]
    session = load_session(root)  # the reader validates the whole folder
    rig = load_calibration(root / "calibration.yaml")
    true_poses = read_true_poses(root)
    gt = session.ground_truth()
    assert len(session.views) == len(spec.view_ids) == len(true_poses)
    vis = {(r["view"], r["camera"], r["fruit"]): r for r in read_view_visibility(root)}
    checked = skipped = 0
    centroid_errors = []
    block_center = np.mean([g.center for g in gt], axis=0) if name == "exp1" else None
    for view, rendered in zip(session.views, renders):
        for camera in ("left", "right"):
            if camera == "right" and rig.right is None:
                assert view.right is None and rendered.right is None
                continue
            cam = rig.left if camera == "left" else rig.right
            image = view.load_left() if camera == "left" else view.load_right()
            written_ids = rendered.fruit_ids_left if camera == "left" else rendered.fruit_ids_right
            # the written image is exactly what the renderer produces for the true pose
            assert np.array_equal(image, rendered.left if camera == "left" else rendered.right)
            cam_T_world = _cam_T_world(true_poses[view.id], rig, camera)
            for g in gt:
                point = g.center if block_center is None else g.center + 0.15 * (block_center - g.center)
                p = cam_T_world[:3, :3] @ point + cam_T_world[:3, 3]
                u, v = cam.project(p[None])[0]
                iu, iv = int(round(u)), int(round(v))
                if not (0 <= iu < cam.width and 0 <= iv < cam.height):
                    continue
                if block_center is not None:
                    assert written_ids[iv, iu] == BLOCK, (view.id, camera, g.id)
                    assert _orange(image[iv, iu]), (view.id, camera, g.id, image[iv, iu])
                    checked += 1
                    continue
                row = vis[(view.id, camera, g.id)]
                assert row["u"] == pytest.approx(u, abs=0.01) and row["v"] == pytest.approx(v, abs=0.01)
                index = rendered.fruit_names.index(g.id)
                if written_ids[iv, iu] != index:
                    # hidden centre: only allowed where the fruit is partly covered
                    assert row["visible_fraction"] < 0.97, (view.id, camera, g.id, row)
                    skipped += 1
                    continue
                assert _orange(image[iv, iu]) or image[iv, iu].max() >= 250, (view.id, camera, g.id, image[iv, iu])
                checked += 1
                mask = written_ids == index
                touches_border = mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any()
                if row["visible_fraction"] > 0.98 and not touches_border:
                    ys, xs = np.nonzero(mask)
                    centroid_errors.append(math.hypot(xs.mean() - u, ys.mean() - v))
    assert checked >= 3, (checked, skipped)
    if name in ("canopy", "canopy-mono"):
        assert checked > skipped  # most fruit centres in view are visible
    if centroid_errors:
        # a fully visible fruit's pixels are centred on its projected centre (perspective bias < 1 px)
        assert max(centroid_errors) < 1.0, centroid_errors


@pytest.mark.parametrize("name", SCENARIOS)
def test_reported_poses_and_sigma(sessions, name):
    root, spec, _ = sessions[name]
    session = load_session(root)
    true_poses = read_true_poses(root)
    dt, dr = [], []
    for view in session.views:
        T = true_poses[view.id]
        dt.append(view.world_T_left[:3, 3] - T[:3, 3])
        rvec, _ = cv2.Rodrigues(view.world_T_left[:3, :3] @ T[:3, :3].T)
        dr.append(rvec.ravel())
    dt, dr = np.array(dt), np.array(dr)
    if name in ("exp3", "exp4"):
        assert all(v.pose_sigma is not None for v in session.views)
        assert session.views[0].pose_sigma.t == pytest.approx(0.003)
        assert session.views[0].pose_sigma.r == pytest.approx(math.radians(0.1))
        rms_t = np.sqrt(np.mean(dt ** 2))
        rms_r = np.sqrt(np.mean(dr ** 2))
        assert 0.0008 < rms_t < 0.008, rms_t  # about 3 mm per axis
        assert math.radians(0.025) < rms_r < math.radians(0.3), math.degrees(rms_r)  # about 0.1° per axis
    else:
        assert all(v.pose_sigma is None for v in session.views)
        assert np.abs(dt).max() < 1e-8 and np.abs(dr).max() < 1e-8


def test_visibility_rows_are_consistent(sessions):
    root, spec, renders = sessions["canopy"]
    rows = read_view_visibility(root)
    assert rows
    for r in rows:
        assert 0 <= r["visible_px"] and r["full_px"] > 0
        assert 0.0 <= r["visible_fraction"] <= 1.0
    # visible_px is the id buffer's count
    r = max(rows, key=lambda r: r["visible_px"])
    i = spec.view_ids.index(r["view"])
    ids = renders[i].fruit_ids_left if r["camera"] == "left" else renders[i].fruit_ids_right
    assert (ids == renders[i].fruit_names.index(r["fruit"])).sum() == r["visible_px"]
    fractions = np.array([r["visible_fraction"] for r in rows])
    assert (fractions < 0.5).any() and (fractions > 0.9).any()  # occlusion and clear fruit both occur


def test_scenario_geometry():
    exp1 = build_scenario("exp1", 0)
    assert len(exp1.view_ids) == 25
    corners = np.array([g.center for g in exp1.ground_truth])
    assert [g.id for g in exp1.ground_truth] == ["c0", "c1", "c2", "c3"]
    assert all(g.semi_axes is None for g in exp1.ground_truth)
    assert np.linalg.norm(corners[1] - corners[0]) == pytest.approx(0.088)
    assert np.linalg.norm(corners[3] - corners[0]) == pytest.approx(0.074)
    depths = [(invert_transform(T)[:3, :3] @ corners.mean(0) + invert_transform(T)[2, 3])[2] for T in exp1.true_poses]
    assert np.allclose(np.diff(depths), 0.05) and depths[0] == pytest.approx(0.30) and depths[-1] == pytest.approx(1.50)

    exp2 = build_scenario("exp2", 0)
    assert len(exp2.view_ids) == 6 and len(exp2.ground_truth) == 4
    z = [[(invert_transform(T)[:3, :3] @ g.center + invert_transform(T)[:3, 3])[2] for g in exp2.ground_truth]
         for T in exp2.true_poses]
    assert 0.63 < np.min(z) < 0.68 and 1.42 < np.max(z) < 1.47

    canopy = build_scenario("canopy", 0)
    assert len(canopy.scene.fruits) >= 30 and len(canopy.view_ids) >= 8
    c = np.array([f.center for f in canopy.scene.fruits])
    a = np.array([f.semi_axes[0] for f in canopy.scene.fruits])
    dist = np.linalg.norm(c[:, None] - c[None], axis=2)
    touching = (dist < 1.02 * (a[:, None] + a[None])) & ~np.eye(len(c), dtype=bool)
    assert touching.sum() // 2 >= 3  # clusters of touching fruit
    sizes = np.array([f.semi_axes for f in canopy.scene.fruits])
    assert sizes[:, 0].mean() == pytest.approx(0.0445, abs=0.001) and sizes[:, 2].mean() == pytest.approx(0.0375, abs=0.001)
    assert 0.0008 < sizes[:, 0].std() < 0.0025
    assert len(build_scenario("canopy", 0, n_fruits=100).scene.fruits) == 100
    assert build_scenario("canopy-mono", 0).rig.right is None
    with pytest.raises(SimulationError, match="unknown scenario"):
        build_scenario("nope", 0)
    with pytest.raises(SimulationError, match="unknown scenario option"):
        build_scenario("exp2", 0, fruits=3)


def test_deterministic_bytes(tmp_path):
    a = simulate_session("exp4", 11, tmp_path / "a", n_views=2, scale=0.25)
    b = simulate_session("exp4", 11, tmp_path / "b", n_views=2, scale=0.25)
    c = simulate_session("exp4", 12, tmp_path / "c", n_views=2, scale=0.25)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "left/v000.png").read_bytes() != (c / "left/v000.png").read_bytes()


def test_refuses_non_empty_folder_and_overwrites(tmp_path):
    from pipeline.cli import main

    out = tmp_path / "s"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["simulate", "--scenario", "exp3", "--views", "1", "--scale", "0.25", "--out", str(out)]) == 2
    assert not (out / "session.yaml").exists()
    assert main(["simulate", "--scenario", "exp3", "--views", "1", "--scale", "0.25", "--out", str(out),
                 "--overwrite"]) == 0
    assert (out / "keep.txt").read_text() == "mine"
    assert len(load_session(out).views) == 1


def test_output_folder_that_cannot_be_made_is_a_clean_error(tmp_path, capsys):
    from pipeline.cli import main

    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["simulate", "--scenario", "exp3", "--views", "1", "--scale", "0.25",
                 "--out", str(blocker / "s")]) == 2
    err = capsys.readouterr().err
    assert f"error: {blocker / 's'}" in err and "Not a directory" in err and "Traceback" not in err


def test_bad_numbers_name_their_flag(tmp_path, capsys):
    from pipeline.cli import main

    for args, says in ((["--seed", "-3"], "--seed -3: must be a non-negative integer"),
                       (["--fruits", "0"], "--fruits 0: must be a positive integer"),
                       (["--views", "-1"], "--views -1: must be a positive integer")):
        assert main(["simulate", "--scenario", "canopy", "--out", str(tmp_path / "s"), *args]) == 2
        err = capsys.readouterr().err
        assert says in err and "Traceback" not in err
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("args, says", [
    (["--scenario", "canopy", "--fruits", "100000000", "--views", "1"], "--fruits 100000000: must be at most 500"),
    (["--scenario", "exp3", "--views", "100000000"], "--views 100000000: must be at most 200"),
    (["--scenario", "canopy", "--views", "201"], "--views 201: must be at most 200"),
    (["--scenario", "canopy", "--scale", "nan"], "--scale nan: must be between 0.05 and 4"),
])
def test_absurd_counts_are_refused_before_the_scene_is_built(tmp_path, capsys, monkeypatch, args, says):
    """Counts far beyond any scan ran for hours with no output; they are refused at once."""
    import pipeline.sim
    from pipeline.cli import main

    def built(*a, **kw):
        raise AssertionError("the scene was built")
    monkeypatch.setattr(pipeline.sim, "build_scenario", built)
    assert main(["simulate", *args, "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err, err
    assert not (tmp_path / "s").exists()


def test_picking_edits_and_append_view(tmp_path):
    spec = build_scenario("canopy", 5, n_views=2, scale=0.25)
    root = simulate_session("canopy", 5, tmp_path / "s", n_views=2, scale=0.25)
    scene = spec.scene
    rows = [r for r in read_view_visibility(root) if r["view"] == "v000" and r["camera"] == "left"]
    picked = max(rows, key=lambda r: r["visible_px"])["fruit"]
    moved = next(f.id for f in scene.fruits if f.id != picked)
    edited = scene.without([picked]).with_displacements({moved: (0.03, 0.0, 0.0)})
    assert picked not in [f.id for f in edited.fruits] and len(edited.fruits) == len(scene.fruits) - 1
    assert np.allclose(edited.fruit(moved).center - scene.fruit(moved).center, [0.03, 0, 0])
    assert np.allclose(scene.fruit(moved).center, spec.scene.fruit(moved).center)  # original untouched
    with pytest.raises(KeyError):
        scene.without(["f999"])

    view_id, rv = append_view(root, edited, spec.true_poses[0], seed=99)
    assert view_id == "v002"
    session = load_session(root)
    assert [v.id for v in session.views] == ["v000", "v001", "v002"]
    assert np.allclose(read_true_poses(root)["v002"], spec.true_poses[0])
    new_rows = [r for r in read_view_visibility(root) if r["view"] == "v002"]
    assert new_rows and picked not in {r["fruit"] for r in new_rows}
    assert picked not in rv.fruit_names
    assert np.array_equal(session.view("v002").load_left(), rv.left)
    with pytest.raises(SimulationError, match="already in the session"):
        append_view(root, edited, spec.true_poses[0], view_id="v001")
