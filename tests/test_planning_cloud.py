"""Dense-stereo canopy cloud: world frame right, free-space carving, fruit-point removal, map command."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.rig import rectify, thesis_rig
from planning.cloud import canopy_cloud_from_session, free_space_votes, remove_fruit_points


@pytest.fixture(scope="module")
def small_canopy(tmp_path_factory):
    """A small simulated stereo canopy: 6 fruit, 2 views at half resolution (≈ 2 s)."""
    from pipeline.session import load_session
    from pipeline.sim import scenario_of_session, simulate_session

    root = simulate_session("canopy", 3, tmp_path_factory.mktemp("sim") / "canopy", n_fruits=6, n_views=2,
                            scale=0.5)
    return load_session(root), scenario_of_session(root)


def _surface_distance(spec, points):
    import open3d.core as o3c

    rc = spec.scene.raycaster()
    return rc.raycasting.compute_distance(o3c.Tensor(np.asarray(points, np.float32))).numpy()


def test_cloud_lies_on_true_scene_surfaces(small_canopy):
    session, spec = small_canopy
    cloud = canopy_cloud_from_session(session)
    assert len(cloud) > 2000
    d = _surface_distance(spec, cloud)
    # right frames: most points on leaves / fruit / branches (measured: median 12 mm, 68 % < 2 cm
    # at half resolution); a cloud shifted by 10 cm gives a median ≈ 40 mm and 18 % < 2 cm
    assert np.median(d) < 0.02
    assert np.mean(d < 0.02) > 0.55
    shifted = _surface_distance(spec, cloud + np.array([0.0, 0.1, 0.0]))
    assert np.mean(shifted < 0.02) < np.mean(d < 0.02) - 0.25
    # every fruit well inside both views shows up as points on its surface
    centres = np.array([f.center for f in spec.scene.fruits])
    near = np.linalg.norm(cloud[:, None, :] - centres[None], axis=2) < 0.06
    views = [v.world_T_left for v in session.views]
    cam = session.rig.left
    for j, c in enumerate(centres):
        inside = True
        for T in views:
            pc = (c - T[:3, 3]) @ T[:3, :3]
            u, v = (cam.K @ (pc / pc[2]))[:2]
            inside &= bool(40 < u < cam.width - 40 and 40 < v < cam.height - 40)
        if inside:
            assert near[:, j].sum() > 5, f"fruit {spec.scene.fruits[j].id} has no surface points"


def test_cloud_depth_range_widens_to_the_sessions_working_distance():
    from planning.cloud import CLOUD_DEPTH_M, cloud_depth_range

    assert cloud_depth_range(None) == CLOUD_DEPTH_M == (0.5, 2.5)
    assert cloud_depth_range((0.6, 1.2)) == (0.5, 2.5)  # within the defaults: unchanged
    assert cloud_depth_range((0.3, 3.0)) == (0.3, 3.5)  # the nearest fruit, and leaves behind the farthest


def test_free_space_carving_drops_a_floating_speckle():
    rig = thesis_rig()
    rect = rectify(rig)
    h, w = rig.left.height, rig.left.width
    # two views 0.1 m apart along x, both looking at a wall 1.2 m ahead (rectified-left depth)
    poses = []
    for x in (0.0, 0.1):
        T = np.eye(4)
        T[:3, :3] = rect.R1        # rectified-left frame axes = world axes
        T[0, 3] = x
        poses.append(T)
    depths = [np.full((h, w), 1.2, np.float32) for _ in poses]
    wall_point = np.array([0.05, 0.0, 1.2])
    speckle = np.array([0.05, 0.0, 0.9])   # 30 cm in front of the wall: both views saw through it
    see_through, confirm = free_space_votes(np.array([wall_point, speckle]), depths, poses, rect)
    assert see_through.tolist() == [0, 2]
    assert confirm.tolist() == [2, 0]
    # without a measurement (NaN) a view abstains
    depths[1][:] = np.nan
    see_through, confirm = free_space_votes(np.array([wall_point, speckle]), depths, poses, rect)
    assert see_through.tolist() == [0, 1] and confirm.tolist() == [1, 0]


def test_remove_fruit_points():
    rng = np.random.default_rng(0)
    centre = np.array([0.0, 1.0, 1.0])
    u = rng.normal(size=(200, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    surface = centre + 0.045 * u              # the fruit's own stereo points
    leaves = centre + 0.10 * u                # foliage around it
    out = remove_fruit_points(np.vstack([surface, leaves]), [centre], [0.041], margin=0.015)
    assert len(out) == 200 and np.allclose(np.linalg.norm(out - centre, axis=1), 0.10)
    assert len(remove_fruit_points(leaves, np.zeros((0, 3)), np.zeros(0))) == 200


def test_map_command_stores_canopy_cloud(small_canopy, tmp_path, monkeypatch):
    """`citrusmap map` stores a 'canopy' cloud for a stereo session and merges on a re-run."""
    import argparse

    import pipeline.commands.map as map_cmd
    from fusion.store import MapStore

    session, _ = small_canopy
    # perception is not under test here: feed no observations
    monkeypatch.setattr("pipeline.perceive.perceive_view",
                        lambda *a, **k: argparse.Namespace(observations=[]))
    monkeypatch.setattr("pipeline.segment.load_model", lambda *a, **k: None)

    def run(db, views, no_cloud=False):
        args = argparse.Namespace(session=str(session.root), db=str(db), method="both", views=views, batch=False,
                                  session_name=None, model=None, no_cloud=no_cloud, dense=False, mask_edges=False,
                                  rrd=None, jobs=1)
        assert map_cmd.run(args) == 0
        with MapStore(db) as store:
            return store.get_cloud("canopy")

    assert run(tmp_path / "none.sqlite", None, no_cloud=True) is None
    db = tmp_path / "map.sqlite"
    one = run(db, "0:0")
    assert one is not None and len(one) > 1000
    both = run(db, "1:1")            # merged with the stored cloud on one voxel grid
    assert len(one) < len(both) < 2 * len(one)
    assert len(run(db, None)) == len(both)   # nothing new to ingest: the cloud stays


def _run_map(session_root, db, views=None, session_name=None):
    import argparse

    import pipeline.commands.map as map_cmd

    args = argparse.Namespace(session=str(session_root), db=str(db), method="both", views=views, batch=False,
                              session_name=session_name, model=None, no_cloud=False, dense=False, mask_edges=False,
                              rrd=None, jobs=1)
    return map_cmd.run(args)


def test_map_command_adds_the_cloud_of_views_a_failed_run_left_without(small_canopy, tmp_path, monkeypatch):
    """A run that fails after committing view 0 (view 1's image cannot be read) leaves view 0 in the
    map without its part of the canopy cloud; the next run adds it, so the cloud is the one an
    uninterrupted run builds."""
    import argparse

    from fusion.store import MapStore
    from pipeline.errors import CitrusmapError

    session, _ = small_canopy
    monkeypatch.setattr("pipeline.segment.load_model", lambda *a, **k: None)

    def perceive(view, *a, **k):
        if view.id == session.views[1].id and fail[0]:
            raise CitrusmapError(f"{view.id}: image cannot be read")
        return argparse.Namespace(observations=[])

    monkeypatch.setattr("pipeline.perceive.perceive_view", perceive)
    fail = [True]
    db = tmp_path / "map.sqlite"
    with pytest.raises(CitrusmapError):  # the first view fails: no empty map file is left behind
        _run_map(session.root, db, views="1:1")
    assert not db.exists()
    with pytest.raises(CitrusmapError):
        _run_map(session.root, db)
    with MapStore(db) as store:
        assert [v.view_id for v in store.views()] == [session.views[0].id]
        assert store.get_cloud("canopy") is None
    fail[0] = False
    assert _run_map(session.root, db) == 0
    assert _run_map(session.root, tmp_path / "clean.sqlite") == 0
    with MapStore(db) as store, MapStore(tmp_path / "clean.sqlite") as clean:
        assert len(store.get_cloud("canopy")) == len(clean.get_cloud("canopy"))
        assert store.cloud_views("canopy") == {(session.root.name, v.id) for v in session.views}


def test_map_command_refuses_a_changed_calibration_and_notes_a_changed_pose(small_canopy, tmp_path, monkeypatch,
                                                                          capsys):
    import argparse
    import shutil

    import yaml

    from fusion.store import MapStore, MapStoreError
    from pipeline.rig import load_calibration, save_calibration

    session, _ = small_canopy
    monkeypatch.setattr("pipeline.segment.load_model", lambda *a, **k: None)
    monkeypatch.setattr("pipeline.perceive.perceive_view", lambda *a, **k: argparse.Namespace(observations=[]))
    db = tmp_path / "map.sqlite"
    assert _run_map(session.root, db, "0:0", session_name="s") == 0
    with MapStore(db) as store:
        before = store.db.execute("SELECT count(*) FROM views").fetchone()
    changed = tmp_path / "changed"
    shutil.copytree(session.root, changed)
    rig = load_calibration(changed / "calibration.yaml")
    rig.left.K[0, 0] *= 1.2
    save_calibration(rig, changed / "calibration.yaml")
    with pytest.raises(MapStoreError, match="differs from the calibration the map .* holds for session 's'"):
        _run_map(changed, db, session_name="s")
    with MapStore(db) as store:
        assert store.db.execute("SELECT count(*) FROM views").fetchone() == before
    assert _run_map(changed, db, session_name="s-recalibrated") == 0  # as another session: fine
    # a view already in the map whose pose the session now gives differently: kept, and said so
    moved = tmp_path / "moved"
    shutil.copytree(session.root, moved)
    doc = yaml.safe_load((moved / "session.yaml").read_text())
    doc["views"][0]["pose"]["t"][0] += 0.5
    (moved / "session.yaml").write_text(yaml.safe_dump(doc))
    capsys.readouterr()
    assert _run_map(moved, db, "0:0", session_name="s") == 0
    assert "already in the map with another pose (0.5 m away)" in capsys.readouterr().err
