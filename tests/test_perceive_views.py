"""Perception of many views in worker processes (``pipeline.perceive.perceive_views``,
``citrusmap map --jobs``): the same results as one process, in order, errors where they belong."""
import shutil

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.perceive import PerceptionConfig, perceive_views
from pipeline.session import load_session

# canopy_root: the two-view canopy session of tests/conftest.py


def _fruits(db):
    from fusion.store import MapStore

    with MapStore(db, create=False) as store:
        return store.fruits(include_picked=True, include_lost=True), [v.view_id for v in store.views()]


def test_workers_give_the_views_in_order_and_the_same_observations(canopy_root):
    session = load_session(canopy_root)
    config = PerceptionConfig(method="best")
    one = list(perceive_views(session.views, session.rig, None, config, jobs=1))
    two = list(perceive_views(session.views, session.rig, None, config, jobs=2))
    assert [v.id for v, _ in two] == [v.id for v, _ in one] == [v.id for v in session.views]
    for (_, a), (_, b) in zip(one, two):
        assert len(a.observations) == len(b.observations) > 0
        assert np.array_equal([o.p_world for o in a.observations], [o.p_world for o in b.observations])
        assert np.array_equal([o.cov_world for o in a.observations], [o.cov_world for o in b.observations])


def test_map_with_jobs_is_the_map_of_one_process(canopy_root, tmp_path):
    one, two = tmp_path / "one.sqlite", tmp_path / "two.sqlite"
    assert main(["map", str(canopy_root), "--db", str(one), "--no-cloud"]) == 0
    assert main(["map", str(canopy_root), "--db", str(two), "--no-cloud", "--jobs", "2"]) == 0
    (a, views_a), (b, views_b) = _fruits(one), _fruits(two)
    assert views_a == views_b and [f.id for f in a] == [f.id for f in b] and len(a) >= 3
    assert np.array_equal([f.position for f in a], [f.position for f in b])
    with pytest.raises(SystemExit):
        main(["map", str(canopy_root), "--db", str(tmp_path / "x.sqlite"), "--jobs", "-1"])


def test_detect_with_jobs_writes_the_rows_and_overlays_of_one_process(canopy_root, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    assert main(["detect", str(canopy_root), "--out", str(one), "--overlays"]) == 0
    assert main(["detect", str(canopy_root), "--out", str(two), "--overlays", "--jobs", "2"]) == 0
    assert (one / "observations.csv").read_bytes() == (two / "observations.csv").read_bytes()
    pngs = sorted(p.name for p in (one / "overlays").glob("*.png"))
    assert pngs == ["v000.png", "v001.png"] == sorted(p.name for p in (two / "overlays").glob("*.png"))
    assert all((one / "overlays" / n).read_bytes() == (two / "overlays" / n).read_bytes() for n in pngs)


def test_a_view_that_fails_in_a_worker_stops_the_map_after_the_views_before_it(canopy_root, tmp_path, capsys):
    root = tmp_path / "canopy"
    shutil.copytree(canopy_root, root)
    broken = load_session(root).views[1].left
    broken.write_bytes(broken.read_bytes()[:200])  # its header still reads, its pixels do not
    db = tmp_path / "m.sqlite"
    assert main(["map", str(root), "--db", str(db), "--no-cloud", "--jobs", "2"]) == 2
    err = capsys.readouterr().err
    assert str(broken) in err and "image cannot be read" in err
    assert "were ingested before this and stay" in err
    assert _fruits(db)[1] == ["v000"]  # the view before the broken one is in the map


def test_no_view_is_an_empty_iteration():
    with pytest.raises(StopIteration):
        next(perceive_views([], None, jobs=2))
